"""The tracker's logic without ROS: keep the window, decide once per step, fall back to holds.

The node (tracker_node.py) feeds every message into a ``TrackerCore`` as plain Python values
and publishes what comes back. The core:

- buffers camera frames, UAV poses and target truth per frame index. Frame ``f`` has the
  stamp ``origin + f * FRAME_DT`` (origin 0 per the simulator API; a TargetTruth, which
  carries its frame index, re-anchors it at the start of an episode);
- validates every input (640x360 rgb8 frames with the right row step, finite poses and
  boxes, stamps on the frame grid) and remembers why it rejected one;
- decides decision step ``k`` exactly once, when frames 5k..5k+4 are all accounted for
  (or, if something never arrives, when its deadline passes), stamped with the newest
  frame's time: that is the stamp the lockstep simulator waits for;
- calls ``policy.predict`` inside try/except and turns any failure, a malformed or a
  non-finite answer, a missing or rejected input, an empty prompt or a policy that could
  not be loaded into a HOLD: zero delta, visibility 0, a logged reason;
- runs the receding-horizon controller (clamp, execute the first delta) on the chunk;
- keeps latency statistics and logs them when the episode ends.

history_source: 'truth' takes the previous frames' boxes and visibility from TargetTruth
(the paper's protocol); 'predicted' feeds back the tracker's own last prediction (for
frames between decisions the last prediction is reused; a hold is not a prediction, so it
does not overwrite it).
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from cosfly_sim.conventions import quaternion_to_yaw as yaw_from_quaternion
from cosfly_sim.limits import (
    ACTION_HORIZON,
    BOX_GRID,
    FRAME_DT,
    FRAMES_PER_STEP,
    HISTORY_FRAMES,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
)

from cosfly_policy.controller import RecedingHorizonController
from cosfly_policy.interface import Policy, Prediction, Window

NS = 1_000_000_000
FRAME_NS = round(FRAME_DT * NS)
HISTORY_SOURCES = ("truth", "predicted")


def predicted_history(
    last: Prediction | None, visibility_threshold: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """The history of history_source=predicted: the last prediction's box and visibility
    for every previous frame (zeros / not visible before the first prediction).
    -> boxes (K-1, 4) float32, visible (K-1,) bool."""
    box = np.zeros(4, np.float32) if last is None else np.asarray(last.box, np.float32)
    vis = last is not None and last.visibility >= visibility_threshold
    return np.tile(box, (HISTORY_FRAMES - 1, 1)), np.full(HISTORY_FRAMES - 1, vis, bool)


ENCODING = "rgb8"

# EpisodeStatus.state values (cosfly_msgs/EpisodeStatus.msg).
RUNNING, DONE, COLLISION, ABORTED = 0, 1, 2, 3
_STATE_NAMES = {RUNNING: "RUNNING", DONE: "DONE", COLLISION: "COLLISION", ABORTED: "ABORTED"}

LogFn = Callable[[str, str], None]  # (level: "info" | "warn" | "error", message)


@dataclass
class TrackerConfig:
    history_source: str = "truth"
    grace_s: float = 0.5
    """Wall seconds to wait for the rest of a step once its newest frame has shown up."""
    input_timeout_s: float = 3.0
    """Wall seconds without any new input for an incomplete step before it is held."""
    stamp_tolerance_s: float = 0.1
    """How far a stamp may sit off the FRAME_DT grid before it is rejected."""
    visibility_threshold: float = 0.5
    """A predicted visibility at or above this counts as visible when fed back."""
    stale_replay: int = 32
    """Messages for already-decided steps kept for replay after a reset (see on_episode)."""
    max_jump_steps: int = 8
    """A stamp more than this many steps ahead of the newest input is suspect (see
    _slot_for)."""

    def __post_init__(self) -> None:
        if self.history_source not in HISTORY_SOURCES:
            raise ValueError(
                f"history_source must be one of {HISTORY_SOURCES}, got {self.history_source!r}"
            )


@dataclass
class Decision:
    """One decision, as the node publishes it (TrackerOutput + WaypointDelta fields).

    stamp_ns:     decision time = the newest input frame's stamp, integer nanoseconds.
    bbox:         (4,) predicted box, 0-1000 grid.
    action_chunk: (H_a * 4,) the policy's chunk, row-major, before the clamp.
    executed:     (4,) dx dy dz dyaw actually commanded (after clamp + controller).
    hold:         empty for a real decision, else why it is a hold.
    """

    step: int
    stamp_ns: int
    bbox: np.ndarray
    visibility: float
    action_chunk: np.ndarray
    executed: np.ndarray
    policy: str
    latency_ms: float
    hold: str = ""
    horizon: int = ACTION_HORIZON
    frame_id: str = "map"
    extra: dict[str, Any] = field(default_factory=dict)

    def all_finite(self) -> bool:
        return bool(
            np.all(np.isfinite(self.bbox))
            and math.isfinite(self.visibility)
            and np.all(np.isfinite(self.action_chunk))
            and np.all(np.isfinite(self.executed))
            and math.isfinite(self.latency_ms)
        )


@dataclass
class _Slot:
    """Everything received for one frame index. ``*_reason`` is set when it was rejected."""

    image: np.ndarray | None = None
    image_reason: str = ""
    image_stamp: int | None = None
    pose: np.ndarray | None = None
    pose_reason: str = ""
    pose_stamp: int | None = None
    truth_box: np.ndarray | None = None
    truth_visible: bool = False
    truth_reason: str = ""
    truth_stamp: int | None = None
    truth_extra: dict[str, Any] = field(default_factory=dict)
    privileged: dict[str, Any] | None = None  # simulator state for the decision at this frame
    privileged_stamp: int | None = None

    def stamp(self) -> int | None:
        for s in (self.image_stamp, self.pose_stamp, self.truth_stamp, self.privileged_stamp):
            if s is not None:
                return s
        return None


def grid_box_to_pixels(
    box: np.ndarray, width: int = IMAGE_WIDTH, height: int = IMAGE_HEIGHT
) -> np.ndarray:
    """(4,) x1 y1 x2 y2 on the 0-1000 grid -> (4,) pixels on a width x height image."""
    scale = np.array([width, height, width, height], np.float64) / BOX_GRID
    return np.asarray(box, np.float64) * scale


def percentile_ms(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, np.float64), q)) if values else float("nan")


class TrackerCore:
    """See the module docstring. All ``on_*`` methods and ``poll`` return the decisions
    they completed (usually none or one), oldest first.

    policy:       the policy to run, or None when it could not be loaded (then every
                  decision is a hold whose reason is ``policy_error``).
    policy_id:    written to Decision.policy.
    now:          wall clock in seconds (injectable for tests).
    needs_privileged: the policy reads simulator state (the expert): a decision then also
                  waits for ``on_privileged`` data stamped with its decision time, which
                  becomes ``Window.privileged``.
    """

    def __init__(
        self,
        policy: Policy | None,
        policy_id: str,
        config: TrackerConfig | None = None,
        log: LogFn | None = None,
        policy_error: str = "",
        now: Callable[[], float] = time.monotonic,
        needs_privileged: bool = False,
    ):
        self.policy = policy
        self.policy_id = policy_id
        self.config = config or TrackerConfig()
        self.log = log or (lambda level, msg: None)
        self.policy_error = policy_error or ("" if policy is not None else "no policy loaded")
        self.now = now
        self.needs_privileged = needs_privileged
        self.controller = RecedingHorizonController()
        self.prompt: str | None = None
        self.episode_id = ""
        self.episode_info: dict[str, Any] = {}
        self.origin_ns = 0
        self._stale: deque[tuple[str, tuple]] = deque(maxlen=self.config.stale_replay)
        self._new_episode_state()

    # ---- episode bookkeeping -------------------------------------------------------

    def _new_episode_state(self) -> None:
        self._slots: dict[int, _Slot] = {}
        self._deadline: dict[int, float] = {}
        self._last_decided = -1
        self._newest_ns = -1
        self._last_accept = -math.inf
        self._last_prediction: Prediction | None = None
        self._latencies: list[float] = []
        self._decisions = 0
        self._holds = 0
        self._origin_locked = False
        self._ended = False
        self.origin_ns = 0
        self.controller.reset()

    def reset(self, reason: str = "") -> None:
        """Forget the window and per-episode state; the prompt is kept (it is latched)."""
        self._new_episode_state()
        if self.policy is not None:
            try:
                self.policy.reset()
            except Exception as exc:  # a policy that cannot reset is still usable
                self.log("warn", f"policy.reset() failed: {type(exc).__name__}: {exc}")
        if reason:
            self.log("info", f"window reset: {reason}")

    def on_episode(
        self,
        episode_id: str,
        state: int,
        step: int = 0,
        frame: int = 0,
        **info: Any,
    ) -> list[Decision]:
        """An EpisodeStatus. A new episode id (or a restart of the same one) resets the
        window; an end state logs the episode's latency statistics.

        Frames of a new episode can overtake its first status on another topic; they look
        like stale frames of the old episode (stamps restart at 0), so they are kept aside
        and replayed here after the reset instead of being lost (a lockstep simulator would
        otherwise wait forever for the decision of step 0)."""
        restart = (
            episode_id == self.episode_id
            and state == RUNNING
            and step == 0
            and (self._ended or self._last_decided > 0)
        )
        out: list[Decision] = []
        if not self.episode_id and not self._ended:
            # The first status this tracker sees: what it has buffered or decided so far
            # belongs to this episode (its start status may have gone out before we matched).
            self.episode_id = episode_id
            self.episode_info = {"episode_id": episode_id, **info}
            self.log("info", f"episode {episode_id!r}")
        elif episode_id != self.episode_id or restart:
            if not self._ended:
                self.log_episode_summary("replaced by a new episode")
            stale = list(self._stale)
            self._stale.clear()
            # Nothing decided yet: the buffered inputs are most likely the new episode's
            # own first frames, which overtook this status.
            keep = self._slots if self._last_decided < 0 else {}
            self.episode_id = episode_id
            self.episode_info = {"episode_id": episode_id, **info}
            self.reset(f"episode {episode_id!r}")
            for f in keep:
                self._slots[f] = keep[f]
                self._arm(f)
            for kind, args in stale:
                out += getattr(self, f"on_{kind}")(*args)
            for k in sorted({f // FRAMES_PER_STEP for f in keep}):
                if k > self._last_decided and self._accounted(k):
                    out += self._decide_up_to(k)
        self.episode_info.update(info, state=state, step=step, frame=frame)
        if state in (DONE, COLLISION, ABORTED) and not self._ended:
            self._ended = True
            self.log_episode_summary(_STATE_NAMES[state])
        return out

    def latency_stats(self) -> dict[str, float]:
        return {
            "decisions": self._decisions,
            "holds": self._holds,
            "policy_calls": len(self._latencies),
            "p50_ms": percentile_ms(self._latencies, 50),
            "p95_ms": percentile_ms(self._latencies, 95),
        }

    @property
    def ended(self) -> bool:
        return self._ended

    def log_episode_summary(self, why: str) -> None:
        s = self.latency_stats()
        latency = (
            f"policy latency p50 {s['p50_ms']:.1f} ms p95 {s['p95_ms']:.1f} ms "
            f"over {s['policy_calls']} calls"
            if s["policy_calls"]
            else "no policy calls"
        )
        self.log(
            "info",
            f"episode {self.episode_id or '(unnamed)'} ended ({why}): {s['decisions']} decisions, "
            f"{s['holds']} holds, {latency}",
        )

    # ---- inputs --------------------------------------------------------------------

    def on_prompt(self, text: str) -> None:
        if text != self.prompt:
            if text.strip():
                self.log("info", f"prompt: {text!r}")
            else:
                self.log(
                    "warn", "empty prompt received: decisions will be holds until a prompt arrives"
                )
        self.prompt = text

    def _frame_index(self, stamp_ns: int) -> tuple[int | None, str]:
        """The frame index of a stamp, or None and why it is not on the frame grid."""
        rel = stamp_ns - self.origin_ns
        f = round(rel / FRAME_NS)
        off = abs(rel - f * FRAME_NS) / NS
        if f < 0:
            return None, f"stamp {stamp_ns / NS:.3f} s is before the episode start"
        if off > self.config.stamp_tolerance_s:
            return None, (
                f"stamp {stamp_ns / NS:.3f} s is {off:.3f} s off the {FRAME_DT} s frame grid"
            )
        return f, ""

    def _slot_for(self, kind: str, args: tuple, stamp_ns: int) -> tuple[int | None, _Slot | None]:
        """The slot a message belongs to, or None if it is off-grid or for a decided step."""
        f, why = self._frame_index(stamp_ns)
        if f is None:
            self.log("warn", f"{kind} rejected: {why}")
            return None, None
        if f // FRAMES_PER_STEP <= self._last_decided:
            # Input for a decided step. Usually harmless (the truth of a step's newest
            # frame may trail its decision) and dropped. If time went back by more than a
            # step, it is most likely the first frames of the next episode overtaking
            # its EpisodeStatus: keep it for on_episode to replay.
            if stamp_ns < self._newest_ns - 2 * FRAMES_PER_STEP * FRAME_NS:
                self._stale.append((kind, args))
            return None, None
        # One corrupt stamp far ahead would otherwise "decide" a far-future step and make
        # every later frame of the episode look stale. A real jump (a long outage) is
        # accepted once nothing else has arrived for input_timeout_s.
        jump = stamp_ns - self._newest_ns
        suspect = jump > self.config.max_jump_steps * FRAMES_PER_STEP * FRAME_NS
        if (
            self._newest_ns >= 0
            and suspect
            and self.now() - self._last_accept < self.config.input_timeout_s
        ):
            self.log(
                "warn",
                f"{kind} rejected: stamp {stamp_ns / NS:.3f} s jumps {jump / NS:.1f} s "
                "ahead of the newest input",
            )
            return None, None
        self._newest_ns = max(self._newest_ns, stamp_ns)
        self._last_accept = self.now()
        return f, self._slots.setdefault(f, _Slot())

    def on_image(
        self,
        stamp_ns: int,
        width: int,
        height: int,
        encoding: str,
        step: int,
        data: bytes | memoryview | np.ndarray,
    ) -> list[Decision]:
        """A sensor_msgs/Image. A frame of the wrong size, encoding, row step or length is
        recorded as rejected (so its step is decided as a hold without waiting)."""
        args = (stamp_ns, width, height, encoding, step, data)
        f, slot = self._slot_for("image", args, stamp_ns)
        if slot is None:
            return []
        reason = ""
        if (width, height) != (IMAGE_WIDTH, IMAGE_HEIGHT):
            reason = f"size {width}x{height}, expected {IMAGE_WIDTH}x{IMAGE_HEIGHT}"
        elif encoding != ENCODING:
            reason = f"encoding {encoding!r}, expected {ENCODING!r}"
        elif step != width * 3:
            reason = f"row step {step} bytes, expected {width * 3} for {ENCODING}"
        else:
            buf = np.frombuffer(data, np.uint8)
            if buf.size != step * height:
                reason = f"{buf.size} data bytes, expected {step * height}"
        slot.image_stamp = stamp_ns
        if reason:
            slot.image, slot.image_reason = None, reason
            self.log("warn", f"frame {f} rejected: {reason}")
        else:
            slot.image = buf.reshape(IMAGE_HEIGHT, IMAGE_WIDTH, 3).copy()
            slot.image_reason = ""
        return self._after_input(f)

    def on_pose(
        self,
        stamp_ns: int,
        position: tuple[float, float, float],
        orientation: tuple[float, float, float, float],
    ) -> list[Decision]:
        """A UAV PoseStamped (map): position x y z, orientation quaternion x y z w."""
        args = (stamp_ns, position, orientation)
        f, slot = self._slot_for("pose", args, stamp_ns)
        if slot is None:
            return []
        values = np.asarray([*position, *orientation], np.float64)
        reason = ""
        if not np.all(np.isfinite(values)):
            reason = f"non-finite pose {values[:3].tolist()} q={values[3:].tolist()}"
        elif np.linalg.norm(values[3:]) < 1e-6:
            reason = "zero quaternion"
        slot.pose_stamp = stamp_ns
        if reason:
            slot.pose, slot.pose_reason = None, reason
            self.log("warn", f"pose of frame {f} rejected: {reason}")
        else:
            q = values[3:] / np.linalg.norm(values[3:])
            slot.pose = np.array([*values[:3], yaw_from_quaternion(*q)], np.float64)
            slot.pose_reason = ""
        return self._after_input(f)

    def on_truth(
        self,
        frame: int,
        stamp_ns: int,
        bbox: tuple[float, float, float, float] | np.ndarray,
        visible: bool,
        **extra: Any,
    ) -> list[Decision]:
        """A TargetTruth. Its frame index re-anchors the stamp origin while the episode has
        not decided anything yet (the simulator's stamps are then exact)."""
        if not self._origin_locked and self._last_decided < 0:
            origin = stamp_ns - int(frame) * FRAME_NS
            if origin != self.origin_ns:
                self.log("info", f"frame origin re-anchored at {origin / NS:.3f} s from truth")
                self._rekey(origin)
            self._origin_locked = True
        args = (frame, stamp_ns, bbox, visible)
        f, slot = self._slot_for("truth", args, stamp_ns)
        if slot is None:
            return []
        if f != frame:
            self.log("warn", f"truth frame {frame} disagrees with its stamp (frame {f})")
        box = np.asarray(bbox, np.float64)
        slot.truth_stamp = stamp_ns
        if box.shape != (4,) or not np.all(np.isfinite(box)):
            slot.truth_box, slot.truth_reason = None, f"non-finite or malformed box {box.tolist()}"
            self.log("warn", f"truth of frame {f} rejected: {slot.truth_reason}")
        else:
            slot.truth_box = np.clip(box, 0.0, BOX_GRID)
            slot.truth_visible = bool(visible)
            slot.truth_reason = ""
            slot.truth_extra = dict(extra)
        return self._after_input(f)

    def on_privileged(self, stamp_ns: int, data: dict[str, Any]) -> list[Decision]:
        """Privileged simulator state for the decision stamped ``stamp_ns`` (expert only)."""
        args = (stamp_ns, data)
        f, slot = self._slot_for("privileged", args, stamp_ns)
        if slot is None:
            return []
        slot.privileged, slot.privileged_stamp = dict(data), stamp_ns
        return self._after_input(f)

    def _rekey(self, origin_ns: int) -> None:
        """Move buffered slots to the frame indices a new origin gives them."""
        old = list(self._slots.values())
        self.origin_ns = origin_ns
        self._slots, self._deadline = {}, {}
        for slot in old:
            stamp = slot.stamp()
            f = None if stamp is None else self._frame_index(stamp)[0]
            if f is not None:
                self._slots[f] = slot
                self._arm(f)

    # ---- deciding ------------------------------------------------------------------

    def _step_frames(self, k: int) -> range:
        return range(FRAMES_PER_STEP * k, FRAMES_PER_STEP * k + HISTORY_FRAMES)

    def _needs_truth(self) -> bool:
        return self.config.history_source == "truth"

    def _accounted(self, k: int) -> bool:
        """Every input of step k has arrived (valid or rejected) and a prompt is known."""
        if self.prompt is None:
            return False
        frames = list(self._step_frames(k))
        for f in frames:
            slot = self._slots.get(f)
            if slot is None or slot.image_stamp is None or slot.pose_stamp is None:
                return False
            if self._needs_truth() and f != frames[-1] and slot.truth_stamp is None:
                return False
        return not self.needs_privileged or self._slots[frames[-1]].privileged is not None

    def _arm(self, f: int) -> None:
        k = f // FRAMES_PER_STEP
        newest = self._slots.get(self._step_frames(k)[-1])
        # The sensors of a step arrive together; the privileged expert chunk is computed
        # by the simulator after them, so it gets the longer timeout.
        short = newest is not None and not (self.needs_privileged and newest.privileged is None)
        wait = self.config.grace_s if short else self.config.input_timeout_s
        self._deadline[k] = self.now() + wait

    def _after_input(self, f: int) -> list[Decision]:
        self._arm(f)
        k = f // FRAMES_PER_STEP
        return self._decide_up_to(k) if self._accounted(k) else []

    def poll(self) -> list[Decision]:
        """Decide steps whose deadline has passed (call it a few times per second)."""
        now = self.now()
        due = [k for k, t in self._deadline.items() if now >= t and k > self._last_decided]
        return self._decide_up_to(max(due)) if due else []

    def _decide_up_to(self, k: int) -> list[Decision]:
        """Decide every pending step <= k in order (earlier ones are incomplete: holds)."""
        out = []
        pending = sorted(j for j in set(self._deadline) | {k} if self._last_decided < j <= k)
        for j in pending:
            if self._after_last_command(j):
                self.log("info", f"step {j}: the episode's last frames, nothing left to execute")
                self._last_decided = j
                self._forget_before(j)
                continue
            out.append(self._decide(j))
        return out

    def _after_last_command(self, k: int) -> bool:
        """Step k ends on the episode's last planned frame (or later): a delta decided on
        it would never be flown (an episode of F frames executes F/5 - 1 steps)."""
        planned = int(self.episode_info.get("planned_frames", 0) or 0)
        return planned > 0 and self._step_frames(k)[-1] >= planned - 1

    def _problems(self, k: int) -> list[str]:
        frames = list(self._step_frames(k))
        problems = []
        for f in frames:
            slot = self._slots.get(f) or _Slot()
            if slot.image_reason:
                problems.append(f"frame {f} rejected ({slot.image_reason})")
            elif slot.image is None:
                problems.append(f"frame {f} missing")
            if slot.pose_reason:
                problems.append(f"pose of frame {f} rejected ({slot.pose_reason})")
            elif slot.pose is None:
                problems.append(f"pose of frame {f} missing")
            if self._needs_truth() and f != frames[-1]:
                if slot.truth_reason:
                    problems.append(f"truth of frame {f} rejected ({slot.truth_reason})")
                elif slot.truth_box is None:
                    problems.append(f"truth of frame {f} missing (history_source=truth)")
        newest = self._slots.get(frames[-1])
        if self.needs_privileged and (newest is None or newest.privileged is None):
            problems.append(f"no privileged simulator state for frame {frames[-1]}")
        if self.prompt is None:
            problems.append("no prompt received on /cosfly/task/prompt")
        elif not self.prompt.strip():
            problems.append("empty prompt")
        if self.policy is None:
            problems.append(f"policy not loaded ({self.policy_error})")
        return problems

    def _decision_stamp(self, k: int) -> int:
        newest = self._slots.get(self._step_frames(k)[-1])
        stamp = newest.stamp() if newest is not None else None
        if stamp is None:
            stamp = self.origin_ns + self._step_frames(k)[-1] * FRAME_NS
        return stamp

    def _window(self, k: int) -> Window:
        frames = list(self._step_frames(k))
        slots = [self._slots[f] for f in frames]
        if self._needs_truth():
            boxes = np.stack([s.truth_box for s in slots[:-1]]).astype(np.float32)
            visible = np.array([s.truth_visible for s in slots[:-1]], bool)
        else:
            boxes, visible = predicted_history(
                self._last_prediction, self.config.visibility_threshold
            )
        return Window(
            privileged=slots[-1].privileged if self.needs_privileged else None,
            frames=np.stack([s.image for s in slots]),
            prompt=self.prompt or "",
            poses=np.stack([s.pose for s in slots]),
            boxes=boxes,
            visible=visible,
            step=k,
            stamp=self._decision_stamp(k) / NS,
        )

    def _predict(self, window: Window) -> tuple[Prediction | None, str]:
        """Run the policy; (prediction, "") or (None, why it is unusable)."""
        try:
            window.validate()
            pred = self.policy.predict(window)
        except Exception as exc:
            return None, f"policy failed: {type(exc).__name__}: {exc}"
        if not isinstance(pred, Prediction):
            return None, f"policy returned {type(pred).__name__}, not a Prediction"
        try:
            box = np.asarray(pred.box, np.float64).reshape(4)
            chunk = np.asarray(pred.chunk, np.float64).reshape(ACTION_HORIZON, 4)
            vis = float(pred.visibility)
        except (TypeError, ValueError) as exc:
            return None, f"malformed prediction: {exc}"
        # float32 is what goes on the wire: a value finite in float64 may overflow it.
        with np.errstate(over="ignore", invalid="ignore"):
            finite = (
                np.all(np.isfinite(box.astype(np.float32)))
                and np.all(np.isfinite(chunk.astype(np.float32)))
                and math.isfinite(vis)
            )
        if not finite:
            return None, "non-finite prediction"
        clean = Prediction(
            box=np.clip(box, 0.0, BOX_GRID),
            visibility=float(np.clip(vis, 0.0, 1.0)),
            chunk=chunk,
            extra=dict(pred.extra),
        )
        return clean, ""

    def _decide(self, k: int) -> Decision:
        t0 = time.perf_counter()
        problems = self._problems(k)
        pred = None
        called = False
        if not problems:
            called = True
            pred, why = self._predict(self._window(k))
            if pred is None:
                problems.append(why)
        if pred is not None:
            control = self.controller.step(pred.chunk)
            if control.hold or not np.all(np.isfinite(control.executed)):
                problems.append("controller rejected the chunk")
                pred = None
        if pred is None:
            control = self.controller.hold()
            hold_reason = "; ".join(problems)
            pred = Prediction.hold(hold_reason)
            executed = (
                np.zeros(4) if not np.all(np.isfinite(control.executed)) else control.executed
            )
        else:
            hold_reason = ""
            executed = control.executed
            self._last_prediction = pred
        latency_ms = (time.perf_counter() - t0) * 1e3
        decision = Decision(
            step=k,
            stamp_ns=self._decision_stamp(k),
            bbox=np.asarray(pred.box, np.float32),
            visibility=float(pred.visibility),
            action_chunk=np.asarray(pred.chunk, np.float32).reshape(-1),
            executed=np.asarray(executed, np.float32),
            policy=self.policy_id,
            latency_ms=latency_ms,
            hold=hold_reason,
            extra=pred.extra,
        )
        if not decision.all_finite():  # the last line of defence: never NaN on the wire
            decision = self._nan_guard(decision)
            hold_reason = decision.hold
            self.controller.hold()
        self._decisions += 1
        if hold_reason:
            self._holds += 1
            self.log("warn", f"step {k} HOLD: {hold_reason}")
        if called:
            self._latencies.append(latency_ms)
        self._last_decided = k
        self._forget_before(k)
        return decision

    @staticmethod
    def _nan_guard(d: Decision) -> Decision:
        d.bbox = np.zeros(4, np.float32)
        d.visibility = 0.0
        d.action_chunk = np.zeros(ACTION_HORIZON * 4, np.float32)
        d.executed = np.zeros(4, np.float32)
        d.latency_ms = 0.0 if not math.isfinite(d.latency_ms) else d.latency_ms
        d.hold = d.hold or "non-finite output replaced by a hold"
        return d

    def _forget_before(self, k: int) -> None:
        first_kept = FRAMES_PER_STEP * (k + 1)
        for f in [f for f in self._slots if f < first_kept]:
            del self._slots[f]
        for j in [j for j in self._deadline if j <= k]:
            del self._deadline[j]
