"""Fixtures for the MAVLink bridge tests: emulated vehicles and bridges, always stopped."""

from __future__ import annotations

import pytest
from emulator import VehicleEmulator
from mavlink_helpers import bridge_for, wait_until

# A nimble copter keeps the flights short; still within what PX4 (MPC_XY_VEL_MAX 12 m/s,
# MPC_Z_VEL_MAX_UP 3 m/s) and ArduPilot (WPNAV_SPEED up to 20 m/s) allow.
TEST_DYNAMICS = {"max_speed_xy": 8.0, "max_speed_up": 3.0, "max_accel": 8.0, "position_gain": 3.0}


@pytest.fixture
def vehicles():
    """Start emulators with ``vehicles(autopilot, **config)``; stopped at teardown."""
    started = []

    def _start(autopilot: str, **config) -> VehicleEmulator:
        emulator = VehicleEmulator(autopilot=autopilot, **{**TEST_DYNAMICS, **config}).start()
        started.append(emulator)
        return emulator

    yield _start
    for emulator in started:
        emulator.stop()
    # The emulator turns its own exceptions into status texts to stay alive; a test whose
    # vehicle misbehaved that way has not tested the bridge.
    faults = [t for e in started for t in e.statustexts if t.startswith("emulator error")]
    assert not faults, f"the vehicle emulator failed internally: {faults}"


@pytest.fixture
def bridges():
    """Start bridges on an emulator with ``bridges(emulator, **config)``; stopped at teardown."""
    started = []

    def _start(emulator: VehicleEmulator, **config):
        bridge = bridge_for(emulator, **config)
        bridge.start()
        started.append(bridge)
        return bridge

    yield _start
    for bridge in started:
        bridge.stop()


@pytest.fixture
def flying(vehicles, bridges):
    """``flying(autopilot)``: an armed vehicle hovering at 4 m, bridge in HOLD."""

    def _fly(autopilot: str, takeoff_alt: float = 4.0, **config):
        emulator = vehicles(autopilot)
        bridge = bridges(emulator, arm=True, takeoff_alt=takeoff_alt, **config)
        assert wait_until(lambda: bridge.state == "HOLD", 20.0), bridge.status()
        return emulator, bridge

    return _fly
