"""Per-episode figures (matplotlib, Agg): a top-down trajectory overlay and a visibility
timeline. Inputs are assembled episodes (``episodes.Episode``) and their results."""

from __future__ import annotations

import functools
import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from cosfly_sim.limits import FRAME_DT, STANDOFF_M, VISIBLE_DISTANCE_M  # noqa: E402

from cosfly_eval.episodes import Episode  # noqa: E402
from cosfly_eval.evaluator import EpisodeResult  # noqa: E402
from cosfly_eval.metrics import occluded  # noqa: E402

log = logging.getLogger("cosfly_eval.plots")

DRIFT_M = 10.0
"""A frame whose UAV position is further than this from the expert's is drawn as drift."""


PROP_STYLE = {  # kind -> (face colour, z-order); buildings darkest, small props lighter
    "building": ("0.45", 1.2),
    "tree": ("#7fb77e", 1.1),
    "vehicle": ("#8fa3bf", 1.1),
    "bus_shelter": ("#b59b6d", 1.1),
    "banner": ("#d49a9a", 1.1),
    "pole": ("0.3", 1.1),
}


@functools.lru_cache(maxsize=8)
def _layout(family: str, seed: int):
    """The map layout (deterministic from family and seed), kept for the next plots."""
    from cosfly_sim.world.layout import generate_layout

    return generate_layout(family, seed)


def _draw_map(ax, episode: Episode, view: tuple[float, float, float, float]) -> bool:
    """Draw the footprints of the episode's map (regenerated from family and seed) under
    the trajectories. False (plain axis) if the map cannot be regenerated."""
    last = episode.last
    if not last.map_family:
        return False
    try:
        from cosfly_sim.world.scene import prop_boxes

        layout = _layout(last.map_family, last.map_seed)
    except Exception as err:  # unknown family / seed, or no sim installed
        log.warning("no map under the plot of %s: %s", episode.episode_id, err)
        return False
    from matplotlib.patches import Rectangle

    x0, x1, y0, y1 = view
    for block in layout.blocks.values():
        ax.add_patch(
            Rectangle(
                (block.x0, block.y0),
                block.x1 - block.x0,
                block.y1 - block.y0,
                color="0.9",
                zorder=0.5,
                lw=0,
            )
        )
    for prop in layout.props:
        style = PROP_STYLE.get(prop.kind)
        if style is None or not (
            x0 - 30 < prop.position[0] < x1 + 30 and y0 - 30 < prop.position[1] < y1 + 30
        ):
            continue
        for bx0, bx1, by0, by1, _top in prop_boxes(prop):
            ax.add_patch(
                Rectangle((bx0, by0), bx1 - bx0, by1 - by0, color=style[0], zorder=style[1], lw=0)
            )
    return True


def drift_frames(episode: Episode, drift_m: float = DRIFT_M) -> tuple[np.ndarray, np.ndarray]:
    """(n,) UAV-expert distance per executed frame and (n,) bool: drifted beyond drift_m."""
    n = episode.uav.shape[0]
    gap = np.linalg.norm(episode.uav[:, :3] - episode.expert[:n, :3], axis=1)
    return gap, gap > drift_m


def _title(r: EpisodeResult) -> str:
    head = (
        f"{r.episode_id} ({r.suite}, {r.difficulty or 'ungraded'}, {r.policy or 'unknown policy'})"
    )
    if not r.valid:
        return f"{head}\ninvalid: {r.reason}"
    return (
        f"{head}\nSR {'yes' if r.sr else 'no'}  TCR {r.tcr:.2f}  ATF {r.atf}  "
        f"ADE {r.ade:.1f} m  dErr {r.derr:.1f} m"
    )


def trajectory_plot(
    episode: Episode, result: EpisodeResult, path: Path | str, drift_m: float = DRIFT_M
) -> Path:
    """Top-down view (map x/y, m) over the map: UAV path, expert path, target path, the
    collision point, the frames where the UAV drifted more than ``drift_m`` from the expert,
    and the lines of sight at invisible frames."""
    if episode.uav is None:
        raise ValueError(f"{episode.episode_id}: no trajectories to plot ({episode.reason})")
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    uav, target = episode.uav, episode.target
    n = uav.shape[0]
    expert = episode.expert[: max(n, 1)]
    pts = np.concatenate([uav[:, :2], target[:, :2], expert[:, :2]])
    margin = 15.0
    view = (
        pts[:, 0].min() - margin,
        pts[:, 0].max() + margin,
        pts[:, 1].min() - margin,
        pts[:, 1].max() + margin,
    )
    on_map = _draw_map(ax, episode, view)
    ax.plot(expert[:, 0], expert[:, 1], "--", color="tab:green", lw=1.6, label="expert path")
    ax.plot(uav[:, 0], uav[:, 1], "-", color="tab:blue", lw=1.8, label="UAV")
    ax.plot(target[:, 0], target[:, 1], "-", color="tab:red", lw=1.4, alpha=0.8, label="target")
    ax.plot(*uav[0, :2], "o", color="tab:blue", ms=7, label="start")
    ax.plot(*target[0, :2], "o", color="tab:red", ms=6)
    gap, drift = drift_frames(episode, drift_m)
    if drift.any():
        ax.scatter(
            uav[drift, 0],
            uav[drift, 1],
            s=14,
            color="tab:orange",
            zorder=4,
            label=f"drift > {drift_m:g} m",
        )
        worst = int(np.argmax(gap))
        ax.annotate(
            f"{gap[worst]:.0f} m",
            uav[worst, :2],
            textcoords="offset points",
            xytext=(6, 6),
            color="tab:orange",
        )
    if result.collision:
        ax.plot(*uav[-1, :2], "X", color="black", ms=13, mec="white", zorder=5, label="collision")
    # Lines of sight at the invisible frames show where the target was lost.
    invisible = ~episode.series.visible
    for f in np.flatnonzero(invisible)[::2]:
        ax.plot(
            [uav[f, 0], target[f, 0]], [uav[f, 1], target[f, 1]], color="0.5", lw=0.4, alpha=0.5
        )
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m, map)")
    ax.set_ylabel("y (m, map)")
    ax.set_title(_title(result), fontsize=9)
    ax.legend(loc="best", fontsize=8, framealpha=0.85)
    if not on_map:
        ax.grid(True, alpha=0.3)
    return _save(fig, path)


def visibility_timeline(episode: Episode, result: EpisodeResult, path: Path | str) -> Path:
    """Per frame: visible / occluded / out-of-view band, vis_frac, and the distance against
    the 28 m stand-off and the (2, 50) m gate; decision-step boundaries as ticks."""
    s = episode.series
    if s is None:
        raise ValueError(f"{episode.episode_id}: nothing to plot ({episode.reason})")
    t = np.arange(s.frames) * FRAME_DT
    big_t = s.planned_frames * FRAME_DT
    occ = occluded(s.vis_frac, s.distance)
    fig, axes = plt.subplots(
        3, 1, figsize=(9, 5.2), dpi=110, sharex=True, gridspec_kw={"height_ratios": [1, 2, 2]}
    )
    band = axes[0]
    colours = np.where(s.visible, 0, np.where(occ, 1, 2))
    palette = ["tab:green", "tab:red", "tab:orange"]
    names = ["visible", "occluded", "not visible, unoccluded (out of view)"]
    for code in range(3):
        sel = colours == code
        if sel.any():
            band.bar(
                t[sel], 1.0, width=FRAME_DT, align="edge", color=palette[code], label=names[code]
            )
    if s.frames < s.planned_frames:
        band.axvspan(s.frames * FRAME_DT, big_t, color="0.85", label="not executed")
    band.set_yticks([])
    band.set_xlim(0, big_t)
    band.legend(loc="lower left", bbox_to_anchor=(0.0, 1.0), ncol=4, fontsize=7, frameon=False)
    axes[1].step(t, s.vis_frac, where="post", color="tab:blue")
    axes[1].axhline(0.6, color="0.4", ls=":", lw=1)
    axes[1].set_ylim(-0.05, 1.05)
    axes[1].set_ylabel("vis_frac")
    axes[2].plot(t, s.distance, color="tab:purple")
    axes[2].axhline(STANDOFF_M, color="tab:green", ls="--", lw=1, label=f"d* = {STANDOFF_M:g} m")
    for gate in VISIBLE_DISTANCE_M:
        axes[2].axhline(gate, color="0.5", ls=":", lw=1)
    axes[2].set_ylabel("distance (m)")
    axes[2].set_xlabel("sim time (s); ticks: decision steps")
    axes[2].legend(loc="upper right", fontsize=7)
    for ax in axes:
        for step_end in np.arange(5 * FRAME_DT, big_t, 5 * FRAME_DT):
            ax.axvline(step_end, color="0.9", lw=0.5, zorder=0)
    if result.collision:
        for ax in axes:
            ax.axvline(t[-1], color="black", lw=1.5)
        axes[2].annotate(
            "collision", (t[-1], STANDOFF_M), textcoords="offset points", xytext=(4, 4), fontsize=8
        )
    fig.suptitle(_title(result), fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: Path | str) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
