"""EpisodeSpec: everything that defines one tracking episode, and its JSON form."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

SUITE_NAMES = ("seen-test", "unseen-test", "train", "rl-train", "rl-test")
GRADES = ("Easy", "Medium", "Hard")


@dataclass
class EpisodeSpec:
    episode_id: str  # e.g. "seen-test-0007"
    suite: str  # "seen-test", "unseen-test", "train", "rl-train", "rl-test"
    map_family: str  # "downtown" (seen), "smalltown", "suburb", "alleys" (unseen)
    map_seed: int
    route: list[tuple[float, float]]  # the target's sidewalk polyline (map, m)
    target_speed: float  # 1.0-1.6 m/s
    stops: list[tuple[float, float]]  # (route arc-length m, duration s) pauses
    start_pose: tuple[float, float, float, float]  # UAV x, y, z, yaw (map, m, rad)
    planned_frames: int = 180
    seed: int = 0  # appearance, distractors
    difficulty: str = ""  # Easy / Medium / Hard from the expert rollout, or ""
    occ_rate: float = 0.0
    occ_streak_s: float = 0.0
    prompt: str = ""  # "Follow the pedestrian in the red jacket and dark trousers."
    # Optional: the expert rollout's UAV poses, (planned_frames, 4), stored in the suites
    # so a reset need not recompute it (TrackingEnv.expert_path recomputes when absent).
    expert_path: np.ndarray | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict:
        out = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name == "expert_path":
                if value is not None:
                    out[f.name] = [[round(float(v), 4) for v in row] for row in np.asarray(value)]
                continue
            if f.name == "route" or f.name == "stops":
                value = [[float(a), float(b)] for a, b in value]
            elif f.name == "start_pose":
                value = [float(v) for v in value]
            out[f.name] = value
        return out

    @classmethod
    def from_dict(cls, data: dict) -> EpisodeSpec:
        problems = spec_problems(data)
        if problems:
            raise ValueError("; ".join(problems))
        kwargs = {f.name: data[f.name] for f in fields(cls) if f.name in data}
        kwargs["route"] = [(float(a), float(b)) for a, b in data["route"]]
        kwargs["stops"] = [(float(a), float(b)) for a, b in data.get("stops", [])]
        kwargs["start_pose"] = tuple(float(v) for v in data["start_pose"])
        if data.get("expert_path") is not None:
            kwargs["expert_path"] = np.asarray(data["expert_path"], dtype=np.float64)
        return cls(**kwargs)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def spec_problems(data: dict) -> list[str]:
    """Field problems of one episode dict, each as 'EPISODE: field: problem'."""
    eid = data.get("episode_id", "<no episode_id>") if isinstance(data, dict) else "<not a dict>"
    if not isinstance(data, dict):
        return [f"{eid}: episode is not an object"]
    out = []

    def bad(name, why):
        out.append(f"{eid}: {name}: {why}")

    for name in (
        "episode_id",
        "suite",
        "map_family",
        "map_seed",
        "route",
        "target_speed",
        "start_pose",
    ):
        if name not in data:
            bad(name, "missing")
    if out:
        return out
    from .world.families import family_names  # late import keeps episode.py light

    if not isinstance(data["episode_id"], str) or not data["episode_id"]:
        bad("episode_id", "must be a non-empty string")
    if data["map_family"] not in family_names():
        bad("map_family", f"unknown family {data['map_family']!r}")
    if (
        not isinstance(data["map_seed"], int)
        or isinstance(data["map_seed"], bool)
        or data["map_seed"] < 0
    ):
        bad("map_seed", "must be a non-negative integer")
    route = data["route"]
    if not isinstance(route, list) or len(route) < 2:
        bad("route", "needs at least two points")
    elif not all(
        isinstance(p, (list, tuple)) and len(p) == 2 and all(_finite(v) for v in p) for p in route
    ):
        bad("route", "points must be two finite numbers")
    if not _finite(data["target_speed"]) or not 0.5 <= data["target_speed"] <= 2.5:
        bad("target_speed", "must be a finite speed in [0.5, 2.5] m/s")
    pose = data["start_pose"]
    if not isinstance(pose, (list, tuple)) or len(pose) != 4 or not all(_finite(v) for v in pose):
        bad("start_pose", "must be four finite numbers (x, y, z, yaw)")
    stops = data.get("stops", [])
    if not isinstance(stops, list) or not all(
        isinstance(s, (list, tuple)) and len(s) == 2 and all(_finite(v) and v >= 0 for v in s)
        for s in stops
    ):
        bad("stops", "must be a list of (arc length >= 0, duration >= 0)")
    frames = data.get("planned_frames", 180)
    if not isinstance(frames, int) or isinstance(frames, bool) or frames < 10 or frames % 5:
        bad("planned_frames", "must be an integer >= 10 and a multiple of 5")
    if data.get("difficulty", "") not in ("", *GRADES):
        bad("difficulty", f"must be one of {GRADES} or empty")
    for name in ("occ_rate", "occ_streak_s"):
        if name in data and (not _finite(data[name]) or data[name] < 0):
            bad(name, "must be a finite number >= 0")
    if "occ_rate" in data and _finite(data["occ_rate"]) and data["occ_rate"] > 1:
        bad("occ_rate", "must be <= 1")
    path = data.get("expert_path")
    if path is not None:
        arr = np.asarray(path, dtype=object)
        ok = (
            arr.ndim == 2
            and arr.shape[1] == 4
            and isinstance(frames, int)
            and arr.shape[0] == frames
        )
        if not ok or not np.all(np.isfinite(np.asarray(path, dtype=np.float64))):
            bad("expert_path", "must be planned_frames rows of four finite numbers")
    return out


def grade(occ_rate: float) -> str:
    """Easy < 5%, Medium 5-20%, Hard >= 20% (episodes over 70% are dropped by the caller)."""
    if occ_rate < 0.05:
        return "Easy"
    if occ_rate < 0.20:
        return "Medium"
    return "Hard"


def occ_streak_seconds(occ: list[bool], frame_dt: float = 0.5) -> float:
    best = run = 0
    for o in occ:
        run = run + 1 if o else 0
        best = max(best, run)
    return best * frame_dt
