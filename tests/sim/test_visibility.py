"""The five-ray line-of-sight test on constructed scenes (real PyBullet rays)."""

from __future__ import annotations

import math

import numpy as np
import pybullet as pb
import pytest
from cosfly_sim.camera import Camera, make_intrinsics
from cosfly_sim.pedestrians import Pedestrian, sample_appearance
from cosfly_sim.visibility import RAY_POINTS, cast_rays, frame_truth, project_box
from cosfly_sim.world.routes import RouteWalker
from cosfly_sim.world.scene import BODY_MASK, GROUP_WORLD


class Scene:
    """A bare PyBullet world: one standing target at the origin and whatever we add."""

    def __init__(self):
        self.client = pb.connect(pb.DIRECT)
        self.names: dict[int, tuple[str, str]] = {}
        walker = RouteWalker([(0.0, 0.0), (10.0, 0.0)], 1.2, stops=[(0.0, 1e6)])
        looks = sample_appearance(np.random.default_rng(0))
        self.target = Pedestrian(self.client, looks, walker, "target", is_target=True)
        self.target.update(0.0)
        self.camera = Camera(self.client, make_intrinsics())

    def box(self, name, kind, centre, half):
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        body = pb.createMultiBody(0, shape, -1, centre, physicsClientId=self.client)
        pb.setCollisionFilterGroupMask(
            body, -1, GROUP_WORLD, BODY_MASK, physicsClientId=self.client
        )
        self.names[body] = (kind, name)
        return body

    def truth(self, cam_pose):
        pose = np.asarray(cam_pose, dtype=np.float64)
        points = self.target.key_points(pose[:3])
        rays = cast_rays(
            self.client, pose[:3], points, lambda b: self.names.get(b, ("unknown", f"body_{b}"))
        )
        uv, depth = self.camera.project(pose, self.target.silhouette())
        in_view, box = project_box(uv, depth, 640, 360)
        distance = float(np.linalg.norm(points["centre"] - pose[:3]))
        return frame_truth(0, 0.0, in_view, box, rays, distance, self.target.pose)

    def close(self):
        pb.disconnect(self.client)


def looking_at_target(distance: float, height: float = 10.0) -> np.ndarray:
    """A camera pose on the -x side of the target, facing it (+x)."""
    return np.array([-distance, 0.0, height, 0.0])


@pytest.fixture
def scene():
    s = Scene()
    yield s
    s.close()


def test_clear_line_of_sight_is_visible(scene):
    truth = scene.truth(looking_at_target(25.0))
    assert [r.point for r in truth.rays] == list(RAY_POINTS)
    assert truth.vis_frac == 1.0 and truth.in_view and truth.visible
    assert all(not r.blocked and r.blocker_id == -1 for r in truth.rays)
    x1, y1, x2, y2 = truth.bbox
    assert 0 <= x1 < x2 <= 1000 and 0 <= y1 < y2 <= 1000
    # The target stands straight ahead: its box straddles the image's vertical centre line.
    assert x1 < 500 < x2


def test_wall_between_camera_and_target_blocks_and_is_named(scene):
    wall = scene.box("building_7", "building", [-10.0, 0.0, 10.0], [0.2, 8.0, 10.0])
    truth = scene.truth(looking_at_target(25.0))
    assert truth.vis_frac == 0.0 and not truth.visible
    assert truth.in_view  # still inside the image, just hidden
    for ray in truth.rays:
        assert ray.blocked and ray.blocker_id == wall
        assert (ray.blocker_kind, ray.blocker_name) == ("building", "building_7")
        assert 10.0 < ray.hit_distance < 20.0


def test_partial_occluder_gives_fractional_vis(scene):
    # A low wall hides the feet and centre rays but not the head.
    scene.box("vehicle_3", "vehicle", [-3.0, 0.0, 0.6], [0.3, 3.0, 0.6])
    truth = scene.truth(looking_at_target(25.0, height=2.5))
    blocked = {r.point for r in truth.rays if r.blocked}
    assert "feet" in blocked and "head" not in blocked
    assert truth.vis_frac == pytest.approx(1 - len(blocked) / 5)
    assert truth.visible == (truth.vis_frac >= 0.6)


def test_geometry_within_half_a_metre_of_the_point_does_not_block(scene):
    cam = looking_at_target(25.0)
    centre = scene.target.key_points(cam[:3])["centre"]
    direction = (centre - cam[:3]) / np.linalg.norm(centre - cam[:3])
    # A small cube on the centre ray, its near face 0.35 m before the centre point.
    near = centre - direction * 0.40
    scene.box("pole_1", "pole", near.tolist(), [0.05, 0.05, 0.05])
    truth = scene.truth(cam)
    centre_ray = truth.rays[RAY_POINTS.index("centre")]
    assert not centre_ray.blocked
    # The same cube 1 m before the point blocks that ray.
    scene2 = Scene()
    try:
        far = scene2.target.key_points(cam[:3])["centre"] - direction * 1.0
        scene2.box("pole_2", "pole", far.tolist(), [0.05, 0.05, 0.05])
        ray = scene2.truth(cam).rays[RAY_POINTS.index("centre")]
        assert ray.blocked and ray.blocker_name == "pole_2"
    finally:
        scene2.close()


def test_distance_gate(scene):
    far = scene.truth(looking_at_target(60.0, height=12.0))
    assert far.vis_frac == 1.0 and far.distance > 50 and not far.visible and far.occluded
    near = scene.truth(np.array([-1.0, 0.0, 1.5, 0.0]))
    assert near.distance < 2 and not near.visible and near.occluded
    ok = scene.truth(looking_at_target(30.0, height=12.0))
    assert 2 < ok.distance < 50 and ok.visible and not ok.occluded


def test_target_outside_the_image_is_not_visible(scene):
    pose = looking_at_target(25.0)
    pose[3] = math.pi  # facing away
    truth = scene.truth(pose)
    assert truth.vis_frac == 1.0  # nothing in between ...
    assert not truth.in_view and not truth.visible  # ... but not in the picture
    assert np.all(truth.bbox == 0)
    # Yawed 60 degrees: beyond the 45 degree half field of view.
    pose[3] = math.radians(60)
    assert not scene.truth(pose).in_view


def test_target_own_body_never_blocks_but_other_pedestrians_do(scene):
    cam = looking_at_target(25.0, height=1.2)  # level with the torso: rays skim the body
    assert scene.truth(cam).vis_frac == 1.0
    walker = RouteWalker([(-3.0, 0.0), (-3.0, 5.0)], 1.0, stops=[(0.0, 1e6)])
    other = Pedestrian(
        scene.client, sample_appearance(np.random.default_rng(1)), walker, "pedestrian_0", False
    )
    other.update(0.0)
    scene.names[other.body] = ("pedestrian", "pedestrian_0")
    truth = scene.truth(cam)
    assert truth.vis_frac < 1.0
    assert any(r.blocked and r.blocker_kind == "pedestrian" for r in truth.rays)
