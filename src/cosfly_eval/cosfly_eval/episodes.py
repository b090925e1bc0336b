"""From contract messages to evaluable episodes: records, episode splitting and pairing.

Messages become small plain records (``*Rec``) right away, from rosbags messages (bags) or
rclpy messages (the live node) alike: both carry the fields named in the .msg files.
``assemble`` then splits the records into episodes and pairs them as DESIGN.md section 2
says:

- Episodes come from EpisodeStatus (episode_id; a new run of the same id starts with a new
  step-0 status after the previous run ended). An episode without a terminal status
  (DONE / COLLISION / ABORTED) never ended and is invalid.
- A TargetTruth, the UAV pose of the same frame and the tracker output belong to the
  episode whose status stamps span their header stamp. The sim bridge restarts the clock
  every episode, so several episodes span the same stamps; then each topic's records, in
  receive order (a topic is delivered in order), split into one block per episode where
  the stamps restart, and the blocks go to the episodes in order (``_assign_ambiguous``).
  Only the order within a topic counts, never the timing across topics, so a busy
  subscriber that lags on one topic cannot move records between episodes.
- The latched expert path goes to the episode whose UAV started where the path starts.
- TargetTruth.frame indexes the frame; the UAV pose of a frame shares its stamp; the
  expert path has one pose per planned frame, in order.

Nothing here reads bags or imports rclpy.
"""

from __future__ import annotations

import bisect
import math
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cosfly_sim.conventions import quaternion_to_yaw, stamp_to_ns
from cosfly_sim.limits import FRAME_DT, FRAMES_PER_STEP, STEP_DT
from cosfly_sim.topics import (
    TOPIC_OUTPUT,
    TOPIC_PATH,
    TOPIC_POSE,
    TOPIC_STATUS,
    TOPIC_TRUTH,
)

from cosfly_eval.metrics import EpisodeSeries

EVAL_TOPICS = (TOPIC_STATUS, TOPIC_TRUTH, TOPIC_POSE, TOPIC_PATH, TOPIC_OUTPUT)

RUNNING, DONE, COLLISION, ABORTED = 0, 1, 2, 3
STATE_NAMES = {RUNNING: "running", DONE: "done", COLLISION: "collision", ABORTED: "aborted"}

FRAME_NS = int(FRAME_DT * 1e9)
STEP_NS = int(STEP_DT * 1e9)
POSE_MATCH_NS = FRAME_NS // 2  # a pose further than half a frame from the truth is no match
START_MATCH_M = 1.0  # an expert path starting this close to the UAV's first pose fits the run


# ---------------------------------------------------------------------------------------
# Records


def _stamp_ns(stamp: Any) -> int:
    return stamp_to_ns(stamp.sec, stamp.nanosec)


def _yaw(q: Any) -> float:
    return quaternion_to_yaw(q.x, q.y, q.z, q.w)


def _pose4(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose -> (4,) x, y, z, yaw."""
    p = pose.position
    return np.array([p.x, p.y, p.z, _yaw(pose.orientation)], dtype=np.float64)


@dataclass
class StatusRec:
    log_ns: int
    stamp_ns: int
    episode_id: str
    suite: str
    map_family: str
    map_seed: int
    difficulty: str
    occ_rate: float
    planned_frames: int
    frame: int
    step: int
    state: int


@dataclass
class TruthRec:
    log_ns: int
    stamp_ns: int
    frame: int
    visible: bool
    in_view: bool
    vis_frac: float
    distance: float
    bbox: np.ndarray  # (4,) 0-1000 grid
    target: np.ndarray  # (4,) x, y, z, yaw


@dataclass
class PoseRec:
    log_ns: int
    stamp_ns: int
    pose: np.ndarray  # (4,) x, y, z, yaw


@dataclass
class PathRec:
    log_ns: int
    stamp_ns: int  # the first pose's stamp if set, else the header's
    poses: np.ndarray  # (N, 4)


@dataclass
class OutputRec:
    log_ns: int
    stamp_ns: int
    step: int
    policy: str
    visibility: float


Record = StatusRec | TruthRec | PoseRec | PathRec | OutputRec


def record_from_msg(topic: str, msg: Any, log_ns: int) -> Record | None:
    """One contract message (rosbags or rclpy) -> its record; None for other topics."""
    if topic == TOPIC_TRUTH:
        return TruthRec(
            log_ns,
            _stamp_ns(msg.header.stamp),
            int(msg.frame),
            bool(msg.visible),
            bool(msg.in_view),
            float(msg.vis_frac),
            float(msg.distance),
            np.asarray(msg.bbox, dtype=np.float64).reshape(4),
            _pose4(msg.pose),
        )
    if topic == TOPIC_POSE:
        return PoseRec(log_ns, _stamp_ns(msg.header.stamp), _pose4(msg.pose))
    if topic == TOPIC_STATUS:
        return StatusRec(
            log_ns,
            _stamp_ns(msg.header.stamp),
            str(msg.episode_id),
            str(msg.suite),
            str(msg.map_family),
            int(msg.map_seed),
            str(msg.difficulty),
            float(msg.occ_rate),
            int(msg.planned_frames),
            int(msg.frame),
            int(msg.step),
            int(msg.state),
        )
    if topic == TOPIC_PATH:
        poses = np.array([_pose4(p.pose) for p in msg.poses], dtype=np.float64).reshape(-1, 4)
        stamp = _stamp_ns(msg.poses[0].header.stamp) if len(msg.poses) else 0
        return PathRec(log_ns, stamp or _stamp_ns(msg.header.stamp), poses)
    if topic == TOPIC_OUTPUT:
        return OutputRec(
            log_ns,
            _stamp_ns(msg.header.stamp),
            int(msg.step),
            str(msg.policy),
            float(msg.visibility),
        )
    return None


# ---------------------------------------------------------------------------------------
# Episodes


@dataclass
class Episode:
    """One run of one episode id, with everything paired to it."""

    episode_id: str
    occurrence: int  # 0 for the first run of this id in the input, 1 for the next...
    statuses: list[StatusRec] = field(default_factory=list)
    truths: list[TruthRec] = field(default_factory=list)
    poses: list[PoseRec] = field(default_factory=list)
    paths: list[PathRec] = field(default_factory=list)
    outputs: list[OutputRec] = field(default_factory=list)
    # Filled by ``finish``:
    used: list = field(default_factory=list)  # the records the series was built from
    path: PathRec | None = None  # the chosen expert path
    reason: str = ""  # why it cannot be evaluated; "" if valid
    note: str = ""  # informational (e.g. aborted early); does not invalidate
    series: EpisodeSeries | None = None
    uav: np.ndarray | None = None  # (n, 4) per executed frame
    target: np.ndarray | None = None  # (n, 4)
    expert: np.ndarray | None = None  # (N, 4)
    in_view: np.ndarray | None = None  # (n,) bool

    # -- what the statuses say
    @property
    def first(self) -> StatusRec:
        return min(self.statuses, key=lambda s: (s.log_ns, s.stamp_ns))

    @property
    def terminal(self) -> StatusRec | None:
        ends = [s for s in self.statuses if s.state != RUNNING]
        return max(ends, key=lambda s: (s.frame, s.stamp_ns)) if ends else None

    @property
    def last(self) -> StatusRec:
        return self.terminal or max(self.statuses, key=lambda s: (s.frame, s.step, s.stamp_ns))

    @property
    def suite(self) -> str:
        return self.last.suite

    @property
    def difficulty(self) -> str:
        return self.last.difficulty

    @property
    def planned_frames(self) -> int:
        return self.last.planned_frames

    @property
    def policy(self) -> str:
        names = Counter(o.policy for o in self.outputs if o.policy)
        return names.most_common(1)[0][0] if names else ""

    # -- where it lies in stamps and receive times
    def stamp_range(self) -> tuple[int, int]:
        """Header stamps its frames can carry: from one frame before the estimated frame-0
        stamp to half a frame after the last frame."""
        t0 = [s.stamp_ns - s.frame * FRAME_NS for s in self.statuses]
        end_frame = max(s.frame for s in self.statuses)
        lo = min(t0) - FRAME_NS
        hi = max(max(s.stamp_ns for s in self.statuses), max(t0) + end_frame * FRAME_NS)
        return lo, hi + FRAME_NS // 2

    def log_range(self) -> tuple[int, int]:
        logs = [s.log_ns for s in self.statuses]
        return min(logs), max(logs)

    @property
    def valid(self) -> bool:
        return self.series is not None and not self.reason


def split_statuses(statuses: list[StatusRec]) -> list[Episode]:
    """Group statuses into episode runs, in receive order.

    A status joins the open run of its episode id unless that run has already progressed
    past step 0 (or ended) and the status is a fresh start (step 0, running): then a new run
    of the same id begins. Late, out-of-order statuses of a run still join it."""
    runs: dict[str, Episode] = {}
    episodes: list[Episode] = []
    for s in sorted(statuses, key=lambda s: (s.log_ns, s.stamp_ns)):
        ep = runs.get(s.episode_id)
        fresh_start = s.state == RUNNING and s.step == 0
        if ep is not None and fresh_start:
            progressed = ep.terminal is not None or any(x.step > 0 for x in ep.statuses)
            # An exact repeat (same stamp and receive time, e.g. a segment re-recording it)
            # is not a new run; a rerun with a restarted clock differs in receive time.
            repeat = any(x.stamp_ns == s.stamp_ns and x.log_ns == s.log_ns for x in ep.statuses)
            if progressed and not repeat:
                ep = None
        if ep is None:
            occurrence = sum(e.episode_id == s.episode_id for e in episodes)
            ep = Episode(s.episode_id, occurrence)
            runs[s.episode_id] = ep
            episodes.append(ep)
        ep.statuses.append(s)
    return episodes


def _fits(stamp_ns: int, ranges: list[tuple[int, int]]) -> list[int]:
    return [i for i, (lo, hi) in enumerate(ranges) if lo <= stamp_ns <= hi]


def _restarts(block_min: int, block_max: int, size: int, stamp_ns: int) -> bool:
    """True when a record stamped ``stamp_ns`` starts a new run on its topic, after a block
    of ``size`` records spanning [block_min, block_max]: its stamp went back more than one
    decision step, or back to the block's first stamp (a restarted sim clock)."""
    return stamp_ns < block_max - STEP_NS or (size >= FRAMES_PER_STEP and stamp_ns <= block_min)


def _assign_ambiguous(
    items: list[tuple[Record, list[int]]], episodes: list[Episode]
) -> list[tuple[Record, int]]:
    """Records of one topic whose stamps fit several runs (the sim clock restarts every
    episode). A topic is delivered in order, so its records, in receive order, form one
    block per run, split where the stamps restart. The blocks go to the runs in order,
    one block per run (skipping the runs that lack this topic, chosen to keep each block
    closest in receive time to its run's start); only with more blocks than runs may a run
    get several. The timing across topics barely matters, so a subscriber lagging on one
    topic cannot move records between runs."""
    items = sorted(items, key=lambda x: x[0].log_ns)
    blocks: list[list[tuple[Record, list[int]]]] = []
    lo = hi = 0
    for item in items:
        stamp = item[0].stamp_ns
        if blocks and not _restarts(lo, hi, len(blocks[-1]), stamp):
            blocks[-1].append(item)
            lo, hi = min(lo, stamp), max(hi, stamp)
        else:
            blocks.append([item])
            lo = hi = stamp
    starts = [ep.log_range()[0] for ep in episodes]
    cands = [set(b[0][1]).intersection(*(set(c) for _, c in b)) or set(b[0][1]) for b in blocks]
    cost = [
        [
            abs(b[0][0].log_ns - starts[e]) if e in cands[k] else math.inf
            for e in range(len(episodes))
        ]
        for k, b in enumerate(blocks)
    ]
    owners = _monotone_assignment(cost) if len(blocks) <= len(episodes) else None
    if owners is None:  # more blocks than runs, or no order fits: nearest start, in order
        owners, last = [], 0
        for k in range(len(blocks)):
            allowed = [e for e in cands[k] if e >= last] or sorted(cands[k])
            last = min(allowed, key=lambda e: (cost[k][e], e))
            owners.append(last)
    return [(rec, owners[k]) for k, block in enumerate(blocks) for rec, _ in block]


def _monotone_assignment(cost: list[list[float]]) -> list[int] | None:
    """Strictly increasing run index per block minimising the summed cost (dynamic
    programming); None if no finite assignment exists."""
    n_blocks, n_runs = len(cost), len(cost[0]) if cost else 0
    inf = math.inf
    best = [[inf] * n_runs for _ in range(n_blocks)]
    back = [[-1] * n_runs for _ in range(n_blocks)]
    for e in range(n_runs):
        best[0][e] = cost[0][e]
    for k in range(1, n_blocks):
        run_min, arg = inf, -1
        for e in range(n_runs):
            if e > 0 and best[k - 1][e - 1] < run_min:
                run_min, arg = best[k - 1][e - 1], e - 1
            if run_min < inf and cost[k][e] < inf:
                best[k][e] = run_min + cost[k][e]
                back[k][e] = arg
    if not n_blocks:
        return []
    end = min(range(n_runs), key=lambda e: best[-1][e])
    if best[-1][end] == inf:
        return None
    owners = [end]
    for k in range(n_blocks - 1, 0, -1):
        owners.append(back[k][owners[-1]])
    return owners[::-1]


def _start_pose(ep: Episode) -> np.ndarray | None:
    """The UAV pose of the run's earliest frame (where the expert path starts too)."""
    if not ep.poses:
        return None
    return min(ep.poses, key=lambda p: (p.stamp_ns, p.log_ns)).pose


def _assign_paths(
    paths: list[PathRec], episodes: list[Episode], ranges
) -> list[tuple[PathRec, int]]:
    """Expert paths to runs. One path per run, latched (received whenever the recorder
    joined, possibly just before the previous run ended): in receive order, each goes to a
    later run than the one before (exact repeats, re-recorded copies, to the same run);
    among the runs its stamps fit, the one whose UAV started where the path starts, then
    the one that started closest in receive time."""
    starts = [_start_pose(ep) for ep in episodes]
    start_logs = [ep.log_range()[0] for ep in episodes]
    out: list[tuple[PathRec, int]] = []
    last = -1
    prev: PathRec | None = None
    for rec in sorted(paths, key=lambda p: p.log_ns):
        if rec.poses.shape[0] == 0:
            continue  # an empty path (a cleared display) is nobody's expert path
        if prev is not None and rec.log_ns == prev.log_ns and np.array_equal(rec.poses, prev.poses):
            out.append((rec, last))
            continue
        fits = _fits(rec.stamp_ns, ranges) or list(range(len(episodes)))
        later = [i for i in fits if i > last] or fits
        if not later:
            continue

        def key(i: int, rec: PathRec = rec):
            start = starts[i]
            ok = start is not None and rec.poses.shape[0] > 0
            offset = float(np.linalg.norm(rec.poses[0, :3] - start[:3])) if ok else math.inf
            return (offset > START_MATCH_M, abs(rec.log_ns - start_logs[i]), i)

        last = min(later, key=key)
        prev = rec
        out.append((rec, last))
    return out


def assemble(records: list[Record]) -> tuple[list[Episode], Counter]:
    """Split records into episodes, pair them and check each (``finish``).

    Returns the episodes in order of their first status and a Counter of records that
    belong to no episode, by kind (e.g. frames recorded before the first status)."""
    statuses = [r for r in records if isinstance(r, StatusRec)]
    episodes = split_statuses(statuses)
    ranges = [ep.stamp_range() for ep in episodes]
    orphans: Counter = Counter()
    paths: list[PathRec] = []
    ambiguous: dict[type, list] = {}
    lists = {TruthRec: "truths", PoseRec: "poses", OutputRec: "outputs"}
    for rec in records:
        if isinstance(rec, StatusRec):
            continue
        if isinstance(rec, PathRec):
            paths.append(rec)
            continue
        fits = _fits(rec.stamp_ns, ranges)
        if len(fits) == 1:
            getattr(episodes[fits[0]], lists[type(rec)]).append(rec)
        elif fits:
            ambiguous.setdefault(type(rec), []).append((rec, fits))
        else:
            orphans[type(rec).__name__] += 1
    for kind, items in ambiguous.items():
        for rec, i in _assign_ambiguous(items, episodes):
            getattr(episodes[i], lists[kind]).append(rec)
    assigned = _assign_paths(paths, episodes, ranges)
    for rec, i in assigned:
        episodes[i].paths.append(rec)
    orphans["PathRec"] += len(paths) - len(assigned)
    if not orphans["PathRec"]:
        del orphans["PathRec"]
    for ep in episodes:
        finish(ep)
    return episodes, orphans


def _frames_list(frames: list[int], limit: int = 8) -> str:
    shown = ", ".join(map(str, frames[:limit]))
    return shown + (f", ... ({len(frames)} in all)" if len(frames) > limit else "")


def _match_poses(
    truths: list[TruthRec], poses: list[PoseRec]
) -> tuple[list[PoseRec | None], list[int]]:
    """The UAV pose record per truth frame (same stamp, else nearest within half a frame;
    of equal stamps the first received) and the frames without one."""
    poses = sorted(poses, key=lambda p: (p.stamp_ns, p.log_ns))
    stamps = [p.stamp_ns for p in poses]
    out: list[PoseRec | None] = []
    missing = []
    for t in truths:
        j = bisect.bisect_left(stamps, t.stamp_ns)
        best = None
        for k in (j - 1, j):
            if 0 <= k < len(poses):
                gap = abs(stamps[k] - t.stamp_ns)
                if gap <= POSE_MATCH_NS and (best is None or gap < best[0]):
                    best = (gap, k)
        if best is None:
            missing.append(t.frame)
            out.append(None)
        else:
            out.append(poses[best[1]])
    return out, missing


def _choose_path(ep: Episode, start_pose: np.ndarray) -> PathRec | None:
    """The expert path of this run: complete (one pose per planned frame) first, then the
    one starting where the UAV started (both begin at the episode's start pose), then the
    one received closest to the run's start."""
    if not ep.paths:
        return None
    start_log = ep.log_range()[0]

    def key(p: PathRec):
        offset = (
            float(np.linalg.norm(p.poses[0, :3] - start_pose[:3])) if p.poses.shape[0] else math.inf
        )
        return (
            p.poses.shape[0] != ep.planned_frames,
            offset > START_MATCH_M,
            abs(p.log_ns - start_log),
        )

    return min(ep.paths, key=key)


def finish(ep: Episode) -> None:
    """Check one episode and build its metric series; sets ``reason`` if it is invalid."""
    end = ep.terminal
    if end is None:
        last = ep.last
        ep.reason = f"never ended (last status: frame {last.frame}, step {last.step}, running)"
        return
    big_f = ep.planned_frames
    if big_f <= 0:
        ep.reason = "planned_frames is 0 in EpisodeStatus"
        return
    if not ep.truths:
        ep.reason = f"no TargetTruth messages ({TOPIC_TRUTH})"
        return
    # One truth per frame index; exact repeats (e.g. re-recorded) collapse, the first wins.
    by_frame: dict[int, TruthRec] = {}
    for t in sorted(ep.truths, key=lambda t: t.log_ns):
        by_frame.setdefault(t.frame, t)
    beyond = sorted(f for f in by_frame if f >= big_f)
    if beyond:
        ep.reason = f"TargetTruth frame {beyond[0]} beyond planned_frames {big_f}"
        return
    n = max(max(by_frame) + 1, min(end.frame, big_f))
    missing = [f for f in range(n) if f not in by_frame]
    if missing:
        ep.reason = f"missing TargetTruth for {len(missing)} frame(s): {_frames_list(missing)}"
        return
    truths = [by_frame[f] for f in range(n)]
    vis_frac = np.array([t.vis_frac for t in truths])
    distance = np.array([t.distance for t in truths])
    if not (np.all(np.isfinite(vis_frac)) and np.all(np.isfinite(distance))):
        bad = [
            t.frame for t in truths if not (math.isfinite(t.vis_frac) and math.isfinite(t.distance))
        ]
        ep.reason = f"non-finite TargetTruth vis_frac/distance at frame(s): {_frames_list(bad)}"
        return
    if not ep.poses:
        ep.reason = f"no UAV pose messages ({TOPIC_POSE})"
        return
    matched, no_pose = _match_poses(truths, ep.poses)
    if no_pose:
        ep.reason = f"no UAV pose with the stamp of frame(s): {_frames_list(no_pose)}"
        return
    uav = np.stack([p.pose for p in matched])
    if not np.all(np.isfinite(uav)):
        ep.reason = "non-finite UAV pose"
        return
    path = _choose_path(ep, uav[0])
    if path is None:
        ep.reason = f"no expert path ({TOPIC_PATH})"
        return
    if path.poses.shape[0] < n:
        ep.reason = f"expert path has {path.poses.shape[0]} poses, the episode executed {n} frames"
        return
    if not np.all(np.isfinite(path.poses[:n])):
        ep.reason = "non-finite expert path pose"
        return
    if end.state == ABORTED or (end.state == DONE and n < big_f):
        ep.note = f"{STATE_NAMES[end.state]} after {n} of {big_f} frames (counts as an early end)"
    ep.uav, ep.expert, ep.path = uav, path.poses, path
    ep.used = [*truths, *matched, path]
    ep.target = np.stack([t.target for t in truths])
    ep.in_view = np.array([t.in_view for t in truths], dtype=bool)
    ep.series = EpisodeSeries(
        visible=np.array([t.visible for t in truths], dtype=bool),
        vis_frac=vis_frac,
        distance=distance,
        uav_xyz=uav[:, :3],
        expert_xyz=path.poses[:, :3],
        planned_frames=big_f,
        steps=int(end.step),
        collision=end.state == COLLISION,
    )
