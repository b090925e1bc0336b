"""``cosfly-train relabel``: a DAgger run's cached decisions labelled again by the
correction teacher with other settings, without flying them.

The correction teacher (cosfly_sim/correction.py) answers from the UAV's pose, the prior's
chunk, the episode's map and where the walkers are at the decision's time, and all of it is
either in a shard's wire records (RAW_ARRAYS) or a function of the episode and the time.
So a cache can be relabelled offline: each episode is reset pixel-free, the scene is put
back as it was at each decision (``TrackingEnv.restore_scene``), and the teacher is asked
twice, with the run's own settings and with the new ones. Where the first answer is not
the stored label (a decision whose time is not its row's, e.g. after a skipped hold) the
row keeps its stored label and is counted, never guessed. The output is a run folder of
the same layout (unchanged arrays hard-linked, new ``raw_expert`` and ``chunk``) that
``cosfly-train dagger --cache-from`` trains on, with no rendering and no policy forward
pass (ray tests only).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from cosfly_policy.models.cosfly_vla.checkpoint import read_checkpoint_config
from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig
from cosfly_policy.models.cosfly_vla.processing import chunk_to_model
from cosfly_policy.training.dagger import RAW_ARRAYS, base_normaliser, override_items, wire_record

log = logging.getLogger("cosfly.relabel")

SHARD_NAME = re.compile(r"shard-\d+-(?P<episode>.+)$")
RELABELLED = ("raw_expert.npy", "chunk.npy")


def decision_stamp(row: int) -> float:
    """The time of the newest frame when the row-th decision of an episode was made
    (reset produces one step's frames, each decision follows one more step's)."""
    from cosfly_sim.bridge_core import decision_frame, frame_stamp

    return frame_stamp(decision_frame(row))


def window_velocity(poses: np.ndarray) -> np.ndarray:
    """(3,) the UAV's velocity at a decision, from its window's last two poses (K, 4): the
    cache keeps no velocity, so the expert's chunk here (``expert_switch_steps``) plans from
    this estimate where the flown teacher used the vehicle's own."""
    from cosfly_sim.limits import FRAME_DT

    return (poses[-1, :3].astype(np.float64) - poses[-2, :3]) / FRAME_DT


def run_config(run: Path) -> tuple[Path, CosFlyVLAConfig]:
    """The checkpoint whose processing config the run's stored chunks were made with."""
    for name in ("round-init", "round-0/checkpoint"):
        if (run / name / "config.json").exists():
            return run / name, read_checkpoint_config(run / name)[0]
    raise ValueError(f"{run}: no round-init/ or round-0/checkpoint/ to read the run's config from")


def run_episodes(run_cfg: dict) -> dict:
    """The episodes a run flew, by id (its suites, names or files, as ``dagger`` reads them)."""
    from cosfly_sim.suites import load_suite

    names = [name for name in run_cfg.get("suite", "").split(",") if name]
    return {spec.episode_id: spec for name in names for spec in load_suite(name).episodes}


def relabel_shard(
    env, shard: Path, out: Path, spec, source, variant, config: CosFlyVLAConfig
) -> dict:
    """Write ``out`` as ``shard`` with the variant teacher's labels; the shard's counts."""
    from cosfly_sim.correction import ChunkCorrector

    arrays = {k: np.load(shard / f"{k}.npy") for k in RAW_ARRAYS}
    chunk = np.load(shard / "chunk.npy")
    env.reset(spec)
    graph = env.world.graph
    own = ChunkCorrector(env.expert, source, graph=graph)
    new = ChunkCorrector(env.expert, variant, graph=graph)
    labels = arrays["raw_expert"].copy()
    counts = {"decisions": len(labels), "changed": 0, "kept": 0}
    for j in range(len(labels)):
        pose = arrays["raw_poses"][j][-1].astype(np.float64)
        prior = arrays["raw_prior"][j].astype(np.float64)
        stamp = decision_stamp(j)
        env.restore_scene(stamp, pose)
        if not np.allclose(own.correct(prior, pose, stamp), labels[j], atol=1e-4):
            counts["kept"] += 1  # not this row's time: the stored label stays
            continue
        label = new.correct(prior, pose, stamp, window_velocity(arrays["raw_poses"][j]))
        label = label.astype(labels.dtype)
        if not np.allclose(label, labels[j], atol=1e-4):  # the same answer, float32-stored
            counts["changed"] += 1
            labels[j] = label
            window, prior_inputs = wire_record(arrays, j)
            chunk[j] = chunk_to_model(label, window.poses[-1], config.processing, prior_inputs,
                                      base_normaliser(config)).numpy()  # fmt: skip
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for path in shard.iterdir():
        if path.name not in RELABELLED:
            os.link(path, tmp / path.name)
    np.save(tmp / "raw_expert.npy", labels)
    np.save(tmp / "chunk.npy", chunk)
    tmp.rename(out)  # a shard exists only once complete
    return counts


_worker_env = None  # one pixel-free TrackingEnv per worker process


def _relabel_in_worker(task) -> dict:
    global _worker_env
    from cosfly_sim.env import TrackingEnv

    if _worker_env is None:
        _worker_env = TrackingEnv(render=False)
    return relabel_shard(_worker_env, *task)


def relabel_shards(todo, source, variant, config, workers: int):
    """(shard, counts) for each (shard, out, spec) of ``todo`` as it finishes; ``workers``
    processes, each with its own simulator (1: in this process)."""
    if workers <= 1:
        from cosfly_sim.env import TrackingEnv

        env = TrackingEnv(render=False)
        try:
            for shard, out, spec in todo:
                yield shard, relabel_shard(env, shard, out, spec, source, variant, config)
        finally:
            env.close()
        return
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {
            pool.submit(_relabel_in_worker, (shard, out, spec, source, variant, config)): shard
            for shard, out, spec in todo
        }
        for future in as_completed(futures):
            yield futures[future], future.result()


def relabel(src: Path, dst: Path, overrides: list[str], limit: int = 0, workers: int = 1) -> dict:
    """Every shard of run ``src`` relabelled into ``dst`` (resumable: finished shards are
    skipped) by ``workers`` processes; the totals, also written to ``dst/relabel.json``."""
    from cosfly_sim.correction import CorrectionConfig

    if not (src / "dagger_config.json").exists():
        raise ValueError(f"{src}: not a cosfly-train dagger run (no dagger_config.json)")
    run_cfg = json.loads((src / "dagger_config.json").read_text())
    if run_cfg.get("teacher") != "correction":
        raise ValueError(
            f"{src}: labelled by {run_cfg.get('teacher')!r}, not the correction teacher"
        )
    # The run's own settings (a relabelled run records its overrides), then the new ones.
    own_overrides = override_items(run_cfg.get("teacher_overrides", ""))
    source = CorrectionConfig().with_overrides(own_overrides)
    variant = source.with_overrides(overrides)
    config_dir, config = run_config(src)
    episodes = run_episodes(run_cfg)
    shards = sorted(p for p in src.glob("round-*/shard-*") if not p.name.endswith(".tmp"))
    if not shards:
        raise ValueError(f"{src}: no cached decisions (round-*/shard-*)")
    shards = shards[:limit] if limit else shards
    dst.mkdir(parents=True, exist_ok=True)
    if not (dst / "round-init").exists():  # so that a relabelled run can be relabelled again
        (dst / "round-init").mkdir()
        for path in config_dir.iterdir():
            os.link(path, dst / "round-init" / path.name)
    record = dst / "relabel.json"
    previous = json.loads(record.read_text()) if record.exists() else {}
    if previous and previous.get("overrides") != overrides:
        raise ValueError(f"{dst}: relabelled with {previous.get('overrides')}, not {overrides}")
    totals = previous.get("totals", {"shards": 0, "decisions": 0, "changed": 0, "kept": 0})
    todo = []
    for shard in shards:
        match = SHARD_NAME.match(shard.name)
        if match is None or match["episode"] not in episodes:
            raise ValueError(f"{shard}: no episode of the run's suites {run_cfg.get('suite')!r}")
        out = dst / shard.parent.name / shard.name
        if not out.exists():
            out.parent.mkdir(exist_ok=True)
            todo.append((shard, out, episodes[match["episode"]]))
    t0 = time.monotonic()
    done = len(shards) - len(todo)
    for shard, counts in relabel_shards(todo, source, variant, config, workers):
        done += 1
        totals = {"shards": totals["shards"] + 1} | {
            k: totals[k] + counts[k] for k in ("decisions", "changed", "kept")
        }
        record.write_text(json.dumps({"source": str(src), "overrides": overrides,
                                      "totals": totals}, indent=1))  # fmt: skip
        log.info("[%d/%d] %s: %d of %d labels changed, %d kept (%.0f s)", done, len(shards),
                 shard.name, counts["changed"], counts["decisions"], counts["kept"],
                 time.monotonic() - t0)  # fmt: skip
    (dst / "dagger_config.json").write_text(
        json.dumps(
            run_cfg
            | {"teacher": "correction", "teacher_overrides": ";".join(own_overrides + overrides)},
            indent=1,
        )
    )
    return totals


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cosfly-train relabel",
        description=__doc__.split("\n\n")[0],
        epilog="e.g. --set clearance_m=0.5 --set w_offset=0.01; then cosfly-train dagger "
        "--cache-from DST ... to train on the new labels.",
    )
    p.add_argument(
        "src", type=Path, help="a cosfly-train dagger run labelled by the correction teacher"
    )
    p.add_argument("dst", type=Path, help="the relabelled run folder (resumes where it stopped)")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="a CorrectionConfig field (cosfly_sim/correction.py; tuples comma-separated); repeatable")  # fmt: skip
    p.add_argument("--limit", type=int, default=0, help="only the first N shards (0: all)")
    p.add_argument("--workers", type=int, default=1,
                   help="processes, each with its own simulator (default 1)")  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    p = build_parser()
    args = p.parse_args(argv)
    if args.workers < 1:
        p.error("--workers must be at least 1")
    try:
        totals = relabel(args.src, args.dst, args.set, args.limit, args.workers)
    except ValueError as err:
        p.error(str(err))
    print(json.dumps(totals))
    return 0


if __name__ == "__main__":
    sys.exit(main())
