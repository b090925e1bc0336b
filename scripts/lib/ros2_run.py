#!/usr/bin/env python3
"""A minimal ``ros2`` command for environments without ros2cli (the PyPI wheel setup).

Implements ``ros2 run <package> <executable> [args...] [--ros-args ...]`` with ros2cli's
lookup: the package's prefix from the ament index on AMENT_PREFIX_PATH, then the
executable at ``<prefix>/lib/<package>/<executable>``. Every other verb says plainly that
it is not available here. On a full ROS 2 install, setup does not install this file and
the real ros2cli is used.
"""

from __future__ import annotations

import os
import sys

USAGE = """usage: ros2 run <package> <executable> [args ...] [--ros-args ...]

This is CosFly's minimal ros2 command for the PyPI (wheel) install of ROS 2 Jazzy, where
ros2cli is not available. Only 'ros2 run' is implemented, with the ament-index lookup of
ros2cli. For 'ros2 topic', 'ros2 bag' and the rest, use a full ROS 2 Jazzy install
(see README.md, "With a full ROS 2 install").
"""


def package_prefix(package: str) -> str | None:
    for prefix in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
        marker = os.path.join(prefix, "share", "ament_index", "resource_index", "packages", package)
        if prefix and os.path.isfile(marker):
            return prefix
    return None


def list_executables(prefix: str, package: str) -> list[str]:
    folder = os.path.join(prefix, "lib", package)
    if not os.path.isdir(folder):
        return []
    return sorted(
        name
        for name in os.listdir(folder)
        if os.path.isfile(os.path.join(folder, name))
        and os.access(os.path.join(folder, name), os.X_OK)
    )


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print(USAGE, end="")
        return 0
    verb, rest = argv[0], argv[1:]
    if verb != "run":
        print(
            f"ros2: the '{verb}' verb is not available in this environment; only 'ros2 run' "
            "is (ros2cli is not on PyPI). Use a full ROS 2 Jazzy install for the rest.",
            file=sys.stderr,
        )
        return 2
    if len(rest) < 2 or rest[0].startswith("-"):
        print(USAGE, end="", file=sys.stderr)
        return 2
    package, executable, args = rest[0], rest[1], rest[2:]
    prefix = package_prefix(package)
    if prefix is None:
        print(f"Package '{package}' not found (searched AMENT_PREFIX_PATH)", file=sys.stderr)
        return 1
    path = os.path.join(prefix, "lib", package, executable)
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        found = ", ".join(list_executables(prefix, package)) or "none"
        print(
            f"No executable '{executable}' found in package '{package}' (available: {found})",
            file=sys.stderr,
        )
        return 1
    os.execv(path, [path, *args])
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
