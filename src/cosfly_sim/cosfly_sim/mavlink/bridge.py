"""The MAVLink vehicle bridge core (no ROS): one autopilot, position + yaw setpoints.

Two threads:
- the I/O thread reads the link, keeps the vehicle state (heartbeat, pose), sends our
  heartbeat at 1 Hz and streams the current target at ``setpoint_hz``; it notices link
  loss (no autopilot HEARTBEAT for ``link_timeout_s``) and stops the stream then;
- a sequencer thread runs the engage sequence after each (re)connect: message intervals,
  control mode (ArduPilot GUIDED; PX4 OFFBOARD only after streaming setpoints), and, only
  when ``arm`` is set, arming and take-off.

States: DISCONNECTED -> ENGAGING -> HOLD <-> TRACKING; LINK_LOST when the heartbeat stops
(no setpoints), STANDBY when the vehicle is not in the control mode (the pilot or a
failsafe took it; we do not fight that), FAULT when the vehicle refused a step (retried
after ``engage_retry_s``). ``submit_delta`` accepts a WaypointDelta only in HOLD/TRACKING,
with the vehicle armed and a fresh pose; the target it makes is absolute, so resending it
at the stream rate is harmless and keeps PX4's offboard proof-of-life alive.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from cosfly_sim.limits import UAV_LIMITS
from cosfly_sim.mavlink.commands import CommandClient, CommandResult
from cosfly_sim.mavlink.frames import enu_to_ned
from cosfly_sim.mavlink.link import DEFAULT_URLS, LinkClosed, MavlinkLink
from cosfly_sim.mavlink.pose import PoseTracker, VehiclePose
from cosfly_sim.mavlink.protocol import (
    ARDUPILOT,
    PX4,
    TYPE_MASK_POSITION_YAW,
    VehicleHeartbeat,
    control_mode_label,
    control_mode_params,
    parse_vehicle_heartbeat,
)
from cosfly_sim.mavlink.setpoint import Geofence, Target, target_from_delta

log = logging.getLogger("cosfly.mavlink")

DISCONNECTED = "DISCONNECTED"
ENGAGING = "ENGAGING"
HOLD = "HOLD"
TRACKING = "TRACKING"
STANDBY = "STANDBY"
LINK_LOST = "LINK_LOST"
FAULT = "FAULT"


@dataclass
class BridgeConfig:
    url: str = ""  # "" = the SITL default of the autopilot (ArduPilot's when "auto")
    autopilot: str = "auto"  # auto | ardupilot | px4
    arm: bool = False  # arm (and take off) only when asked
    takeoff_alt: float = 10.0  # m above home, used only with arm
    set_mode: bool = True  # request GUIDED / OFFBOARD ourselves
    link_timeout_s: float = 2.0
    setpoint_hz: float = 20.0
    telemetry_hz: float = 25.0  # requested LOCAL_POSITION_NED and ATTITUDE rate
    pose_timeout_s: float = 0.5
    geofence_radius_m: float = 300.0
    geofence_min_alt_m: float = UAV_LIMITS.min_altitude
    geofence_max_alt_m: float = UAV_LIMITS.max_altitude
    map_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # map position of the local origin
    command_timeout_s: float = 1.0
    command_retries: int = 3
    offboard_warmup_s: float = 1.2  # PX4 wants > 1 s of > 2 Hz setpoints before OFFBOARD
    engage_retry_s: float = 5.0
    reengage_after_link_loss: bool = True
    reconnect_interval_s: float = 1.0
    source_system: int = 255
    source_component: int = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER

    def resolved_url(self) -> str:
        if self.url:
            return self.url
        return DEFAULT_URLS[PX4 if self.autopilot == PX4 else ARDUPILOT]

    def validate(self) -> None:
        if self.autopilot not in ("auto", ARDUPILOT, PX4):
            raise ValueError(f"autopilot must be auto, ardupilot or px4, not {self.autopilot!r}")
        if not isinstance(self.arm, bool) or not isinstance(self.set_mode, bool):
            raise ValueError("arm and set_mode must be booleans")
        if not self.setpoint_hz >= 10.0:
            raise ValueError("setpoint_hz must be >= 10 (PX4 needs > 2 Hz; we promise 10)")
        for name in ("link_timeout_s", "telemetry_hz", "pose_timeout_s", "geofence_radius_m"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0")
        if not self.geofence_max_alt_m > self.geofence_min_alt_m:
            raise ValueError("geofence_max_alt_m must exceed geofence_min_alt_m")


@dataclass
class BridgeStatus:
    state: str
    detail: str
    autopilot: str
    mode: str
    armed: bool
    link_up: bool
    pose_fresh: bool
    counters: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Decision:
    """What became of one WaypointDelta."""

    accepted: bool
    reason: str
    target: Target | None = None


class MavlinkBridge:
    def __init__(
        self,
        config: BridgeConfig,
        on_pose: Callable[[VehiclePose], None] | None = None,
        on_status: Callable[[BridgeStatus], None] | None = None,
    ):
        config.validate()
        self.config = config
        self.on_pose = on_pose
        self.on_status = on_status
        self.link = MavlinkLink(
            config.resolved_url(), config.source_system, config.source_component
        )
        self.commands = CommandClient(self._send, config.command_timeout_s, config.command_retries)
        self.poses = PoseTracker(config.pose_timeout_s, config.pose_timeout_s, config.map_offset)
        ox, oy, oz = config.map_offset
        self.fence = Geofence(
            ox,
            oy,
            oz,
            config.geofence_radius_m,
            config.geofence_min_alt_m,
            config.geofence_max_alt_m,
        )
        self._lock = threading.RLock()
        self._running = False
        self._io_thread: threading.Thread | None = None
        self._seq_thread: threading.Thread | None = None
        self._t0 = time.monotonic()
        # vehicle
        self._vehicle: VehicleHeartbeat | None = None
        self._target_ids: tuple[int, int] | None = None
        self._last_hb = -math.inf
        # control
        self._state, self._detail = DISCONNECTED, "waiting for an autopilot heartbeat"
        self._generation = 0  # bumped on link loss: a running sequence stops
        self._engaged_once = False
        self._armed_by_us = False
        self._fault_since = math.inf
        self._target: Target | None = None
        self._hold_follows_pose = True  # before we own the vehicle, "hold" means "where it is"
        self._stream_paused = False  # ArduPilot take-off: our setpoints would cancel it
        self._stream_since: float | None = None
        self._send_now = False
        self._engage_requested = False
        self._next_setpoint = 0.0
        self._next_heartbeat = 0.0
        self._next_reconnect = 0.0
        self._last_open_warning = -math.inf
        self.counters = {
            "setpoints_sent": 0,
            "commands_accepted": 0,
            "commands_refused": 0,
            "steps_limited": 0,
            "geofence_clips": 0,
            "link_losses": 0,
        }

    # -- lifetime ---------------------------------------------------------------------------
    def start(self) -> None:
        self._running = True
        self._io_thread = threading.Thread(target=self._io_loop, name="mavlink-io", daemon=True)
        self._io_thread.start()
        log.info(
            "MAVLink bridge on %s (autopilot %s, arm %s)",
            self.link.url,
            self.config.autopilot,
            self.config.arm,
        )

    def stop(self) -> None:
        self._running = False
        self.commands.cancel()
        self.link.wake()
        for thread in (self._io_thread, self._seq_thread):
            if thread is not None and thread is not threading.current_thread():
                thread.join(timeout=3.0)
        self.link.close()

    # -- public queries -----------------------------------------------------------------------
    def status(self) -> BridgeStatus:
        with self._lock:
            vehicle = self._vehicle
            counters = dict(self.counters)
            counters.update(asdict(self.link.counters))
            counters.update(asdict(self.poses.counters))
            return BridgeStatus(
                state=self._state,
                detail=self._detail,
                autopilot=vehicle.autopilot if vehicle else "",
                mode=vehicle.mode if vehicle else "",
                armed=bool(vehicle and vehicle.armed),
                link_up=self._link_up(time.monotonic()),
                pose_fresh=self.poses.latest(time.monotonic()) is not None,
                counters=counters,
            )

    @property
    def state(self) -> str:
        return self._state

    def pose(self) -> VehiclePose | None:
        with self._lock:
            return self.poses.latest(time.monotonic())

    def target(self) -> Target | None:
        with self._lock:
            return self._target

    # -- commands -------------------------------------------------------------------------------
    def submit_delta(self, dx: float, dy: float, dz: float, dyaw: float) -> Decision:
        """One WaypointDelta (map/ENU, m and rad) -> a new absolute target, or a refusal."""
        delta = (float(dx), float(dy), float(dz), float(dyaw))
        if not all(math.isfinite(v) for v in delta):
            return self._refuse(f"non-finite delta {delta}")
        with self._lock:
            if self._state not in (HOLD, TRACKING):
                return self._refuse(f"bridge is {self._state} ({self._detail})")
            if not (self._vehicle and self._vehicle.armed):
                return self._refuse("vehicle is disarmed")
            pose = self.poses.latest(time.monotonic())
            if pose is None:
                return self._refuse("vehicle pose is stale")
            target = target_from_delta(pose.as_tuple(), delta, self.fence)
            self._target = target
            self._set_state(TRACKING, "following waypoint deltas")
            self._send_now = True
            self.counters["commands_accepted"] += 1
            if target.limited:
                self.counters["steps_limited"] += 1
                log.info("delta %s beyond the feasibility limits: step limited", delta)
            if target.fenced:
                self.counters["geofence_clips"] += 1
                log.warning(
                    "target outside the geofence: clipped to (%.1f, %.1f, %.1f)",
                    target.x,
                    target.y,
                    target.z,
                )
        self.link.wake()
        return Decision(True, "accepted", target)

    def _refuse(self, reason: str) -> Decision:
        self.counters["commands_refused"] += 1
        log.warning("waypoint delta refused: %s", reason)
        return Decision(False, reason)

    # -- state ------------------------------------------------------------------------------------
    def _set_state(self, state: str, detail: str) -> None:
        with self._lock:
            if (state, detail) == (self._state, self._detail):
                return
            if state != self._state:
                level = logging.WARNING if state in (LINK_LOST, FAULT, STANDBY) else logging.INFO
                log.log(level, "state %s -> %s: %s", self._state, state, detail)
            self._state, self._detail = state, detail
            if state == FAULT:
                self._fault_since = time.monotonic()
        if self.on_status is not None:
            self.on_status(self.status())

    def _link_up(self, now: float) -> bool:
        return now - self._last_hb <= self.config.link_timeout_s

    def _send(self, msg) -> bool:
        return self.link.send(msg)

    def _time_boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    # -- I/O thread -----------------------------------------------------------------------------------
    def _io_loop(self) -> None:
        while self._running:
            now = time.monotonic()
            if not self.link.is_open and now >= self._next_reconnect:
                self._next_reconnect = now + self.config.reconnect_interval_s
                try:
                    self.link.open()
                    self.link.counters.opens += 1
                except OSError as exc:
                    if now - self._last_open_warning > 10.0:  # say it, but not every second
                        self._last_open_warning = now
                        log.warning(
                            "cannot open %s (%s); retrying every %.0f s",
                            self.link.url,
                            exc,
                            self.config.reconnect_interval_s,
                        )
            wait = min(self._next_setpoint, self._next_heartbeat, now + 0.05) - now
            try:
                messages = self.link.poll(0.0 if self._send_now else wait)
            except LinkClosed as exc:
                log.warning("link closed: %s", exc)
                messages = []
            now = time.monotonic()
            for msg in messages:
                try:
                    self._dispatch(msg, now)
                except Exception:  # a surprising message must not stop the bridge
                    log.exception("error handling %s", msg.get_type())
            self._tick(now)

    def _dispatch(self, msg, now: float) -> None:
        kind = msg.get_type()
        if kind == "HEARTBEAT":
            self._on_heartbeat(msg, now)
            return
        if self._target_ids is None or msg.get_srcSystem() != self._target_ids[0]:
            return  # not from our vehicle (or we have none yet)
        if kind == "COMMAND_ACK":
            self.commands.handle_ack(msg)
        elif kind == "LOCAL_POSITION_NED":
            with self._lock:
                accepted = self.poses.update_position(msg, now)
                pose = self.poses.latest(now) if accepted else None
            if pose is not None and self.on_pose is not None:
                self.on_pose(pose)
        elif kind == "ATTITUDE":
            with self._lock:
                self.poses.update_attitude(msg, now)
        elif kind == "STATUSTEXT":
            log.info("vehicle says: %s", str(msg.text).rstrip("\x00"))

    def _on_heartbeat(self, msg, now: float) -> None:
        beat = parse_vehicle_heartbeat(msg)
        if beat is None:
            return
        with self._lock:
            if self._target_ids is not None and beat.system != self._target_ids[0]:
                return  # a second vehicle on the link: we follow the first
            wanted = self.config.autopilot
            if wanted != "auto" and beat.autopilot != wanted:
                self._target_ids = (beat.system, beat.component)
                self._last_hb = now
                self._vehicle = beat
                self._set_state(FAULT, f"expected {wanted} but the vehicle is {beat.autopilot}")
                self._fault_since = math.inf  # configuration error: no retry
                return
            if beat.autopilot not in (ARDUPILOT, PX4):
                self._set_state(FAULT, f"unsupported autopilot in HEARTBEAT ({msg.autopilot})")
                self._fault_since = math.inf
                return
            was_up = self._link_up(now) and self._vehicle is not None
            previous = self._vehicle
            self._target_ids = (beat.system, beat.component)
            self._vehicle = beat
            self._last_hb = now
            if not was_up:
                log.info(
                    "autopilot %s (system %d) in %s, %s",
                    beat.autopilot,
                    beat.system,
                    beat.mode,
                    "armed" if beat.armed else "disarmed",
                )
                self._engage_requested = True
                return
            if previous is not None and previous.in_control_mode != beat.in_control_mode:
                self._on_mode_change(beat)

    def _on_mode_change(self, beat: VehicleHeartbeat) -> None:
        if self._state == ENGAGING:
            return  # the sequencer expects and checks this itself
        if not beat.in_control_mode and self._state in (HOLD, TRACKING):
            self._hold_follows_pose = True
            self._set_state(
                STANDBY,
                f"vehicle left {control_mode_label(beat.autopilot)} (now {beat.mode}); commands suspended",
            )
        elif beat.in_control_mode and self._state in (STANDBY, FAULT):
            self._freeze_hold()
            self._set_state(HOLD, f"vehicle in {beat.mode}: holding position")

    def _tick(self, now: float) -> None:
        if now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0
            self._send(
                mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                    mavlink.MAV_AUTOPILOT_INVALID,
                    0,
                    0,
                    mavlink.MAV_STATE_ACTIVE,
                    3,
                )
            )
        with self._lock:
            if self._vehicle is not None and not self._link_up(now) and self._state != LINK_LOST:
                self._on_link_lost(now)
            if (
                self._state == FAULT
                and now - self._fault_since > self.config.engage_retry_s
                and not self._sequencer_running()
            ):
                self._engage_requested = True
        if self._engage_requested:
            self._engage_requested = False
            self._begin_engage()
        if self._send_now or now >= self._next_setpoint:
            period = 1.0 / self.config.setpoint_hz
            if self._send_now:  # a new target goes out now; the stream restarts from here
                self._next_setpoint = now + period
            else:  # keep the nominal rate: schedule from the due time, never in a burst
                self._next_setpoint = max(self._next_setpoint + period, now + 0.5 * period)
            self._send_now = False
            self._stream(now)

    def _on_link_lost(self, now: float) -> None:
        self._generation += 1
        self.commands.cancel()
        self._target = None
        self._stream_since = None
        self._hold_follows_pose = True
        self.counters["link_losses"] += 1
        self._set_state(
            LINK_LOST, f"no autopilot heartbeat for {now - self._last_hb:.1f} s; setpoints stopped"
        )

    def _stream(self, now: float) -> None:
        with self._lock:
            if (
                self._state in (DISCONNECTED, LINK_LOST)
                or self._stream_paused
                or self._target_ids is None
            ):
                self._stream_since = None
                return
            if self._hold_follows_pose:
                pose = self.poses.latest(now)
                if pose is None:
                    self._stream_since = None
                    return
                self._target = Target(*pose.as_tuple())
            target = self._target
            if target is None:
                self._stream_since = None
                return
            ids = self._target_ids
        ox, oy, oz = self.config.map_offset
        x, y, z, yaw = enu_to_ned(target.x - ox, target.y - oy, target.z - oz, target.yaw)
        msg = mavlink.MAVLink_set_position_target_local_ned_message(
            self._time_boot_ms(),
            ids[0],
            ids[1],
            mavlink.MAV_FRAME_LOCAL_NED,
            TYPE_MASK_POSITION_YAW,
            x,
            y,
            z,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            yaw,
            0.0,
        )
        if self._send(msg):
            self.counters["setpoints_sent"] += 1
            if self._stream_since is None:
                self._stream_since = now

    def _freeze_hold(self) -> None:
        """Hold where the vehicle is now (needs a fresh pose; else keep following it)."""
        pose = self.poses.latest(time.monotonic())
        if pose is not None:
            self._target = Target(*pose.as_tuple())
            self._hold_follows_pose = False

    # -- engage sequence (sequencer thread) ---------------------------------------------------------
    def _sequencer_running(self) -> bool:
        return self._seq_thread is not None and self._seq_thread.is_alive()

    def _begin_engage(self) -> None:
        """Start the engage sequence (I/O thread, never under the lock: it may join the old one)."""
        with self._lock:
            self._generation += 1  # stops a sequence still running from before
            generation = self._generation
        if self._sequencer_running():
            self.commands.cancel()
            self._seq_thread.join(timeout=5.0)
        with self._lock:
            self.poses.reset()  # the vehicle may have rebooted: its clock starts over
            self._hold_follows_pose = True
            self._set_state(ENGAGING, "requesting telemetry")
        self._seq_thread = threading.Thread(
            target=self._engage, args=(generation,), name="mavlink-engage", daemon=True
        )
        self._seq_thread.start()

    def _alive(self, generation: int) -> bool:
        return self._running and self._generation == generation

    def _wait_for(self, predicate: Callable[[], bool], timeout: float, generation: int) -> bool:
        deadline = time.monotonic() + timeout
        while self._alive(generation):
            if predicate():
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.02)
        return False

    def _command(
        self, command: int, params: tuple[float, ...], generation: int
    ) -> CommandResult | None:
        if not self._alive(generation) or self._target_ids is None:
            return None
        result = self.commands.run(self._target_ids, command, params)
        if not self._alive(generation):
            return None
        (log.info if result.accepted else log.warning)("%s", result.describe())
        return result

    def _fault(self, detail: str, generation: int) -> None:
        self._progress(FAULT, detail, generation)

    def _progress(self, state: str, detail: str, generation: int) -> None:
        """A state change by the sequencer, dropped when the link was lost meanwhile."""
        with self._lock:
            if self._alive(generation):
                self._set_state(state, detail)

    def _engage(self, generation: int) -> None:
        try:
            self._engage_steps(generation)
        except Exception:
            log.exception("engage sequence failed")
            self._fault("engage sequence raised; see log", generation)
        finally:
            with self._lock:
                self._stream_paused = False

    def _engage_steps(self, gen: int) -> None:
        cfg = self.config
        autopilot = self._vehicle.autopilot
        interval_us = 1e6 / cfg.telemetry_hz
        for message_id in (
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
            mavlink.MAVLINK_MSG_ID_ATTITUDE,
        ):
            result = self._command(
                mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (message_id, interval_us), gen
            )
            if result is None:
                return
        if not self._wait_for(lambda: self.pose() is not None, 5.0, gen):
            self._fault("no fresh LOCAL_POSITION_NED + ATTITUDE from the vehicle", gen)
            return
        label = control_mode_label(autopilot)
        if not self._vehicle.in_control_mode:
            reengaging = self._engaged_once and not cfg.reengage_after_link_loss
            if not cfg.set_mode or reengaging:
                self._progress(
                    STANDBY,
                    f"waiting for the vehicle to enter {label} (now {self._vehicle.mode})",
                    gen,
                )
                return
            if autopilot == PX4:
                # PX4 accepts OFFBOARD only after a setpoint stream has been running (> 2 Hz, ~1 s).
                self._progress(ENGAGING, "streaming setpoints before requesting OFFBOARD", gen)
                if not self._wait_for(self._stream_warm, cfg.offboard_warmup_s + 3.0, gen):
                    self._fault("could not stream setpoints before OFFBOARD", gen)
                    return
            self._progress(ENGAGING, f"requesting {label}", gen)
            result = self._command(mavlink.MAV_CMD_DO_SET_MODE, control_mode_params(autopilot), gen)
            if result is None:
                return
            if not result.accepted:
                self._fault(f"vehicle refused {label}: {result.describe()}", gen)
                return
            self._request_heartbeat()
            if not self._wait_for(lambda: self._vehicle.in_control_mode, 3.0, gen):
                self._fault(
                    f"{label} acknowledged but the vehicle reports {self._vehicle.mode}", gen
                )
                return
        with self._lock:
            self._freeze_hold()
        self._engaged_once = True
        if cfg.arm and not self._armed_by_us and not self._vehicle.armed:
            self._progress(ENGAGING, "arming", gen)
            result = self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,), gen)
            if result is None:
                return
            if not result.accepted:
                self._fault(f"arming refused: {result.describe()}", gen)
                return
            self._request_heartbeat()
            if not self._wait_for(lambda: self._vehicle.armed, 3.0, gen):
                self._fault("arm acknowledged but the vehicle reports disarmed", gen)
                return
            self._armed_by_us = True
            if cfg.takeoff_alt > 0 and not self._take_off(autopilot, gen):
                return
        with self._lock:
            if self._hold_follows_pose:
                self._freeze_hold()
        armed = "armed" if self._vehicle.armed else "disarmed"
        self._progress(HOLD, f"in {self._vehicle.mode}, {armed}: holding position", gen)

    def _request_heartbeat(self) -> None:
        """Ask for a HEARTBEAT now (MAV_CMD_REQUEST_MESSAGE) to confirm a mode or arming
        change without waiting up to a second for the periodic one. Fire and forget: the
        periodic heartbeat confirms it anyway if the request is not supported."""
        if self._target_ids is not None:
            self._send(
                mavlink.MAVLink_command_long_message(
                    *self._target_ids,
                    mavlink.MAV_CMD_REQUEST_MESSAGE,
                    0,
                    float(mavlink.MAVLINK_MSG_ID_HEARTBEAT),
                    0,
                    0,
                    0,
                    0,
                    0,
                    0,
                )
            )

    def _stream_warm(self) -> bool:
        since = self._stream_since
        return since is not None and time.monotonic() - since >= self.config.offboard_warmup_s

    def _altitude(self) -> float | None:
        pose = self.pose()
        return None if pose is None else pose.z - self.config.map_offset[2]

    def _take_off(self, autopilot: str, gen: int) -> bool:
        cfg = self.config
        alt = self._altitude()
        if alt is None:
            self._fault("pose went stale before take-off", gen)
            return False
        if alt > 0.5:
            log.info("already airborne (%.1f m): no take-off", alt)
            return True
        goal = min(cfg.takeoff_alt, cfg.geofence_max_alt_m)
        self._progress(ENGAGING, f"taking off to {goal:.1f} m", gen)
        if autopilot == ARDUPILOT:
            with self._lock:
                self._stream_paused = True  # a position target would replace the take-off
            result = self._command(
                mavlink.MAV_CMD_NAV_TAKEOFF, (0, 0, 0, math.nan, 0, 0, goal), gen
            )
            if result is None:
                return False
            if not result.accepted:
                self._fault(f"take-off refused: {result.describe()}", gen)
                return False
        else:
            with self._lock:
                pose = self.poses.latest(time.monotonic())
                if pose is None:
                    self._fault("pose went stale before take-off", gen)
                    return False
                self._target = Target(pose.x, pose.y, cfg.map_offset[2] + goal, pose.yaw)
                self._hold_follows_pose = False
        climb_time = goal / 0.5 + 10.0  # generous: any copter climbs faster than 0.5 m/s
        reached = self._wait_for(lambda: (self._altitude() or 0.0) >= 0.95 * goal, climb_time, gen)
        with self._lock:
            self._stream_paused = False
            pose = self.poses.latest(time.monotonic())
            if reached and pose is not None:  # hold over here at the take-off altitude
                self._target = Target(pose.x, pose.y, cfg.map_offset[2] + goal, pose.yaw)
                self._hold_follows_pose = False
            else:
                self._freeze_hold()
        if not reached:
            self._fault(f"take-off did not reach {goal:.1f} m", gen)
        return reached
