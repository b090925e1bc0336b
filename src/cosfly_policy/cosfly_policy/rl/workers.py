"""Rollout workers: the same ``RolloutWorker`` in-process or as Ray actors.

A factory (picklable, so Ray can ship it) builds each worker's environment and its own
serving copy of the policy. The trainer broadcasts the action-expert weights with a
version after every update; workers hot-reload them and stamp every trajectory with it.

- ``InProcessPool``: one worker in this process (no Ray needed). A rollout that raises is
  dropped and counted.
- ``RayPool``: ``workers`` actors; ``ray.init(num_cpus=..., include_dashboard=False)``
  locally or ``ray.init(address=...)`` for a cluster, the same code otherwise. Each actor
  runs one rollout at a time; a rollout whose actor dies (process killed, node lost) is
  dropped and counted, the actor is replaced (with the current weights) and the
  iteration goes on with the remaining tasks.

Rollouts are seeded from (seed, iteration, group, member) (rollout.rollout_seed) and the
results are sorted by that key, so both pools return the same trajectories.
"""

from __future__ import annotations

import logging
import os
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Protocol

import torch
from tqdm import tqdm

from cosfly_policy.rl.egfpo import RewardConfig
from cosfly_policy.rl.rollout import RolloutTask, Trajectory, run_rollout

log = logging.getLogger("cosfly-rl")


class WorkerFactory(Protocol):
    def build_env(self) -> Any: ...

    def build_actor(self) -> Any: ...


@dataclass
class ToyFactory:
    """The toy problem (toy.py) for tests and benchmarks."""

    actor_seed: int = 0
    step_cost_s: float = 0.0
    crash_on: tuple = ()
    driver_pid: int = field(default_factory=os.getpid)

    def build_env(self):
        from cosfly_policy.rl.toy import ToyEnv

        return ToyEnv(None, self.step_cost_s, tuple(self.crash_on), self.driver_pid)

    def build_actor(self):
        from cosfly_policy.rl.toy import ToyActor

        return ToyActor(seed=self.actor_seed)


@dataclass
class VLAFactory:
    """CosFly-VLA in the simulator.

    checkpoint: an SFT checkpoint directory, "" for the shipped default, "random" for an
    untrained model built from ``config`` (a CosFlyVLAConfig dict) and ``seed``."""

    checkpoint: str = ""
    config: dict | None = None
    seed: int = 0
    flow_steps: int = 0
    render: bool = True
    planned_frames: int = 0
    reward: RewardConfig = field(default_factory=RewardConfig)
    view: str = ""  # "WxH": render only what the model consumes (runner.py)
    anchor: str = "expert"  # or "correction" (RLConfig.anchor)
    anchor_overrides: str = ""  # the correction anchor's settings (RLConfig)

    def build_env(self):
        from cosfly_policy.rl.config import correction_config
        from cosfly_policy.rl.rollout import SimRolloutEnv
        from cosfly_policy.runner import parse_view

        return SimRolloutEnv(self.reward, self.render, self.planned_frames or None,
                             view=parse_view(self.view), anchor=self.anchor,
                             correction=correction_config(self.anchor_overrides))  # fmt: skip

    def build_actor(self):
        from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
        from cosfly_policy.policies import make_policy
        from cosfly_policy.rl.actor import VLAActor

        config = CosFlyVLAConfig.from_dict(self.config) if self.config else None
        policy = make_policy(
            "cosfly-vla", checkpoint=self.checkpoint or None, config=config, seed=self.seed
        )
        return VLAActor(policy, self.flow_steps or None)

    def export(self, actor, path, metadata: dict) -> None:
        """A full cosfly-vla checkpoint (checkpoint.py) of the actor's current weights,
        marked to be served as RL flew it: from the flow mean, with its Euler steps, and
        with the init's own serving metadata (its prior, its residual gain) kept."""
        from cosfly_policy.models.cosfly_vla.checkpoint import save_checkpoint

        served = {**actor.model.metadata, **metadata, "flow_source": "mean",
                  "flow_steps": int(actor.flow_steps)}  # fmt: skip
        save_checkpoint(actor.model, path, served)


class RolloutWorker:
    """One environment and one serving policy; ``threads`` torch threads (None: leave)."""

    def __init__(self, factory: WorkerFactory, threads: int | None = None) -> None:
        if threads:
            torch.set_num_threads(threads)
        self.env = factory.build_env()
        self.actor = factory.build_actor()

    def load_weights(self, state: dict[str, torch.Tensor], version: int) -> int:
        self.actor.load_trainable(state, version)
        return int(version)

    def rollout(self, task: RolloutTask) -> Trajectory:
        return run_rollout(self.env, self.actor, task)

    def pid(self) -> int:
        return os.getpid()


@dataclass
class CollectResult:
    trajectories: list[Trajectory]  # sorted by (iteration, group, member)
    dropped: list[tuple[int, int, int]]  # keys of the rollouts that were lost
    errors: list[str]


class InProcessPool:
    def __init__(self, factory: WorkerFactory, progress: bool = False) -> None:
        self.factory = factory
        self.progress = progress
        self.worker: RolloutWorker | None = None
        self._weights: tuple[dict, int] | None = None

    def _get_worker(self) -> RolloutWorker:
        if self.worker is None:
            self.worker = RolloutWorker(self.factory)
            if self._weights is not None:
                self.worker.load_weights(*self._weights)
        return self.worker

    def broadcast(self, state: dict[str, torch.Tensor], version: int) -> None:
        self._weights = (state, int(version))
        self._get_worker().load_weights(state, version)

    def collect(self, tasks: list[RolloutTask]) -> CollectResult:
        worker = self._get_worker()
        out, dropped, errors = [], [], []
        for task in tqdm(tasks, desc="rollouts", disable=not self.progress, leave=False):
            try:
                out.append(worker.rollout(task))
            except Exception as exc:  # one bad rollout must not end the iteration
                dropped.append(task.key)
                errors.append(f"rollout {task.key}: {type(exc).__name__}: {exc}")
                log.warning("rollout %s dropped: %s: %s", task.key, type(exc).__name__, exc)
        return CollectResult(sorted(out, key=lambda t: t.key), dropped, errors)

    @property
    def actors(self) -> list:
        return []

    def close(self) -> None:
        self.worker = None


class RayPool:
    """``workers`` Ray actors of ``RolloutWorker``.

    address: None starts (or reuses) a local instance with ``num_cpus``; "auto" or
    "ray://host:port" joins a cluster. Ray is shut down on ``close`` only if this pool
    started it."""

    def __init__(
        self,
        factory: WorkerFactory,
        workers: int = 2,
        address: str | None = None,
        num_cpus: int = 2,
        worker_cpus: float = 1.0,
        threads: int | None = None,
        progress: bool = False,
    ) -> None:
        import ray

        self.ray = ray
        self.owns_ray = not ray.is_initialized()
        if self.owns_ray:
            if address:
                ray.init(address=address, include_dashboard=False, log_to_driver=False)
            else:
                ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        self.factory = factory
        self.threads = threads or max(1, int(worker_cpus))  # torch threads per actor
        self.progress = progress
        self.remote_cls = ray.remote(num_cpus=worker_cpus, max_restarts=0)(RolloutWorker)
        self.actors = [self._spawn() for _ in range(workers)]
        self._weights: tuple[Any, int] | None = None
        self.replaced = 0

    def _spawn(self):
        return self.remote_cls.remote(self.factory, self.threads)

    def broadcast(self, state: dict[str, torch.Tensor], version: int) -> None:
        ref = self.ray.put(state)  # one copy in the object store, shared by every actor
        self._weights = (ref, int(version))
        calls = [(i, a.load_weights.remote(ref, version)) for i, a in enumerate(self.actors)]
        for i, call in calls:
            try:
                self.ray.get(call)
            except self.ray.exceptions.RayActorError as exc:
                log.warning("worker %d died while loading weights (%s); replacing it", i, exc)
                self._replace(i)

    def _replace(self, index: int) -> None:
        self.actors[index] = self._spawn()
        self.replaced += 1
        if self._weights is not None:
            # Actor calls run in submission order, so this lands before any rollout.
            self.actors[index].load_weights.remote(*self._weights)

    def collect(self, tasks: list[RolloutTask]) -> CollectResult:
        ray = self.ray
        pending = deque(tasks)
        inflight: dict[Any, tuple[int, RolloutTask]] = {}
        out, dropped, errors = [], [], []

        def submit(index: int) -> None:
            if pending:
                task = pending.popleft()
                inflight[self.actors[index].rollout.remote(task)] = (index, task)

        for i in range(len(self.actors)):
            submit(i)
        bar = tqdm(total=len(tasks), desc="rollouts", disable=not self.progress, leave=False)
        while inflight:
            ready, _ = ray.wait(list(inflight), num_returns=1)
            index, task = inflight.pop(ready[0])
            try:
                out.append(ray.get(ready[0]))
            except ray.exceptions.RayActorError as exc:
                dropped.append(task.key)
                errors.append(f"rollout {task.key}: worker {index} died ({type(exc).__name__})")
                log.warning("rollout %s dropped: worker %d died; replacing it", task.key, index)
                self._replace(index)
            except ray.exceptions.RayTaskError as exc:
                dropped.append(task.key)
                errors.append(f"rollout {task.key}: {exc.cause!r}")
                log.warning("rollout %s dropped: %r", task.key, exc.cause)
            bar.update(1)
            submit(index)
        bar.close()
        return CollectResult(sorted(out, key=lambda t: t.key), dropped, errors)

    def close(self) -> None:
        for actor in self.actors:
            self.ray.kill(actor)
        self.actors = []
        if self.owns_ray:
            self.ray.shutdown()


def make_pool(
    factory: WorkerFactory,
    ray_mode: str = "off",
    workers: int = 2,
    num_cpus: int = 2,
    worker_cpus: float = 1.0,
    progress: bool = False,
):
    """ray_mode: "off" (in-process), "local" (a local Ray instance) or a cluster address.
    Falls back to in-process, with a log line, when Ray is asked for but not installed."""
    if ray_mode in ("", "off", "none"):
        return InProcessPool(factory, progress)
    try:
        import ray  # noqa: F401
    except ImportError:
        log.warning("ray is not installed; collecting rollouts in-process")
        return InProcessPool(factory, progress)
    address = None if ray_mode == "local" else ray_mode
    return RayPool(factory, workers, address, num_cpus, worker_cpus, progress=progress)
