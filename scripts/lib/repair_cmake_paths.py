"""Rewrite the build-machine paths baked into the ROS 2 wheels' CMake export files.

The ros-jazzy-* wheels are built under /opt/python/cp311-cp311; their CMake exports name
that interpreter's include directory and site-packages. rosidl_generate_interfaces fails
unless they point at the interpreter that runs colcon. Idempotent: prints how many files
it changed.
"""

import sys
import sysconfig
from pathlib import Path

BUILD_PREFIX = "/opt/python/cp311-cp311"


def main(prefix: str) -> int:
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    replacements = {
        f"{BUILD_PREFIX}/include/{version}": sysconfig.get_paths()["include"],
        f"{BUILD_PREFIX}/lib/{version}/site-packages": sysconfig.get_paths()["purelib"],
    }
    changed = 0
    for path in Path(prefix, "share").rglob("*.cmake"):
        text = path.read_text(errors="surrogateescape")
        if BUILD_PREFIX not in text:
            continue
        for old, new in replacements.items():
            text = text.replace(old, new)
        path.write_text(text, errors="surrogateescape")
        changed += 1
    print(f"repaired {changed} CMake export file(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else sys.prefix))
