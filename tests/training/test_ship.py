"""``cosfly-train ship``: the chain's steps parse with the real CLIs, chain into each other,
resume where they stopped, and export the last step's checkpoint."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from cosfly_policy.models.cosfly_vla.checkpoint import CONFIG_FILE, WEIGHTS_FILE, copy_checkpoint
from cosfly_policy.training.ship import run_chain, ship_steps

DEFAULT = (
    Path(__file__).resolve().parents[2] / "src/cosfly_policy/cosfly_policy/checkpoints/default"
)


def finish(step) -> None:
    """Leave what a finished step leaves: a checkpoint folder (the shipped one's files)."""
    copy_checkpoint(DEFAULT, step.output)
    if step.marker is not None:
        step.marker.write_text("{}")


def test_steps_parse_with_the_real_clis_and_chain_into_each_other(tmp_path):
    from cosfly_policy.training.cli import make_parser
    from cosfly_policy.training.dagger import build_parser
    from cosfly_policy.training.relabel import build_parser as relabel_parser
    from cosfly_sim.correction import CorrectionConfig

    switch = ("expert_switch_steps=2",)
    steps = ship_steps(tmp_path / "ship", tmp_path / "data", workers=2, fit_teacher=switch)
    assert [s.name for s in steps] == ["sft", "v6", "rounds", "relabel", "fit"]
    sft = make_parser().parse_args(list(steps[0].argv))
    assert sft.command == "all" and Path(sft.export) == steps[0].output
    trained = [s for s in steps if s.name != "relabel"]
    parsed = [vars(build_parser().parse_args(list(s.argv[1:]))) for s in trained[1:]]
    for previous, step, args in zip(trained[:-1], trained[1:], parsed, strict=True):
        assert step.argv[0] == "dagger"
        assert Path(args["init_from"]) == previous.output  # each starts where the last ended
    v6, rounds, fit = parsed
    # With a fit teacher the fit learns the rounds' decisions relabelled by it.
    relabel = relabel_parser().parse_args(list(steps[3].argv[1:]))
    assert steps[3].argv[0] == "relabel" and Path(relabel.src) == Path(rounds["out"])
    assert Path(fit["cache_from"]) == Path(relabel.dst) == steps[3].output
    assert CorrectionConfig().with_overrides(relabel.set).expert_switch_steps == 2
    assert relabel.workers == 2
    assert v6["teacher"] == "expert" and v6["serve_residual_scale"] == 0.0
    # checkpoints/v6 holds round 1's weights (its metadata: stage dagger-1): two rounds
    from cosfly_policy.models.cosfly_vla.checkpoint import read_checkpoint_doc

    shipped_v6 = read_checkpoint_doc(DEFAULT.parent / "v6")[1]["metadata"]["stage"]
    assert shipped_v6 == f"dagger-{v6['rounds'] - 1}"
    # ... trained over v3's prior: the paper's stand-off on the camera axis, no open streets
    from cosfly_policy.training.dagger import DaggerConfig
    from cosfly_sim.camera import DEFAULT_CAMERA
    from cosfly_sim.limits import STANDOFF_M

    v3_prior = DaggerConfig(prior_overrides=v6["prior_overrides"]).prior_config()
    assert v3_prior.standoff_m == STANDOFF_M and not v3_prior.open_streets
    assert v3_prior.view_elevation == pytest.approx(DEFAULT_CAMERA.pitch)
    assert rounds["prior_overrides"] == ""  # the rounds fly the shipped prior
    assert rounds["teacher"] == "correction" and rounds["view"] == "160x90"
    assert rounds["rounds"] * rounds["episodes_per_round"] == 240
    assert fit["steps_per_round"] == 3000
    assert fit["serve_residual_scale"] == 0.5 and Path(fit["export"]) == steps[-1].output
    served = read_checkpoint_doc(DEFAULT)[1]["metadata"]  # the chain exports what ships
    assert fit["serve_flow_steps"] == served["flow_steps"] == 1
    assert fit["serve_residual_scale"] == served["residual_scale"]
    assert fit["label_scale"] == rounds["label_scale"] == 4.0


def test_the_shortening_knobs_reach_only_the_steps_they_name(tmp_path):
    from cosfly_policy.training.dagger import build_parser

    def parsed(**knobs):
        steps = ship_steps(tmp_path / "ship", tmp_path / "data", **knobs)
        return [vars(build_parser().parse_args(list(s.argv[1:]))) for s in steps[1:]
                if s.argv[0] == "dagger"]  # fmt: skip

    v6, rounds, fit = parsed()
    assert v6["view"] == "" and rounds["steps_per_round"] == 800  # the v12 chain by default
    short = parsed(v6_view="160x90", round_steps=400)
    assert short[0]["view"] == "160x90" and short[1]["steps_per_round"] == 400
    assert short[1]["view"] == rounds["view"] and short[2] == fit  # the rest unchanged
    assert {k: v for k, v in short[0].items() if k != "view"} == {
        k: v for k, v in v6.items() if k != "view"
    }
    # By default the fit learns the rounds' own labels (the v12-v14 chain).
    own = ship_steps(tmp_path / "ship", tmp_path / "data")
    assert [s.name for s in own] == ["sft", "v6", "rounds", "fit"]
    own_fit = vars(build_parser().parse_args(list(own[-1].argv[1:])))
    assert Path(own_fit["cache_from"]) == Path(rounds["out"])
    assert {k: v for k, v in own_fit.items() if k != "cache_from"} == {
        k: v for k, v in fit.items() if k != "cache_from"
    }


def test_the_student_prior_reaches_the_rounds_and_the_fit_not_the_v6_step(tmp_path):
    from cosfly_policy.training.dagger import DaggerConfig, build_parser

    def parsed(**knobs):
        steps = ship_steps(tmp_path / "ship", tmp_path / "data", **knobs)
        return [vars(build_parser().parse_args(list(s.argv[1:]))) for s in steps[1:]]

    v6, rounds, fit = parsed()
    no_open = parsed(prior=("open_streets=false", "standoff_m=16"))
    assert no_open[0] == v6  # v3's prior, whatever the student flies later
    for default, changed in zip((rounds, fit), no_open[1:], strict=True):
        prior = DaggerConfig(prior_overrides=changed["prior_overrides"]).prior_config()
        assert not prior.open_streets and prior.standoff_m == 16
        assert {k: v for k, v in changed.items() if k != "prior_overrides"} == {
            k: v for k, v in default.items() if k != "prior_overrides"
        }


def test_a_malformed_prior_override_is_refused_before_any_step(tmp_path, capsys):
    from cosfly_policy.training.ship import main

    with pytest.raises(SystemExit) as stop:
        main(["--out", str(tmp_path / "ship"), "--prior-set", "no_such_field=1", "--dry-run"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "--prior-set" in err and "no_such_field" in err
    assert not (tmp_path / "ship").exists()


def test_the_rounds_suites_reach_the_rounds_alone(tmp_path):
    from cosfly_policy.training.dagger import build_parser

    def parsed(**knobs):
        steps = ship_steps(tmp_path / "ship", tmp_path / "data", **knobs)
        return [vars(build_parser().parse_args(list(s.argv[1:]))) for s in steps[1:]]

    v6, rounds, fit = parsed()
    assert rounds["suite"] == "train,train-mixed"
    wider = parsed(suite="train,train-mixed,train-sides")
    assert wider[1]["suite"] == "train,train-mixed,train-sides"
    assert {k: v for k, v in wider[1].items() if k != "suite"} == {
        k: v for k, v in rounds.items() if k != "suite"
    }
    assert (wider[0], wider[2]) == (v6, fit)


def test_the_round_teacher_and_the_expert_fit_reach_the_steps_they_name(tmp_path):
    from cosfly_policy.training.dagger import DaggerConfig, build_parser
    from cosfly_policy.training.expert_fit import build_parser as expert_parser

    wide = ("lateral_m=-9,-6,-3,0,3,6,9", "vertical_m=-2,0,2,4,6,8")
    base = ship_steps(tmp_path / "ship", tmp_path / "data")
    steps = ship_steps(tmp_path / "ship", tmp_path / "data", round_teacher=wide,
                       fit_kind="expert", direct_pool=10, expert_steps=1500)  # fmt: skip
    assert [s.argv for s in steps[:2]] == [s.argv for s in base[:2]]
    rounds = vars(build_parser().parse_args(list(steps[2].argv[1:])))
    teacher = DaggerConfig(teacher="correction", teacher_overrides=rounds["teacher_overrides"])
    assert teacher.teacher_config().lateral_m == (-9, -6, -3, 0, 3, 6, 9)
    assert teacher.teacher_config().vertical_m == (-2, 0, 2, 4, 6, 8)
    fit = steps[-1]
    assert fit.argv[0] == "expert-fit" and fit.output == base[-1].output
    args = expert_parser().parse_args(list(fit.argv[1:]))
    assert Path(args.init) == steps[2].output and Path(args.cache) == Path(rounds["out"])
    assert (args.direct_pool, args.steps, args.serve_residual_scale) == (10, 1500, 0.5)
    assert args.flow_steps == 1 and fit.marker == fit.output / "expert_fit.json"
    with pytest.raises(ValueError, match="fit kind"):
        ship_steps(tmp_path / "ship", tmp_path / "data", fit_kind="partial")
    from cosfly_policy.training.ship import main

    with pytest.raises(SystemExit) as stop:  # a flag the full fit would silently ignore
        main(["--out", str(tmp_path / "ship"), "--direct-pool", "10", "--dry-run"])
    assert stop.value.code == 2


def test_the_collection_chain_flies_new_episodes_each_time_and_fits_on_all_of_them(tmp_path):
    from cosfly_policy.training.dagger import build_parser
    from cosfly_policy.training.expert_fit import build_parser as expert_parser
    from cosfly_policy.training.ship import main

    base = ship_steps(tmp_path / "ship", tmp_path / "data")
    steps = ship_steps(tmp_path / "ship", tmp_path / "data", fit_kind="expert", direct_pool=10,
                       collections=2, collection_episodes=96)  # fmt: skip
    assert [s.name for s in steps] == ["sft", "v6", "collect-0", "fit-0", "collect-1", "fit-1"]
    assert [s.argv for s in steps[:2]] == [s.argv for s in base[:2]]
    collects = [vars(build_parser().parse_args(list(s.argv[1:]))) for s in steps[2::2]]
    fits = [expert_parser().parse_args(list(s.argv[1:])) for s in steps[3::2]]
    assert [c["round_offset"] for c in collects] == [0, 1]  # other episodes each time
    assert all(c["steps_per_round"] == 0 and c["episodes_per_round"] == 96 for c in collects)
    assert [c["beta0"] for c in collects] == [0.5, 0.25]
    assert Path(collects[0]["init_from"]) == steps[1].output  # the v6 export's prior alone
    assert Path(collects[1]["init_from"]) == steps[3].output  # then fit 0 as it is served
    assert collects[1]["keep_residual"] and collects[1]["fly_flow_steps"] == 1
    assert Path(fits[0].init) == steps[2].output and Path(fits[1].init) == steps[3].output
    assert fits[1].cache.split(",") == [c["out"] for c in collects]  # every collection
    assert steps[-1].output == base[-1].output and fits[1].serve_residual_scale == 0.5
    assert fits[0].encoded != fits[1].encoded  # another cache, another encoding
    full = ship_steps(tmp_path / "ship", tmp_path / "data", fit_kind="expert", collections=2,
                      serve_scale=1.0)  # fmt: skip
    flown = vars(build_parser().parse_args(list(full[4].argv[1:])))
    assert flown["fly_residual_scale"] == 1.0  # collection 1 flies fit 0 as it is served
    assert expert_parser().parse_args(list(full[5].argv[1:])).serve_residual_scale == 1.0
    with pytest.raises(ValueError, match="collections"):
        ship_steps(tmp_path / "ship", tmp_path / "data", collections=2)
    for flags in (
        ["--collections", "2"],  # the full fit kind has no collections
        ["--collections", "2", "--fit-kind", "expert", "--fit-set", "in_view=true"],
        ["--collections", "2", "--fit-kind", "expert", "--collection-episodes", "195"],  # > 289
    ):
        with pytest.raises(SystemExit) as stop:
            main(["--out", str(tmp_path / "ship"), *flags, "--dry-run"])
        assert stop.value.code == 2


def test_prior_collections_are_all_flown_by_the_prior_then_one_fit_learns_them_all(tmp_path):
    from cosfly_policy.training.dagger import build_parser
    from cosfly_policy.training.expert_fit import build_parser as expert_parser
    from cosfly_policy.training.ship import main

    fixed = "train,train-mixed,train-sides"
    wanted = ((fixed, 192), ("train-random", 144), (fixed, 192))
    steps = ship_steps(tmp_path / "ship", tmp_path / "data", fit_kind="expert", direct_pool=10,
                       expert_steps=4000, serve_scale=1.0, prior_collections=wanted)  # fmt: skip
    assert [s.name for s in steps] == ["sft", "v6", "collect-0", "collect-1", "collect-2", "fit"]
    collects = [vars(build_parser().parse_args(list(s.argv[1:]))) for s in steps[2:5]]
    assert all(Path(c["init_from"]) == steps[1].output for c in collects)  # the prior alone
    assert all(c["beta0"] == 0.5 and not c["keep_residual"] for c in collects)
    assert [(c["suite"], c["episodes_per_round"]) for c in collects] == list(wanted)
    assert [c["round_offset"] for c in collects] == [0, 0, 1]  # the fixed set's next block
    fit = expert_parser().parse_args(list(steps[-1].argv[1:]))
    assert fit.cache.split(",") == [c["out"] for c in collects] and fit.steps == 4000
    assert Path(fit.init) == steps[2].output and fit.serve_residual_scale == 1.0
    assert steps[-1].output == tmp_path / "ship" / "default"
    assert fit.seed == 0  # the expert-fit's default; --fit-seed reaches the fit alone
    seeded = ship_steps(tmp_path / "ship", tmp_path / "data", fit_kind="expert",
                        direct_pool=10, expert_steps=4000, serve_scale=1.0,
                        prior_collections=wanted, fit_seed=1)  # fmt: skip
    assert expert_parser().parse_args(list(seeded[-1].argv[1:])).seed == 1
    assert [s.argv for s in seeded[:-1]] == [s.argv for s in steps[:-1]]
    with pytest.raises(ValueError, match="one kind"):
        ship_steps(tmp_path / "s", tmp_path / "d", fit_kind="expert", collections=2,
                   prior_collections=wanted)  # fmt: skip
    for flags in (
        ["--prior-collection", "train:16"],  # the full fit kind has no collections
        ["--fit-kind", "expert", "--prior-collection", "train"],  # no episode count
        ["--fit-kind", "expert", "--prior-collection", "no-such-suite:16"],
        ["--fit-kind", "expert", "--prior-collection", "train:100", "--prior-collection",
         "train:96"],  # another count: the blocks would overlap
        ["--fit-kind", "expert", "--prior-collection", "train-random:100",
         "--prior-collection", "train-random:100"],  # 200 of its 144 episodes
        ["--fit-seed", "1"],  # the full fit kind has no expert-fit to seed
        ["--fit-kind", "expert", "--fit-seed", "-1"],
    ):  # fmt: skip
        with pytest.raises(SystemExit) as stop:
            main(["--out", str(tmp_path / "ship"), *flags, "--dry-run"])
        assert stop.value.code == 2, flags


def test_an_unknown_rounds_suite_is_refused_before_any_step(tmp_path, capsys):
    from cosfly_policy.training.ship import main

    with pytest.raises(SystemExit) as stop:
        main(["--out", str(tmp_path / "ship"), "--suite", "train,no-such-suite", "--dry-run"])
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert "--suite" in err and "no-such-suite" in err
    assert not (tmp_path / "ship").exists()


def test_a_rerun_skips_finished_steps_and_resumes_the_first_unfinished(tmp_path):
    steps = ship_steps(tmp_path / "ship", tmp_path / "data", fit_teacher=("w_offset=0.01",))
    finish(steps[0])
    finish(steps[1])
    ran = []

    def fails_then_works(argv):
        ran.append(argv)
        if len(ran) == 1:
            return 3  # a step stops (killed, out of disk): the chain stops with its code
        finish(next(s for s in steps if list(s.argv) == argv))
        return 0

    record = tmp_path / "ship" / "ship.json"
    code, _ = run_chain(steps, fails_then_works, record)
    assert code == 3 and ran == [list(steps[2].argv)]
    assert not steps[3].done()
    code, timings = run_chain(steps, fails_then_works, record)
    assert code == 0 and ran[1:] == [list(s.argv) for s in steps[2:]]
    assert set(timings) == {"rounds", "relabel", "fit"}  # the finished steps did not run again
    assert json.loads(record.read_text()) == timings


def test_a_step_that_exits_0_without_its_checkpoint_is_a_failure(tmp_path):
    steps = ship_steps(tmp_path / "ship", tmp_path / "data")
    code, _ = run_chain(steps[:1], lambda argv: 0, tmp_path / "ship.json")
    assert code == 1


def test_the_command_exports_the_finished_chain_and_dry_run_lists_what_is_left(tmp_path):
    out = tmp_path / "ship"
    steps = ship_steps(out, Path("data"))
    for step in steps[:2]:
        finish(step)
    cli = [sys.executable, "-m", "cosfly_policy.training.cli", "ship", "--out", str(out)]
    relabelled = [line for line in subprocess.run(
        [*cli, "--fit-set", "w_offset=0.01", "--dry-run"], capture_output=True, text=True,
        check=True).stdout.splitlines() if line.startswith("cosfly-train")]  # fmt: skip
    assert relabelled[1].startswith("cosfly-train relabel") and "w_offset=0.01" in relabelled[1]
    listing = subprocess.run([*cli, "--dry-run"], capture_output=True, text=True, check=True)
    commands = [line for line in listing.stdout.splitlines() if line.startswith("cosfly-train")]
    assert commands == [s.command() for s in steps[2:]]
    for step in steps[2:]:
        finish(step)
    dest = tmp_path / "exported"
    done = subprocess.run([*cli, "--export", str(dest)], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    for name in (WEIGHTS_FILE, CONFIG_FILE):
        assert (dest / name).read_bytes() == (DEFAULT / name).read_bytes()
    for flag, value in (("--workers", "0"), ("--round-steps", "0"), ("--v6-view", "100x50"),
                        ("--fit-set", "horizon=8")):  # fmt: skip
        bad = subprocess.run([*cli, flag, value], capture_output=True, text=True)
        assert bad.returncode == 2 and flag in bad.stderr, bad.stderr


def test_help_names_the_steps():
    shown = subprocess.run(
        [sys.executable, "-m", "cosfly_policy.training.cli", "ship", "--help"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert all(name in shown for name in ("sft", "v6", "rounds", "relabel", "fit", "--export"))
