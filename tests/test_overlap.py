"""View overlap (the recall@1 criterion) on a hand-made scene with a known answer."""

from __future__ import annotations

import numpy as np
import pytest

from reloc.core.camera import Camera
from reloc.evaluation.evaluator import view_overlaps

CAM = Camera(fx=500.0, fy=500.0, cx=319.5, cy=239.5, name="test")
IDENTITY = np.array([0, 0, 0, 0, 0, 0, 1.0])


def _pose(x=0.0, y=0.0, z=0.0, yaw_deg=0.0):
    """Camera at (x, y, z) turned about its y axis (OpenCV axes, world = first camera)."""
    half = np.radians(yaw_deg) / 2
    return np.array([x, y, z, 0.0, np.sin(half), 0.0, np.cos(half)])


def test_overlap_of_a_wall_seen_from_known_poses():
    depth = np.full((480, 640), 2 * 5000, np.uint16)  # a wall 2 m in front of the query
    depth[:, :10] = 0  # no reading on a strip: those pixels do not count
    poses = np.stack([
        IDENTITY,                          # the query's own view
        _pose(yaw_deg=180.0),              # looking away
        _pose(x=2 * 320 / 500.0),          # moved right by half the wall's visible width
        _pose(z=-2.0),                     # backed off 2 m: sees all of it, smaller
        _pose(z=2.5),                      # behind the wall
    ])
    ov = view_overlaps(depth, CAM, IDENTITY, poses, CAM)
    assert ov[0] == pytest.approx(1.0)
    assert ov[1] == pytest.approx(0.0)
    # the right half of the wall (minus the strip without depth on the left) stays in view
    assert ov[2] == pytest.approx(320 / 630, abs=0.02)
    assert ov[3] == pytest.approx(1.0)
    assert ov[4] == pytest.approx(0.0)


SAMPLED_U = np.arange(4, 640, 8)  # the columns view_overlaps samples (stride 8, from 4)
HALF_FOV_DEG = (np.degrees(np.arctan(319.5 / 500)), np.degrees(np.arctan(320.5 / 500)))


def _strip(depth_m: np.ndarray, columns: slice) -> np.ndarray:
    """A depth image valid on a strip 20 rows high around the centre row (so that no view
    loses a point above or below its image) and on ``columns`` only; ``depth_m`` per
    column (640,) or one value."""
    depth = np.zeros((480, 640), np.uint16)
    depth[230:250, columns] = np.rint(np.broadcast_to(depth_m, (640,)) * 5000)[columns]
    return depth


def _in_view(x_wall, centre_x, yaw_deg):
    """Whether a camera at (centre_x, 0, 0) turned by yaw_deg (towards +x) has the wall
    point (x_wall, 0, 2) inside its image horizontally: the ray's angle to the optical
    axis within the half fields of view (closed form, not a projection)."""
    a = np.degrees(np.arctan2(x_wall - centre_x, 2.0)) - yaw_deg
    return (a >= -HALF_FOV_DEG[0]) & (a < HALF_FOV_DEG[1])


WALL_X = (SAMPLED_U - 319.5) / 500 * 2.0  # world x of the wall point of each sampled column
LEFT, RIGHT = SAMPLED_U < 320, SAMPLED_U >= 320


def test_overlap_of_a_turned_camera_is_not_mirrored():
    """A camera at the query's centre turned 30 degrees to the right sees a sliver of the
    wall's left half (the columns within 2.6 degrees left of the centre: 3 of 40 samples)
    and all of its right half; turned to the left, the other way round. A rotation used
    where its transpose belongs mirrors the yaw and swaps the answers."""
    to_right = _in_view(WALL_X, 0.0, 30.0)
    assert to_right[LEFT].sum() == 3 and to_right[RIGHT].all()  # the geometry
    poses = np.stack([_pose(yaw_deg=30.0), _pose(yaw_deg=-30.0)])
    ov_left = view_overlaps(_strip(2.0, slice(0, 320)), CAM, IDENTITY, poses, CAM)
    ov_right = view_overlaps(_strip(2.0, slice(320, 640)), CAM, IDENTITY, poses, CAM)
    assert ov_left.tolist() == pytest.approx([3 / 40, 1.0])
    assert ov_right.tolist() == pytest.approx([1.0, 3 / 40])


def test_overlap_of_a_moved_and_turned_camera():
    """A camera 1 m to the right turned 30 degrees back to the left (looking at the wall
    point straight ahead of the query) sees the wall's right half up to x = 1.09 m
    (samples below column 592: 34 of 40); turned to the right it would see 12."""
    in_view = _in_view(WALL_X, 1.0, -30.0)
    assert in_view[RIGHT].sum() == 34 and _in_view(WALL_X, 1.0, 30.0)[RIGHT].sum() == 12
    depth = _strip(2.0, slice(320, 640))
    ov = view_overlaps(depth, CAM, IDENTITY, _pose(x=1.0, yaw_deg=-30.0)[None], CAM)
    assert ov[0] == pytest.approx(34 / 40)


def test_overlap_from_a_moved_and_turned_query():
    """The query itself 0.5 m to the right and turned 20 degrees to the right, seeing the
    wall z = 2 m of the world; a mapped view at the origin looking straight ahead sees the
    wall points of x below 1.28 m. The query's depth along each column's ray, and the
    wall x of the ray, in closed form."""
    yaw = np.radians(20.0)
    xn = (np.arange(640) - 319.5) / 500  # normalised ray x of each column
    ray_x = np.cos(yaw) * xn + np.sin(yaw)  # the ray (xn, 0, 1) turned into the world
    ray_z = -np.sin(yaw) * xn + np.cos(yaw)
    depth_m = 2.0 / ray_z  # camera z of the wall point (the query centre at world z 0)
    x_wall = 0.5 + depth_m * ray_x
    expected = _in_view(x_wall[SAMPLED_U], 0.0, 0.0)
    assert 0.3 < expected.mean() < 0.7  # the geometry
    ov = view_overlaps(_strip(depth_m, slice(0, 640)), CAM, _pose(x=0.5, yaw_deg=20.0),
                       IDENTITY[None], CAM)
    assert ov[0] == pytest.approx(expected.mean(), abs=1 / 80)  # depth rounded to 0.2 mm


def test_no_depth_gives_nan():
    ov = view_overlaps(np.zeros((480, 640), np.uint16), CAM, IDENTITY, IDENTITY[None], CAM)
    assert np.isnan(ov).all()
