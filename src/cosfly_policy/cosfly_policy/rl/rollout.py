"""Rollout collection: K on-policy trajectories and one expert anchor per start condition.

On-policy member m of group g samples a ~ N(mu_theta(s), diag(sigma^2)) around the
deterministic flow mean in the normalised action space at every decision, with a torch
generator seeded from (seed, iteration, group, member) alone, so a rollout is the same
wherever it runs (in-process or on any Ray worker). The expert anchor replays the
simulator's privileged expert chunks from the states it reaches; its log-probabilities
under the current policy are computed at update time (trainer.py), since it was not
sampled from any policy version.

``SimRolloutEnv`` is the closed loop around ``cosfly_sim.env.TrackingEnv``: it assembles
the 5-frame ``Window`` as the tracker does, with the ground-truth box / visibility history
(paper: "the box/visibility history used for evaluation remains ground truth"), executes
the first delta of the clamped chunk (receding horizon, controller.py) and scores each
step with ``egfpo.step_reward``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from cosfly_sim.limits import HISTORY_FRAMES

from cosfly_policy.controller import RecedingHorizonController
from cosfly_policy.interface import Window
from cosfly_policy.rl.actor import RLActor
from cosfly_policy.rl.egfpo import RewardConfig, box_iou, gaussian_log_prob, step_reward


def rollout_seed(seed: int, iteration: int, group: int, member: int) -> int:
    """A 31-bit seed that depends on (seed, iteration, group, member) only."""
    ss = np.random.SeedSequence([int(seed), int(iteration), int(group), int(member)])
    return int(ss.generate_state(1, dtype=np.uint32)[0] & 0x7FFFFFFF)


@dataclass
class RolloutTask:
    """One trajectory to collect. ``member == k`` (the last) is the expert anchor."""

    spec: Any  # cosfly_sim EpisodeSpec (or a toy spec)
    iteration: int
    group: int
    member: int
    expert: bool
    seed: int
    sigma: float
    max_steps: int | None = None

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.iteration, self.group, self.member)


@dataclass
class Trajectory:
    """A finished rollout (numpy, so it pickles cheaply to and from Ray workers).

    cond:     (T, ...) float32 conditions of the visited states (RLActor.observe).
    actions:  (T, H_a, A) float32 normalised chunks taken (sampled, or the expert's).
    logp_old: (T,) float32 log-probs under the behaviour policy; NaN for the expert anchor.
    rewards:  (T,) float32 step rewards.
    version:  the policy version that produced the rollout (the worker's at the time).
    """

    iteration: int
    group: int
    member: int
    expert: bool
    seed: int
    version: int
    sigma: float
    cond: np.ndarray
    actions: np.ndarray
    logp_old: np.ndarray
    rewards: np.ndarray
    success: bool = False
    collision: bool = False
    episode_id: str = ""
    info: dict = field(default_factory=dict)

    @property
    def length(self) -> int:
        return int(self.rewards.shape[0])

    @property
    def ret(self) -> float:
        return float(np.sum(self.rewards, dtype=np.float64))

    @property
    def key(self) -> tuple[int, int, int]:
        return (self.iteration, self.group, self.member)


@dataclass
class EnvStep:
    obs: Any  # the next observation (ignored once done)
    reward: float
    done: bool
    success: bool = False
    collision: bool = False
    info: dict = field(default_factory=dict)  # per-step diagnostics (reward terms)


class RolloutEnv(Protocol):
    def reset(self, task: RolloutTask) -> Any: ...

    def step(self, chunk: np.ndarray, box: np.ndarray | None) -> EnvStep:
        """chunk: (H_a, A) wire-unit chunk; box: the predicted current box (or None)."""

    def expert_chunk(self) -> np.ndarray:
        """(H_a, A) privileged expert chunk from the current state, wire units."""


def run_rollout(env: RolloutEnv, actor: RLActor, task: RolloutTask) -> Trajectory:
    """Collect one trajectory of ``task`` with the actor's current weights."""
    gen = torch.Generator().manual_seed(task.seed)
    obs = env.reset(task)
    conds, actions, logps, rewards = [], [], [], []
    info: dict[str, list] = {}
    success = collision = False
    steps = 0
    while task.max_steps is None or steps < task.max_steps:
        seen = actor.observe(obs)
        with torch.no_grad():
            mu = actor.mean(seen.cond.unsqueeze(0))  # (1, H_a, A)
        if task.expert:
            action = actor.to_model(env.expert_chunk()).to(mu.dtype).reshape(mu.shape[1:])
            logp = float("nan")
        else:
            noise = torch.randn(mu.shape, generator=gen, dtype=mu.dtype)
            sample = mu + task.sigma * noise
            logp = float(gaussian_log_prob(sample, mu, task.sigma)[0])
            action = sample[0]
        out = env.step(actor.to_wire(action), seen.box)
        conds.append(seen.cond.numpy().astype(np.float32))
        actions.append(action.detach().cpu().numpy().astype(np.float32))
        logps.append(logp)
        rewards.append(out.reward)
        for key, value in out.info.items():
            info.setdefault(key, []).append(value)
        steps += 1
        if out.done:
            success, collision = out.success, out.collision
            break
        obs = out.obs
    return Trajectory(
        iteration=task.iteration,
        group=task.group,
        member=task.member,
        expert=task.expert,
        seed=task.seed,
        version=int(actor.version),
        sigma=float(task.sigma),
        cond=np.stack(conds),
        actions=np.stack(actions),
        logp_old=np.asarray(logps, np.float32),
        rewards=np.asarray(rewards, np.float32),
        success=bool(success),
        collision=bool(collision),
        episode_id=str(getattr(task.spec, "episode_id", "")),
        info=info,
    )


class SimRolloutEnv:
    """The closed loop on TrackingEnv (see the module docstring).

    planned_frames: overrides the spec's episode length (short RL episodes), or None.
    """

    def __init__(
        self,
        reward: RewardConfig | None = None,
        render: bool = True,
        planned_frames: int | None = None,
        seed_offset: int = 0,
    ) -> None:
        from cosfly_sim.env import TrackingEnv

        self.reward_cfg = reward or RewardConfig()
        self.planned_frames = planned_frames
        self.env = TrackingEnv(render=render, seed_offset=seed_offset)
        self.controller = RecedingHorizonController()
        self.frames: list = []

    def close(self) -> None:
        self.env.close()

    def reset(self, task: RolloutTask) -> Window:
        spec = task.spec
        n = self.planned_frames
        if n and spec.planned_frames != n:
            # The stored expert path is planned for the whole episode; its first n poses are
            # the expert's flight over the shortened one (None: TrackingEnv replans).
            path = spec.expert_path
            short = path[:n] if path is not None and len(path) >= n else None
            spec = type(spec).from_dict({**spec.to_dict(), "planned_frames": n,
                                         "expert_path": short})  # fmt: skip
        self.spec = spec
        self.controller.reset()
        self.frames = list(self.env.reset(spec))
        self.last_distance = self.frames[-1].truth.distance
        return self._window()

    def _window(self) -> Window:
        recent = self.frames[-HISTORY_FRAMES:]
        return Window(
            frames=np.stack([f.image for f in recent]),
            prompt=self.spec.prompt,
            poses=np.stack([f.uav_pose for f in recent]),
            boxes=np.stack([f.truth.bbox for f in recent[:-1]]).astype(np.float32),
            visible=np.array([f.truth.visible for f in recent[:-1]], bool),
            step=self.env.step_index,
            stamp=recent[-1].stamp,
        )

    def expert_chunk(self) -> np.ndarray:
        return self.env.expert_chunk()

    def step(self, chunk: np.ndarray, box: np.ndarray | None) -> EnvStep:
        truth_box = self.frames[-1].truth.bbox  # the frame the box was predicted for
        iou = 0.0 if box is None else float(box_iou(box, truth_box))
        control = self.controller.step(chunk)
        result = self.env.step(control.executed)
        self.frames.extend(result.frames)
        if result.frames:
            self.last_distance = result.frames[-1].truth.distance
        done = bool(result.done)
        success = done and not result.collision and self._success()
        reward = float(
            step_reward(self.last_distance, iou, result.collision, success, self.reward_cfg)
        )
        obs = None if done else self._window()
        info = {"distance": float(self.last_distance), "iou": iou}
        return EnvStep(obs, reward, done, success, bool(result.collision), info)

    def _success(self) -> bool:
        from cosfly_eval.metrics import success  # the one SR definition (DESIGN.md 2)

        visible = np.array([f.truth.visible for f in self.frames], bool)
        return success(visible, self.spec.planned_frames, bool(self.env.collided_with))
