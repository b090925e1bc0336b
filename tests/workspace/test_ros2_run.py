"""`ros2 run` resolves executables through the ament index of the built install."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest


def _ros2(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ros2", *args], capture_output=True, text=True, timeout=60)


def test_tracker_help_resolves_through_the_ament_index():
    result = _ros2("run", "cosfly_policy", "tracker", "--help")
    assert result.returncode == 0, result.stderr
    assert "history_source" in result.stdout
    prefix = next(
        p
        for p in os.environ["AMENT_PREFIX_PATH"].split(os.pathsep)
        if os.path.isfile(
            os.path.join(p, "share/ament_index/resource_index/packages/cosfly_policy")
        )
    )
    assert os.access(os.path.join(prefix, "lib", "cosfly_policy", "tracker"), os.X_OK)


def test_unknown_package_and_executable_are_reported():
    missing_pkg = _ros2("run", "no_such_package", "tracker")
    assert missing_pkg.returncode != 0
    assert "no_such_package" in missing_pkg.stderr
    missing_exe = _ros2("run", "cosfly_policy", "no_such_exe")
    assert missing_exe.returncode != 0
    assert "tracker" in missing_exe.stderr  # lists what the package does provide


def test_other_verbs_say_they_are_unavailable():
    ros2 = shutil.which("ros2")
    if ros2 and "ros2cli is not on PyPI" not in Path(ros2).read_text(errors="replace"):
        pytest.skip("a full ros2cli is installed; its verbs are real")
    result = _ros2("topic", "list")
    assert result.returncode != 0
    assert "not available in this environment" in result.stderr
