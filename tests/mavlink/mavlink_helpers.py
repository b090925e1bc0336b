"""Shared pieces of the MAVLink tests: start an emulator + bridge pair, wait for things."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

from cosfly_sim.mavlink.bridge import BridgeConfig, MavlinkBridge
from emulator import VehicleEmulator

AUTOPILOTS = ["ardupilot", "px4"]


def wait_until(predicate: Callable[[], bool], timeout: float = 10.0, step: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


def bridge_for(emulator: VehicleEmulator, **overrides) -> MavlinkBridge:
    config = BridgeConfig(url=emulator.url, autopilot=emulator.config.autopilot, **overrides)
    return MavlinkBridge(config)


def distance(a, b) -> float:
    return math.dist(a[:3], b[:3])


def fly_to_rest(
    bridge: MavlinkBridge, emulator: VehicleEmulator, goal, tol: float = 0.1, timeout: float = 12.0
) -> bool:
    """Wait until the vehicle is within ``tol`` of goal (x, y, z) and nearly still."""

    def settled() -> bool:
        pose = bridge.pose()
        speed = math.hypot(*emulator.state.vel)
        return pose is not None and distance(pose.as_tuple(), goal) < tol and speed < 0.2

    if wait_until(settled, timeout):
        return True
    # pytest shows a failing test's stdout: say where the vehicle ended up and why
    print(
        f"not at rest at {goal} within {tol} m after {timeout} s: bridge pose {bridge.pose()}, "
        f"target {bridge.target()}, vehicle at {emulator.position_enu()} (ENU) moving "
        f"{emulator.state.vel} toward {emulator.state.target} (NED); {bridge.status()}"
    )
    return False
