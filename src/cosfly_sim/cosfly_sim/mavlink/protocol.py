"""MAVLink constants and small codecs the bridge needs: autopilots, flight modes, type masks.

Flight modes live in HEARTBEAT.custom_mode and mean different things per autopilot:
ArduPilot Copter puts its mode number there (GUIDED = 4); PX4 packs a main mode in
bits 16-23 and a sub mode in bits 24-31 (OFFBOARD = main mode 6).
"""

from __future__ import annotations

from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

ARDUPILOT = "ardupilot"
PX4 = "px4"

AUTOPILOT_NAMES = {
    mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA: ARDUPILOT,
    mavlink.MAV_AUTOPILOT_PX4: PX4,
}

# ArduPilot Copter flight mode numbers (HEARTBEAT.custom_mode).
COPTER_MODES = {
    0: "STABILIZE",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
}
COPTER_GUIDED = 4

# PX4 main modes and the AUTO sub modes (px4_custom_mode.h).
PX4_MAIN_MODES = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
}
PX4_AUTO_SUB_MODES = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND"}
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_AUTO = 4
PX4_SUB_LOITER = 3


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """Pack a PX4 main/sub mode into HEARTBEAT.custom_mode."""
    return (main << 16) | (sub << 24)


def px4_split_mode(custom_mode: int) -> tuple[int, int]:
    """Unpack HEARTBEAT.custom_mode of a PX4 vehicle into (main, sub)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(autopilot: str, custom_mode: int) -> str:
    """Human-readable flight mode, e.g. GUIDED, OFFBOARD, AUTO.LOITER."""
    if autopilot == ARDUPILOT:
        return COPTER_MODES.get(custom_mode, f"MODE_{custom_mode}")
    if autopilot == PX4:
        main, sub = px4_split_mode(custom_mode)
        name = PX4_MAIN_MODES.get(main, f"MAIN_{main}")
        if main == PX4_MAIN_AUTO:
            name += "." + PX4_AUTO_SUB_MODES.get(sub, str(sub))
        return name
    return str(custom_mode)


def is_control_mode(autopilot: str, custom_mode: int) -> bool:
    """True when the vehicle is in the mode that obeys our position setpoints."""
    if autopilot == ARDUPILOT:
        return custom_mode == COPTER_GUIDED
    if autopilot == PX4:
        return px4_split_mode(custom_mode)[0] == PX4_MAIN_OFFBOARD
    return False


def control_mode_params(autopilot: str) -> tuple[float, float, float]:
    """MAV_CMD_DO_SET_MODE param1..3 that request GUIDED (ArduPilot) or OFFBOARD (PX4)."""
    base = float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
    if autopilot == ARDUPILOT:
        return base, float(COPTER_GUIDED), 0.0
    if autopilot == PX4:
        return base, float(PX4_MAIN_OFFBOARD), 0.0
    raise ValueError(f"unknown autopilot {autopilot!r}")


def control_mode_label(autopilot: str) -> str:
    return "GUIDED" if autopilot == ARDUPILOT else "OFFBOARD"


# SET_POSITION_TARGET_LOCAL_NED.type_mask: bits set = fields to ignore. Position + yaw
# used; velocity, acceleration and yaw rate ignored (0x09F8 = 2552).
TYPE_MASK_POSITION_YAW = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
)

RESULT_NAMES = {
    mavlink.MAV_RESULT_ACCEPTED: "ACCEPTED",
    mavlink.MAV_RESULT_TEMPORARILY_REJECTED: "TEMPORARILY_REJECTED",
    mavlink.MAV_RESULT_DENIED: "DENIED",
    mavlink.MAV_RESULT_UNSUPPORTED: "UNSUPPORTED",
    mavlink.MAV_RESULT_FAILED: "FAILED",
    mavlink.MAV_RESULT_IN_PROGRESS: "IN_PROGRESS",
}


def command_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name if entry is not None else f"MAV_CMD_{command}"


@dataclass(frozen=True)
class VehicleHeartbeat:
    """What one autopilot HEARTBEAT tells us."""

    system: int
    component: int
    autopilot: str  # ARDUPILOT, PX4 or "other"
    custom_mode: int
    armed: bool
    system_status: int

    @property
    def mode(self) -> str:
        return mode_name(self.autopilot, self.custom_mode)

    @property
    def in_control_mode(self) -> bool:
        return is_control_mode(self.autopilot, self.custom_mode)


def parse_vehicle_heartbeat(msg) -> VehicleHeartbeat | None:
    """A HEARTBEAT from an autopilot, or None for GCSs, companions and other components."""
    if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
        return None
    if msg.type in (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER):
        return None
    return VehicleHeartbeat(
        system=msg.get_srcSystem(),
        component=msg.get_srcComponent(),
        autopilot=AUTOPILOT_NAMES.get(msg.autopilot, "other"),
        custom_mode=int(msg.custom_mode),
        armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        system_status=int(msg.system_status),
    )
