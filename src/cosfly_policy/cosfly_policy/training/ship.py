"""``cosfly-train ship``: the chain behind the shipped default checkpoint, one command.

Four steps, each an existing ``cosfly-train`` command with its documented flags, each
writing under one run folder and each resumable on its own (stages resume from their last
checkpoint, DAgger from its last finished round), so rerunning ``ship`` after a stop skips
what is finished and resumes the step that was running:

1. ``sft``: the paper's recipe (``cosfly-train all``: data, CPT, three SFT stages, CoT);
2. ``v6``: two DAgger rounds with the privileged expert over the trail-pursuit prior at v3's
   geometry (28 m), exported served at residual 0 (the weights of ``checkpoints/v6``);
3. ``rounds``: three rounds with the correction teacher on the model view, 5x the decisions;
4. ``fit``: 3,000 more steps on the whole cache, exported served at half its residual and
   one Euler step of the flow expert (its mean answer; model card v12).

With ``--fit-set FIELD=VALUE`` (a ``CorrectionConfig`` override) a ``relabel`` step runs
before the fit (``cosfly-train relabel``: the rounds' decisions labelled again offline by
that teacher) and the fit learns those labels instead (model card v16 tried the switch
teacher, ``expert_switch_steps=2``; it does not ship).

``--round-teacher-set FIELD=VALUE`` gives the correction rounds' own teacher those settings
(``dagger --teacher-overrides``: it flies the mixed-in steps and labels every decision).
``--fit-kind expert`` replaces the fit by ``cosfly-train expert-fit``: the action expert
alone on the last round's frozen backbone, ``--expert-steps`` steps, with the direct path
of ``--direct-pool`` (model card v21), served at half the residual and one flow step.

``--collections N`` (with ``--fit-kind expert``) replaces the rounds and the fit: N
collections that only fly and cache (``dagger --steps-per-round 0``), each on new episodes
and each followed by an expert-fit on everything collected so far, the next collection
flown by that fit (``collection_steps``; model card v22).

``--prior-collection NAMES:EPISODES`` (repeatable, with ``--fit-kind expert``) replaces
them by collections that are all flown by the v6 export's prior alone (the teacher mixed in
at 0.5), a suite set named twice flying its next episodes, and one expert-fit on all of
them (``prior_collection_steps``; model card v25's fit-all: the fixed families twice and
``train-random`` once).

``--export`` copies the result (the ``fit`` step's export) to a checkpoint folder, e.g. the
package's ``checkpoints/default``. Per-step wall times go to ``ship.json`` in the run folder.
"""

from __future__ import annotations

import argparse
import json
import logging
import shlex
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from cosfly_policy.models.cosfly_vla.checkpoint import copy_checkpoint, is_complete

log = logging.getLogger("cosfly-train.ship")

# The prior v3 trained against (the paper's 28 m stand-off on the camera's 25 degree axis,
# no open streets): checkpoints/v6 holds those weights, served over the later 14 m prior.
V3_PRIOR = "standoff_m=28,view_elevation=0.4363323129985824,open_streets=false"
ROUNDS_SUITES = "train,train-mixed"  # the training suites the correction rounds fly
FIT_KINDS = ("full", "expert")  # the last step: 3,000 full DAgger steps, or expert-fit


@dataclass(frozen=True)
class Step:
    name: str
    what: str
    argv: tuple[str, ...]  # cosfly-train's arguments
    output: Path  # the checkpoint folder (or run folder) the step leaves when finished
    marker: Path | None = None  # a file written after the output, where the step has one
    checkpoint: bool = True  # the output is a checkpoint folder (else the marker says done)

    def done(self) -> bool:
        finished = not self.checkpoint or is_complete(self.output)
        return finished and (self.marker is None or self.marker.exists())

    def command(self) -> str:
        return shlex.join(("cosfly-train", *self.argv))


def _argv(template: str, **paths: Path | str | int) -> tuple[str, ...]:
    """A command line written out once, its paths quoted in (they may hold spaces)."""
    return tuple(shlex.split(template.format(**{k: shlex.quote(str(v)) for k, v in paths.items()})))


def ship_steps(
    out: Path,
    data: Path,
    workers: int = 2,
    v6_view: str = "",
    round_steps: int = 800,
    fit_teacher: tuple[str, ...] = (),
    prior: tuple[str, ...] = (),
    suite: str = ROUNDS_SUITES,
    round_teacher: tuple[str, ...] = (),
    fit_kind: str = "full",
    direct_pool: int = 0,
    expert_steps: int = 3000,
    collections: int = 0,
    collection_episodes: int = 192,
    serve_scale: float = 0.5,
    prior_collections: tuple[tuple[str, int], ...] = (),
    fit_seed: int = 0,
) -> list[Step]:
    """The chain under run folder ``out``; each step starts from the previous one's output.

    ``v6_view`` (e.g. ``160x90``) flies the v6 step's rounds on the model view instead of the
    live 640x360 frames, and ``round_steps`` sets the training steps of each of the three
    correction rounds: both shorten the chain and both change every weight after them.
    ``fit_teacher`` (``CorrectionConfig`` overrides) relabels the rounds' cache before the
    fit (the ``relabel`` step); empty: the fit learns the rounds' own labels. ``prior``
    (``PursuitConfig`` overrides) is the student's prior from the correction rounds on, in
    the rounds' flights, their labels and the export (the v6 step keeps v3's). ``suite``:
    the suites the correction rounds fly (comma-separated). ``round_teacher``
    (``CorrectionConfig`` overrides) is the rounds' own teacher. ``fit_kind`` "expert" fits
    the action expert alone (``expert-fit``, ``expert_steps`` steps, direct path
    ``direct_pool``) instead of the 3,000 full steps. ``collections`` > 0 (with fit kind
    "expert") replaces the rounds and the fit by that many collections of
    ``collection_episodes`` each, every one followed by an expert-fit on all decisions so
    far (``collection_steps``). ``serve_scale``: the residual scale the product is served
    at (its metadata), and the one the later collections fly their fit at.
    ``prior_collections`` ((suites, episodes), ...) instead: every collection flown by the
    v6 export's prior, then one expert-fit on all of them (``prior_collection_steps``).
    ``fit_seed``: the expert-fits' seed (batches, flow noise, held-out draw)."""
    if fit_kind not in FIT_KINDS:
        raise ValueError(f"fit kind: one of {FIT_KINDS}, got {fit_kind!r}")
    if (collections or prior_collections) and fit_kind != "expert":
        raise ValueError("collections: the expert fit kind's chain (fit kind 'expert')")
    if collections and prior_collections:
        raise ValueError("collections and prior collections: one kind of chain at a time")
    sft, v6, rounds = out / "sft-v1", out / "v6", out / "dagger-v8"
    relabelled = out / "dagger-v8-relabel"
    view = f" --view {shlex.quote(v6_view)}" if v6_view else ""
    last_round = rounds / "round-2"
    learned = "--label-scale 4 --action-loss-only true"
    if prior:
        learned += " --prior-overrides " + shlex.quote(",".join(prior))
    teacher = (
        " --teacher-overrides " + shlex.quote(";".join(round_teacher)) if round_teacher else ""
    )
    common = [
        Step(
            "sft",
            "the paper's recipe: data, CPT, SFT x3, CoT",
            _argv(
                "all --data {data} --out {train} --export {sft}",
                data=data,
                train=out / "train",
                sft=sft,
            ),
            sft,
        ),
        Step(
            "v6",
            "two DAgger rounds with the privileged expert over v3's 28 m pursuit prior",
            _argv(
                "dagger --init-from {sft} --out {run} --rounds 2 --episodes-per-round 20 "
                "--steps-per-round 600 --prior-overrides " + V3_PRIOR + " --workers {workers} "
                "--export {v6} --serve-residual-scale 0" + view,
                sft=sft,
                run=out / "dagger-v3",
                workers=workers,
                v6=v6,
            ),
            v6,
        ),
    ]
    if prior_collections:
        return common + prior_collection_steps(
            out, v6, learned + teacher, workers, prior_collections, direct_pool, expert_steps,
            serve_scale, fit_seed,
        )  # fmt: skip
    if collections:
        return common + collection_steps(
            out, v6, learned + teacher, suite, workers, collections, collection_episodes,
            direct_pool, expert_steps, serve_scale, fit_seed,
        )  # fmt: skip
    steps = [
        *common,
        Step(
            "rounds",
            "three rounds with the correction teacher on the model view",
            _argv(
                "dagger --init-from {v6} --teacher correction "
                + learned
                + teacher
                + " --suite {suite} "
                "--rounds 3 --episodes-per-round 80 --steps-per-round {steps} "
                "--view 160x90 --workers {workers} --out {run}",
                v6=v6,
                suite=suite,
                steps=round_steps,
                workers=workers,
                run=rounds,
            ),
            last_round / "checkpoint",
            last_round / "done.json",
        ),
    ]
    if fit_teacher:
        sets = " ".join(f"--set {shlex.quote(item)}" for item in fit_teacher)
        steps.append(
            Step(
                "relabel",
                "the rounds' decisions labelled again by " + ", ".join(fit_teacher),
                _argv(
                    "relabel {run} {dst} " + sets + " --workers {workers}",
                    run=rounds,
                    dst=relabelled,
                    workers=workers,
                ),
                relabelled,
                relabelled / "dagger_config.json",  # written last
                checkpoint=False,
            )
        )
    cache = relabelled if fit_teacher else rounds
    if fit_kind == "expert":
        steps.append(
            Step(
                "fit",
                f"the action expert alone on the frozen backbone, {expert_steps} steps, "
                f"direct path {direct_pool}, served at residual {serve_scale:g}, one flow step",
                _argv(
                    "expert-fit --init {init} --cache {cache} --direct-pool {pool} "
                    "--steps {steps} --encoded {encoded} --out {default} "
                    "--serve-residual-scale {scale}" + _seed_flag(fit_seed),
                    scale=serve_scale,
                    init=last_round / "checkpoint",
                    cache=cache,
                    pool=direct_pool,
                    steps=expert_steps,
                    encoded=out / "expert-fit-encoded.pt",
                    default=out / "default",
                ),
                out / "default",
                out / "default" / "expert_fit.json",
            )
        )
        return steps
    steps.append(
        Step(
            "fit",
            f"3,000 steps on the whole cache, served at residual {serve_scale:g}, one flow step",
            _argv(
                "dagger --init-from {init} --cache-from {cache} --out {run} --rounds 1 "
                "--steps-per-round 3000 " + learned + " --export {default} "
                "--serve-residual-scale {scale} --serve-flow-steps 1",
                scale=serve_scale,
                init=last_round / "checkpoint",
                cache=cache,
                run=out / "dagger-v8-fit",
                default=out / "default",
            ),
            out / "default",
        )
    )
    return steps


def _seed_flag(seed: int) -> str:
    """The expert-fit's ``--seed`` flag; none at the default, so older commands stay."""
    return f" --seed {int(seed)}" if seed else ""


def _collect_step(
    run: Path, init: Path, labels: str, suite: str, offset: int, episodes: int, beta: float,
    workers: int, carried: str = "",
) -> Step:  # fmt: skip
    """One fly-and-cache collection (``dagger --steps-per-round 0``): ``episodes`` episodes
    of ``suite``, block ``offset`` of its seeded order, the teacher mixed in at ``beta``."""
    return Step(
        run.name,
        f"fly and cache {episodes} episodes of {suite}, the teacher mixed in at {beta:g}",
        _argv(
            "dagger --init-from {init} --teacher correction " + labels + " --suite {suite} "
            "--rounds 1 --round-offset {offset} --episodes-per-round {episodes} "
            "--steps-per-round 0 --beta0 {beta} --view 160x90 --workers {workers} "
            "--out {run}" + carried,
            init=init,
            suite=suite,
            offset=offset,
            episodes=episodes,
            beta=beta,
            workers=workers,
            run=run,
        ),
        run / "round-0" / "checkpoint",
        run / "round-0" / "done.json",
    )


def _expert_fit_step(
    name: str, init: Path, caches: list[str], fit: Path, encoded: Path, direct_pool: int,
    expert_steps: int, serve_scale: float, seed: int = 0,
) -> Step:  # fmt: skip
    """``expert-fit`` on ``caches``: the action expert alone, the backbone frozen."""
    return Step(
        name,
        f"the action expert alone on {len(caches)} collection(s), {expert_steps} steps, "
        f"direct path {direct_pool}, served at residual {serve_scale:g}, one flow step",
        _argv(
            "expert-fit --init {init} --cache {cache} --direct-pool {pool} "
            "--steps {steps} --encoded {encoded} --out {fit} "
            "--serve-residual-scale {scale}" + _seed_flag(seed),
            scale=serve_scale,
            init=init,
            cache=",".join(caches),
            pool=direct_pool,
            steps=expert_steps,
            encoded=encoded,
            fit=fit,
        ),
        fit,
        fit / "expert_fit.json",
    )


def prior_collection_steps(
    out: Path,
    init: Path,
    labels: str,
    workers: int,
    collections: tuple[tuple[str, int], ...],
    direct_pool: int,
    expert_steps: int,
    serve_scale: float,
    fit_seed: int = 0,
) -> list[Step]:
    """Collections that are all flown by the v6 export's prior alone (``init``, the teacher
    mixed in at 0.5), then one expert-fit on every one of them from collection 0's
    checkpoint (the v6 weights), the backbone frozen; the product is ``out/default``
    (model card v25: fit-all). A suite set named again flies its next block of episodes."""
    steps, caches, seen = [], [], {}
    for k, (suite, episodes) in enumerate(collections):
        offset = seen.get(suite, 0)
        seen[suite] = offset + 1
        run = out / f"collect-{k}"
        steps.append(_collect_step(run, init, labels, suite, offset, episodes, 0.5, workers))
        caches.append(str(run))
    steps.append(
        _expert_fit_step(
            "fit",
            steps[0].output,
            caches,
            out / "default",
            out / "fit-encoded.pt",
            direct_pool,
            expert_steps,
            serve_scale,
            fit_seed,
        )  # fmt: skip
    )
    return steps


def parse_prior_collection(text: str) -> tuple[str, int]:
    """``NAMES:EPISODES`` (e.g. ``train,train-mixed:192``) as (suites, episodes)."""
    suite, sep, count = text.rpartition(":")
    if not sep or not suite or not count.isdigit() or int(count) < 1:
        raise ValueError(f"{text!r}: expected SUITES:EPISODES, e.g. train,train-mixed:192")
    return suite, int(count)


def collection_steps(
    out: Path,
    init: Path,
    labels: str,
    suite: str,
    workers: int,
    collections: int,
    episodes: int,
    direct_pool: int,
    expert_steps: int,
    serve_scale: float,
    fit_seed: int = 0,
) -> list[Step]:
    """The expert chain after v6 (model card v22): collection k flies ``episodes`` new
    episodes of ``suite`` (``dagger --round-offset k --steps-per-round 0``: fly and cache,
    no training) with the teacher mixed in at 0.5 / 2^k, collection 0 over the v6 export's
    prior alone and each later one as fit k-1 is served (its residual kept at
    ``serve_scale``, one flow step); fit k is ``expert-fit`` on every collection so far,
    from fit k-1 (collection 0's checkpoint, the v6 weights, for the first), the backbone
    frozen throughout. The last fit is the product, ``out/default``."""
    steps, caches, fly = [], [], init
    for k in range(collections):
        run = out / f"collect-{k}"
        carried = (
            f" --keep-residual true --direct-pool -1 --fly-flow-steps 1 --fly-residual-scale "
            f"{serve_scale:g}"
            if k
            else ""
        )
        steps.append(
            _collect_step(run, fly, labels, suite, k, episodes, 0.5 / 2**k, workers, carried)
        )
        caches.append(str(run))
        fit = out / "default" if k == collections - 1 else out / f"expert-{k}"
        steps.append(
            _expert_fit_step(
                f"fit-{k}",
                run / "round-0" / "checkpoint" if k == 0 else fly,
                list(caches),
                fit,
                out / f"expert-{k}-encoded.pt",
                direct_pool,
                expert_steps,
                serve_scale,
                fit_seed,
            )  # fmt: skip
        )
        fly = fit
    return steps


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
        start, code = time.monotonic(), 1
        try:
            code = run_step(list(step.argv))
        finally:  # a stopped step's time counts too (KeyboardInterrupt, SystemExit, errors)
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
        epilog="Steps: sft (cosfly-train all), v6, rounds, fit (cosfly-train dagger); with "
        "--fit-set also relabel (cosfly-train relabel) before the fit; with --collections N "
        "sft, v6, then collect-k and fit-k (cosfly-train dagger, expert-fit) for k < N; with "
        "--prior-collection sft, v6, collect-k for each, then one fit. "
        "On 2 free cores, as one command: the defaults 2 h 14 min, --v6-view 160x90 "
        "--round-steps 400 2 h 20 min (docs/training.md).",
    )
    p.add_argument("--out", default="runs/ship", help="run folder (default: %(default)s)")
    p.add_argument(
        "--data", default="data", help="expert-rollout data folder (default: %(default)s)"
    )
    p.add_argument("--workers", type=int, default=2,
                   help="rollout workers of the DAgger steps (default: %(default)s)")  # fmt: skip
    p.add_argument("--v6-view", default="", metavar="WxH",
                   help="fly the v6 step on this model view (e.g. 160x90) instead of the live "
                   "640x360 frames; shorter, different weights (default: live)")  # fmt: skip
    p.add_argument("--round-steps", type=int, default=800,
                   help="training steps of each correction round (default: %(default)s)")  # fmt: skip
    p.add_argument("--fit-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="relabel the rounds' cache with this CorrectionConfig override before "
                   "the fit (a relabel step; repeatable; default: none, the fit learns the "
                   "rounds' own labels)")  # fmt: skip
    p.add_argument("--prior-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="the student's pursuit prior from the correction rounds on (a "
                   "PursuitConfig override, e.g. open_streets=false; repeatable; default: "
                   "the shipped prior)")  # fmt: skip
    p.add_argument("--suite", default=ROUNDS_SUITES, metavar="NAMES",
                   help="the suites the correction rounds fly, comma-separated (shipped names "
                   "or files; default: %(default)s)")  # fmt: skip
    p.add_argument("--round-teacher-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="the correction rounds' own teacher setting (a CorrectionConfig "
                   "override, e.g. 'lateral_m=-9,-6,-3,0,3,6,9'; repeatable; default: none)")  # fmt: skip
    p.add_argument("--fit-kind", choices=FIT_KINDS, default="full",
                   help="the last step: full (3,000 DAgger steps on the whole model) or "
                   "expert (cosfly-train expert-fit on the frozen backbone; default: %(default)s)")  # fmt: skip
    p.add_argument("--direct-pool", type=int, default=0,
                   help="with --fit-kind expert: the action expert's direct path (0 off, or "
                   "the px block it pools the newest frame over; default: %(default)s)")  # fmt: skip
    p.add_argument("--expert-steps", type=int, default=3000,
                   help="with --fit-kind expert: its training steps (default: %(default)s)")  # fmt: skip
    p.add_argument("--collections", type=int, default=0,
                   help="with --fit-kind expert: instead of the three correction rounds and "
                   "the fit, this many collections (fly and cache only), each followed by an "
                   "expert-fit on all of them so far, the next flown by that fit (default: "
                   "%(default)s, off)")  # fmt: skip
    p.add_argument("--collection-episodes", type=int, default=192,
                   help="with --collections: episodes each collection flies, new ones every "
                   "time (default: %(default)s)")  # fmt: skip
    p.add_argument("--prior-collection", action="append", default=[], metavar="SUITES:EPISODES",
                   help="with --fit-kind expert: instead of the rounds and the fit, a "
                   "collection flown by the v6 export's prior alone (repeatable; a suite set "
                   "named again flies its next episodes), then one expert-fit on all of them, "
                   "e.g. train,train-mixed,train-sides:192 (default: none)")  # fmt: skip
    p.add_argument("--serve-residual-scale", type=float, default=0.5,
                   help="the residual scale the product is served at (its metadata; the "
                   "later collections also fly at it; default: %(default)s)")  # fmt: skip
    p.add_argument("--fit-seed", type=int, default=0,
                   help="with --fit-kind expert: the expert-fits' seed (their batches, flow "
                   "noise and held-out draw; default: %(default)s)")  # fmt: skip
    p.add_argument("--export", help="copy the final checkpoint here (e.g. checkpoints/default)")
    p.add_argument("--dry-run", action="store_true", help="print the steps still to run and exit")
    return p


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    for flag, value in (("--workers", args.workers), ("--round-steps", args.round_steps),
                        ("--expert-steps", args.expert_steps),
                        ("--collection-episodes", args.collection_episodes)):  # fmt: skip
        if value < 1:
            parser.error(f"{flag} must be at least 1")
    if not 0 <= args.serve_residual_scale <= 2:
        parser.error("--serve-residual-scale: between 0 and 2")
    if args.collections < 0:
        parser.error("--collections must be 0 (off) or more")
    if args.collections and args.fit_kind != "expert":
        parser.error("--collections belongs to --fit-kind expert")
    if args.collections and args.fit_set:
        parser.error("--fit-set: the collections are labelled by --round-teacher-set")
    if args.collections and args.round_steps != 800:
        parser.error("--round-steps: with --collections there are no correction rounds")
    if not args.collections and args.collection_episodes != 192:
        parser.error("--collection-episodes belongs to --collections")
    try:
        prior_collections = tuple(parse_prior_collection(t) for t in args.prior_collection)
    except ValueError as err:
        parser.error(f"--prior-collection: {err}")
    if prior_collections and (args.fit_kind != "expert" or args.collections):
        parser.error("--prior-collection belongs to --fit-kind expert, without --collections")
    if prior_collections and (args.fit_set or args.round_steps != 800):
        parser.error("--fit-set and --round-steps: a prior-collection chain has no rounds")
    if args.direct_pool < 0:
        parser.error("--direct-pool must be 0 (off) or a px block size")
    if args.fit_kind != "expert" and (args.direct_pool or args.expert_steps != 3000
                                      or args.fit_seed):  # fmt: skip
        parser.error("--direct-pool, --expert-steps and --fit-seed belong to --fit-kind expert")
    if args.fit_seed < 0:
        parser.error("--fit-seed must be 0 or more")
    fit_teacher, prior = tuple(args.fit_set), tuple(args.prior_set)
    round_teacher = tuple(args.round_teacher_set)
    if args.v6_view or fit_teacher or prior or round_teacher or args.suite != ROUNDS_SUITES:
        # refused now, not after the sft step's half hour
        from cosfly_sim.correction import CorrectionConfig
        from cosfly_sim.suites import load_suite

        from cosfly_policy.runner import parse_view
        from cosfly_policy.training.dagger import DaggerConfig

        checks = (
            ("--v6-view", args.v6_view, lambda: parse_view(args.v6_view)),
            ("--fit-set", fit_teacher, lambda: CorrectionConfig().with_overrides(fit_teacher)),
            ("--round-teacher-set", round_teacher,
             lambda: CorrectionConfig().with_overrides(round_teacher)),
            # parsed as the rounds' and the fit's dagger will parse it
            ("--prior-set", prior,
             lambda: DaggerConfig(prior_overrides=",".join(prior)).prior_config()),
            ("--suite", args.suite, lambda: [load_suite(name) for name in args.suite.split(",")]),
        )  # fmt: skip
        for flag, given, check in checks:
            try:
                if given:
                    check()
            except (ValueError, FileNotFoundError) as err:
                parser.error(f"{flag}: {err}")
    if args.collections or prior_collections:
        from cosfly_sim.suites import load_suite

        def episodes_of(suites: str, flag: str) -> int:
            try:
                return sum(len(load_suite(name).episodes) for name in suites.split(","))
            except (ValueError, FileNotFoundError) as err:
                parser.error(f"{flag} {suites}: {err}")

        if args.collections:
            total = episodes_of(args.suite, "--suite")
            if args.collections * args.collection_episodes > total:
                parser.error(f"--collections {args.collections} x --collection-episodes "
                             f"{args.collection_episodes}: more than the {total} episodes of "
                             f"{args.suite}")  # fmt: skip
        for suites in {suites for suites, _ in prior_collections}:
            counts = [n for name, n in prior_collections if name == suites]
            if len(set(counts)) > 1:
                parser.error(f"--prior-collection {suites}: named again with another episode "
                             "count (its blocks would overlap)")  # fmt: skip
            if sum(counts) > (total := episodes_of(suites, "--prior-collection")):
                parser.error(f"--prior-collection {suites}: {sum(counts)} episodes asked, "
                             f"{total} in those suites")  # fmt: skip
    out = Path(args.out)
    steps = ship_steps(
        out,
        Path(args.data),
        args.workers,
        args.v6_view,
        args.round_steps,
        fit_teacher,
        prior,
        args.suite,
        round_teacher,
        args.fit_kind,
        args.direct_pool,
        args.expert_steps,
        args.collections,
        args.collection_episodes,
        args.serve_residual_scale,
        prior_collections,
        args.fit_seed,
    )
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
        copy_checkpoint(steps[-1].output, Path(args.export))
        log.info("exported %s -> %s", steps[-1].output, args.export)
    print(f"final checkpoint: {args.export or steps[-1].output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
