"""``cosfly-train ship``: the chain behind the shipped default checkpoint, one command.

Four steps, each an existing ``cosfly-train`` command with its documented flags, each
writing under one run folder and each resumable on its own (stages resume from their last
checkpoint, DAgger from its last finished round), so rerunning ``ship`` after a stop skips
what is finished and resumes the step that was running:

1. ``sft``: the paper's recipe (``cosfly-train all``: data, CPT, three SFT stages, CoT);
2. ``v6``: DAgger with the privileged expert over the trail-pursuit prior, exported served
   at residual 0 (the prior alone; the shipped ``checkpoints/v6``);
3. ``rounds``: three rounds with the correction teacher on the model view, 5x the decisions;
4. ``fit``: 3,000 more steps on the whole cache, exported served at half its residual.

``--export`` copies the result (the ``fit`` step's export) to a checkpoint folder, e.g. the
package's ``checkpoints/default``. Per-step wall times go to ``ship.json`` in the run folder.
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("cosfly-train.ship")

CHECKPOINT_FILES = ("model.safetensors", "config.json")


@dataclass(frozen=True)
class Step:
    name: str
    what: str
    argv: tuple[str, ...]  # cosfly-train's arguments
    output: Path  # the checkpoint folder the step leaves when it is finished

    def done(self) -> bool:
        return all((self.output / name).exists() for name in CHECKPOINT_FILES)

    def command(self) -> str:
        return " ".join(("cosfly-train", *self.argv))


def ship_steps(out: Path, data: Path, workers: int = 2) -> list[Step]:
    """The chain under run folder ``out``; each step starts from the previous one's output."""
    sft, v6 = out / "sft-v1", out / "v6"
    rounds, fit = out / "dagger-v8", out / "dagger-v8-fit"
    learned = ("--label-scale", "4", "--action-loss-only", "true")
    return [
        Step(
            "sft",
            "the paper's recipe: data, CPT, SFT x3, CoT",
            ("all", "--data", str(data), "--out", str(out / "train"), "--export", str(sft)),
            sft,
        ),  # fmt: skip
        Step(
            "v6",
            "DAgger with the privileged expert over the pursuit prior",
            (
                "dagger",
                "--init-from",
                str(sft),
                "--out",
                str(out / "dagger-v3"),
                "--rounds",
                "3",
                "--episodes-per-round",
                "20",
                "--steps-per-round",
                "600",
                "--workers",
                str(workers),
                "--export",
                str(v6),
                "--serve-residual-scale",
                "0",
            ),
            v6,
        ),  # fmt: skip
        Step(
            "rounds",
            "three rounds with the correction teacher on the model view",
            (
                "dagger",
                "--init-from",
                str(v6),
                "--teacher",
                "correction",
                *learned,
                "--suite",
                "train,train-mixed",
                "--rounds",
                "3",
                "--episodes-per-round",
                "80",
                "--steps-per-round",
                "800",
                "--view",
                "160x90",
                "--workers",
                str(workers),
                "--out",
                str(rounds),
            ),
            rounds / "round-2" / "checkpoint",
        ),  # fmt: skip
        Step(
            "fit",
            "3,000 steps on the whole cache, served at half the residual",
            (
                "dagger",
                "--init-from",
                str(rounds / "round-2" / "checkpoint"),
                "--cache-from",
                str(rounds),
                "--out",
                str(fit),
                "--rounds",
                "1",
                "--steps-per-round",
                "3000",
                *learned,
                "--export",
                str(out / "default"),
                "--serve-residual-scale",
                "0.5",
            ),
            out / "default",
        ),  # fmt: skip
    ]


def run_chain(
    steps: list[Step], run_step: Callable[[list[str]], int], record: Path
) -> tuple[int, dict]:
    """Run the unfinished steps in order; (exit code, per-step record)."""
    timings = json.loads(record.read_text()) if record.exists() else {}
    for i, step in enumerate(steps, 1):
        if step.done():
            log.info("[%d/%d] %s: done (%s)", i, len(steps), step.name, step.output)
            continue
        log.info("[%d/%d] %s: %s\n  %s", i, len(steps), step.name, step.what, step.command())
        start = time.monotonic()
        code = run_step(list(step.argv))
        elapsed = time.monotonic() - start
        entry = timings.setdefault(step.name, {"command": step.command(), "wall_s": 0.0})
        entry["wall_s"] = round(entry["wall_s"] + elapsed, 1)  # summed over resumes
        record.write_text(json.dumps(timings, indent=1))
        if code != 0 or not step.done():
            log.error("%s failed (exit %s); rerun `cosfly-train ship` to resume", step.name, code)
            return code or 1, timings
        log.info("%s: finished in %.1f min", step.name, elapsed / 60)
    return 0, timings


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="cosfly-train ship",
        description=__doc__.split("\n\n")[0]
        + " Resumable: rerun it to continue; finished steps are skipped.",
        epilog="Steps: sft (cosfly-train all), v6, rounds, fit (cosfly-train dagger). "
        "About 2 h 55 min on a quiet 2-core machine (docs/training.md).",
    )
    p.add_argument("--out", default="runs/ship", help="run folder (default: %(default)s)")
    p.add_argument(
        "--data", default="data", help="expert-rollout data folder (default: %(default)s)"
    )
    p.add_argument("--workers", type=int, default=2, help="rollout workers (default: %(default)s)")
    p.add_argument("--export", help="copy the final checkpoint here (e.g. checkpoints/default)")
    p.add_argument("--dry-run", action="store_true", help="print the steps still to run and exit")
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    args = build_parser().parse_args(argv)
    if args.workers < 1:
        print("cosfly-train ship: error: --workers must be at least 1", file=sys.stderr)
        return 2
    out = Path(args.out)
    steps = ship_steps(out, Path(args.data), args.workers)
    if args.dry_run:
        for step in steps:
            print(f"# {step.name}: {'done' if step.done() else step.what}")
            if not step.done():
                print(step.command())
        return 0
    out.mkdir(parents=True, exist_ok=True)
    from cosfly_policy.training.cli import main as train_main

    code, timings = run_chain(steps, train_main, out / "ship.json")
    if code != 0:
        return code
    total = sum(entry["wall_s"] for entry in timings.values())
    log.info("chain finished: %s (%.1f min of steps run by this folder's ship)", steps[-1].output,
             total / 60)  # fmt: skip
    if args.export:
        dest = Path(args.export)
        dest.mkdir(parents=True, exist_ok=True)
        for name in CHECKPOINT_FILES:
            shutil.copy2(steps[-1].output / name, dest / name)
        log.info("exported %s -> %s", steps[-1].output, dest)
    print(f"final checkpoint: {args.export or steps[-1].output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
