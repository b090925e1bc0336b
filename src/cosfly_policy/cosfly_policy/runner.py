"""The in-process closed loop: a ``Policy`` flying ``TrackingEnv`` episodes, no ROS.

One runner serves fast evaluation (``cosfly-closedloop``), closed-loop data aggregation
(training/dagger.py) and RL rollouts. It assembles each decision's ``Window`` the way the
tracker node does (tracker_core.py): the newest 5 frames, their UAV poses, and the previous
frames' boxes and visibility from the simulator's truth (``history="truth"``, the paper's
protocol) or from the policy's own last prediction (``history="predicted"``); it runs the
receding-horizon controller on the chunk, and scores the episode with the same metric code
as the bag evaluator (``cosfly_eval.metrics.evaluate_series``), so both agree frame for frame.

A policy that raises or answers a non-finite chunk gets a hold (zero delta), counted in
``EpisodeRun.holds``, exactly as the tracker does; the episode goes on.

``render=False`` skips the camera: the window's frames are black. Only policies that never
look at pixels (servo, pursuit, expert) may be scored that way; it is ~10x faster.

``view=(width, height)`` renders only what CosFly-VLA consumes: each frame at that lower
resolution and, per decision, the full-resolution crop around the last known box
(``Window.crop``, through an off-axis frustum). The crop equals the live frame's pixels;
the view is the camera's frame sampled once per view pixel instead of averaged
(docs/benchmarks.md, "model view", measures both and what the policy flies on them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
from cosfly_sim.expert_policy import PRIVILEGED_ENV
from cosfly_sim.limits import ACTION_HORIZON, HISTORY_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH

from cosfly_policy.controller import RecedingHorizonController
from cosfly_policy.interface import Policy, Prediction, Window
from cosfly_policy.models.cosfly_vla.configuration import ProcessingConfig
from cosfly_policy.models.cosfly_vla.processing import crop_origin, last_known_box
from cosfly_policy.tracker_core import predicted_history

if TYPE_CHECKING:
    from cosfly_sim.correction import CorrectionConfig

HISTORY_MODES = ("truth", "predicted")
# Who labels (and, with expert_prob, flies) a visited step: the full privileged expert,
# the privileged causal correction of the policy's action prior (cosfly_sim.correction), or
# "scene", the shipped trail-pursuit prior reading the frame (open streets, scene_cues.py;
# not privileged), to distil those cues into a student whose own prior leaves them out.
TEACHERS = ("expert", "correction", "scene")
CROP_SIZE = ProcessingConfig().crop_size
BLACK_FRAMES = np.zeros((HISTORY_FRAMES, IMAGE_HEIGHT, IMAGE_WIDTH, 3), np.uint8)


@dataclass
class Decision:
    """One visited decision step, kept for data aggregation.

    window: what the policy saw; prediction: what it answered (a hold on failure);
    executed: (4,) the delta flown; expert_chunk: (H_a, 4) the privileged expert's chunk
    from the same state (when labelled); by_expert: the expert flew this step (mixing)."""

    window: Window
    prediction: Prediction
    executed: np.ndarray
    expert_chunk: np.ndarray | None = None
    by_expert: bool = False
    truth_box: np.ndarray | None = None  # (4,) the newest frame's true box, 0-1000 grid
    truth_visible: bool = False


@dataclass
class EpisodeRun:
    episode_id: str
    suite: str
    difficulty: str
    metrics: dict  # cosfly_eval.metrics.EpisodeMetrics.to_dict()
    holds: int = 0  # decisions that could not be made (exception / non-finite answer)
    collided_with: str = ""
    decisions: list[Decision] = field(default_factory=list)

    def row(self) -> dict:
        """One report.json episode row (DESIGN.md section 9)."""
        return {
            "episode_id": self.episode_id,
            "suite": self.suite,
            "difficulty": self.difficulty,
            "valid": True,
            "reason": "",
            **self.metrics,
            "note": "; ".join(
                x
                for x in (
                    f"hit {self.collided_with}" if self.collided_with else "",
                    f"{self.holds} holds" if self.holds else "",
                )
                if x
            ),  # fmt: skip
        }


class ClosedLoopRunner:
    """Owns one TrackingEnv (one PyBullet client); flies one episode at a time."""

    def __init__(
        self,
        render: bool = True,
        history: str = "truth",
        seed_offset: int = 0,
        privileged: bool = False,
        view: tuple[int, int] | None = None,
        crop_size: int = CROP_SIZE,
        correction: CorrectionConfig | None = None,
    ):
        """privileged: windows carry the live env, for the expert policy (``make_policy
        ("expert")``) as the tracker's ``needs_privileged`` does; learned policies never.
        view, crop_size: the model view (module docstring); crop_size is the model's
        ``ProcessingConfig.crop_size``. correction: the correction teacher's
        ``CorrectionConfig`` (default: its defaults)."""
        from cosfly_sim.env import TrackingEnv

        if history not in HISTORY_MODES:
            raise ValueError(f"history must be one of {HISTORY_MODES}, got {history!r}")
        self.render = render
        self.history = history
        self.privileged = privileged
        self.view = view if render else None
        self.crop_size = int(crop_size)
        self.env = TrackingEnv(
            render=render, seed_offset=seed_offset, view=self.view, correction=correction
        )
        self.controller = RecedingHorizonController()

    def close(self) -> None:
        self.env.close()

    def _window(self, frames: list, prompt: str, last: Prediction | None) -> Window:
        recent = frames[-HISTORY_FRAMES:]
        if self.history == "truth":
            boxes = np.stack([f.truth.bbox for f in recent[:-1]]).astype(np.float32)
            visible = np.array([f.truth.visible for f in recent[:-1]], bool)
        else:
            boxes, visible = predicted_history(last)
        images = np.stack([f.image for f in recent]) if self.render else BLACK_FRAMES
        crop = origin = None
        if self.view is not None:
            c = self.crop_size
            origin = crop_origin(last_known_box(boxes), c)
            crop = self.env.render_region(*origin, c, c)
        return Window(
            frames=images,
            prompt=prompt,
            poses=np.stack([f.uav_pose for f in recent]),
            boxes=boxes,
            visible=visible,
            step=self.env.step_index,
            stamp=float(recent[-1].stamp),
            # The privileged expert (cosfly_sim.expert_policy) plans from the live env.
            privileged={PRIVILEGED_ENV: self.env} if self.privileged else None,
            crop=crop,
            crop_origin=origin,
        )

    # -- one decision at a time (RL rollouts drive the loop themselves) ----------------
    def start(self, spec) -> Window:
        """Reset the episode; the first decision's window."""
        self.spec = spec
        self.frames = list(self.env.reset(spec))
        self.controller.reset()
        self.last: Prediction | None = None
        self.holds = 0
        return self.window()

    def window(self) -> Window:
        return self._window(self.frames, self.spec.prompt, self.last)

    @property
    def done(self) -> bool:
        return self.env.done

    def act(self, chunk: np.ndarray | None, prediction: Prediction | None = None):
        """Fly one decision step: the clamped first delta of ``chunk``, or a hold for None.
        ``prediction`` is what predicted-history windows feed back. -> the ControlStep."""
        if chunk is None:
            self.holds += 1
            control = self.controller.hold()
        else:
            control = self.controller.step(chunk)
            if control.hold:
                self.holds += 1
        if prediction is not None:
            self.last = prediction
        self.frames.extend(self.env.step(control.executed).frames)
        return control

    def metrics(self) -> dict:
        """The episode's closed-loop metrics (cosfly_eval.metrics, as the bag evaluator)."""
        from cosfly_eval.metrics import EpisodeSeries, evaluate_series

        truths = [f.truth for f in self.frames]
        series = EpisodeSeries(
            visible=np.array([t.visible for t in truths], bool),
            vis_frac=np.array([t.vis_frac for t in truths], float),
            distance=np.array([t.distance for t in truths], float),
            uav_xyz=np.stack([f.uav_pose[:3] for f in self.frames]),
            expert_xyz=self.env.expert_path()[:, :3],
            planned_frames=self.spec.planned_frames,
            steps=self.env.step_index,
            collision=bool(self.env.collided_with),
        )
        return evaluate_series(series).to_dict()

    # -- a whole episode -----------------------------------------------------------------
    def fly(
        self,
        policy: Policy,
        spec,
        *,
        label: bool = False,
        expert_prob: float = 0.0,
        rng: np.random.Generator | None = None,
        keep: bool = False,
        on_step: Callable[[int], None] | None = None,
        teacher: str = "expert",
    ) -> EpisodeRun:
        """Fly one episode. label: compute the teacher's chunk at every visited step;
        expert_prob: chance that the teacher, not the policy, flies a step (DAgger's beta;
        needs rng); keep: return the decisions (windows included) for aggregation.
        teacher: "expert" (``env.expert_chunk``), "correction" (``env.corrected_chunk``
        of the policy's prior chunk: ``prediction.extra["prior"]`` where the policy has
        one, else its own chunk; a failed decision's prior is a hold) or "scene" (the
        default ``PursuitPolicy``'s chunk on the same window)."""
        if teacher not in TEACHERS:
            raise ValueError(f"teacher must be one of {TEACHERS}, got {teacher!r}")
        env = self.env
        window = self.start(spec)
        policy.reset()
        scene = None
        if teacher == "scene":
            from cosfly_policy.policies.pursuit import PursuitPolicy

            scene = PursuitPolicy()
        decisions: list[Decision] = []
        while not env.done:
            try:
                pred = policy.predict(window)
                if not isinstance(pred, Prediction) or not pred.is_finite():
                    raise ValueError("non-finite or malformed answer")
            except Exception:  # the tracker's rule: any failed decision becomes a hold
                pred = None
            expert = None
            if label or expert_prob > 0.0:
                if teacher == "expert":
                    expert = env.expert_chunk()
                elif teacher == "scene":
                    expert = np.asarray(scene.predict(window).chunk, np.float64)
                else:
                    expert = self._corrected(pred)
            by_expert = bool(expert_prob > 0.0 and rng is not None and rng.random() < expert_prob)
            truth = self.frames[-1].truth
            if by_expert:
                control = self.act(expert, pred)
            else:
                control = self.act(None if pred is None else pred.chunk, pred)
            if keep:
                decisions.append(
                    Decision(window, pred or Prediction.hold("failed"), control.executed,
                             expert, by_expert, np.asarray(truth.bbox, np.float32),
                             bool(truth.visible))
                )  # fmt: skip
            if on_step is not None:
                on_step(env.step_index)
            if not env.done:
                window = self.window()
        return EpisodeRun(
            episode_id=spec.episode_id,
            suite=spec.suite,
            difficulty=spec.difficulty,
            metrics=self.metrics(),
            holds=self.holds,
            collided_with=env.collided_with,
            decisions=decisions,
        )

    def _corrected(self, pred: Prediction | None) -> np.ndarray:
        prior = None if pred is None else pred.extra.get("prior")
        if prior is not None:
            base = np.asarray(prior.chunk, np.float64)
        elif pred is not None:
            base = np.asarray(pred.chunk, np.float64)
        else:
            base = np.zeros((ACTION_HORIZON, 4))
        return self.env.corrected_chunk(base)


def parse_view(text: str) -> tuple[int, int] | None:
    """Parse a model view: "160x90" -> (160, 90); "" -> None (the camera's own frames)."""
    if not text:
        return None
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"expected WIDTHxHEIGHT, got {text!r}") from None
    s = IMAGE_WIDTH // max(width, 1)
    # Coarser than 1/4 would leave the model's 160x90 frames and the scene cues' grid.
    if (width * s, height * s) != (IMAGE_WIDTH, IMAGE_HEIGHT) or s not in (1, 2, 4):
        raise ValueError(f"{text} is not {IMAGE_WIDTH}x{IMAGE_HEIGHT} divided by 1, 2 or 4")
    return width, height


def evenly_spaced(specs: list, count: int) -> list:
    """``count`` episodes spread evenly over a suite (every grade when it is ordered)."""
    if count >= len(specs):
        return list(specs)
    idx = np.linspace(0, len(specs) - 1, count).round().astype(int)
    return [specs[i] for i in idx]
