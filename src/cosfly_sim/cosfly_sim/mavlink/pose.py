"""The vehicle pose from LOCAL_POSITION_NED + ATTITUDE, in the ROS map frame (ENU).

Only fresh, in-order, finite samples count: a sample whose ``time_boot_ms`` is not newer
than the last accepted one is dropped (out of order or repeated), and ``latest`` returns
None when either message is older than ``max_age_s`` (wall clock) or the two disagree in
vehicle time by more than ``max_skew_s``. No setpoint may be computed from a None pose.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from cosfly_sim.mavlink.frames import ned_to_enu

log = logging.getLogger(__name__)

# After this many consecutive backwards samples, believe the vehicle rebooted its clock.
_REBOOT_RUN = 40


@dataclass(frozen=True)
class VehiclePose:
    """Map-frame (ENU) pose: x, y, z in m; yaw in rad CCW from east."""

    x: float
    y: float
    z: float
    yaw: float
    time_boot_ms: int  # vehicle time of the position sample
    received: float  # local monotonic time the newer of the two samples arrived

    def as_tuple(self) -> tuple[float, float, float, float]:
        return self.x, self.y, self.z, self.yaw


@dataclass
class PoseCounters:
    positions: int = 0
    attitudes: int = 0
    out_of_order: int = 0
    non_finite: int = 0


class PoseTracker:
    def __init__(
        self,
        max_age_s: float = 0.5,
        max_skew_s: float = 0.5,
        map_offset: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ):
        self.max_age_s = max_age_s
        self.max_skew_s = max_skew_s
        self.map_offset = map_offset
        self.counters = PoseCounters()
        self.reset()

    def reset(self) -> None:
        """Forget ordering and samples (after a reconnect: the vehicle may have rebooted)."""
        self._pos: tuple[int, float, float, float, float] | None = None  # t_ms, x, y, z, wall
        self._att: tuple[int, float, float] | None = None  # t_ms, yaw_ned, wall
        self._backwards = {"pos": 0, "att": 0}

    def _in_order(self, kind: str, t_ms: int, last: int | None) -> bool:
        if last is None or t_ms > last:
            self._backwards[kind] = 0
            return True
        self._backwards[kind] += 1
        self.counters.out_of_order += 1
        if self._backwards[kind] >= _REBOOT_RUN:
            log.warning(
                "vehicle clock went back for %d %s samples: assuming a reboot", _REBOOT_RUN, kind
            )
            self._backwards[kind] = 0
            return True
        if self.counters.out_of_order % 20 == 1:
            log.warning(
                "dropped out-of-order %s sample (time_boot_ms %d <= %d); %d dropped so far",
                kind,
                t_ms,
                last,
                self.counters.out_of_order,
            )
        return False

    def update_position(self, msg, now: float) -> bool:
        """LOCAL_POSITION_NED; True when accepted."""
        x, y, z = float(msg.x), float(msg.y), float(msg.z)
        if not all(math.isfinite(v) for v in (x, y, z)):
            self.counters.non_finite += 1
            log.warning("dropped LOCAL_POSITION_NED with non-finite values (%s, %s, %s)", x, y, z)
            return False
        t_ms = int(msg.time_boot_ms)
        if not self._in_order("pos", t_ms, self._pos[0] if self._pos else None):
            return False
        self._pos = (t_ms, x, y, z, now)
        self.counters.positions += 1
        return True

    def update_attitude(self, msg, now: float) -> bool:
        """ATTITUDE; True when accepted."""
        yaw = float(msg.yaw)
        if not math.isfinite(yaw):
            self.counters.non_finite += 1
            log.warning("dropped ATTITUDE with non-finite yaw")
            return False
        t_ms = int(msg.time_boot_ms)
        if not self._in_order("att", t_ms, self._att[0] if self._att else None):
            return False
        self._att = (t_ms, yaw, now)
        self.counters.attitudes += 1
        return True

    def latest(self, now: float) -> VehiclePose | None:
        """The fresh map-frame pose, or None when stale, inconsistent or not yet known."""
        if self._pos is None or self._att is None:
            return None
        t_pos, xn, yn, zn, wall_pos = self._pos
        t_att, yaw_ned, wall_att = self._att
        if now - min(wall_pos, wall_att) > self.max_age_s:
            return None
        if abs(t_pos - t_att) > self.max_skew_s * 1000.0:
            return None
        x, y, z, yaw = ned_to_enu(xn, yn, zn, yaw_ned)
        ox, oy, oz = self.map_offset
        return VehiclePose(x + ox, y + oy, z + oz, yaw, t_pos, max(wall_pos, wall_att))
