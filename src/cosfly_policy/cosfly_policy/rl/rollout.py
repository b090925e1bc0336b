"""Rollout collection: K on-policy trajectories and one expert anchor per start condition.

On-policy member m of group g samples a ~ N(mu_theta(s), diag(sigma^2)) around the
deterministic flow mean in the normalised action space at every decision, with a torch
generator seeded from (seed, iteration, group, member) alone, so a rollout is the same
wherever it runs (in-process or on any Ray worker). The expert anchor replays the
simulator's privileged expert chunks from the states it reaches (the correction anchor:
the correction teacher's chunk over the policy's own prior there); its log-probabilities
under the current policy are computed at update time (trainer.py), since it was not
sampled from any policy version.

``SimRolloutEnv`` is the closed loop around ``cosfly_sim.env.TrackingEnv`` through the
shared in-process runner (runner.py): it assembles the 5-frame ``Window`` as the tracker
does, with the ground-truth box / visibility history (paper: "the box/visibility history
used for evaluation remains ground truth"), executes the first delta of the clamped chunk
(receding horizon, controller.py), scores each step with ``egfpo.step_reward`` and the
episode's success with the bag evaluator's metric code.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch
from cosfly_sim.limits import ACTION_HORIZON

from cosfly_policy.interface import Window
from cosfly_policy.rl.actor import RLActor
from cosfly_policy.rl.egfpo import RewardConfig, box_iou, gaussian_log_prob, step_reward

ANCHORS = ("expert", "correction")  # who flies a group's anchor trajectory (SimRolloutEnv)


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
    scored_rows: int = 0  # chunk rows the log-prob sums over (gaussian_log_prob); 0 = all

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

    def expert_chunk(self, prior: np.ndarray | None = None) -> np.ndarray:
        """(H_a, A) the anchor's chunk from the current state, wire units (the privileged
        expert's; or the correction of ``prior``, the policy's action prior)."""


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
            anchor = env.expert_chunk(seen.prior)
            action = actor.to_model(anchor).to(mu.dtype).reshape(mu.shape[1:])
            logp = float("nan")
        else:
            noise = torch.randn(mu.shape, generator=gen, dtype=mu.dtype)
            sample = mu + task.sigma * noise
            logp = float(gaussian_log_prob(sample, mu, task.sigma, task.scored_rows)[0])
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
    """The closed loop on TrackingEnv for RL: the shared in-process runner (runner.py),
    driven one decision at a time, with each step scored by ``egfpo.step_reward``.

    planned_frames: overrides the spec's episode length (short RL episodes), or None.
    view: (W, H) renders only what the model consumes (runner.py), or None for 640x360.
    anchor: "expert" (the privileged expert's chunk) or "correction" (the correction
    teacher's, ``correction`` its CorrectionConfig, over the policy's prior chunk; a hold
    where the policy has no prior).
    """

    def __init__(
        self,
        reward: RewardConfig | None = None,
        render: bool = True,
        planned_frames: int | None = None,
        seed_offset: int = 0,
        view: tuple[int, int] | None = None,
        anchor: str = "expert",
        correction=None,
    ) -> None:
        from cosfly_policy.runner import ClosedLoopRunner

        if anchor not in ANCHORS:
            raise ValueError(f"anchor: expected one of {ANCHORS}, got {anchor!r}")
        self.reward_cfg = reward or RewardConfig()
        self.planned_frames = planned_frames
        self.anchor = anchor
        self.loop = ClosedLoopRunner(render=render, seed_offset=seed_offset, view=view,
                                     correction=correction)  # fmt: skip
        self.env = self.loop.env

    @property
    def frames(self) -> list:
        return self.loop.frames

    def close(self) -> None:
        self.loop.close()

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
        window = self.loop.start(spec)
        self.last_distance = self.frames[-1].truth.distance
        return window

    def expert_chunk(self, prior: np.ndarray | None = None) -> np.ndarray:
        if self.anchor == "expert":
            return self.env.expert_chunk()
        base = np.zeros((ACTION_HORIZON, 4)) if prior is None else np.asarray(prior, np.float64)
        return self.env.corrected_chunk(base)

    def step(self, chunk: np.ndarray, box: np.ndarray | None) -> EnvStep:
        truth_box = self.frames[-1].truth.bbox  # the frame the box was predicted for
        iou = 0.0 if box is None else float(box_iou(box, truth_box))
        before = len(self.frames)
        self.loop.act(chunk)
        if len(self.frames) > before:
            self.last_distance = self.frames[-1].truth.distance
        done = self.loop.done
        collision = bool(self.env.collided_with)
        success = done and not collision and bool(self.loop.metrics()["sr"])
        reward = float(step_reward(self.last_distance, iou, collision, success, self.reward_cfg))
        obs = None if done else self.loop.window()
        info = {"distance": float(self.last_distance), "iou": iou}
        return EnvStep(obs, reward, done, success, collision, info)
