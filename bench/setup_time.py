#!/usr/bin/env python3
"""Cold and warm wall time of scripts/setup on a fresh clone of this repository.

Cold: a new clone (no .venv, no build), so the venv is created, the lock is installed
(from pip's local cache where it has the wheels) and colcon builds the workspace.
Warm: the same command again, which must be a no-op (goal: under 10 s).

    bench/setup_time.py [--json] [--keep]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def timed(cmd: list[str], cwd: Path) -> float:
    start = time.perf_counter()
    result = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    elapsed = time.perf_counter() - start
    if result.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed:\n{result.stdout}\n{result.stderr}")
    return elapsed


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--keep", action="store_true", help="keep the scratch clone")
    args = parser.parse_args()

    scratch = Path(tempfile.mkdtemp(prefix="cosfly-setup-bench-"))
    clone = scratch / "cosfly"
    subprocess.run(["git", "clone", "-q", str(REPO), str(clone)], check=True)
    try:
        cold = timed(["scripts/setup"], clone)
        warm = timed(["scripts/setup"], clone)
    finally:
        if not args.keep:
            shutil.rmtree(scratch, ignore_errors=True)
    figures = {"cold_s": round(cold, 1), "warm_s": round(warm, 2), "warm_goal_s": 10.0}
    if args.json:
        print(json.dumps(figures))
    else:
        print(f"cold setup: {cold:.1f} s\nwarm setup: {warm:.2f} s (goal < 10 s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
