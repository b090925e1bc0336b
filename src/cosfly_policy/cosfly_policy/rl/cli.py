"""``cosfly-train rl``: closed-loop EG-FPO fine-tuning of the action expert.

Config: ``RLConfig`` defaults, then a YAML file (``--config``), then ``--set key=value``.
Examples::

    cosfly-train rl --set init_checkpoint=runs/train/sft-hard --set iterations=20
    cosfly-train rl --set ray=local --set workers=2          # rollouts on a local Ray
    cosfly-train rl --set ray=ray://head:10001 --set workers=16   # on a Ray cluster
    cosfly-train rl --set env=toy --set iterations=5          # no simulator (smoke test)
    cosfly-train rl --set suite=rl,train-sides --set split=rl-train,train-sides  # two families

On a cluster every node needs this workspace's environment (the same venv and sourced
install as locally); workers import cosfly_policy and cosfly_sim.

Outputs in ``out_dir`` (default runs/rl): log.jsonl, curves.png, resumable checkpoints and,
for CosFly-VLA, ``model/`` (a cosfly-vla checkpoint usable with ``make_policy``).
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

import yaml

from cosfly_policy.rl.config import RLConfig, comma_list

log = logging.getLogger("cosfly-rl")


def _set(cfg: RLConfig, key: str, value, origin: str) -> None:
    fields = {f.name for f in dataclasses.fields(cfg)}
    if key not in fields:
        raise SystemExit(f"{origin}: unknown field {key!r}; known: {', '.join(sorted(fields))}")
    default = getattr(cfg, key)
    if isinstance(value, str) and not isinstance(default, str):
        value = yaml.safe_load(value)
    try:
        if isinstance(default, bool):
            if not isinstance(value, bool):
                raise TypeError("expected true or false")
        else:
            value = type(default)(value)
    except (TypeError, ValueError) as exc:
        raise SystemExit(f"{origin}: field {key!r}: bad value {value!r} ({exc})") from exc
    setattr(cfg, key, value)


def build_config(config_path: str | None, sets: list[str], out: str | None) -> RLConfig:
    cfg = RLConfig()
    if config_path:
        try:
            doc = yaml.safe_load(Path(config_path).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise SystemExit(f"--config {config_path}: cannot read ({exc})") from exc
        if not isinstance(doc, dict):
            raise SystemExit(f"--config {config_path}: expected a mapping")
        for key, value in doc.items():
            _set(cfg, key, value, config_path)
    for item in sets:
        if "=" not in item:
            raise SystemExit(f"--set {item!r}: expected key=value")
        key, value = item.split("=", 1)
        _set(cfg, key.strip(), value, f"--set {item}")
    if out:
        cfg.out_dir = out
    try:
        cfg.validate()
    except ValueError as exc:
        raise SystemExit(f"cosfly-train rl: bad config: {exc}") from exc
    return cfg


def build_run(cfg: RLConfig, progress: bool = True):
    """(factory, start conditions, pool) for a config."""
    from cosfly_policy.rl.workers import ToyFactory, VLAFactory, make_pool

    if cfg.env == "toy":
        from cosfly_policy.rl.toy import ToySpec

        factory = ToyFactory(actor_seed=cfg.seed)
        specs = [ToySpec(seed=s, episode_id=f"toy-{s}") for s in range(16)]
    else:
        from cosfly_sim.suites import load_suite

        from cosfly_policy.models.cosfly_vla.configuration import CosFlyVLAConfig

        specs, splits = [], comma_list(cfg.split)
        for name in comma_list(cfg.suite):
            try:
                suite = load_suite(name)
            except FileNotFoundError as exc:
                raise FileNotFoundError(
                    f"suite {name!r} not found ({exc}); generate it with cosfly-suite or "
                    "set suite=PATH to a suite JSON file"
                ) from exc
            specs += [e for e in suite.episodes if not splits or e.suite in splits]
        if cfg.grades():
            specs = [s for s in specs if s.difficulty in cfg.grades()]
        if not specs:
            raise ValueError(
                f"suite {cfg.suite!r} has no episodes in split {cfg.split!r}"
                + (f" of difficulty {cfg.difficulty}" if cfg.grades() else "")
            )
        config = None
        if cfg.init_checkpoint == "random":
            config = (
                CosFlyVLAConfig.tiny() if cfg.model == "tiny" else CosFlyVLAConfig()
            ).to_dict()
        factory = VLAFactory(
            checkpoint=cfg.init_checkpoint, config=config, seed=cfg.seed,
            flow_steps=cfg.flow_steps, render=cfg.render, planned_frames=cfg.planned_frames,
            reward=cfg.reward(), view=cfg.view, anchor=cfg.anchor,
            anchor_overrides=cfg.anchor_overrides,
        )  # fmt: skip
    pool = make_pool(factory, cfg.ray, cfg.workers, cfg.ray_num_cpus, cfg.worker_cpus, progress)
    return factory, specs, pool


def make_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cosfly-train rl",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Fields: " + ", ".join(f.name for f in dataclasses.fields(RLConfig)),
    )
    parser.add_argument("--config", help="YAML file overriding RLConfig fields")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override one field (repeatable)")  # fmt: skip
    parser.add_argument("--out", help="run folder (default: runs/rl)")
    parser.add_argument("--print-config", action="store_true", help="print the config and exit")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = make_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    cfg = build_config(args.config, args.set, args.out)
    if args.print_config:
        print(yaml.safe_dump(dataclasses.asdict(cfg), sort_keys=False))
        return 0
    from cosfly_policy.models.cosfly_vla.checkpoint import CheckpointError
    from cosfly_policy.rl.trainer import EGFPOTrainer

    pool = None
    try:
        factory, specs, pool = build_run(cfg, progress=not args.quiet)
        trainer = EGFPOTrainer(cfg, factory, specs, pool, progress=not args.quiet)
        trainer.train()
        log.info("rl: run folder %s", cfg.out_dir)
    except (CheckpointError, ValueError, FileNotFoundError) as exc:
        print(f"cosfly-train rl: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if pool is not None:
            pool.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
