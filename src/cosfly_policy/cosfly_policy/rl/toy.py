"""A simulator-free toy problem for testing and benchmarking the RL machinery.

State: a fixed random vector per (spec seed, step); the best chunk a*(s) = tanh(W s) for a
fixed matrix W; step reward -||a - a*||^2 in wire units (here wire == normalised). The
expert chunk is a*, so the anchor always has the highest return. ``ToyActor`` is a tiny
MLP from the state to the mean chunk.

Fault injection (tests): ``crash_on`` lists (iteration, group, member) rollouts that die
at their second step: in a Ray worker the process SIGKILLs itself (a real worker death);
in the driver process it raises instead, so an in-process run is not taken down.
"""

from __future__ import annotations

import os
import signal
import time
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from cosfly_policy.rl.actor import Observed
from cosfly_policy.rl.rollout import EnvStep, RolloutTask


@dataclass
class ToySpec:
    seed: int
    episode_id: str = ""


@dataclass
class ToyDims:
    obs: int = 6
    horizon: int = 2
    action: int = 2
    steps: int = 4  # decisions per episode


def _target_matrix(dims: ToyDims) -> np.ndarray:
    rng = np.random.default_rng(1234)
    return rng.normal(0.0, 0.6, size=(dims.horizon * dims.action, dims.obs))


class ToyEnv:
    def __init__(
        self,
        dims: ToyDims | None = None,
        step_cost_s: float = 0.0,
        crash_on: tuple[tuple[int, int, int], ...] = (),
        driver_pid: int | None = None,
    ) -> None:
        self.dims = dims or ToyDims()
        self.w = _target_matrix(self.dims)
        self.step_cost_s = step_cost_s
        self.crash_on = {tuple(k) for k in crash_on}
        self.driver_pid = driver_pid

    def _obs(self) -> np.ndarray:
        rng = np.random.default_rng([self.task.spec.seed, self.t])
        return rng.normal(size=self.dims.obs).astype(np.float32)

    def reset(self, task: RolloutTask) -> np.ndarray:
        self.task, self.t = task, 0
        self.state = self._obs()
        return self.state

    def best_chunk(self) -> np.ndarray:
        d = self.dims
        return np.tanh(self.w @ self.state).reshape(d.horizon, d.action).astype(np.float32)

    def expert_chunk(self, prior: np.ndarray | None = None) -> np.ndarray:
        return self.best_chunk()

    def step(self, chunk: np.ndarray, box: np.ndarray | None) -> EnvStep:
        if self.step_cost_s:
            time.sleep(self.step_cost_s)  # stands in for rendering / physics in benchmarks
        if self.t == 1 and self.task.key in self.crash_on:
            if self.driver_pid is not None and os.getpid() != self.driver_pid:
                os.kill(os.getpid(), signal.SIGKILL)
            raise RuntimeError(f"toy: injected crash in rollout {self.task.key}")
        reward = -float(np.sum((np.asarray(chunk, np.float64) - self.best_chunk()) ** 2))
        self.t += 1
        done = self.t >= self.dims.steps
        self.state = self._obs()
        return EnvStep(self.state, reward, done, success=done and reward > -0.05)


class ToyActor:
    """A tiny MLP mean; ``trainable()`` is the whole net."""

    def __init__(self, dims: ToyDims | None = None, seed: int = 0, hidden: int = 32) -> None:
        self.dims = dims or ToyDims()
        d = self.dims
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.net = nn.Sequential(
                nn.Linear(d.obs, hidden), nn.Tanh(), nn.Linear(hidden, d.horizon * d.action)
            )
        self.version = 0

    def observe(self, obs: np.ndarray) -> Observed:
        return Observed(cond=torch.as_tensor(obs, dtype=torch.float32))

    def mean(self, cond: torch.Tensor) -> torch.Tensor:
        return self.net(cond).view(cond.shape[0], self.dims.horizon, self.dims.action)

    def to_wire(self, chunk: torch.Tensor) -> np.ndarray:
        return chunk.detach().cpu().numpy().astype(np.float32)

    def to_model(self, chunk: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(chunk, np.float32))

    def trainable(self) -> nn.Module:
        return self.net

    def load_trainable(self, state: dict[str, torch.Tensor], version: int) -> None:
        self.net.load_state_dict(state)
        self.version = int(version)
