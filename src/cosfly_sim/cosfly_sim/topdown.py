"""Top-down PNG of a map (and optionally an episode's route and UAV path), with matplotlib.

python -m cosfly_sim.topdown --family downtown --seed 0 --out map.png
python -m cosfly_sim.topdown --suite seen-test --episode seen-test-0003 --out ep.png
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from .world.layout import CityLayout, generate_layout
from .world.scene import prop_boxes

KIND_COLOURS = {
    "tree": "#2f7a32",
    "pole": "#333333",
    "banner": "#d04030",
    "bus_shelter": "#4a90b8",
    "vehicle": "#1c2c4c",
}


def render_topdown(
    layout: CityLayout,
    out: str,
    route: np.ndarray | None = None,
    path: np.ndarray | None = None,
    title: str = "",
    size_in: float = 8.0,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Polygon, Rectangle

    fig, ax = plt.subplots(figsize=(size_in, size_in), dpi=110)
    xmin, xmax, ymin, ymax = layout.bounds
    ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, color="#5b7f4a", zorder=0))
    tallest = max(
        (b[4] for p in layout.props if p.kind == "building" for b in prop_boxes(p)), default=1.0
    )
    for prop in layout.props:
        if prop.kind in ("road", "sidewalk", "ground", "marking"):
            for part in prop.parts:
                cx, cy = prop.position[0] + part.offset[0], prop.position[1] + part.offset[1]
                hx, hy = part.size[:2]
                colour = tuple(part.rgba[:3])
                ax.add_patch(
                    Rectangle(
                        (cx - hx, cy - hy),
                        2 * hx,
                        2 * hy,
                        color=colour,
                        zorder=1 if prop.kind != "marking" else 2,
                        lw=0,
                    )
                )
    c = math.cos
    for prop in layout.props:
        if prop.kind == "building":
            for x0, x1, y0, y1, top in prop_boxes(prop):
                shade = 0.85 - 0.6 * top / tallest
                ax.add_patch(
                    Rectangle(
                        (x0, y0),
                        x1 - x0,
                        y1 - y0,
                        color=(shade, shade, shade * 1.05 if shade < 0.95 else shade),
                        zorder=3,
                        lw=0.3,
                        ec="#222",
                    )
                )
        elif prop.kind == "tree":
            radius = max(part.size[0] for part in prop.parts if part.shape == "sphere")
            ax.add_patch(
                Circle(prop.position[:2], radius, color=KIND_COLOURS["tree"], alpha=0.85, zorder=4)
            )
        elif prop.kind in ("pole",):
            ax.add_patch(Circle(prop.position[:2], 0.5, color=KIND_COLOURS["pole"], zorder=4))
        elif prop.kind in ("vehicle", "bus_shelter", "banner"):
            part = prop.parts[0]
            hx, hy = part.size[0], part.size[1]
            yaw = prop.yaw
            cs, sn = c(yaw), math.sin(yaw)
            corners = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
            pts = corners @ np.array([[cs, sn], [-sn, cs]]) + np.asarray(prop.position[:2])
            ax.add_patch(Polygon(pts, closed=True, color=KIND_COLOURS[prop.kind], zorder=5))
    if route is not None:
        r = np.asarray(route)
        ax.plot(r[:, 0], r[:, 1], "-", color="#ff3b8d", lw=2.2, zorder=6, label="target route")
        ax.plot(r[0, 0], r[0, 1], "o", color="#ff3b8d", ms=7, zorder=7)
    if path is not None:
        p = np.asarray(path)
        ax.plot(p[:, 0], p[:, 1], "-", color="#ffd21f", lw=1.8, zorder=6, label="expert UAV path")
        ax.plot(p[0, 0], p[0, 1], "s", color="#ffd21f", ms=6, zorder=7)
    if route is not None or path is not None:
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, map)")
    ax.set_ylabel("y (m, map)")
    ax.set_title(title or f"{layout.family} seed {layout.seed}")
    fig.tight_layout()
    fig.savefig(out)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--family", default="downtown")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--suite", default="", help="draw an episode of this suite (name or file)")
    parser.add_argument("--episode", default="", help="episode id inside --suite")
    parser.add_argument("--out", required=True, help="PNG path")
    args = parser.parse_args(argv)
    route = path = None
    title = ""
    family, seed = args.family, args.seed
    if args.suite:
        from .suites import load_suite

        suite = load_suite(args.suite)
        ep = suite.get(args.episode) if args.episode else suite.episodes[0]
        family, seed, route, path = ep.map_family, ep.map_seed, np.asarray(ep.route), ep.expert_path
        title = f"{ep.episode_id}: {family} seed {seed}, {ep.difficulty} (occ {ep.occ_rate:.2f})"
    render_topdown(generate_layout(family, seed), args.out, route, path, title)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
