"""A MAVLink vehicle emulator for the bridge tests (test code, not part of the product).

Real SITL binaries cannot be built or fetched here, so this endpoint reproduces the
documented behaviour the bridge relies on, with point-mass dynamics and speed limits.
It follows:

- ArduPilot, "Copter Commands in Guided Mode"
  (https://ardupilot.org/dev/docs/copter-commands-in-guided-mode.html):
  SET_POSITION_TARGET_LOCAL_NED is obeyed only in GUIDED; accepted coordinate_frame
  values are MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED and
  MAV_FRAME_BODY_OFFSET_NED; type_mask bits set mean "ignore"; position, velocity and
  acceleration must each be given for all three axes; yaw or yaw rate alone is not
  supported. Take-off is MAV_CMD_NAV_TAKEOFF (param7 = altitude above home), accepted only
  when armed, in a mode with user take-off (GUIDED), landed, and above the current
  altitude (ArduCopter takeoff.cpp ``do_user_takeoff``); arming in GUIDED needs a position
  estimate; a new position target during the take-off replaces it. Copter modes are the
  HEARTBEAT custom_mode numbers (GUIDED = 4). Failures are MAV_RESULT_FAILED. A landed,
  armed copter disarms after DISARM_DELAY (10 s).
- PX4, "Offboard Mode" (https://docs.px4.io/v1.18/en/flight_modes/offboard and the v1.13
  page https://docs.px4.io/v1.13/en/flight_modes/offboard): the vehicle must already
  receive a setpoint stream (> 2 Hz, for more than a second) before OFFBOARD can be
  engaged or the vehicle armed in it; it leaves OFFBOARD and runs the offboard-loss
  failsafe when setpoints stop for COM_OF_LOSS_T (configurable here, 0.5 s by default;
  recent PX4 releases default to 1 s), here the Hold (AUTO.LOITER) action of a vehicle
  without RC. Supported SET_POSITION_TARGET_LOCAL_NED frames: MAV_FRAME_LOCAL_NED
  and MAV_FRAME_BODY_NED. Modes are set with MAV_CMD_DO_SET_MODE (param1 =
  MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = main mode, 6 = OFFBOARD; param3 = sub mode)
  and reported in HEARTBEAT.custom_mode as main << 16 | sub << 24; a refused transition
  is MAV_RESULT_TEMPORARILY_REJECTED. A landed, armed vehicle disarms after
  COM_DISARM_PRFLT (10 s).
- MAVLink common message set (https://mavlink.io/en/messages/common.html) and "Message
  Rates" (https://mavlink.io/en/guide/message_rates.html): MAV_CMD_SET_MESSAGE_INTERVAL
  param1 = message id, param2 = interval in us (-1 disables, 0 restores the default);
  every COMMAND_LONG is answered by COMMAND_ACK (UNSUPPORTED for unknown commands);
  MAV_CMD_REQUEST_MESSAGE (param1 = message id) sends one HEARTBEAT after its ACK;
  HEARTBEAT carries the autopilot type, MAV_MODE_FLAG_SAFETY_ARMED and custom_mode.

Simplifications (not claimed to be either autopilot): a square-root position controller
with speed and acceleration limits instead of the real cascades; velocity targets are
followed directly (ArduPilot's 3 s timeout kept), acceleration-only targets ignored; the
position estimate is ready after ``position_estimate_after_s``; ArduPilot starts in
STABILIZE with its GCS failsafe off (FS_GCS_ENABLE = 0, the default), PX4 in Hold; no
battery, wind, RC or parameters protocol.

Fault injection for the tests: garbage bytes, malformed frames (bad CRC, truncated, NaN
fields), refused modes and commands, withheld ACKs, a dropped link (no traffic either
way), a closed TCP connection, stale / out-of-order positions, a frozen position stream.
"""

from __future__ import annotations

import contextlib
import math
import os
import random
import select
import socket
import threading
import time
from dataclasses import dataclass, field

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("ardupilotmega")
mavlink = mavutil.mavlink

COPTER_GUIDED, COPTER_LOITER, COPTER_LAND, COPTER_STABILIZE = 4, 5, 9, 0
COPTER_KNOWN_MODES = {0, 2, 3, 4, 5, 6, 9, 16, 17}
PX4_MAIN_POSCTL, PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 3, 4, 6
PX4_SUB_LOITER, PX4_SUB_LAND = 3, 6
ARDUPILOT_FRAMES = {
    mavlink.MAV_FRAME_LOCAL_NED,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED,
    mavlink.MAV_FRAME_BODY_NED,
    mavlink.MAV_FRAME_BODY_OFFSET_NED,
}
PX4_FRAMES = {mavlink.MAV_FRAME_LOCAL_NED, mavlink.MAV_FRAME_BODY_NED}
POS_BITS, VEL_BITS, ACC_BITS = 0b111, 0b111000, 0b111000000
YAW_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
YAW_RATE_IGNORE = mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class EmulatorConfig:
    autopilot: str = "ardupilot"  # ardupilot | px4
    port: int = 0  # 0: a free port; ArduPilot listens on TCP, PX4 sends UDP to it
    system_id: int = 1
    rate_hz: float = 100.0
    position_estimate_after_s: float = 0.0  # EKF origin/position available after this
    start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_ned: float = 0.0
    max_speed_xy: float = 5.0  # WPNAV_SPEED / MPC_XY_CRUISE, m/s
    max_speed_up: float = 2.5  # WPNAV_SPEED_UP / MPC_Z_V_AUTO_UP
    max_speed_down: float = 1.5  # WPNAV_SPEED_DN / MPC_Z_V_AUTO_DN
    max_accel: float = 5.0  # m/s^2
    max_yaw_rate: float = math.radians(90.0)
    position_gain: float = 2.0  # 1/s, P gain from position error to velocity
    offboard_loss_timeout_s: float = 0.5  # PX4 COM_OF_LOSS_T
    offboard_min_stream_s: float = 1.0  # PX4: stream "for more than a second" first
    disarm_delay_s: float = 10.0  # DISARM_DELAY / COM_DISARM_PRFLT


@dataclass
class SetpointRecord:
    t: float  # local monotonic receive time
    frame: int
    type_mask: int
    x: float
    y: float
    z: float
    yaw: float
    target_system: int


@dataclass
class VehicleState:
    pos: list = field(default_factory=lambda: [0.0, 0.0, 0.0])  # NED, m
    vel: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    yaw: float = 0.0  # NED heading, rad
    armed: bool = False
    custom_mode: int = 0
    flying: bool = False
    target: list | None = None  # NED position target
    target_yaw: float | None = None
    target_vel: list | None = None
    target_vel_time: float = 0.0
    landed_since: float = 0.0


class VehicleEmulator:
    """Run with ``start()``; ``url`` is what the bridge connects to."""

    def __init__(self, config: EmulatorConfig | None = None, **overrides):
        self.config = config or EmulatorConfig(**overrides)
        cfg = self.config
        if cfg.autopilot not in ("ardupilot", "px4"):
            raise ValueError(cfg.autopilot)
        self.px4 = cfg.autopilot == "px4"
        if self.px4:
            port = cfg.port or free_port(socket.SOCK_DGRAM)
            self.url = f"udpin:127.0.0.1:{port}"  # the bridge binds it; we send to it
            self.conn = mavutil.mavlink_connection(
                f"udpout:127.0.0.1:{port}", source_system=cfg.system_id, source_component=1
            )
        else:
            port = cfg.port or free_port()
            self.url = f"tcp:127.0.0.1:{port}"
            self.conn = mavutil.mavlink_connection(
                f"tcpin:127.0.0.1:{port}", source_system=cfg.system_id, source_component=1
            )
        self.port = port
        self._lock = threading.RLock()
        self._write_lock = threading.Lock()
        self._running = False
        self._thread: threading.Thread | None = None
        self._boot = time.monotonic()
        self.state = VehicleState()
        self.state.pos = list(cfg.start_ned)
        self.state.yaw = cfg.start_yaw_ned
        self.state.flying = cfg.start_ned[2] < -0.3
        self.state.custom_mode = (
            (PX4_MAIN_AUTO << 16) | (PX4_SUB_LOITER << 24) if self.px4 else COPTER_STABILIZE
        )
        self.home = list(cfg.start_ned[:2]) + [0.0]
        self.takeoff_active = False
        # message id -> interval s (None: off). Both streams are off until requested.
        self.intervals: dict[int, float | None] = {
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: None,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: None,
        }
        self._next_send: dict[int, float] = {}
        self._next_heartbeat = 0.0
        # PX4 offboard proof of life
        self._last_setpoint_t = -math.inf
        self._stream_start_t: float | None = None
        self._last_setpoint: SetpointRecord | None = None
        # fault knobs (set from the test thread)
        self.refuse_modes = False
        self.drop_acks: set[int] = set()
        self.refuse_commands: set[int] = (
            set()
        )  # answered FAILED / TEMPORARILY_REJECTED, not acted on
        self.link_down = False
        self.freeze_positions = False
        # records
        self.setpoints: list[SetpointRecord] = []
        self.commands: list[tuple[float, int, tuple]] = []
        self.acks: list[tuple[int, int]] = []
        self.statustexts: list[str] = []
        self.companion_heartbeats = 0
        self.mode_history: list[int] = [self.state.custom_mode]

    # -- lifetime ----------------------------------------------------------------------------
    def start(self) -> VehicleEmulator:
        self._running = True
        self._thread = threading.Thread(
            target=self._loop, name=f"emulator-{self.config.autopilot}", daemon=True
        )
        self._thread.start()
        return self

    def stop(self) -> None:
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=3.0)
        self.conn.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # -- queries for tests -------------------------------------------------------------------
    def time_boot_ms(self) -> int:
        return int((time.monotonic() - self._boot) * 1000)

    @property
    def armed(self) -> bool:
        return self.state.armed

    @property
    def custom_mode(self) -> int:
        return self.state.custom_mode

    def in_control_mode(self) -> bool:
        if self.px4:
            return (self.state.custom_mode >> 16) & 0xFF == PX4_MAIN_OFFBOARD
        return self.state.custom_mode == COPTER_GUIDED

    def position_enu(self) -> tuple[float, float, float, float]:
        with self._lock:
            n, e, d = self.state.pos
            yaw_enu = math.atan2(math.cos(self.state.yaw), math.sin(self.state.yaw))  # pi/2 - yaw
            return e, n, -d, yaw_enu

    def commands_of(self, command: int) -> list[tuple]:
        return [params for _, cmd, params in self.commands if cmd == command]

    def setpoints_since(self, t: float) -> list[SetpointRecord]:
        with self._lock:
            return [s for s in self.setpoints if s.t >= t]

    # -- fault injection ---------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        with self._write_lock, contextlib.suppress(OSError):
            self.conn.write(data)

    def _send(self, msg) -> None:
        if self.link_down:
            return
        with self._write_lock, contextlib.suppress(OSError):
            self.conn.write(msg.pack(self.conn.mav))

    def inject_garbage(self, nbytes: int = 256, seed: int = 0) -> None:
        """Random bytes, including stray MAVLink start markers."""
        rng = random.Random(seed)
        data = bytearray(rng.randrange(256) for _ in range(nbytes))
        for i in range(0, nbytes, 17):
            data[i] = 0xFD if i % 2 else 0xFE
        self._write(bytes(data))

    def inject_malformed(self) -> None:
        """A frame with a bad CRC, a truncated frame and a frame of an unknown message id."""
        hb = mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0, 3
        ).pack(self.conn.mav)
        bad_crc = bytearray(hb)
        bad_crc[-1] ^= 0xFF
        self._write(bytes(bad_crc))
        self._write(hb[: len(hb) // 2])
        # MAVLink 2 frame with message id 0xABCDEF (unknown), valid-looking header
        self._write(
            bytes([0xFD, 4, 0, 0, 7, self.config.system_id, 1, 0xEF, 0xCD, 0xAB, 1, 2, 3, 4, 0, 0])
        )

    def inject_nan_telemetry(self) -> None:
        """Well-formed LOCAL_POSITION_NED and ATTITUDE messages full of NaN."""
        nan = float("nan")
        self._send(
            mavlink.MAVLink_local_position_ned_message(self.time_boot_ms(), nan, nan, nan, 0, 0, 0)
        )
        self._send(mavlink.MAVLink_attitude_message(self.time_boot_ms(), 0, 0, nan, 0, 0, 0))

    def send_stale_positions(
        self, count: int = 5, age_s: float = 5.0, offset_m: float = 100.0
    ) -> None:
        """LOCAL_POSITION_NED from ``age_s`` ago (time_boot_ms going backwards), far away."""
        t = max(0, self.time_boot_ms() - int(age_s * 1000))
        with self._lock:
            n, e, d = self.state.pos
        for i in range(count):
            self._send(
                mavlink.MAVLink_local_position_ned_message(
                    t + i, n + offset_m, e + offset_m, d, 0, 0, 0
                )
            )

    def close_link(self) -> None:
        """Hang up the TCP client (ArduPilot); it has to reconnect."""
        with self._write_lock:
            port = getattr(self.conn, "port", None)
            if isinstance(port, socket.socket) and hasattr(self.conn, "listen"):
                port.close()
                self.conn.port = None
                self.conn.fd = self.conn.listen.fileno()

    # -- main loop -----------------------------------------------------------------------------
    def _loop(self) -> None:
        # Physics and telemetry run every 1/rate_hz; incoming bytes wake us at once, so the
        # receive times recorded for setpoints are accurate (the benchmark relies on them).
        dt = 1.0 / self.config.rate_hz
        last = next_step = time.monotonic()
        while self._running:
            fd = getattr(self.conn, "fd", None)
            wait = max(0.0, next_step - time.monotonic())
            try:
                if fd is not None:
                    select.select([fd], [], [], wait)
                else:
                    time.sleep(wait)
            except (OSError, ValueError):
                time.sleep(wait)
            self._receive()
            now = time.monotonic()
            if now < next_step:
                continue
            next_step = max(next_step + dt, now)
            with self._lock:
                self._physics(now, now - last)
                self._autopilot_logic(now)
            last = now
            self._telemetry(now)

    def _receive(self) -> None:
        for _ in range(200):
            try:
                msg = self.conn.recv_msg()
            except (OSError, ValueError):
                return
            if msg is None:
                return
            if self.link_down:
                continue  # the radio is down: nothing gets through
            try:
                self._handle(msg, time.monotonic())
            except Exception as exc:  # keep the emulator alive; the test reads statustexts
                self.statustexts.append(f"emulator error: {exc!r}")

    def _handle(self, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            if msg.get_srcSystem() != self.config.system_id:
                self.companion_heartbeats += 1
        elif kind == "COMMAND_LONG":
            if msg.target_system in (0, self.config.system_id):
                self._handle_command(msg, now)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED" and msg.target_system == self.config.system_id:
            self._handle_setpoint(msg, now)

    # -- commands ------------------------------------------------------------------------------
    def _ack(self, command: int, result: int) -> None:
        if command in self.drop_acks:
            return
        self.acks.append((command, result))
        self._send(mavlink.MAVLink_command_ack_message(command, result))

    def _text(self, text: str, severity: int = mavlink.MAV_SEVERITY_INFO) -> None:
        self.statustexts.append(text)
        self._send(mavlink.MAVLink_statustext_message(severity, text.encode()[:50]))

    def _position_ok(self, now: float) -> bool:
        return now - self._boot >= self.config.position_estimate_after_s

    def _handle_command(self, msg, now: float) -> None:
        params = (
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
        )
        cmd = msg.command
        with self._lock:
            self.commands.append((now, cmd, params))
            if cmd in self.refuse_commands:
                result = (
                    mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                    if self.px4
                    else mavlink.MAV_RESULT_FAILED
                )
            elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                result = self._set_interval(int(params[0]), params[1])
            elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
                result = self._set_mode_command(params, now)
            elif cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                result = self._arm_command(params, now)
            elif cmd == mavlink.MAV_CMD_NAV_TAKEOFF and not self.px4:
                result = self._takeoff_command(params, now)
            elif cmd == mavlink.MAV_CMD_REQUEST_MESSAGE:
                requested = int(params[0]) == mavlink.MAVLINK_MSG_ID_HEARTBEAT
                result = mavlink.MAV_RESULT_ACCEPTED if requested else mavlink.MAV_RESULT_DENIED
            else:
                result = mavlink.MAV_RESULT_UNSUPPORTED
        self._ack(cmd, result)
        if cmd == mavlink.MAV_CMD_REQUEST_MESSAGE and result == mavlink.MAV_RESULT_ACCEPTED:
            with self._lock:
                heartbeat = self._heartbeat()
            self._send(heartbeat)  # "the requested message is sent after the ACK"

    def _set_interval(self, message_id: int, interval_us: float) -> int:
        if message_id not in self.intervals:
            return mavlink.MAV_RESULT_DENIED
        if interval_us < 0:
            self.intervals[message_id] = None
        elif interval_us == 0:
            self.intervals[message_id] = None  # our default for these streams is off
        else:
            self.intervals[message_id] = interval_us / 1e6
        self._next_send[message_id] = 0.0
        return mavlink.MAV_RESULT_ACCEPTED

    def _enter_mode(self, custom_mode: int) -> None:
        s = self.state
        s.custom_mode = custom_mode
        self.mode_history.append(custom_mode)
        s.target = list(s.pos)  # every mode starts by holding where the vehicle is
        s.target_yaw = None
        s.target_vel = None
        self.takeoff_active = False

    def _set_mode_command(self, params, now: float) -> int:
        if not int(params[0]) & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return mavlink.MAV_RESULT_DENIED
        if self.px4:
            main, sub = int(params[1]), int(params[2])
            if self.refuse_modes:
                self._text("Mode switch rejected", mavlink.MAV_SEVERITY_CRITICAL)
                return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
            if main == PX4_MAIN_OFFBOARD:
                if not self._offboard_signal_ok(now):
                    self._text(
                        "Switching to Offboard is currently not available",
                        mavlink.MAV_SEVERITY_CRITICAL,
                    )
                    return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                self._enter_mode(main << 16)
                self._apply_setpoint(self._last_setpoint)
                return mavlink.MAV_RESULT_ACCEPTED
            if main == PX4_MAIN_AUTO and sub in (PX4_SUB_LOITER, PX4_SUB_LAND):
                self._enter_mode((main << 16) | (sub << 24))
                return mavlink.MAV_RESULT_ACCEPTED
            if main == PX4_MAIN_POSCTL:
                self._enter_mode(main << 16)
                return mavlink.MAV_RESULT_ACCEPTED
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED
        mode = int(params[1])
        if self.refuse_modes or mode not in COPTER_KNOWN_MODES:
            self._text("Flight mode change failed", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_FAILED
        if mode == COPTER_GUIDED and not self._position_ok(now):
            self._text("Mode change failed: requires position", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_FAILED
        self._enter_mode(mode)
        return mavlink.MAV_RESULT_ACCEPTED

    def _arm_command(self, params, now: float) -> int:
        s = self.state
        forced = int(params[1]) == 21196
        if params[0] < 0.5:  # disarm
            if s.flying and not forced:
                return (
                    mavlink.MAV_RESULT_FAILED
                    if not self.px4
                    else mavlink.MAV_RESULT_TEMPORARILY_REJECTED
                )
            s.armed = False
            return mavlink.MAV_RESULT_ACCEPTED
        refused = mavlink.MAV_RESULT_TEMPORARILY_REJECTED if self.px4 else mavlink.MAV_RESULT_FAILED
        if s.armed:
            return mavlink.MAV_RESULT_ACCEPTED
        if not self._position_ok(now):
            self._text("PreArm: Need Position Estimate", mavlink.MAV_SEVERITY_CRITICAL)
            return refused
        if self.px4 and self.in_control_mode() and not self._offboard_signal_ok(now):
            self._text("Arming denied: no offboard signal", mavlink.MAV_SEVERITY_CRITICAL)
            return refused
        s.armed = True
        s.landed_since = now
        s.target = list(s.pos)
        return mavlink.MAV_RESULT_ACCEPTED

    def _takeoff_command(self, params, now: float) -> int:
        s = self.state
        alt = float(params[6])
        if not s.armed or s.custom_mode != COPTER_GUIDED or s.flying or not alt > -s.pos[2]:
            self._text("Takeoff failed", mavlink.MAV_SEVERITY_WARNING)
            return mavlink.MAV_RESULT_FAILED
        s.flying = True
        self.takeoff_active = True
        s.target = [s.pos[0], s.pos[1], self.home[2] - alt]
        s.target_vel = None
        return mavlink.MAV_RESULT_ACCEPTED

    # -- setpoints -----------------------------------------------------------------------------
    def _handle_setpoint(self, msg, now: float) -> None:
        record = SetpointRecord(
            now,
            msg.coordinate_frame,
            msg.type_mask,
            msg.x,
            msg.y,
            msg.z,
            msg.yaw,
            msg.target_system,
        )
        frames = PX4_FRAMES if self.px4 else ARDUPILOT_FRAMES
        mask = msg.type_mask
        pos_used = (mask & POS_BITS) == 0
        vel_used = (mask & VEL_BITS) == 0
        partial = any((mask & bits) not in (0, bits) for bits in (POS_BITS, VEL_BITS, ACC_BITS))
        finite = all(math.isfinite(v) for v in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz))
        valid = msg.coordinate_frame in frames and not partial and (pos_used or vel_used) and finite
        with self._lock:
            self.setpoints.append(record)
            if not valid:
                return
            if self.px4:  # any valid setpoint is offboard proof of life
                if (
                    self._stream_start_t is None
                    or now - self._last_setpoint_t > self.config.offboard_loss_timeout_s
                ):
                    self._stream_start_t = now
                self._last_setpoint_t = now
                self._last_setpoint = msg
                if self.in_control_mode():
                    self._apply_setpoint(msg)
            elif self.state.custom_mode == COPTER_GUIDED:
                self.takeoff_active = False  # a position target replaces a take-off
                self._apply_setpoint(msg)

    def _apply_setpoint(self, msg) -> None:
        if msg is None:
            return
        s = self.state
        frame = msg.coordinate_frame
        mask = msg.type_mask
        if (mask & POS_BITS) == 0:
            x, y, z = msg.x, msg.y, msg.z
            if frame in (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED):
                c, sn = math.cos(s.yaw), math.sin(s.yaw)
                x, y = c * x - sn * y, sn * x + c * y
            if frame != mavlink.MAV_FRAME_LOCAL_NED:
                x, y, z = s.pos[0] + x, s.pos[1] + y, s.pos[2] + z
            s.target, s.target_vel = [x, y, z], None
        elif (mask & VEL_BITS) == 0:
            s.target_vel, s.target_vel_time = [msg.vx, msg.vy, msg.vz], time.monotonic()
            s.target = None
        if not mask & YAW_IGNORE and math.isfinite(msg.yaw):
            relative = frame == mavlink.MAV_FRAME_BODY_OFFSET_NED
            s.target_yaw = (s.yaw if relative else 0.0) + msg.yaw

    def _offboard_signal_ok(self, now: float) -> bool:
        return (
            self._stream_start_t is not None
            and now - self._last_setpoint_t <= self.config.offboard_loss_timeout_s
            and now - self._stream_start_t >= self.config.offboard_min_stream_s
        )

    # -- autopilot logic + dynamics ----------------------------------------------------------------
    def _autopilot_logic(self, now: float) -> None:
        s, cfg = self.state, self.config
        if (
            self.px4
            and self.in_control_mode()
            and now - self._last_setpoint_t > cfg.offboard_loss_timeout_s
        ):
            self._enter_mode((PX4_MAIN_AUTO << 16) | (PX4_SUB_LOITER << 24))
            self._text(
                "Failsafe activated: no offboard signal, holding", mavlink.MAV_SEVERITY_CRITICAL
            )
        if not self.px4 and s.target_vel is not None and now - s.target_vel_time > 3.0:
            s.target_vel, s.target = None, list(s.pos)  # Copter stops after 3 s without update
        # take-off detection: a setpoint above ground in OFFBOARD lifts PX4 off
        if (
            s.armed
            and not s.flying
            and self.px4
            and self.in_control_mode()
            and s.target
            and s.target[2] < s.pos[2] - 0.3
        ):
            s.flying = True
        if s.armed and not s.flying and now - s.landed_since > cfg.disarm_delay_s:
            s.armed = False
            self._text("Disarming: landed without take-off")
        if (
            s.flying
            and s.pos[2] >= -0.05
            and s.vel[2] >= 0
            and s.target is not None
            and s.target[2] >= -0.05
        ):
            s.flying = False  # touched down
            s.landed_since = now
        if self.takeoff_active and s.target is not None and abs(s.pos[2] - s.target[2]) < 0.1:
            self.takeoff_active = False

    def _approach_speed(self, distance: float) -> float:
        cfg = self.config
        return min(cfg.position_gain * distance, math.sqrt(2.0 * 0.5 * cfg.max_accel * distance))

    def _physics(self, now: float, dt: float) -> None:
        # An autopilot's controller runs at a fixed rate however late this thread wakes:
        # one long step of the position law would overshoot and ring on a loaded machine.
        if dt <= 0:
            return
        substeps = max(1, math.ceil(dt * self.config.rate_hz - 1e-6))
        for _ in range(substeps):
            self._physics_step(dt / substeps)

    def _physics_step(self, dt: float) -> None:
        s, cfg = self.state, self.config
        moving = s.armed and s.flying
        if not moving:
            s.vel = [0.0, 0.0, 0.0]
            return
        if s.target_vel is not None:
            desired = list(s.target_vel)
        elif s.target is not None:
            # A square-root position controller (as ArduPilot's AC_PosControl and PX4's
            # trajectory generator do): linear near the target, and never faster than the
            # speed it can still brake from, so it arrives without overshoot.
            desired = [0.0, 0.0, 0.0]
            err_xy = (s.target[0] - s.pos[0], s.target[1] - s.pos[1])
            dist_xy = math.hypot(*err_xy)
            if dist_xy > 1e-9:
                speed = self._approach_speed(dist_xy)
                desired[0], desired[1] = err_xy[0] / dist_xy * speed, err_xy[1] / dist_xy * speed
            err_z = s.target[2] - s.pos[2]
            desired[2] = math.copysign(self._approach_speed(abs(err_z)), err_z)
        else:
            desired = [0.0, 0.0, 0.0]
        horizontal = math.hypot(desired[0], desired[1])
        if horizontal > cfg.max_speed_xy:
            desired[0] *= cfg.max_speed_xy / horizontal
            desired[1] *= cfg.max_speed_xy / horizontal
        desired[2] = min(max(desired[2], -cfg.max_speed_up), cfg.max_speed_down)  # NED: up is -z
        step = cfg.max_accel * dt
        for i in range(3):
            s.vel[i] += min(max(desired[i] - s.vel[i], -step), step)
            s.pos[i] += s.vel[i] * dt
        if s.pos[2] > 0.0:  # the ground
            s.pos[2], s.vel[2] = 0.0, 0.0
        if s.target_yaw is not None:
            err = (s.target_yaw - s.yaw + math.pi) % (2 * math.pi) - math.pi
            turn = min(max(err, -cfg.max_yaw_rate * dt), cfg.max_yaw_rate * dt)
            s.yaw = (s.yaw + turn + math.pi) % (2 * math.pi) - math.pi

    # -- telemetry ---------------------------------------------------------------------------------
    def _heartbeat(self):
        s = self.state
        base = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if s.armed:
            base |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.in_control_mode():
            base |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        autopilot = mavlink.MAV_AUTOPILOT_PX4 if self.px4 else mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
        status = mavlink.MAV_STATE_ACTIVE if s.armed else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(
            mavlink.MAV_TYPE_QUADROTOR, autopilot, base, s.custom_mode, status, 3
        )

    def _telemetry(self, now: float) -> None:
        if self.link_down:
            return
        with self._lock:
            s = self.state
            out = []
            if now >= self._next_heartbeat:
                self._next_heartbeat = now + 1.0
                out.append(self._heartbeat())
            t_ms = self.time_boot_ms()
            for message_id, interval in self.intervals.items():
                if interval is None or now < self._next_send.get(message_id, 0.0):
                    continue
                self._next_send[message_id] = now + interval
                if message_id == mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                    if self.freeze_positions:
                        continue
                    out.append(mavlink.MAVLink_local_position_ned_message(t_ms, *s.pos, *s.vel))
                else:
                    out.append(
                        mavlink.MAVLink_attitude_message(t_ms, 0.0, 0.0, s.yaw, 0.0, 0.0, 0.0)
                    )
        for msg in out:
            self._send(msg)
