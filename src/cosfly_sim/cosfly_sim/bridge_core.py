"""The sim bridge without ROS: episode sequencing, lockstep / free-running scheduling,
command validation and counters over a TrackingEnv.

``bridge_node.py`` is a thin shell around ``BridgeCore``: it feeds commands, resets and
external poses in, calls ``tick()`` from a wall-clock timer and turns the returned events
(plain dataclasses) into messages. Everything here imports and tests without rclpy.

Timing (cosfly_sim.limits, sim-api): frame f has sim time f * FRAME_DT. ``env.reset``
yields frames 0..4 (the pre-roll); decision step k is decided on frames 5k..5k+4 and its
*decision time* is the stamp of frame 5k+4. A command answers step k when its stamp equals
that decision time, compared in integer nanoseconds so float round-off cannot matter.

Modes:
- lockstep: after a step's frames are out, the world waits (sim time frozen) until the
  command for that decision arrives, then executes it. A slow policy costs wall time only.
- free: sim time runs at ``realtime_factor`` x wall time. The command for decision k must
  arrive before the first frame of the next step is due (decision time + FRAME_DT); if it
  has not, the UAV holds (zero delta) for that step and a late answer counts as stale.
  Frames are released when sim time reaches their stamps; time spent inside env.step (the
  rendering) is not counted as sim time, so a slow machine slows sim time down instead of
  skipping frames.
- external vehicle (always paced like free): the UAV is flown by someone else (the MAVLink
  bridge); every frame is rendered with ``env.render_at`` at the latest reported pose.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import numpy as np

from cosfly_sim.limits import FRAME_DT, FRAMES_PER_STEP, UAV_LIMITS, UavLimits

log = logging.getLogger("cosfly_sim.bridge")

# EpisodeStatus.state values (cosfly_msgs/EpisodeStatus), repeated here so the core needs
# no ROS import; tests/sim_ros check they match the message constants.
RUNNING, DONE, COLLISION, ABORTED = 0, 1, 2, 3
STATE_NAMES = {RUNNING: "RUNNING", DONE: "DONE", COLLISION: "COLLISION", ABORTED: "ABORTED"}

LIMIT_TOLERANCE = 1e-6
"""Slack on the per-step limits so a delta clamped exactly to a bound is not rejected."""


def to_ns(seconds: float) -> int:
    """Sim seconds -> integer nanoseconds (the unit stamps are compared in)."""
    return int(round(seconds * 1e9))


def fmt_stamp(ns: int) -> str:
    """A stamp for log lines: milliseconds, or full nanoseconds when they matter."""
    return f"{ns * 1e-9:.3f}s" if ns % 1_000_000 == 0 else f"{ns * 1e-9:.9f}s"


def frame_stamp(frame: int) -> float:
    return frame * FRAME_DT


def decision_frame(step: int) -> int:
    """Index of the newest frame of decision step ``step`` (its decision time's frame)."""
    return FRAMES_PER_STEP * step + FRAMES_PER_STEP - 1


def check_delta(delta: np.ndarray, limits: UavLimits = UAV_LIMITS) -> str:
    """Return "" if ``delta`` (4,) dx dy dz dyaw is a command the vehicle may fly, else why not."""
    delta = np.asarray(delta, dtype=np.float64)
    if delta.shape != (4,):
        return f"expected 4 values, got shape {delta.shape}"
    if not np.all(np.isfinite(delta)):
        return f"non-finite delta {delta.tolist()}"
    dxy = math.hypot(delta[0], delta[1])
    if dxy > limits.max_step_xy + LIMIT_TOLERANCE:
        return f"horizontal step {dxy:.3f} m > {limits.max_step_xy:.3f} m"
    if abs(delta[2]) > limits.max_step_z + LIMIT_TOLERANCE:
        return f"vertical step {abs(delta[2]):.3f} m > {limits.max_step_z:.3f} m"
    if abs(delta[3]) > limits.max_step_yaw + LIMIT_TOLERANCE:
        return f"yaw step {abs(delta[3]):.4f} rad > {limits.max_step_yaw:.4f} rad"
    return ""


# ----------------------------------------------------------------------------- config


@dataclass
class BridgeConfig:
    """The bridge's parameters (the node declares one ROS parameter per field)."""

    suite: str = "seen-test"  # suite name or path to a suite JSON file
    episode: str = ""  # episode id, or comma-separated ids; "" = the suite's first
    episodes: int = 1  # with a single id: run this many consecutive episodes from it
    mode: str = "lockstep"  # lockstep | free
    realtime_factor: float = 1.0  # free mode: sim seconds per wall second
    autostart: bool = True  # start the episode sequence without waiting for a reset call
    vehicle: str = "internal"  # internal (simulated UAV) | external (pose from /cosfly/uav/pose)
    lockstep_timeout_s: float = 0.0  # lockstep: wall seconds to wait for a command, 0 = forever
    render: bool = True  # render camera images (False: poses and truth only, no image topic)

    def validate(self) -> None:
        if self.mode not in ("lockstep", "free"):
            raise ValueError(f"mode: expected 'lockstep' or 'free', got {self.mode!r}")
        if self.vehicle not in ("internal", "external"):
            raise ValueError(f"vehicle: expected 'internal' or 'external', got {self.vehicle!r}")
        if not (math.isfinite(self.realtime_factor) and self.realtime_factor > 0):
            raise ValueError(f"realtime_factor: expected > 0, got {self.realtime_factor}")
        if self.episodes < 1:
            raise ValueError(f"episodes: expected >= 1, got {self.episodes}")
        if not (math.isfinite(self.lockstep_timeout_s) and self.lockstep_timeout_s >= 0):
            raise ValueError(f"lockstep_timeout_s: expected >= 0, got {self.lockstep_timeout_s}")

    @property
    def paced(self) -> bool:
        """True when sim time follows the wall clock (free mode or an external vehicle)."""
        return self.mode == "free" or self.vehicle == "external"


# ----------------------------------------------------------------------------- events


@dataclass
class EpisodeBegin:
    """A new episode: publish the prompt and the expert path (transient local), camera info."""

    spec: object  # EpisodeSpec
    camera: object  # CameraIntrinsics
    expert_path: np.ndarray  # (F, 4) x y z yaw per planned frame


@dataclass
class FrameOut:
    """One camera frame: clock, image, camera info, UAV pose (unless external), truth."""

    record: object  # FrameRecord
    publish_pose: bool = True


@dataclass
class StatusOut:
    spec: object
    frame: int  # frames executed so far
    step: int  # decision steps executed so far
    state: int
    stamp: float


@dataclass
class ClockOut:
    stamp: float


@dataclass
class DecisionOut:
    """The bridge now accepts the command for decision ``step`` stamped ``stamp``."""

    step: int
    stamp: float


Event = EpisodeBegin | FrameOut | StatusOut | ClockOut | DecisionOut


class Verdict(Enum):
    ACCEPTED = "accepted"
    REJECTED = "rejected"  # bad values: the UAV holds for this step
    STALE = "stale"  # for a decision already executed (or an earlier stamp)
    FUTURE = "future"  # for a decision not reached yet
    DUPLICATE = "duplicate"  # a second command for a decision already answered
    IGNORED = "ignored"  # no episode running, or the vehicle is external


@dataclass
class Counters:
    """Per-episode command bookkeeping (logged at the end of each episode)."""

    accepted: int = 0
    rejected: int = 0
    stale: int = 0
    future: int = 0
    duplicate: int = 0
    held: int = 0  # steps flown with a zero delta (rejected, timed out or missed)

    def summary(self) -> str:
        return (
            f"accepted={self.accepted} rejected={self.rejected} stale={self.stale} "
            f"future={self.future} duplicate={self.duplicate} held={self.held}"
        )


@dataclass
class ExpertDecision:
    """The privileged expert's chunk for one decision (published on a privileged topic)."""

    step: int
    stamp: float  # decision time
    chunk: np.ndarray  # (8, 4) dx dy dz dyaw per step
    truth_bbox: np.ndarray  # (4,) truth box of the newest frame, 0-1000 grid
    truth_visible: bool


@dataclass
class _Episode:
    spec: object
    frames: int = 0  # frames published so far
    step: int = 0  # decision steps executed so far
    awaiting: int | None = None  # decision step whose command is accepted now
    command: np.ndarray | None = None  # the delta to execute for ``awaiting``
    answered: bool = False  # a command (valid or not) for ``awaiting`` came in
    rejected: bool = False  # ... and it was rejected (the UAV holds)
    awaiting_since: float = 0.0  # wall time (lockstep timeout)
    pending: list = field(default_factory=list)  # free mode: FrameRecords not yet released
    last_result: object | None = None  # free mode: the StepResult whose frames are pending
    last_record: object | None = None  # the newest FrameRecord published
    expert: ExpertDecision | None = None  # cached privileged answer for ``awaiting``


# ----------------------------------------------------------------------------- core


class BridgeCore:
    """Owns the TrackingEnv and the episode sequence; the node calls in and publishes events.

    env:         a TrackingEnv (or anything with its API); created with rendering on by default.
    suite_loader: ``load_suite``-like callable, name or path -> Suite.
    wall_clock:  seconds, monotonic; injectable so pacing is testable without sleeping.
    """

    def __init__(
        self,
        config: BridgeConfig,
        env=None,
        suite_loader: Callable | None = None,
        suite_validator: Callable | None = None,
        wall_clock: Callable[[], float] = time.monotonic,
    ):
        config.validate()
        self.config = config
        if env is None:
            from cosfly_sim.env import TrackingEnv

            env = TrackingEnv(render=config.render)
        if suite_loader is None or suite_validator is None:
            from cosfly_sim import suites

            suite_loader = suite_loader or suites.load_suite
            suite_validator = suite_validator or suites.validate_suite
        self.env = env
        self._load_suite = suite_loader
        self._validate_suite = suite_validator
        self._clock = wall_clock

        self.suite = None
        self.queue: list = []  # EpisodeSpecs still to run, in order
        self.episode: _Episode | None = None
        self.counters = Counters()
        self.finished: list[tuple[str, str]] = []  # (episode_id, outcome) in order
        self._pending_reset: object | None = None  # EpisodeSpec requested by the service
        self._sim_time = 0.0
        self._last_wall: float | None = None
        self._external_pose: np.ndarray | None = None
        self._external_pose_wall = 0.0
        self.started = False
        self.episodes_begun = 0  # tells apart two runs of the same episode id

    # ------------------------------------------------------------------ suite and sequence

    def load_suite(self, name_or_file: str) -> tuple[object | None, list[str]]:
        """Load and validate a suite. Returns (suite or None, problems). Never raises."""
        problems: list[str] = []
        looks_like_file = name_or_file.endswith(".json") or "/" in name_or_file
        if looks_like_file:
            try:
                problems = list(self._validate_suite(name_or_file))
            except Exception as exc:  # unreadable file, bad JSON: report, keep running
                return None, [f"suite {name_or_file}: {exc}"]
            if problems:  # a suite that fails validation is refused as a whole
                return None, problems
        try:
            suite = self._load_suite(name_or_file)
        except Exception as exc:
            return None, problems + [f"suite {name_or_file}: {exc}"]
        return suite, problems

    def plan_sequence(self) -> list[str]:
        """Load the configured suite and queue the configured episodes.

        Returns the problems found (each naming the episode and field where the suite
        validator does); an empty queue with problems means nothing can run until a reset.
        """
        suite, problems = self.load_suite(self.config.suite)
        self.suite = suite
        self.queue = []
        if suite is None:
            return problems
        ids = [s.strip() for s in self.config.episode.split(",") if s.strip()]
        all_ids = [spec.episode_id for spec in suite.episodes]
        if not all_ids:
            return problems + [f"suite {self.config.suite}: no episodes"]
        if not ids:
            ids = [all_ids[0]]
        if len(ids) == 1 and self.config.episodes > 1:
            if ids[0] not in all_ids:
                return problems + [f"episode {ids[0]!r}: not in suite {suite.name}"]
            first = all_ids.index(ids[0])
            ids = all_ids[first : first + self.config.episodes]
        for episode_id in ids:
            spec = self._find(suite, episode_id)
            if spec is None:
                problems.append(f"episode {episode_id!r}: not in suite {suite.name}, skipped")
            else:
                self.queue.append(spec)
        return problems

    @staticmethod
    def _find(suite, episode_id: str):
        try:
            return suite.get(episode_id)
        except (KeyError, ValueError, IndexError):
            return None

    def request_reset(self, suite_name: str, episode_id: str, seed: int) -> tuple[bool, str, str]:
        """The reset service: (ok, message, episode_id). The episode starts on the next tick,
        replacing the running episode (which ends ABORTED) and whatever was still queued.

        suite_name "" keeps the current suite; episode_id "" picks episode ``seed`` modulo
        the suite's length (the seed addresses an episode of the suite deterministically).
        """
        suite = self.suite
        if suite_name and (suite is None or suite_name not in (suite.name, self.config.suite)):
            suite, problems = self.load_suite(suite_name)
            if suite is None:
                return False, "; ".join(problems) or f"cannot load suite {suite_name!r}", ""
        if suite is None:
            return False, "no suite loaded; name one in the request", ""
        if episode_id:
            spec = self._find(suite, episode_id)
            if spec is None:
                return False, f"unknown episode {episode_id!r} in suite {suite.name}", ""
        else:
            if not suite.episodes:
                return False, f"suite {suite.name} has no episodes", ""
            spec = suite.episodes[seed % len(suite.episodes)]
        self.suite = suite
        self._pending_reset = spec
        return True, f"episode {spec.episode_id} of {suite.name} starts now", spec.episode_id

    # ------------------------------------------------------------------ inputs

    @property
    def running(self) -> bool:
        return self.episode is not None

    def on_command(self, stamp_ns: int, delta: np.ndarray) -> tuple[Verdict, str]:
        """A WaypointDelta arrived. Returns the verdict and a log-ready explanation."""
        ep = self.episode
        if ep is None or self.config.vehicle == "external":
            return Verdict.IGNORED, "no episode running" if ep is None else "external vehicle"
        got = fmt_stamp(stamp_ns)
        if ep.awaiting is None:
            # Between the step's execution and the release of its last frame (free mode),
            # or after the end: anything at or before the last decision is stale.
            last = to_ns(frame_stamp(decision_frame(ep.step - 1))) if ep.step > 0 else -1
            if stamp_ns <= last:
                self.counters.stale += 1
                return (
                    Verdict.STALE,
                    f"stale command for t={got}: that step already ran; ignored "
                    f"({self.counters.stale} stale so far)",
                )
            self.counters.future += 1
            return Verdict.FUTURE, f"command for t={got}: no decision pending; ignored"
        want_ns = to_ns(frame_stamp(decision_frame(ep.awaiting)))
        want = f"step {ep.awaiting} (t={fmt_stamp(want_ns)})"
        if stamp_ns < want_ns:
            self.counters.stale += 1
            return (
                Verdict.STALE,
                f"stale command for t={got} while awaiting {want}; ignored "
                f"({self.counters.stale} stale so far)",
            )
        if stamp_ns > want_ns:
            self.counters.future += 1
            return Verdict.FUTURE, f"command for future t={got} while awaiting {want}; ignored"
        if ep.answered:
            self.counters.duplicate += 1
            return Verdict.DUPLICATE, f"second command for step {ep.awaiting}; ignored"
        ep.answered = True
        problem = check_delta(delta)
        if problem:
            self.counters.rejected += 1
            ep.rejected = True
            ep.command = np.zeros(4)
            return Verdict.REJECTED, f"rejected command for step {ep.awaiting}: {problem}; holding"
        self.counters.accepted += 1
        ep.command = np.asarray(delta, dtype=np.float64).copy()
        return Verdict.ACCEPTED, ""

    def on_external_pose(self, pose: np.ndarray) -> str:
        """The external vehicle's pose (4,) x y z yaw in map. Returns "" or why it was dropped."""
        pose = np.asarray(pose, dtype=np.float64)
        if pose.shape != (4,) or not np.all(np.isfinite(pose)):
            return f"non-finite or malformed pose {pose.tolist()}; keeping the last one"
        self._external_pose = pose.copy()
        self._external_pose_wall = self._clock()
        return ""

    @property
    def has_external_pose(self) -> bool:
        return self._external_pose is not None

    def external_pose_age(self) -> float:
        return self._clock() - self._external_pose_wall

    # ------------------------------------------------------------------ the expert's view

    def expert_decision(self) -> ExpertDecision | None:
        """The privileged expert's answer to the decision the bridge awaits, computed once per
        decision; None when no decision is pending (or the vehicle is external)."""
        ep = self.episode
        if ep is None or ep.awaiting is None or self.config.vehicle == "external":
            return None
        if ep.expert is None or ep.expert.step != ep.awaiting:
            truth = ep.last_record.truth
            ep.expert = ExpertDecision(
                step=ep.awaiting,
                stamp=frame_stamp(decision_frame(ep.awaiting)),
                chunk=np.asarray(self.env.expert_chunk(), np.float64),
                truth_bbox=np.asarray(truth.bbox, np.float32),
                truth_visible=bool(truth.visible),
            )
        return ep.expert

    # ------------------------------------------------------------------ the clock

    def tick(self) -> list[Event]:
        """Advance whatever is due. Call often (every few ms of wall time)."""
        events: list[Event] = []
        if self._pending_reset is not None:
            spec, self._pending_reset = self._pending_reset, None
            if self.episode is not None:
                events += self._end(ABORTED, "reset requested")
            if self.queue:
                log.info("reset: dropping %d queued episode(s)", len(self.queue))
            self.queue = [spec]
            self.started = True
        if self.episode is None:
            if self.started and self.queue:
                events += self._begin(self.queue.pop(0))
            return events
        if self.config.vehicle == "external":
            return events + self._tick_external()
        if self.config.mode == "lockstep":
            return events + self._tick_lockstep()
        return events + self._tick_free()

    def start(self) -> None:
        """Allow the queued sequence to run (autostart, or the node's start conditions)."""
        self.started = True

    def shutdown(self) -> list[Event]:
        """End a running episode as ABORTED (node shutdown)."""
        return self.abort("shutdown")

    def abort(self, reason: str) -> list[Event]:
        """End a running episode as ABORTED (a fault, a shutdown); [] if none runs."""
        return self._end(ABORTED, reason) if self.episode is not None else []

    # ------------------------------------------------------------------ episode lifecycle

    def _begin(self, spec) -> list[Event]:
        self.counters = Counters()
        self.episode = _Episode(spec=spec)
        self.episodes_begun += 1
        self._sim_time = 0.0
        self._last_wall = None
        pre_roll = self.env.reset(spec)
        events: list[Event] = [
            EpisodeBegin(spec, self.env.camera_info(), np.asarray(self.env.expert_path())),
            StatusOut(spec, 0, 0, RUNNING, 0.0),
        ]
        log.info(
            "episode %s (%s, %s seed %s, %s, %d frames, %s) started",
            spec.episode_id,
            spec.suite,
            spec.map_family,
            spec.map_seed,
            spec.difficulty or "ungraded",
            spec.planned_frames,
            self._mode_name(),
        )
        if self.config.vehicle == "external":
            return events  # frames come from render_at at the vehicle's pose
        if self.config.mode == "lockstep":
            events += self._emit_frames(pre_roll)
            events += self._await(0)
        else:
            self.episode.pending = list(pre_roll)
            self._last_wall = self._clock()
            events += self._release_due()
        return events

    def _mode_name(self) -> str:
        if self.config.vehicle == "external":
            return f"external vehicle, x{self.config.realtime_factor:g} real time"
        if self.config.mode == "free":
            return f"free-running x{self.config.realtime_factor:g}"
        return "lockstep"

    def _end(self, state: int, reason: str) -> list[Event]:
        ep = self.episode
        assert ep is not None
        self.episode = None
        outcome = STATE_NAMES[state]
        self.finished.append((ep.spec.episode_id, outcome))
        log.info(
            "episode %s ended: %s (%s) after %d/%d frames, %d steps; commands: %s",
            ep.spec.episode_id,
            outcome,
            reason,
            ep.frames,
            ep.spec.planned_frames,
            ep.step,
            self.counters.summary(),
        )
        stamp = frame_stamp(max(ep.frames - 1, 0))
        return [StatusOut(ep.spec, ep.frames, ep.step, state, stamp)]

    def _emit_frames(self, records) -> list[Event]:
        ep = self.episode
        events: list[Event] = []
        for record in records:
            events.append(ClockOut(record.stamp))
            events.append(FrameOut(record, publish_pose=self.config.vehicle == "internal"))
            ep.frames = record.frame + 1
            ep.last_record = record
        return events

    def _await(self, step: int) -> list[Event]:
        ep = self.episode
        ep.awaiting = step
        ep.command = None
        ep.answered = False
        ep.rejected = False
        ep.awaiting_since = self._clock()
        return [DecisionOut(step, frame_stamp(decision_frame(step)))]

    def _execute(self) -> list[Event]:
        """Run the awaited decision with its command (or a hold) through env.step."""
        ep = self.episode
        delta = ep.command
        if delta is None or ep.rejected:
            self.counters.held += 1
            delta = np.zeros(4)
        ep.awaiting = None
        result = self.env.step(delta)
        ep.step = result.step
        return self._after_step(result)

    def _after_step(self, result) -> list[Event]:
        ep = self.episode
        events: list[Event] = []
        if self.config.mode == "lockstep":
            events += self._emit_frames(result.frames)
            events += self._status_or_end(result)
            if self.episode is not None:
                events += self._await(ep.step)
        else:
            ep.pending = list(result.frames)
            ep.last_result = result
        return events

    def _status_or_end(self, result) -> list[Event]:
        ep = self.episode
        stamp = frame_stamp(max(ep.frames - 1, 0))
        if result.collision:
            return self._end(COLLISION, f"hit {result.collided_with or 'geometry'}")
        if result.done:
            return self._end(DONE, "planned length reached")
        return [StatusOut(ep.spec, ep.frames, ep.step, RUNNING, stamp)]

    # ------------------------------------------------------------------ lockstep

    def _tick_lockstep(self) -> list[Event]:
        ep = self.episode
        if ep.awaiting is None:
            return []
        if ep.answered:
            return self._execute()
        timeout = self.config.lockstep_timeout_s
        if timeout > 0 and self._clock() - ep.awaiting_since > timeout:
            log.warning("no command for step %d within %.1f s; holding", ep.awaiting, timeout)
            return self._execute()
        return []

    # ------------------------------------------------------------------ free running

    def _advance_sim_time(self, next_due: float) -> bool:
        """Move sim time with the wall clock, never past ``next_due``; True if it is reached.

        On reaching ``next_due`` the wall reference is set to the moment it was reached
        (not the moment we noticed), so tick granularity does not accumulate as drift. A
        backlog of more than a frame (the machine stalled) is dropped instead of replayed
        as a burst.
        """
        now = self._clock()
        if self._last_wall is None:
            self._last_wall = now
        rtf = self.config.realtime_factor
        target = self._sim_time + (now - self._last_wall) * rtf
        if target < next_due:
            self._sim_time, self._last_wall = target, now
            return False
        overshoot = target - next_due
        self._sim_time = next_due
        self._last_wall = now - overshoot / rtf if overshoot <= FRAME_DT else now
        return True

    def _exclude(self, since: float) -> None:
        """Do not count the wall time since ``since`` (env work: rendering) as sim time."""
        if self._last_wall is not None:
            self._last_wall += self._clock() - since

    def _release_due(self) -> list[Event]:
        """Free mode: publish buffered frames whose stamp sim time has reached."""
        ep = self.episode
        events: list[Event] = []
        while ep.pending and ep.pending[0].stamp <= self._sim_time + 1e-9:
            record = ep.pending.pop(0)
            events += self._emit_frames([record])
            if not ep.pending:
                # The step's newest frame is out: report the step, accept its decision.
                result = ep.last_result
                if result is not None:
                    ep.last_result = None
                    events += self._status_or_end(result)
                    if self.episode is None:
                        return events
                events += self._await(ep.step)
        return events

    def _tick_free(self) -> list[Event]:
        ep = self.episode
        events: list[Event] = []
        if ep.pending:
            if self._advance_sim_time(ep.pending[0].stamp):
                events += self._release_due()
        else:
            # Deadline of the awaited decision: when the next step's first frame is due.
            deadline = frame_stamp(decision_frame(ep.awaiting) + 1)
            if self._advance_sim_time(deadline):
                if not ep.answered:
                    log.info("no command for step %d by t=%.1fs; holding", ep.awaiting, deadline)
                busy_since = self._clock()
                events += self._execute()
                self._exclude(busy_since)
                events += self._release_due()
        if not events:
            events.append(ClockOut(self._sim_time))
        return events

    # ------------------------------------------------------------------ external vehicle

    def _tick_external(self) -> list[Event]:
        ep = self.episode
        if self._external_pose is None:
            return []  # nothing to render from until the vehicle reports a pose
        next_stamp = frame_stamp(ep.frames)
        if not self._advance_sim_time(next_stamp):
            return [ClockOut(self._sim_time)]
        busy_since = self._clock()
        record = self.env.render_at(self._external_pose.copy(), next_stamp)
        self._exclude(busy_since)
        events = self._emit_frames([record])
        if ep.frames % FRAMES_PER_STEP == 0:
            ep.step = ep.frames // FRAMES_PER_STEP - 1
            if ep.frames >= ep.spec.planned_frames:
                events += self._end(DONE, "planned length reached")
            elif ep.step > 0:
                stamp = frame_stamp(ep.frames - 1)
                events.append(StatusOut(ep.spec, ep.frames, ep.step, RUNNING, stamp))
        return events
