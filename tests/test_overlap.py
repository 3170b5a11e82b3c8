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


def test_no_depth_gives_nan():
    ov = view_overlaps(np.zeros((480, 640), np.uint16), CAM, IDENTITY, IDENTITY[None], CAM)
    assert np.isnan(ov).all()
