"""On-disk record of one expert rollout: ``<root>/trajectories/<id>/``.

Layout (written by datagen.py, read by everything downstream)::

    frames/000000.png ...   lossless 640x360 RGB PNGs, one per frame (the exact pixels the
                            tracker would have received live)
    trajectory.json         TrajectoryRecord below; written last and atomically, so its
                            presence marks a finished trajectory (resume skips it)

Per frame: UAV pose, the simulator truth (visible, in_view, vis_frac, distance, box,
target pose), the five line-of-sight rays with the blocking object, the clearance from the
UAV to the nearest obstacle, and (on the last frame of each decision step) the number of
other pedestrians inside the image. Per decision step: the expert's (8, 4) chunk.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cosfly_policy.training.windows import Trajectory

RECORD_VERSION = 1
RECORD_FILE = "trajectory.json"
FRAMES_DIR = "frames"


def frame_name(frame: int) -> str:
    return f"{frame:06d}.png"


@dataclass
class FrameInfo:
    """One frame of a rollout; poses and boxes in wire units (map m / rad, 0-1000 grid)."""

    frame: int
    stamp: float
    uav_pose: list[float]  # x, y, z, yaw
    visible: bool
    in_view: bool
    vis_frac: float
    distance: float
    bbox: list[float]
    target_pose: list[float]
    rays: list[dict[str, Any]]  # RayHit fields; hit_distance None when no hit
    clearance: float  # m to the nearest static obstacle (inf beyond the search radius)
    pedestrians_in_view: int = -1  # other pedestrians inside the image; -1 if not counted
    image: str = ""  # path relative to the trajectory directory, "" if not rendered


@dataclass
class TrajectoryRecord:
    trajectory_id: str
    spec: dict[str, Any]
    prompt: str
    map_family: str
    frames: list[FrameInfo]
    expert_chunks: list[list[list[float]]]  # per decision step, (8, 4) m / rad
    collided: bool = False
    collided_with: str = ""
    n_bad: int = 0
    bad_frames: list[int] = field(default_factory=list)
    seconds: float = 0.0
    version: int = RECORD_VERSION

    # -- arrays ---------------------------------------------------------------------------
    def poses(self) -> np.ndarray:
        return np.array([f.uav_pose for f in self.frames], np.float64).reshape(-1, 4)

    def visible(self) -> np.ndarray:
        return np.array([f.visible for f in self.frames], bool)

    def boxes(self) -> np.ndarray:
        return np.array([f.bbox for f in self.frames], np.float32).reshape(-1, 4)

    def clearance(self) -> np.ndarray:
        return np.array([f.clearance for f in self.frames], np.float64)

    def to_trajectory(self) -> Trajectory:
        """The window builder's view of this rollout."""
        return Trajectory(
            trajectory_id=self.trajectory_id,
            poses=self.poses(),
            visible=self.visible(),
            boxes=self.boxes(),
            clearance=self.clearance(),
            collided=self.collided,
            n_bad=self.n_bad,
        )

    # -- files ----------------------------------------------------------------------------
    def save(self, directory: Path) -> Path:
        doc = asdict(self)
        path = directory / RECORD_FILE
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(_jsonable(doc)))
        tmp.replace(path)
        return path

    @staticmethod
    def load(directory: Path) -> TrajectoryRecord:
        path = Path(directory) / RECORD_FILE
        try:
            doc = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise ValueError(f"{path}: unreadable trajectory record ({exc})") from exc
        if doc.get("version") != RECORD_VERSION:
            raise ValueError(
                f"{path}: record version {doc.get('version')!r}, expected {RECORD_VERSION}"
            )
        try:
            doc["frames"] = [FrameInfo(**_unjson(f)) for f in doc["frames"]]
            return TrajectoryRecord(**doc)
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{path}: malformed trajectory record ({exc})") from exc


def _jsonable(value: Any) -> Any:
    """JSON has no inf/nan: store them as None / the string 'inf'."""
    if isinstance(value, float):
        if math.isnan(value):
            return None
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return value
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    return value


def _unjson(frame: dict[str, Any]) -> dict[str, Any]:
    if frame.get("clearance") in ("inf", None):
        frame["clearance"] = math.inf
    if frame.get("distance") is None:
        frame["distance"] = math.nan
    return frame


def list_records(root: Path) -> list[Path]:
    """Finished trajectory directories under ``root/trajectories``, sorted by id."""
    base = Path(root) / "trajectories"
    if not base.is_dir():
        return []
    return sorted(p for p in base.iterdir() if (p / RECORD_FILE).is_file())
