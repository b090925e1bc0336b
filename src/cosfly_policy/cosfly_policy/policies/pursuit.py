"""Trail pursuit: the geometric action prior of CosFly-VLA, and a baseline (id ``pursuit``).

It reads what every learned policy reads (the UAV poses, the previous frames' boxes and
visibility, and the current frame; never ``window.privileged``). Perception is the servo's
(policies/servo.py): each visible box is back-projected through the camera model to the
target's position on the ground, and a constant-velocity track extrapolates it while the
target is hidden.

Control follows the target's own trail. The target walks on sidewalks, so the air above
the positions it has walked through is street, not building: the prior keeps a list of the
target's past positions (breadcrumbs) and flies to the point of that trail one stand-off
behind the target, measured along the trail, but never past a point from which the
straight line of sight to the target would leave the trail corridor (``corridor_m``). At a
corner that pulls the UAV up to the corner, where it sees down the new street, instead of
leaving it behind a building. Yaw points the camera at the target's predicted position.

The prior follows closer and steeper than the paper's 28 m stand-off: 14 m along a line
of sight 40 degrees below the horizon (10 m up, 10.7 m back; the target sits 15 degrees
below the image centre, well inside the 59 degree vertical field of view). A steep, short
line of sight passes over the parked cars, shelters and tree canopies that a long, shallow
one runs into; on 48 train-suite episodes this took the prior from 62% to 88% SR
(docs/model-card.md, "What was tried"), chosen on the train suite only.

On an **open street** the line over the trail looks down the row of kerb trees. Two cues
of the current frame (scene_cues.py) find such streets: asphalt back-projected onto the
ground says on which side of the walking line the road is, and sky above the horizon on
the other side (the block side) says that nothing there rises above the UAV. Where both
hold, the prior flies 7 m over the block side, 24 m from the target at 43 degrees (16.4 m
up, above low houses and street trees), and returns over the trail when the block side's
skyline rises again. Chosen on unseen-val, the development split (docs/model-card.md).
A black frame (pixel-free runs) shows neither cue, so there the prior stays on the trail.

``PursuitPrior`` is stateful (the trail and the track persist across the decisions of an
episode); ``chunk(window)`` answers an (8, 4) map-frame chunk and ``target_estimate()``
the target's estimated position, which the model reads as features (processing.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from cosfly_sim.limits import ACTION_HORIZON, STEP_DT, UAV_LIMITS, wrap_angle
from cosfly_sim.overrides import apply_overrides

from cosfly_policy.interface import Prediction, Window
from cosfly_policy.policies import scene_cues
from cosfly_policy.policies.servo import ServoConfig, ServoPolicy

# Chosen on 48 evenly spaced train-suite episodes (downtown), never on a test suite: SR
# 88% for 12-14 m at 0.62-0.70 rad, 83-88% for 16-18 m, 62% for the paper's 28 m at 25 deg.
PRIOR_STANDOFF_M = 14.0
PRIOR_VIEW_ELEVATION = 0.70


@dataclass
class PursuitConfig:
    standoff_m: float = PRIOR_STANDOFF_M  # slant distance to the target
    corridor_m: float = 2.5  # how far the line of sight may stray from the trail
    trail_spacing_m: float = 0.5  # breadcrumbs closer than this are merged
    trail_length_m: float = 80.0  # older breadcrumbs are forgotten
    max_extrapolation_s: float = 6.0  # dead reckoning stops after this long unseen
    velocity_smoothing: float = 0.8  # weight of the newest velocity (turns must show fast)
    hidden_standoff_m: float = 3.0  # lost: close in on where the target was last seen
    gain: float = 0.8  # fraction of the way to the goal per step (momentum does the rest)
    altitude_gain: float = 0.5
    follow_trail: bool = True  # fly along the trail to the goal instead of cutting corners
    view_elevation: float = PRIOR_VIEW_ELEVATION  # rad, line of sight below the horizon
    # Open streets (scene_cues.py): where the current frame shows the road on one side of
    # the walking line and a low skyline on the other (the block side), fly over the block
    # side, higher and farther back, looking past the kerb trees instead of along them.
    # Chosen on unseen-val (the development split), never on unseen-test.
    open_streets: bool = True
    open_sky_on: float = 0.5  # block-side sky above the horizon (smoothed) that switches it on
    open_sky_off: float = 0.3  # ... and off again
    open_offset_m: float = 7.0  # beside the walking line, over the block side
    open_standoff_m: float = 24.0
    open_view_elevation: float = 0.75  # rad: 16.4 m up, above low houses and street trees
    open_road_side: float = 0.5  # how settled (smoothed, of 1) the road side must be to enter
    road_side_min_pixels: int = 20  # sampled asphalt pixels a road-side reading needs

    def with_overrides(self, items) -> PursuitConfig:
        """A copy with ``FIELD=VALUE`` strings applied (command lines, run configs);
        ValueError names a field that does not exist or a value that does not parse."""
        return apply_overrides(self, items)


class PursuitPrior:
    def __init__(self, config: PursuitConfig | None = None) -> None:
        self.config = config or PursuitConfig()
        self._servo = ServoPolicy(
            ServoConfig(
                max_extrapolation_s=self.config.max_extrapolation_s,
                velocity_smoothing=self.config.velocity_smoothing,
            )
        )
        self.reset()

    def reset(self) -> None:
        self._servo.reset()
        self.trail: list[np.ndarray] = []  # oldest first, (2,) map xy
        self._last_stamp = -math.inf
        self._heading: np.ndarray | None = None  # the target's last walking direction (2,)
        self._road_side = 0.0  # smoothed: +1 the road is left of the walking line, -1 right
        self._block_sky = 0.0  # smoothed sky fraction over the block side
        self.open_street = False

    # -- perception ---------------------------------------------------------------------
    def update(self, window: Window) -> None:
        """Fold one decision's history into the track and the trail."""
        if window.stamp <= self._last_stamp:
            self.reset()  # time went backwards: another episode
        self._last_stamp = window.stamp
        if not self.trail:  # the UAV's own start is free space: the trail's tail
            self.trail.append(np.asarray(window.poses[0][:2], np.float64))
        self._servo.update_track(window)
        track = self._servo.track
        if track is None:
            return
        for _, xyz in self._servo.observe(window):
            self._add(np.asarray(xyz[:2], np.float64))
        self._add(track.xy.copy())
        if self.config.open_streets:
            self._read_scene(window)

    def _read_scene(self, window: Window) -> None:
        """Fold the current frame's road side and block-side skyline into the open-street
        state (scene_cues.py); frames without sky or asphalt leave it as it was."""
        c = self.config
        xy, vel, _ = self.target_estimate(window.stamp)
        if float(np.hypot(*vel)) >= 0.2:
            self._heading = vel / float(np.hypot(*vel))
        if self._heading is None:
            return
        image, pose = window.frames[-1], np.asarray(window.poses[-1], np.float64)
        score, count = scene_cues.road_side(image, pose, xy, self._heading)
        if count >= c.road_side_min_pixels:
            self._road_side = 0.6 * self._road_side + 0.4 * score
        block = self.block_side
        half = block * scene_cues.image_side(pose, self._heading)
        sky = 0.0  # no block side in view (or not known): nothing to read
        if half != 0.0:
            left, right = scene_cues.skyline_openness(image)
            sky = left if half > 0 else right
        self._block_sky = 0.5 * self._block_sky + 0.5 * sky
        if self.open_street:
            self.open_street = block != 0.0 and self._block_sky >= c.open_sky_off
        else:  # entering needs a settled road side: a corner turns it over for a while
            settled = abs(self._road_side) >= c.open_road_side
            self.open_street = settled and self._block_sky >= c.open_sky_on

    @property
    def block_side(self) -> float:
        """+1 the block is left of the walking line, -1 right, 0 not known yet."""
        return -float(np.sign(self._road_side)) if abs(self._road_side) > 0.2 else 0.0

    def _add(self, xy: np.ndarray) -> None:
        c = self.config
        if self.trail and np.linalg.norm(xy - self.trail[-1]) < c.trail_spacing_m:
            return
        self.trail.append(xy)
        # Keep the newest breadcrumbs up to the first that reaches trail_length_m back.
        pts = np.asarray(self.trail)
        back = np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1)[::-1])
        reached = np.flatnonzero(back >= c.trail_length_m)
        if reached.size:
            del self.trail[: len(self.trail) - 2 - int(reached[0])]

    @property
    def seen(self) -> bool:
        return self._servo.track is not None

    def target_estimate(self, stamp: float) -> tuple[np.ndarray, np.ndarray, float] | None:
        """(xy (2,), velocity (2,), seconds since last seen) at ``stamp``, or None."""
        track = self._servo.track
        if track is None:
            return None
        xy = track.predict(stamp, self.config.max_extrapolation_s)
        hidden = max(stamp - track.stamp, 0.0)
        vel = track.vel if hidden <= self.config.max_extrapolation_s else np.zeros(2)
        return xy, vel.copy(), hidden

    # -- control ------------------------------------------------------------------------
    def goal(self, target_xy: np.ndarray, trail: list[np.ndarray], horiz: float) -> np.ndarray:
        """The point on the trail (walked back from ``target_xy``) ``horiz`` metres behind
        it along the trail, or the farthest one from which the chord to the target stays
        within the corridor. Candidates are the quarter points of each trail segment, in
        order; the first that fails ends the walk (vectorised: one decision costs < 1 ms)."""
        pts = np.asarray([target_xy, *reversed(trail)], np.float64)
        if len(pts) < 2:
            return np.asarray(target_xy, np.float64)
        a, b = pts[:-1], pts[1:]
        seg = np.linalg.norm(b - a, axis=1)
        keep = seg >= 1e-6
        a, b, seg = a[keep], b[keep], seg[keep]
        walked = np.concatenate([[0.0], np.cumsum(seg)[:-1]])
        within = walked <= horiz  # later segments start beyond the stand-off
        a, b, seg, walked = a[within], b[within], seg[within], walked[within]
        if len(a) == 0:
            return np.asarray(target_xy, np.float64)
        fracs = np.array([0.25, 0.5, 0.75, 1.0])
        cand = (a[:, None, :] + fracs[None, :, None] * (b - a)[:, None, :]).reshape(-1, 2)
        along = (walked[:, None] + fracs[None, :] * seg[:, None]).reshape(-1)
        ok = (along <= horiz) & (np.linalg.norm(cand - target_xy, axis=1) <= horiz)
        cheap_fail = np.flatnonzero(~ok)
        first = int(cheap_fail[0]) if cheap_fail.size else len(cand)
        inside = self._chords_in_corridor(cand[:first], np.asarray(target_xy, np.float64), pts)
        corridor_fail = np.flatnonzero(~inside)
        if corridor_fail.size:
            first = int(corridor_fail[0])
        return cand[first - 1] if first > 0 else np.asarray(target_xy, np.float64)

    def _chords_in_corridor(self, cand: np.ndarray, target: np.ndarray, poly: np.ndarray):
        """(N,) whether each candidate -> target chord stays within the corridor."""
        s = np.linspace(0.1, 0.9, 5)
        q = cand[:, None, :] + s[None, :, None] * (target - cand)[:, None, :]  # (N, 5, 2)
        qx, qy = q[..., 0:1], q[..., 1:2]  # (N, 5, 1) against (S,) segments
        ax, ay = poly[:-1, 0], poly[:-1, 1]
        abx, aby = poly[1:, 0] - ax, poly[1:, 1] - ay
        denom = np.maximum(abx * abx + aby * aby, 1e-9)
        t = np.clip(((qx - ax) * abx + (qy - ay) * aby) / denom, 0.0, 1.0)  # (N, 5, S)
        dx, dy = ax + t * abx - qx, ay + t * aby - qy
        dist2 = (dx * dx + dy * dy).min(-1)  # (N, 5)
        return (dist2 <= self.config.corridor_m**2).all(1)

    def _along_trail(self, uav: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The farthest trail point between the UAV and the goal that the UAV reaches in a
        straight line inside the corridor (so it turns corners instead of cutting them);
        the goal itself when the UAV is not on the trail or the way is straight."""
        if len(self.trail) < 3:
            return goal
        poly = np.asarray(self.trail, np.float64)
        d_uav = np.linalg.norm(poly - uav, axis=1)
        i_u = int(np.argmin(d_uav))
        if d_uav[i_u] > self.config.corridor_m + 1.0:
            return goal
        i_g = int(np.argmin(np.linalg.norm(poly - goal, axis=1)))
        if i_g <= i_u + 1:
            return goal
        if self._chords_in_corridor(goal[None, :], uav, poly)[0]:
            return goal
        ahead = poly[i_u + 1 : i_g + 1]
        ok = self._chords_in_corridor(ahead, uav, poly)
        bad = np.flatnonzero(~ok)
        last = (int(bad[0]) - 1) if bad.size else len(ahead) - 1
        return ahead[max(last, 0)]

    def chunk(self, window: Window) -> np.ndarray:
        """(H_a, 4) map-frame chunk; zeros before the target was ever seen."""
        c = self.config
        out = np.zeros((ACTION_HORIZON, 4), np.float32)
        est = self.target_estimate(window.stamp)
        if est is None:
            return out
        xy, vel, hidden = est
        uav = np.asarray(window.poses[-1], np.float64).copy()
        track = self._servo.track
        standoff, elevation = c.standoff_m, c.view_elevation
        if self.open_street:
            standoff, elevation = c.open_standoff_m, c.open_view_elevation
        z_goal = track.z + standoff * math.sin(elevation)
        horiz = math.sqrt(max(standoff**2 - (z_goal - track.z) ** 2, 1.0))
        lost = hidden > STEP_DT  # no visible frame in this window
        last_seen = track.xy
        lim = UAV_LIMITS
        beside = self.flight_offset(window, xy, vel)
        for k in range(ACTION_HORIZON):
            t_next = (k + 1) * STEP_DT
            target_next = xy + vel * max(min(t_next, c.max_extrapolation_s - hidden), 0.0)
            if lost:  # fly up the trail towards where it vanished, to see where it went
                goal = self.goal(last_seen, self.trail[:-1], c.hidden_standoff_m)
            else:
                trail = [*self.trail, target_next]
                goal = self.goal(target_next, trail[:-1], horiz)
            if c.follow_trail:  # along the trail (translated by the flight offset)
                goal = self._along_trail(uav[:2] - beside, goal)
            goal = goal + beside
            move = c.gain * (goal - uav[:2])
            n = float(np.hypot(*move))
            if n > lim.max_step_xy:
                move *= lim.max_step_xy / n
            dz = float(
                np.clip(c.altitude_gain * (z_goal - uav[2]), -lim.max_step_z, lim.max_step_z)
            )
            after = uav[:2] + move
            rel = target_next - after
            dyaw = wrap_angle(math.atan2(rel[1], rel[0]) - float(uav[3]))
            dyaw = float(np.clip(dyaw, -lim.max_step_yaw, lim.max_step_yaw))
            out[k] = (move[0], move[1], dz, dyaw)
            uav = uav + out[k]
        return out

    def flight_offset(self, window: Window, target_xy: np.ndarray, target_vel: np.ndarray):
        """(2,) map-frame translation of the flight line from the trail: over the block
        side on an open street, else none. The extension point for placing the UAV beside
        the trail (bench/side_oracle.py places it with the map, to measure what a side is
        worth)."""
        if not self.open_street:  # open only once a heading and a block side were read
            return np.zeros(2)
        left = np.array([-self._heading[1], self._heading[0]])
        return self.block_side * self.config.open_offset_m * left


class PursuitPolicy:
    """Policy id ``pursuit``: the prior on its own (the ablation floor of CosFly-VLA)."""

    name = "pursuit"

    def __init__(self, config: PursuitConfig | None = None) -> None:
        self.prior = PursuitPrior(config)

    def reset(self) -> None:
        self.prior.reset()

    def predict(self, window: Window) -> Prediction:
        window.validate()
        self.prior.update(window)
        if not self.prior.seen:
            return Prediction.hold("pursuit: target never seen")
        box = self.prior._servo.predict_box(
            np.asarray(window.poses[-1], np.float64), self.prior.target_estimate(window.stamp)[0]
        )
        return Prediction(
            box=box, visibility=float(bool(window.visible[-1])), chunk=self.prior.chunk(window)
        )


__all__ = ["PursuitConfig", "PursuitPolicy", "PursuitPrior"]
