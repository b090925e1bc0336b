"""Rollouts on real Ray actors: same result as in-process, a killed worker is dropped.

One Ray run is shared by the tests (actor start-up dominates the cost): 2 iterations of 3
groups x (K=3 + 1 expert) toy rollouts on 2 actors, where rollout (iteration 0, group 1,
member 2) SIGKILLs its own worker process at its second step. The in-process run of the
same config drops the same rollout (there the fault raises instead of killing the test).
"""

from __future__ import annotations

import numpy as np
import pytest
import ray
import torch
from cosfly_policy.rl.trainer import EGFPOTrainer
from cosfly_policy.rl.workers import InProcessPool, RayPool, ToyFactory
from rl_helpers import SPECS, toy_config

torch.set_num_threads(1)
CRASH = (0, 1, 2)


def run(cfg, factory, pool):
    t = EGFPOTrainer(cfg, factory, SPECS, pool, progress=False)
    try:
        rows = t.train()
    finally:
        pool.close()
    return t, rows


@pytest.fixture(scope="module")
def ray_run(tmp_path_factory):
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        factory = ToyFactory(actor_seed=3, crash_on=(CRASH,))
        pool = RayPool(factory, workers=2)
        owned = pool.owns_ray
        pids = {ray.get(a.pid.remote()) for a in pool.actors}
        trainer, rows = run(toy_config(tmp_path_factory.mktemp("ray"), seed=3), factory, pool)
        yield {"trainer": trainer, "rows": rows, "pool": pool, "pids": pids, "owned": owned}
    finally:
        ray.shutdown()


def test_ray_and_in_process_give_the_same_result(ray_run, tmp_path):
    factory = ToyFactory(actor_seed=3, crash_on=(CRASH,))
    local, rows_local = run(toy_config(tmp_path, seed=3), factory, InProcessPool(factory))
    assert not ray_run["owned"]  # the pool reused the running instance
    assert len(ray_run["pids"]) == 2  # two separate worker processes did the rollouts
    for a, b in zip(rows_local, ray_run["rows"], strict=True):
        assert a["rollouts"] == b["rollouts"] and a["dropped"] == b["dropped"]
        assert a["return_mean"] == pytest.approx(b["return_mean"], rel=1e-6, abs=1e-6)
        assert a["approx_kl"] == pytest.approx(b["approx_kl"], rel=1e-5, abs=1e-7)
        assert a["version"] == b["version"]
    sa = local.actor.trainable().state_dict()
    sb = ray_run["trainer"].actor.trainable().state_dict()
    for k in sa:
        torch.testing.assert_close(sa[k], sb[k], rtol=1e-5, atol=1e-6)


def test_killed_worker_is_dropped_and_counted(ray_run):
    first, second = ray_run["rows"]
    assert first["dropped"] == 1 and first["rollouts"] == 3 * 4 - 1 and not first["skipped"]
    assert ray_run["pool"].replaced == 1
    # The replacement worker got the current weights: the next iteration is complete and
    # every rollout carries the version trained after iteration 0.
    assert second["dropped"] == 0 and second["rollouts"] == 12 and second["stale"] == 0
    assert np.isfinite(second["return_mean"])
    assert ray_run["trainer"].version == 2
