"""Rotation math, PnP, and the two-view estimators on synthetic data with known answers."""

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reloc.features import OrbConfig, extract
from reloc.geometry import (
    cam_from_world_to_tum,
    essential_pose,
    homography_pose,
    pose_errors,
    quat_angle_deg,
    rotation_error_deg,
    solve_pnp,
)

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])


def test_theta_is_sign_invariant_and_zero_for_identity():
    q = Rotation.from_rotvec([0.1, -0.4, 0.2]).as_quat()
    assert quat_angle_deg(q, q) == pytest.approx(0.0, abs=1e-6)
    assert quat_angle_deg(q, -q) == pytest.approx(0.0, abs=1e-6)
    assert quat_angle_deg([0, 0, 0, 1], [0, 0, 0, -1]) == pytest.approx(0.0, abs=1e-9)
    r = Rotation.from_rotvec([0, 0, np.radians(37.0)]).as_quat()
    assert quat_angle_deg([0, 0, 0, 1], r) == pytest.approx(37.0, abs=1e-9)
    assert quat_angle_deg([0, 0, 0, 1], -r) == pytest.approx(37.0, abs=1e-9)


def test_theta_near_180_degrees():
    r = Rotation.from_rotvec([np.radians(179.9), 0, 0]).as_quat()
    assert quat_angle_deg([0, 0, 0, 1], r) == pytest.approx(179.9, abs=1e-6)
    flip = Rotation.from_rotvec([0, np.pi, 0]).as_quat()
    assert quat_angle_deg([0, 0, 0, 1], flip) == pytest.approx(180.0, abs=1e-6)


def test_pose_errors():
    a = np.array([1.0, 2.0, 3.0, 0, 0, 0, 1])
    b = np.concatenate([[1.0, 2.03, 3.04], Rotation.from_rotvec([0, 0.1, 0]).as_quat()])
    te, re = pose_errors(a, b)
    assert te == pytest.approx(0.05) and re == pytest.approx(np.degrees(0.1))


def _textured(seed=0, size=(480, 640)):
    rng = np.random.default_rng(seed)
    img = np.full(size, 128, np.uint8)
    for _ in range(400):
        x, y = rng.integers(0, size[1]), rng.integers(0, size[0])
        w, h = rng.integers(5, 60, 2)
        cv2.rectangle(img, (int(x), int(y)), (int(x + w), int(y + h)), int(rng.integers(0, 256)),
                      -1)
    for _ in range(150):
        c = (int(rng.integers(0, size[1])), int(rng.integers(0, size[0])))
        cv2.circle(img, c, int(rng.integers(3, 25)), int(rng.integers(0, 256)), -1)
    return cv2.GaussianBlur(img, (3, 3), 0)


@pytest.mark.parametrize("rotvec_deg", [(0.0, 4.0, 0.0), (3.0, -2.0, 5.0), (-6.0, 0.0, 1.5)])
def test_pure_rotation_homography_is_recovered(rotvec_deg):
    R_q_m = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    H_true = K @ R_q_m @ np.linalg.inv(K)
    view = _textured()
    query = cv2.warpPerspective(view, H_true, (640, 480), flags=cv2.INTER_LINEAR)
    orb = OrbConfig(n_features=1500)
    kv, dv = extract(view, orb)
    kq, dq = extract(query, orb)
    matches = cv2.BFMatcher(cv2.NORM_HAMMING, crossCheck=True).match(dv, dq)
    pm = kv[[m.queryIdx for m in matches], :2].astype(np.float64)
    pq = kq[[m.trainIdx for m in matches], :2].astype(np.float64)
    rel = homography_pose(pm, pq, K, K, ransac_px=2.0)
    assert rel is not None and rel.n_inliers > 200
    assert rotation_error_deg(rel.R_q_m, R_q_m) < 0.5
    assert rel.rotation_deg == pytest.approx(np.linalg.norm(rotvec_deg), abs=0.5)


def _scene(n=300, seed=1):
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1, 1, n),
                            rng.uniform(2.0, 5.0, n)])


def _project(X_world, R_cw, t_cw):
    Xc = X_world @ R_cw.T + t_cw
    return np.column_stack([Xc[:, 0] / Xc[:, 2] * K[0, 0] + K[0, 2],
                            Xc[:, 1] / Xc[:, 2] * K[1, 1] + K[1, 2]])


def test_pnp_recovers_pose_with_outliers():
    rng = np.random.default_rng(2)
    X = _scene()
    R_cw = Rotation.from_rotvec([0.05, -0.2, 0.1]).as_matrix()
    t_cw = np.array([0.1, -0.05, 0.3])
    px = _project(X, R_cw, t_cw) + rng.normal(0, 0.5, (len(X), 2))
    px[:90] = rng.uniform([0, 0], [640, 480], (90, 2))  # 30 % outliers
    res = solve_pnp(X, px, K, ransac_px=3.0)
    assert res is not None
    te, re = pose_errors(res.t_world_cam, cam_from_world_to_tum(R_cw, t_cw))
    assert te < 0.01 and re < 0.2
    assert 200 <= res.n_inliers <= 215
    assert res.reproj_rmse_px < 1.0


def test_essential_matrix_relative_pose():
    X_m = _scene(seed=4)
    R_q_m = Rotation.from_rotvec(np.radians([1.0, 6.0, -2.0])).as_matrix()
    t_q_m = np.array([0.3, 0.02, 0.05])
    pm = _project(X_m, np.eye(3), np.zeros(3))
    pq = _project(X_m, R_q_m, t_q_m)
    rel = essential_pose(pm, pq, K, K, ransac_px=1.0)
    assert rel is not None
    assert rotation_error_deg(rel.R_q_m, R_q_m) < 0.1
    np.testing.assert_allclose(rel.translation_dir, t_q_m / np.linalg.norm(t_q_m), atol=1e-3)
