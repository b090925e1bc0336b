"""Write requirements.lock from a ``pip install --dry-run --report`` resolution.

pip freeze is no good here: the ROS wheels install extra dist-info folders (action_msgs,
...) that no index serves. The resolver's report names exactly what an index provides.
"""

import json
import sys

HEADER = """\
# Generated from requirements/requirements.in by: scripts/setup --relock
# Every package the project installs, pinned. ROS 2 Jazzy comes as ros-jazzy-* wheels;
# with /opt/ros/jazzy present, scripts/setup skips the ros-jazzy-* lines and uses that ROS.
"""


def main(report_path: str, lock_path: str) -> int:
    with open(report_path) as f:
        report = json.load(f)
    pins = {}
    for item in report["install"]:
        name = item["metadata"]["name"].lower().replace("_", "-")
        version = item["metadata"]["version"]
        # The CPU torch build carries a local label; "==2.13.0" still matches it.
        pins[name] = version.split("+")[0] if name == "torch" else version
    with open(lock_path, "w") as f:
        f.write(HEADER)
        for name in sorted(pins):
            f.write(f"{name}=={pins[name]}\n")
    print(f"wrote {len(pins)} pins to {lock_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:3]))
