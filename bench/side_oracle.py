"""What flying beside the walking line is worth, per map family: a diagnostic, not a policy.

  python bench/side_oracle.py --suite unseen-val --episodes 72 --side block --offset 3 [--json F]
  python bench/side_oracle.py --family suburb,smalltown --offset 7 --standoff 24 --elevation 0.75

The trail-pursuit prior (policies/pursuit.py) flies over the target's own trail. This script
translates its flight line ``--offset`` metres sideways, to the side that the *map* says is
the road (beyond the kerb) or the block (sidewalk, yards, facades), and scores it pixel-free
with the in-process runner. It reads the map, so it answers a question about the cities
("from which side of the walking line is the target seen?"), which tells whether a policy
that cannot read the map could learn a side from the training family at all.

``--json`` writes one row per episode (``episode_id``, ``sr``, ``collision``, ``occ_rate``,
...), which ``scripts/family_table.py`` tabulates per family beside the unshifted prior
(``--offset 0``). docs/model-card.md and docs/benchmarks.md have the figures.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--suite", default="unseen-val")
    parser.add_argument("--episodes", type=int, default=72)
    parser.add_argument("--side", choices=["road", "block"], default="block")
    parser.add_argument("--offset", type=float, default=3.0, help="metres beside the trail")
    parser.add_argument("--standoff", type=float, default=None, help="the prior's stand-off (m)")
    parser.add_argument("--elevation", type=float, default=None, help="its view elevation (rad)")
    parser.add_argument("--family", default="", help="only these map families (comma list)")
    parser.add_argument("--json", default="", help="also write the result here")
    args = parser.parse_args()

    from cosfly_policy.policies.pursuit import PursuitConfig, PursuitPolicy, PursuitPrior
    from cosfly_policy.runner import ClosedLoopRunner, evenly_spaced
    from cosfly_sim.suites import load_suite

    runner = ClosedLoopRunner(render=False)

    def on_block(xy: np.ndarray) -> bool:
        blocks = runner.env.world.layout.blocks.values()
        return any(b.x0 <= xy[0] <= b.x1 and b.y0 <= xy[1] <= b.y1 for b in blocks)

    class SideOraclePrior(PursuitPrior):
        side = 0.0  # +1: left of the target's walking direction

        def reset(self) -> None:
            super().reset()
            self.side = 0.0

        def flight_offset(self, window, target_xy, target_vel):
            speed = float(np.hypot(*target_vel))
            if args.offset <= 0.0 or speed < 0.2:
                return np.zeros(2)
            left = np.array([-target_vel[1], target_vel[0]]) / speed
            truth = np.asarray(runner.frames[-1].truth.target_pose[:2], np.float64)
            probe = 1.0 + runner.env.world.layout.walk_offset  # past the kerb
            blocks = on_block(truth + probe * left), on_block(truth - probe * left)
            if blocks[0] != blocks[1]:  # a kerb on exactly one side: the road is there
                self.side = (1.0 if blocks[0] else -1.0) * (1.0 if args.side == "block" else -1.0)
            return self.side * args.offset * left

    policy = PursuitPolicy()
    geometry = PursuitConfig()
    if args.standoff is not None:
        geometry.standoff_m = args.standoff
    if args.elevation is not None:
        geometry.view_elevation = args.elevation
    policy.prior = SideOraclePrior(geometry)
    runs = []
    specs = evenly_spaced(list(load_suite(args.suite).episodes), args.episodes)
    if args.family:
        specs = [s for s in specs if s.map_family in args.family.split(",")]
    try:
        for i, spec in enumerate(specs):
            run = runner.fly(policy, spec)
            runs.append({"episode_id": spec.episode_id, **run.metrics})
            print(f"[{i + 1}/{len(specs)}] {spec.episode_id} {spec.map_family}: "
                  f"SR {bool(run.metrics['sr'])} {run.collided_with}", flush=True)  # fmt: skip
    finally:
        runner.close()
    sr, coll = (sum(bool(r[k]) for r in runs) for k in ("sr", "collision"))
    print(f"SR {sr}/{len(runs)}  collisions {coll}")
    if args.json:
        report = {"suite": args.suite, "side": args.side, "offset_m": args.offset,
                  "standoff_m": geometry.standoff_m, "view_elevation": geometry.view_elevation,
                  "episodes": runs}  # fmt: skip
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
