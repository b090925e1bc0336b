"""``cosfly-train STAGE``: the CosFly-VLA training recipe (paper section 4.3, DESIGN.md 5).

Stages: ``data`` (expert rollouts on the train split -> frames, records, JSONL samples,
statistics), ``cpt``, ``sft-warmup``, ``sft-natural``, ``sft-hard``, ``cot``, and ``all``
(every stage in order: the paper's recipe, the first step of ``cosfly-train ship``, the one
resumable command behind the shipped default; ``training/ship.py``).

Each stage has one dataclass config (stages.py); a YAML file (``--config``) and
``--set key=value`` override it, in that order. For ``all`` the YAML may hold a
``common:`` mapping (every training stage), ``data:`` and one mapping per stage name, and
``--set stage.key=value`` targets one stage (``--set key=value`` every stage that has it).

Data parallel: ``torchrun --nproc_per_node 2 -m cosfly_policy.training.cli sft-natural ...``
(gloo on CPU, nccl on CUDA).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from cosfly_policy.training.stages import BASELINE_STAGES, STAGE_CONFIGS, STAGES, DataConfig

log = logging.getLogger("cosfly-train")


def _coerce(cfg: Any, key: str, value: Any, origin: str) -> Any:
    fields = {f.name: f for f in dataclasses.fields(cfg)}
    if key not in fields:
        raise SystemExit(f"{origin}: unknown field {key!r} for {type(cfg).__name__}; "
                         f"known: {', '.join(fields)}")  # fmt: skip
    default = getattr(cfg, key)
    if isinstance(value, str) and not isinstance(default, str):
        value = yaml.safe_load(value)
    try:
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise TypeError("expected true or false")
        elif isinstance(default, int):
            value = int(value)
        elif isinstance(default, float):
            value = float(value)
        elif isinstance(default, dict):
            if not isinstance(value, dict):
                raise TypeError("expected a mapping")
        elif isinstance(default, str):
            value = str(value)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"{origin}: field {key!r}: bad value {value!r} ({exc})") from exc
    return value


def apply_overrides(cfg: Any, values: dict[str, Any], origin: str) -> Any:
    for key, value in values.items():
        setattr(cfg, key, _coerce(cfg, key, value, origin))
    return cfg


def _parse_sets(items: list[str]) -> list[tuple[str, str]]:
    out = []
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--set {item!r}: expected key=value")
        key, value = item.split("=", 1)
        out.append((key.strip(), value))
    return out


def _load_yaml(path: str | None) -> dict:
    if not path:
        return {}
    try:
        doc = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as exc:
        raise SystemExit(f"--config {path}: cannot read ({exc})") from exc
    if not isinstance(doc, dict):
        raise SystemExit(f"--config {path}: expected a mapping at the top level")
    return doc


def build_config(stage: str, args) -> Any:
    """The config of ``stage`` from defaults, the YAML file and --set, plus --data/--out."""
    cfg = DataConfig() if stage == "data" else STAGE_CONFIGS[stage]()
    doc = _load_yaml(args.config)
    if args.command == "all":
        section = dict(doc.get("common", {})) if stage != "data" else {}
        section.update(doc.get(stage, {}) or {})
    else:
        section = doc
    apply_overrides(cfg, section, args.config or "config")
    names = {f.name for f in dataclasses.fields(cfg)}
    for key, value in _parse_sets(args.set):
        target, _, field = key.rpartition(".")
        if target and target != stage:
            continue
        if not target and field not in names and args.command == "all":
            continue  # a plain key=value under `all` applies where the field exists
        apply_overrides(cfg, {field: value}, f"--set {key}")
    if args.data:
        cfg.data_dir = args.data
    if args.out and stage != "data":
        cfg.out_dir = args.out
    return cfg


def run_data(cfg: DataConfig, progress: bool = True) -> dict:
    from cosfly_policy.training.datagen import generate_trajectories
    from cosfly_policy.training.samples import SampleConfig, build_samples
    from cosfly_policy.training.stats import write_stats

    try:
        from cosfly_sim.suites import load_suite
    except ImportError as exc:
        raise SystemExit(f"data: cosfly_sim.suites is not available ({exc})") from exc
    try:
        suite = load_suite(cfg.suite)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"data: suite {cfg.suite!r}: {exc}") from exc
    specs = list(suite.episodes)
    if 0 < cfg.episodes < len(specs):
        # evenly spaced, so a subset still covers every map of the split
        picks = np.linspace(0, len(specs) - 1, cfg.episodes).round().astype(int)
        specs = [specs[i] for i in sorted(set(picks.tolist()))]
    if cfg.planned_frames:
        for spec in specs:
            spec.planned_frames = cfg.planned_frames
            spec.expert_path = None
    root = Path(cfg.data_dir)
    root.mkdir(parents=True, exist_ok=True)
    log.info("data: %d episodes of suite %s -> %s", len(specs), cfg.suite, root)
    summary = generate_trajectories(specs, root, cfg.workers, True, cfg.seed_offset, progress)
    counts = build_samples(root, SampleConfig(cfg.max_bad, cfg.cot_easy_every, cfg.cpt_every))
    stats = write_stats(root, counts, {"generation": summary})
    log.info("data: %s", json.dumps({k: summary[k] for k in ("generated", "skipped_done",
                                                              "frames_per_s")}))  # fmt: skip
    log.info("data: statistics in %s", stats)
    if summary["failed"]:
        log.error("data: %d rollouts failed (listed above); rerun to retry them",
                  len(summary["failed"]))  # fmt: skip
    return counts


def run_training(stage: str, cfg, progress: bool = True) -> Path:
    from cosfly_policy.training.trainer import run_stage

    path = run_stage(stage, cfg, progress)
    log.info("%s: checkpoint %s", stage, path)
    return path


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cosfly-train",
        description=__doc__.split("\n\n")[0],
        epilog="Stages: data, "
        + ", ".join(STAGES)
        + ", all; baseline: "
        + ", ".join(BASELINE_STAGES)
        + " (from the cpt checkpoint). Show a stage's config "
        "with `cosfly-train STAGE --print-config`. Also: `cosfly-train ship` (the whole chain "
        "behind the shipped default, resumable), `dagger`, `relabel`, `expert-fit`, `rl` (each with --help).",
    )
    parser.add_argument(
        "command", choices=["data", *STAGES, "all", *BASELINE_STAGES], help="what to run"
    )
    parser.add_argument("--config", help="YAML file overriding the stage config")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one field (repeatable); under `all`, stage.key=value",
    )
    parser.add_argument("--data", help="data folder (default: data/)")
    parser.add_argument("--out", help="run folder (default: runs/train/)")
    parser.add_argument(
        "--export", help="copy the final checkpoint here (e.g. the package's checkpoints/)"
    )
    parser.add_argument("--print-config", action="store_true", help="print the config and exit")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["rl"]:  # closed-loop RL has its own config and CLI (cosfly_policy.rl)
        from cosfly_policy.rl.cli import main as rl_main

        return rl_main(argv[1:])
    if argv[:1] == ["dagger"]:  # closed-loop data aggregation (training/dagger.py)
        from cosfly_policy.training.dagger import main as dagger_main

        return dagger_main(argv[1:])
    if argv[:1] == ["relabel"]:  # a DAgger cache labelled again (training/relabel.py)
        from cosfly_policy.training.relabel import main as relabel_main

        return relabel_main(argv[1:])
    if argv[:1] == ["expert-fit"]:  # the action expert on a frozen backbone (expert_fit.py)
        from cosfly_policy.training.expert_fit import main as expert_fit_main

        return expert_fit_main(argv[1:])
    if argv[:1] == ["ship"]:  # the chain behind the shipped default (training/ship.py)
        from cosfly_policy.training.ship import main as ship_main

        return ship_main(argv[1:])
    args = make_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    import torch

    from cosfly_policy.models.cosfly_vla.checkpoint import CheckpointError
    from cosfly_policy.training.dataset import DataError
    from cosfly_policy.training.trainer import ConfigMismatch

    progress = not args.quiet
    stages = ["data", *STAGES] if args.command == "all" else [args.command]
    configs = {s: build_config(s, args) for s in stages}
    if args.print_config:
        print(yaml.safe_dump({s: dataclasses.asdict(c) for s, c in configs.items()},
                             sort_keys=False))  # fmt: skip
        return 0
    torch.set_num_threads(max(1, torch.get_num_threads()))
    distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
    try:
        last = None
        for stage in stages:
            cfg = configs[stage]
            if stage == "data":
                if distributed:  # rollouts are parallel already; N ranks would collide
                    if args.command == "data" or not (Path(cfg.data_dir) / "samples").is_dir():
                        raise SystemExit("data: run `cosfly-train data` without torchrun first")
                    continue
                run_data(cfg, progress)
            else:
                last = run_training(stage, cfg, progress)
        if args.export and last is not None:
            from cosfly_policy.models.cosfly_vla.checkpoint import copy_checkpoint

            copy_checkpoint(last, Path(args.export))
            log.info("exported %s -> %s", last, args.export)
    except (ConfigMismatch, DataError, CheckpointError, ValueError) as exc:
        log.error("%s", exc)
        print(f"cosfly-train: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
