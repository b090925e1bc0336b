"""Shared fixtures: an isolated DDS domain per test process and real node processes.

Tests that start nodes use ``launch`` to run ``ros2 run <pkg> <exe>`` as real processes
(over Fast DDS with the shared-memory profile from cosfly_env.sh) and ``ros_node`` for an
in-test rclpy node to talk to them.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _unique_domain_id() -> int:
    # Spread concurrent pytest processes (CI, developers, xdist workers) over domains 1..200.
    return 1 + (os.getpid() % 200)


@pytest.fixture(scope="session", autouse=True)
def ros_domain() -> int:
    domain = int(os.environ.get("COSFLY_TEST_DOMAIN", _unique_domain_id()))
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    return domain


class NodeProcess:
    def __init__(self, args: list[str], log_path: Path, env: dict[str, str]):
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(
            args, stdout=self._log, stderr=subprocess.STDOUT, env=env, start_new_session=True
        )

    def log(self) -> str:
        if not self._log.closed:  # stop() closes it; its text is still on disk
            self._log.flush()
        return self.log_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGINT, timeout: float = 10.0) -> int:
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=timeout)
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def launch(tmp_path: Path) -> Iterator[Callable[..., NodeProcess]]:
    """Start ``ros2 run pkg exe`` with ROS parameters; every process is stopped at teardown."""
    started: list[NodeProcess] = []

    def _launch(
        package: str, executable: str, *args: str, params: dict | None = None
    ) -> NodeProcess:
        cmd = ["ros2", "run", package, executable, *args]
        if params:
            cmd.append("--ros-args")
            for key, value in params.items():
                if isinstance(value, bool):
                    value = "true" if value else "false"
                cmd += ["-p", f"{key}:={value}"]
        log_path = tmp_path / f"{executable}-{len(started)}.log"
        node = NodeProcess(cmd, log_path, dict(os.environ))
        started.append(node)
        return node

    yield _launch
    for node in reversed(started):
        node.stop()


@pytest.fixture
def ros_node(request: pytest.FixtureRequest):
    """An rclpy node in the test process, spun by the test with ``spin_until``."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node(f"cosfly_test_{os.getpid()}", context=context)
    executor = rclpy.executors.SingleThreadedExecutor(context=context)
    executor.add_node(node)

    def spin_until(predicate: Callable[[], bool], timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            executor.spin_once(timeout_sec=0.05)
        return predicate()

    node.spin_until = spin_until  # type: ignore[attr-defined]
    yield node
    executor.shutdown()
    node.destroy_node()
    rclpy.shutdown(context=context)


@pytest.fixture
def grey_window() -> Callable:
    """A factory of 5-frame windows of noisy grey frames (the newest ``brighten`` levels
    brighter), the UAV flying forward at 20 m, the target's box in the image centre."""
    import numpy as np
    from cosfly_policy.interface import Window
    from cosfly_sim.limits import HISTORY_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH

    def make(brighten: int = 0) -> Window:
        rng = np.random.default_rng(0)
        k = HISTORY_FRAMES
        frames = rng.integers(60, 120, (k, IMAGE_HEIGHT, IMAGE_WIDTH, 3)).astype(np.int64)
        frames[-1] += brighten
        poses = np.stack([np.arange(k) * 0.8, np.zeros(k), np.full(k, 20.0), np.zeros(k)], 1)
        boxes = np.tile([480.0, 450.0, 520.0, 550.0], (k - 1, 1))
        return Window(frames.astype(np.uint8), "Follow the pedestrian.", poses, boxes,
                      np.ones(k - 1, bool), step=0, stamp=0.0)  # fmt: skip

    return make
