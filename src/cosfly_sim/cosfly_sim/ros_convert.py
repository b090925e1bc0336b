"""Conversions between the simulator's plain data and ROS messages (the only place).

Needs the ROS message packages (sensor_msgs, geometry_msgs, nav_msgs, cosfly_msgs...), so
only ``*_node.py`` modules and ROS tests import it. Poses are (4,) x y z yaw in ``map``
(REP-103: metres, yaw counter-clockwise from +x in radians); quaternions are yaw-only.
"""

from __future__ import annotations

import math

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import Pose, PoseStamped
from nav_msgs.msg import Path
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header

from cosfly_msgs.msg import EpisodeStatus, TargetTruth, TrackerOutput, WaypointDelta
from cosfly_sim.conventions import quaternion_to_yaw, stamp_to_ns, yaw_to_quaternion  # noqa: F401

MAP_FRAME = "map"
CAMERA_FRAME = "uav/camera_optical"


# ----------------------------------------------------------------------------- time


def stamp_msg(seconds: float) -> Time:
    """Sim seconds -> builtin_interfaces/Time, exact to the nanosecond for frame stamps."""
    ns = int(round(seconds * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_ns(stamp: Time) -> int:
    return stamp_to_ns(stamp.sec, stamp.nanosec)


def header(seconds: float, frame_id: str = MAP_FRAME) -> Header:
    return Header(stamp=stamp_msg(seconds), frame_id=frame_id)


def clock_msg(seconds: float) -> Clock:
    return Clock(clock=stamp_msg(seconds))


# ----------------------------------------------------------------------------- poses


def pose_msg(pose4: np.ndarray) -> Pose:
    x, y, z, yaw = (float(v) for v in pose4)
    msg = Pose()
    msg.position.x, msg.position.y, msg.position.z = x, y, z
    qx, qy, qz, qw = yaw_to_quaternion(yaw)
    msg.orientation.x, msg.orientation.y, msg.orientation.z, msg.orientation.w = qx, qy, qz, qw
    return msg


def pose4_from_msg(msg: Pose) -> np.ndarray:
    """geometry_msgs/Pose -> (4,) x y z yaw."""
    q = msg.orientation
    yaw = quaternion_to_yaw(q.x, q.y, q.z, q.w)
    return np.array([msg.position.x, msg.position.y, msg.position.z, yaw], dtype=np.float64)


def pose_stamped_msg(pose4: np.ndarray, seconds: float) -> PoseStamped:
    return PoseStamped(header=header(seconds), pose=pose_msg(pose4))


def path_msg(poses: np.ndarray, frame_dt: float) -> Path:
    """(F, 4) poses, one per frame -> nav_msgs/Path with pose f stamped f * frame_dt."""
    msg = Path(header=header(0.0))
    msg.poses = [pose_stamped_msg(p, f * frame_dt) for f, p in enumerate(np.asarray(poses))]
    return msg


# ----------------------------------------------------------------------------- camera


def image_msg(rgb: np.ndarray, seconds: float) -> Image:
    """(H, W, 3) uint8 RGB -> sensor_msgs/Image rgb8 in the camera's optical frame."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    height, width, channels = rgb.shape
    if channels != 3:
        raise ValueError(f"image: expected (H, W, 3), got {rgb.shape}")
    msg = Image(header=header(seconds, CAMERA_FRAME), height=height, width=width)
    msg.encoding = "rgb8"
    msg.is_bigendian = 0
    msg.step = width * 3
    msg.data = rgb.tobytes()
    return msg


def rgb_from_image(msg: Image) -> np.ndarray:
    """sensor_msgs/Image rgb8 -> (H, W, 3) uint8 (a copy)."""
    if msg.encoding != "rgb8":
        raise ValueError(f"image: expected rgb8, got {msg.encoding!r}")
    data = np.frombuffer(bytes(msg.data), dtype=np.uint8)
    return data.reshape(msg.height, msg.step)[:, : msg.width * 3].reshape(msg.height, msg.width, 3)


def camera_info_msg(camera, seconds: float) -> CameraInfo:
    """CameraIntrinsics (fx fy cx cy width height) -> an undistorted pinhole CameraInfo."""
    fx, fy, cx, cy = float(camera.fx), float(camera.fy), float(camera.cx), float(camera.cy)
    msg = CameraInfo(header=header(seconds, CAMERA_FRAME))
    msg.width, msg.height = int(camera.width), int(camera.height)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


# ----------------------------------------------------------------------------- cosfly_msgs


def truth_msg(truth) -> TargetTruth:
    """FrameTruth -> cosfly_msgs/TargetTruth stamped with the frame's time."""
    msg = TargetTruth(header=header(truth.stamp))
    msg.frame = int(truth.frame)
    msg.visible = bool(truth.visible)
    msg.in_view = bool(truth.in_view)
    msg.vis_frac = float(truth.vis_frac)
    msg.distance = float(truth.distance) if math.isfinite(truth.distance) else 0.0
    msg.bbox = [float(v) for v in np.asarray(truth.bbox, dtype=np.float32)]
    msg.pose = pose_msg(np.asarray(truth.target_pose))
    return msg


def status_msg(spec, frame: int, step: int, state: int, seconds: float) -> EpisodeStatus:
    """EpisodeSpec + progress -> cosfly_msgs/EpisodeStatus."""
    msg = EpisodeStatus(header=header(seconds))
    msg.episode_id = spec.episode_id
    msg.suite = spec.suite
    msg.map_family = spec.map_family
    msg.map_seed = int(spec.map_seed)
    msg.difficulty = spec.difficulty or ""
    msg.occ_rate = float(spec.occ_rate)
    msg.planned_frames = int(spec.planned_frames)
    msg.frame = int(frame)
    msg.step = int(step)
    msg.state = int(state)
    return msg


def waypoint_msg(delta: np.ndarray, seconds: float) -> WaypointDelta:
    dx, dy, dz, dyaw = (float(v) for v in delta)
    return WaypointDelta(header=header(seconds), dx=dx, dy=dy, dz=dz, dyaw=dyaw)


def delta_from_msg(msg: WaypointDelta) -> np.ndarray:
    """cosfly_msgs/WaypointDelta -> (4,) float64 dx dy dz dyaw (may be non-finite)."""
    return np.array([msg.dx, msg.dy, msg.dz, msg.dyaw], dtype=np.float64)


def tracker_output_msg(
    seconds: float,
    step: int,
    box: np.ndarray,
    visibility: float,
    chunk: np.ndarray,
    executed: np.ndarray,
    policy: str,
    latency_ms: float,
) -> TrackerOutput:
    """One decision -> cosfly_msgs/TrackerOutput. chunk: (H, 4), flattened row-major."""
    chunk = np.asarray(chunk, dtype=np.float32)
    msg = TrackerOutput(header=header(seconds))
    msg.step = int(step)
    msg.bbox = [float(v) for v in np.asarray(box, dtype=np.float32).reshape(4)]
    msg.visibility = float(visibility)
    msg.horizon = int(chunk.shape[0])
    msg.action_chunk = [float(v) for v in chunk.reshape(-1)]
    msg.executed = [float(v) for v in np.asarray(executed, dtype=np.float32).reshape(4)]
    msg.policy = policy
    msg.latency_ms = float(latency_ms)
    return msg


def chunk_from_tracker_output(msg: TrackerOutput) -> np.ndarray:
    """TrackerOutput.action_chunk -> (horizon, 4) float64."""
    return np.asarray(msg.action_chunk, dtype=np.float64).reshape(int(msg.horizon), 4)


def privileged_from_expert_chunk(msg: TrackerOutput) -> dict:
    """A /cosfly/sim/expert_chunk message -> ``Window.privileged`` for ExpertPolicy."""
    from cosfly_sim.expert_policy import PRIVILEGED_BOX, PRIVILEGED_CHUNK, PRIVILEGED_VISIBLE

    return {
        PRIVILEGED_CHUNK: chunk_from_tracker_output(msg),
        PRIVILEGED_BOX: np.asarray(msg.bbox, dtype=np.float32),
        PRIVILEGED_VISIBLE: msg.visibility >= 0.5,
    }
