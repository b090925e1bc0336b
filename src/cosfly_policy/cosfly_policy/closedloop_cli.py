"""cosfly-closedloop: score a policy on N evenly spaced episodes in-process (no ROS).

The fast loop for iterating on a policy (runner.py): the same TrackingEnv, Policy interface
and metric code as the ROS benchmark, without the graph or the bags. Headline figures still
come from ``scripts/benchmark``; this is for deciding what to try next.

    cosfly-closedloop --policy pursuit --suite seen-test --episodes 20 --no-render
    cosfly-closedloop --policy cosfly-vla --suite unseen-test --episodes 12 --json out.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np


def build_parser() -> argparse.ArgumentParser:
    from cosfly_policy.runner import TEACHERS

    p = argparse.ArgumentParser(
        prog="cosfly-closedloop",
        description="Fly a policy on evenly spaced suite episodes in-process and print SR, "
        "collisions, TCR, ATF, dErr and ADE (the bag evaluator's definitions).",
    )
    p.add_argument("--policy", default="cosfly-vla",
                   help="cosfly-vla | openvla-style | servo | pursuit | expert")  # fmt: skip
    p.add_argument("--checkpoint", default=None, help="checkpoint directory (learned policies)")
    p.add_argument("--suite", default="seen-test", help="shipped suite name or a suite file")
    p.add_argument("--split", default=None, help="only episodes whose suite field is this")
    p.add_argument("--episodes", type=int, default=20, help="evenly spaced episodes (default 20)")
    p.add_argument("--residual-scale", type=float, default=None,
                   help="cosfly-vla with a prior: scale of the learned residual (default: "
                   "the checkpoint's)")  # fmt: skip
    p.add_argument("--residual-axes", default=None, metavar="F,L,U,Y",
                   help="a learned policy over a prior: a factor per residual axis (forward, "
                   "left, up, yaw in the heading frame), e.g. 0,1,0,0 for the sideways "
                   "move alone (default: the checkpoint's, else 1,1,1,1)")  # fmt: skip
    p.add_argument("--flow-steps", type=int, default=None,
                   help="cosfly-vla: Euler steps of the flow expert (default: the "
                   "checkpoint's)")  # fmt: skip
    p.add_argument("--flow-source", default=None, choices=("mean", "noise"),
                   help="cosfly-vla: integrate the flow from x0 = 0 (mean) or from sampled "
                   "noise, seeded per episode (default: the checkpoint's)")  # fmt: skip
    p.add_argument("--confidence-gate", type=float, default=None, metavar="C",
                   help="cosfly-vla: scale each residual axis by m^2 / (m^2 + C v), v the "
                   "spread of --gate-draws chunks drawn from noise (0: off; default: the "
                   "checkpoint's)")  # fmt: skip
    p.add_argument("--gate-draws", type=int, default=None,
                   help="cosfly-vla: chunks drawn for the confidence gate (default: the "
                   "checkpoint's, else 8)")  # fmt: skip
    p.add_argument("--seed", type=int, default=None,
                   help="cosfly-vla: seed of the flow noise, restarted at every episode, so "
                   "--flow-source noise draws another chunk sequence per seed (default: "
                   "the policy's, 0)")  # fmt: skip
    p.add_argument("--history", default="truth", choices=("truth", "predicted"))
    p.add_argument("--no-render", action="store_true",
                   help="skip the camera (only for policies that never read pixels)")  # fmt: skip
    p.add_argument("--view", default="", metavar="WxH",
                   help="render only what the model consumes: frames at WxH (160x90 or "
                   "320x180) and the full-resolution crop (default: the "
                   "camera's 640x360, as the ROS graph)")  # fmt: skip
    p.add_argument("--pursuit", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a PursuitConfig field: of policy pursuit, or of a learned "
                   "policy's action prior over its checkpoint's (repeatable)")  # fmt: skip
    p.add_argument("--shadow", action="store_true",
                   help="open loop: the teacher (--teacher; default the expert) flies, the "
                   "policy answers every decision; report the first waypoint's error "
                   "against the teacher's beside a constant-velocity extrapolation of the "
                   "pose history")  # fmt: skip
    p.add_argument("--teacher", default=None, choices=TEACHERS,
                   help="a DAgger teacher that flies every step instead of the policy "
                   "(expert; correction: the policy's prior chunk corrected with the map's "
                   "ray tests, the labeller's upper bound; scene: the default pursuit prior "
                   "reading the frame); default: the policy flies")  # fmt: skip
    p.add_argument("--teacher-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a CorrectionConfig field of the correction teacher (tuples comma-separated) "
                   "(cosfly_sim/correction.py; repeatable)")  # fmt: skip
    p.add_argument("--json", default=None, help="write the per-episode rows and summary here")
    p.add_argument("--quiet", action="store_true", help="no per-episode lines")
    p.add_argument("--episode-ids", default="", help="comma-separated ids instead of --episodes")
    p.add_argument("--print-ids", action="store_true",
                   help="print the selected episode ids (comma-separated) and exit")  # fmt: skip
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from cosfly_eval.evaluator import EpisodeResult
    from cosfly_eval.report import build_report, write_json
    from cosfly_sim.suites import load_suite

    from cosfly_policy.runner import ClosedLoopRunner, evenly_spaced

    suite = load_suite(args.suite)
    specs = suite.split(args.split) if args.split else suite.episodes
    if args.episode_ids:
        specs = [suite.get(i.strip()) for i in args.episode_ids.split(",") if i.strip()]
    else:
        specs = evenly_spaced(specs, args.episodes)
    if args.print_ids:
        print(",".join(s.episode_id for s in specs))
        return 0
    from cosfly_policy.runner import parse_view

    try:
        view = parse_view(args.view)
    except ValueError as err:
        raise SystemExit(f"--view: {err}") from None
    from cosfly_sim.correction import CorrectionConfig

    try:
        correction = CorrectionConfig().with_overrides(args.teacher_set)
    except ValueError as err:
        raise SystemExit(f"--teacher-set: {err}") from None
    runner = ClosedLoopRunner(
        render=not args.no_render,
        history=args.history,
        privileged=args.policy == "expert",
        view=view,
        correction=correction,
    )
    teach = {} if args.teacher is None else {"teacher": args.teacher, "expert_prob": 1.0,
                                              "rng": np.random.default_rng(0)}  # fmt: skip
    shadow_teacher = args.teacher or "expert"  # who flies a --shadow run
    policy = make(args.policy, args.checkpoint, args.pursuit, args.residual_scale, args.flow_steps,
                  args.flow_source, args.residual_axes, args.confidence_gate,
                  args.gate_draws, args.seed)  # fmt: skip
    runs, shadow = [], []
    t0 = time.monotonic()
    try:
        for i, spec in enumerate(specs):
            if args.shadow:
                run = runner.fly(policy, spec, expert_prob=1.0, label=True, keep=True,
                                 rng=np.random.default_rng(0),
                                 teacher=shadow_teacher)  # fmt: skip
                shadow.extend(first_waypoint_errors(run))
                run.decisions = []
            else:
                run = runner.fly(policy, spec, **teach)
            runs.append(run)
            if not args.quiet:
                m = run.metrics
                print(
                    f"[{i + 1}/{len(specs)}] {spec.episode_id} {spec.difficulty:6s} "
                    f"sr={int(m['sr'])} tcr={m['tcr']:.2f} atf={m['atf']:2d} "
                    f"derr={m['derr']:5.1f} coll={run.collided_with or '-'} "
                    f"({time.monotonic() - t0:.0f} s)",
                    flush=True,
                )
    finally:
        runner.close()
    report = build_report(
        [EpisodeResult.from_dict({**r.row(), "policy": args.policy}) for r in runs]
    )
    summary = {"policy": args.policy, "holds": sum(r.holds for r in runs)}
    if shadow:
        err = np.array(shadow)
        summary["first_de_m"] = {"teacher": shadow_teacher,
                                 "policy": float(err[:, 0].mean()),
                                 "constant_velocity": float(err[:, 1].mean()),
                                 "hold": float(err[:, 2].mean()), "windows": len(err)}  # fmt: skip
    summary["wall_s"] = round(time.monotonic() - t0, 1)
    report["summary"] = summary
    print(headline(report))
    if args.json:
        write_json(report, args.json)
    return 0


def headline(report: dict) -> str:
    """One line per split: SR, collisions, TCR, ATF, dErr (means) and SR per grade."""
    lines = []
    for split, entry in report["aggregate"]["splits"].items():
        a = entry["all"]
        grades = " ".join(f"{g} {entry[g]['sr']:.0%}" for g in ("Easy", "Medium", "Hard")
                          if entry[g]["sr"] is not None)  # fmt: skip
        lines.append(
            f"{split}: {a['valid']} episodes, SR {a['sr']:.0%} [{a['ci']['sr'][0]:.0%}, "
            f"{a['ci']['sr'][1]:.0%}], collisions {a['collision_rate']:.0%}, TCR {a['tcr']:.0%}, "
            f"ATF {a['atf']:.1f}, dErr {a['derr']:.1f} m ({grades})"
        )
    return "\n".join(lines + [json.dumps(report["summary"])])


def first_waypoint_errors(run) -> list[tuple[float, float, float]]:
    """Per decision: |first waypoint - the teacher's| (m, 3-D) for the policy's chunk, for a
    constant-velocity extrapolation of the window's last two poses over one decision
    step, and for holding still."""
    from cosfly_sim.limits import FRAMES_PER_STEP

    out = []
    for d in run.decisions:
        truth = np.asarray(d.expert_chunk[0, :3], np.float64)
        mine = np.asarray(d.prediction.chunk[0, :3], np.float64)
        poses = np.asarray(d.window.poses, np.float64)
        cv = (poses[-1, :3] - poses[-2, :3]) * FRAMES_PER_STEP
        out.append((float(np.linalg.norm(mine - truth)), float(np.linalg.norm(cv - truth)),
                    float(np.linalg.norm(truth))))  # fmt: skip
    return out


def make(
    name: str,
    checkpoint: str | None,
    pursuit=(),
    residual_scale=None,
    flow_steps=None,
    flow_source=None,
    residual_axes=None,
    confidence_gate=None,
    gate_draws=None,
    seed=None,
):
    """The policy to fly; ``pursuit`` overrides fields of the pursuit policy's config, or
    of a learned policy's action prior (over its checkpoint's ``prior_config``)."""
    from cosfly_policy.policies import DEFAULT_CHECKPOINT_DIRS, make_policy
    from cosfly_policy.policies.pursuit import PursuitConfig

    kw = {}
    if name == "cosfly-vla" and residual_scale is not None:
        kw["residual_scale"] = residual_scale
    if residual_axes is not None:
        if name not in DEFAULT_CHECKPOINT_DIRS:
            raise SystemExit(f"--residual-axes: policy {name} has no learned residual")
        try:
            kw["residual_axes"] = [float(v) for v in residual_axes.split(",")]
        except ValueError:
            raise SystemExit(
                f"--residual-axes: expected F,L,U,Y numbers, got {residual_axes!r}"
            ) from None
    if flow_steps is not None:
        if name != "cosfly-vla":
            raise SystemExit(f"--flow-steps: policy {name} has no flow expert")
        kw["flow_steps"] = flow_steps
    for flag, key, value in (("--confidence-gate", "confidence_gate", confidence_gate),
                             ("--gate-draws", "gate_draws", gate_draws),
                             ("--seed", "seed", seed)):  # fmt: skip
        if value is not None:
            if name != "cosfly-vla":
                raise SystemExit(f"{flag}: policy {name} has no flow expert")
            kw[key] = value
    if flow_source is not None:
        if name != "cosfly-vla":
            raise SystemExit(f"--flow-source: policy {name} has no flow expert")
        kw["flow_source"] = flow_source
    try:
        if name == "pursuit" and pursuit:
            return make_policy(name, pursuit_config=PursuitConfig().with_overrides(pursuit))
        if pursuit and name not in DEFAULT_CHECKPOINT_DIRS:
            raise ValueError(f"policy {name} has no pursuit prior to override")
        if pursuit:
            kw["prior_overrides"] = pursuit
        return make_policy(name, checkpoint=checkpoint, **kw)
    except ValueError as err:  # a bad --pursuit field or --flow-steps count, named
        raise SystemExit(f"cosfly-closedloop: {err}") from None


if __name__ == "__main__":
    sys.exit(main())
