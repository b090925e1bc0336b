"""Classical visual-servo pursuit baseline (policy id ``servo``).

It reads only what a Window carries for every learned policy: the UAV poses and the
boxes / visibility flags of the previous frames (the paper's ground-truth-history
protocol, or the tracker's own predictions with ``history_source=predicted``). It does not
look at pixels and never reads ``window.privileged``.

Per visible history frame the box gives the target's position in the map: the ray through
the box centre (the sim camera's model: 90 deg HFOV, fixed downward pitch, at the UAV
position, looking along its yaw) times a slant range that fuses, by inverse variance, two
estimates: from the box height (a pedestrian of height H at depression theta and slant
range d is about f_y H cos(theta) / d pixels tall, a quadratic in d^2, ``slant_range``)
and from the ray's depression meeting the height of the target centre over flat ground.
Boxes of invisible frames are ignored (a camera would not see an occluded target).
A least-squares line through those positions gives the target's velocity; the track (last
position, velocity, time) persists across decisions, so while the target is hidden its
position is extrapolated at constant velocity from the last seen motion.

Control: discrete PID over decision steps on the range error (slant distance - d* = 28 m,
from the box size) and on the bearing error (from the box centre), the bearing driving yaw
and a lateral correction, plus the target's predicted displacement as feed-forward. The
controller is rolled out over the 8 steps against the extrapolated target, giving an
(8, 4) chunk of world-frame deltas; only the PID state of the first step is kept
(H_c = 1). Altitude is held.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from cosfly_sim.camera import DEFAULT_CAMERA, camera_axes
from cosfly_sim.limits import (
    ACTION_HORIZON,
    BOX_GRID,
    FRAME_DT,
    HISTORY_FRAMES,
    IMAGE_HEIGHT,
    IMAGE_WIDTH,
    STANDOFF_M,
    STEP_DT,
    UAV_LIMITS,
    wrap_angle,
)

from cosfly_policy.interface import Prediction, Window


@dataclass
class ServoConfig:
    hfov_deg: float = math.degrees(DEFAULT_CAMERA.hfov)  # the sim camera: 90 deg
    camera_pitch_deg: float = math.degrees(DEFAULT_CAMERA.pitch)  # downward tilt
    target_height_m: float = 1.75  # assumed pedestrian height, standing on the z = 0 ground
    target_aspect: float = 0.4  # box width / height used when predicting a box
    standoff_m: float = STANDOFF_M  # slant distance to keep
    # PID on the range error (m -> m of motion along the line of sight per step)
    kp_range: float = 0.5
    ki_range: float = 0.02
    kd_range: float = 0.1
    # PID on the bearing error (rad -> rad of yaw per step)
    kp_yaw: float = 0.8
    ki_yaw: float = 0.0
    kd_yaw: float = 0.05
    k_lateral: float = 0.2  # lateral offset (m) -> sideways motion (m) per step
    integral_limit: float = 10.0  # anti-windup, in error units x steps
    max_target_speed: float = 3.0  # m/s; estimates above this are range noise
    velocity_smoothing: float = 0.5  # weight of the new velocity estimate vs the track's
    max_extrapolation_s: float = 20.0  # dead reckoning stops moving the target after this
    min_box_px: float = 1.0  # smaller boxes give no usable range
    pixel_noise: float = 1.0  # px, the box-edge uncertainty that weights the two ranges

    @property
    def fx(self) -> float:
        return (IMAGE_WIDTH / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def fy(self) -> float:
        return self.fx  # square pixels

    @property
    def pitch(self) -> float:
        return math.radians(self.camera_pitch_deg)


@dataclass
class TargetTrack:
    """Last estimated target state: xy (2,) map position at ``stamp`` (the last frame it
    was seen), vel (2,) m/s, z the assumed height of its centre."""

    xy: np.ndarray
    vel: np.ndarray
    stamp: float
    z: float

    def predict(self, stamp: float, horizon_s: float) -> np.ndarray:
        dt = float(np.clip(stamp - self.stamp, 0.0, horizon_s))
        return self.xy + self.vel * dt


@dataclass
class _Pid:
    kp: float
    ki: float
    kd: float
    limit: float
    integral: float = 0.0
    prev_error: float | None = None

    def __call__(self, error: float) -> float:
        self.integral = float(np.clip(self.integral + error, -self.limit, self.limit))
        derivative = 0.0 if self.prev_error is None else error - self.prev_error
        self.prev_error = error
        return self.kp * error + self.ki * self.integral + self.kd * derivative


def slant_range(box_height_px: float, dz: float, fy: float, target_height: float) -> float:
    """Camera-target distance (m) from the box height (px) and the height difference dz (m).

    h = fy * H * cos(theta) / d with cos(theta) = sqrt(d^2 - dz^2) / d gives
    s^2 - c^2 s + c^2 dz^2 = 0 for s = d^2 and c = fy * H / h; the far root is the
    physical one (it tends to c^2 as dz -> 0). A box too tall for the altitude (negative
    discriminant: the target is close below) takes the double root."""
    c = fy * target_height / box_height_px
    disc = c**4 - 4.0 * c**2 * dz**2
    s = 0.5 * (c**2 + math.sqrt(disc)) if disc > 0.0 else 0.5 * c**2
    return math.sqrt(max(s, dz**2 + 1e-6))


class ServoPolicy:
    """PID visual-servo pursuit with constant-velocity extrapolation under occlusion."""

    name = "servo"

    def __init__(self, config: ServoConfig | None = None):
        self.config = config or ServoConfig()
        self.reset()

    def reset(self) -> None:
        c = self.config
        self.track: TargetTrack | None = None
        self._pid_range = _Pid(c.kp_range, c.ki_range, c.kd_range, c.integral_limit)
        self._pid_yaw = _Pid(c.kp_yaw, c.ki_yaw, c.kd_yaw, c.integral_limit)
        self._last_step: int | None = None
        self._last_stamp = -math.inf

    # -- perception from the box history -------------------------------------------------

    def _ray(self, pose: np.ndarray, u: float, v: float) -> np.ndarray:
        """Unit map-frame direction of pixel (u, v) from the camera at ``pose``."""
        c = self.config
        forward, right, up = camera_axes(float(pose[3]), c.pitch)
        ray = (
            forward + (u - IMAGE_WIDTH / 2.0) / c.fx * right - (v - IMAGE_HEIGHT / 2.0) / c.fy * up
        )
        return ray / np.linalg.norm(ray)

    def _range(self, ray: np.ndarray, dz: float, h_px: float) -> float:
        """Slant range to the target centre, fusing two estimates by inverse variance:
        from the box height (``slant_range``) and from the ray's depression meeting the
        plane of the target centre (flat ground). One pixel of box error costs the first
        d / h_px metres and the second dz cos(delta) / (fy sin^2(delta))."""
        c = self.config
        d_size = slant_range(h_px, dz, c.fy, c.target_height_m)
        var_size = (c.pixel_noise * d_size / h_px) ** 2
        sin_dep = -float(ray[2])
        if dz <= 0.5 or sin_dep < math.sin(math.radians(2.0)):
            return d_size  # level or upward view: the ground gives no range
        d_ground = dz / sin_dep
        cos_dep = math.sqrt(max(1.0 - sin_dep * sin_dep, 0.0))
        var_ground = (c.pixel_noise * dz * cos_dep / (c.fy * sin_dep * sin_dep)) ** 2
        w = var_ground / (var_size + var_ground)
        return w * d_size + (1.0 - w) * d_ground

    def observe(self, window: Window) -> list[tuple[float, np.ndarray]]:
        """(stamp, target centre xyz) per usable visible history frame."""
        c = self.config
        sx, sy = IMAGE_WIDTH / BOX_GRID, IMAGE_HEIGHT / BOX_GRID
        seen = []
        for i in range(len(window.boxes)):
            if not bool(window.visible[i]):
                continue  # an occluded target's box is not something a camera would see
            if (
                i > 0
                and window.visible[i - 1]
                and np.array_equal(window.boxes[i], window.boxes[i - 1])
            ):
                continue  # a repeat (predicted history tiles the last box): one measurement
            x1, y1, x2, y2 = (float(v) for v in window.boxes[i])
            h_px = (y2 - y1) * sy
            touches_edge = y1 <= 0.5 or y2 >= BOX_GRID - 0.5  # clipped: height is wrong
            if h_px < c.min_box_px or x2 <= x1 or touches_edge:
                continue
            pose = window.poses[i].astype(np.float64)
            ray = self._ray(pose, 0.5 * (x1 + x2) * sx, 0.5 * (y1 + y2) * sy)
            dz = float(pose[2]) - 0.5 * c.target_height_m
            d = self._range(ray, dz, h_px)
            stamp = window.stamp - (HISTORY_FRAMES - 1 - i) * FRAME_DT
            seen.append((stamp, pose[:3] + d * ray))
        return seen

    def update_track(self, window: Window) -> None:
        c = self.config
        seen = self.observe(window)
        if not seen:
            return  # keep extrapolating the previous track
        stamps = np.array([s for s, _ in seen])
        xys = np.stack([p[:2] for _, p in seen])
        if len(seen) >= 2 and stamps[-1] - stamps[0] > 0.9 * FRAME_DT:
            t = stamps - stamps.mean()
            vel = (t[:, None] * (xys - xys.mean(0))).sum(0) / (t**2).sum()
            xy = xys.mean(0) + vel * (stamps[-1] - stamps.mean())  # fitted position, last seen
        elif self.track is not None and stamps[-1] > self.track.stamp:
            xy = xys[-1]
            vel = (xy - self.track.xy) / (stamps[-1] - self.track.stamp)
        else:
            xy, vel = xys[-1], np.zeros(2)
        if self.track is not None:
            a = c.velocity_smoothing
            vel = a * vel + (1.0 - a) * self.track.vel
        speed = float(np.hypot(*vel))
        if speed > c.max_target_speed:
            vel = vel * (c.max_target_speed / speed)
        self.track = TargetTrack(xy=xy, vel=vel, stamp=float(stamps[-1]), z=0.5 * c.target_height_m)

    # -- the box we expect in the current frame ------------------------------------------

    def predict_box(self, pose: np.ndarray, target_xy: np.ndarray) -> np.ndarray:
        """The box (0-1000 grid) of an upright target of the assumed size at target_xy,
        seen from ``pose``; zeros if its centre is not in front of the camera's view."""
        c = self.config
        forward, right, up = camera_axes(float(pose[3]), c.pitch)
        centre = np.array([target_xy[0], target_xy[1], self.track.z])
        half_h = np.array([0.0, 0.0, 0.5 * c.target_height_m])
        pts = np.stack([centre - half_h, centre, centre + half_h]) - pose[:3]
        depth = pts @ forward
        if np.any(depth < 1.0):
            return np.zeros(4, np.float32)
        u = IMAGE_WIDTH / 2.0 + c.fx * (pts @ right) / depth
        v = IMAGE_HEIGHT / 2.0 - c.fy * (pts @ up) / depth
        if not (0.0 <= u[1] <= IMAGE_WIDTH and 0.0 <= v[1] <= IMAGE_HEIGHT):
            return np.zeros(4, np.float32)
        h_px = abs(v[0] - v[2])
        w_px = c.target_aspect * h_px
        box = np.array([u[1] - w_px / 2, min(v[0], v[2]), u[1] + w_px / 2, max(v[0], v[2])])
        box *= np.array([BOX_GRID / IMAGE_WIDTH, BOX_GRID / IMAGE_HEIGHT] * 2)
        return np.clip(box, 0.0, BOX_GRID).astype(np.float32)

    # -- control --------------------------------------------------------------------------

    def _step_command(
        self,
        uav: np.ndarray,
        target_now: np.ndarray,
        target_next: np.ndarray,
        z_target: float,
        pid_range: _Pid,
        pid_yaw: _Pid,
    ) -> np.ndarray:
        """One decision step's (dx, dy, dz, dyaw) from UAV state uav (4,) and the target now
        and at the end of the step."""
        c = self.config
        rel = target_now - uav[:2]
        d_h = max(float(np.hypot(*rel)), 1e-3)
        los = rel / d_h
        normal = np.array([-los[1], los[0]])  # left of the line of sight
        dz = float(uav[2]) - z_target
        range_error = math.hypot(d_h, dz) - c.standoff_m  # the box-size error, in metres
        bearing_error = wrap_angle(math.atan2(rel[1], rel[0]) - float(uav[3]))  # box centre
        lateral_offset = d_h * math.sin(bearing_error)

        move = target_next - target_now  # feed-forward: the target's predicted motion
        move = move + pid_range(range_error) * los + c.k_lateral * lateral_offset * normal
        n = float(np.hypot(*move))
        if n > UAV_LIMITS.max_step_xy:
            move *= UAV_LIMITS.max_step_xy / n

        after = uav[:2] + move
        rel_after = target_next - after
        heading_error = wrap_angle(math.atan2(rel_after[1], rel_after[0]) - float(uav[3]))
        dyaw = float(
            np.clip(pid_yaw(heading_error), -UAV_LIMITS.max_step_yaw, UAV_LIMITS.max_step_yaw)
        )
        return np.array([move[0], move[1], 0.0, dyaw])

    def predict(self, window: Window) -> Prediction:
        window.validate()
        last_step, last_stamp = self._last_step, self._last_stamp
        if last_step is not None and (window.step <= last_step or window.stamp <= last_stamp):
            # Time went backwards: another episode or shuffled open-loop windows. Nothing
            # remembered applies; the window's own box history is all there is.
            self.reset()
        elif last_step is not None and window.step != last_step + 1:
            # Decisions were skipped (e.g. held on bad input): the PID memory is stale, but
            # the track is timestamped, so dead reckoning across the gap stays valid.
            c = self.config
            self._pid_range = _Pid(c.kp_range, c.ki_range, c.kd_range, c.integral_limit)
            self._pid_yaw = _Pid(c.kp_yaw, c.ki_yaw, c.kd_yaw, c.integral_limit)
        self._last_step, self._last_stamp = window.step, window.stamp
        self.update_track(window)
        if self.track is None:
            return Prediction.hold("servo: target never seen")

        c = self.config
        pose = window.poses[-1].astype(np.float64)
        target_now = self.track.predict(window.stamp, c.max_extrapolation_s)
        box = self.predict_box(pose, target_now)
        visibility = float(bool(window.visible[-1]))

        chunk = np.zeros((ACTION_HORIZON, 4))
        uav = pose.copy()
        pid_range, pid_yaw = replace(self._pid_range), replace(self._pid_yaw)
        for k in range(ACTION_HORIZON):
            t0 = window.stamp + k * STEP_DT
            now = self.track.predict(t0, c.max_extrapolation_s)
            nxt = self.track.predict(t0 + STEP_DT, c.max_extrapolation_s)
            chunk[k] = self._step_command(uav, now, nxt, self.track.z, pid_range, pid_yaw)
            uav = uav + chunk[k]
            if k == 0:  # H_c = 1: only the executed step advances the controller's memory
                self._pid_range, self._pid_yaw = replace(pid_range), replace(pid_yaw)
        hidden_for = window.stamp - self.track.stamp
        return Prediction(
            box=box,
            visibility=visibility,
            chunk=chunk.astype(np.float32),
            extra={"target_xy": target_now.tolist(), "hidden_for_s": hidden_for},
        )


__all__ = ["ServoConfig", "ServoPolicy", "TargetTrack", "slant_range"]
