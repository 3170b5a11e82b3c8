"""Rotation math, PnP, and the two-view estimators on synthetic data with known answers."""

import math

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reloc.core.geometry import (
    cam_from_world_to_tum,
    essential_pose,
    homography_pose,
    pose_errors,
    quat_angle_deg,
    quat_angles_deg,
    rotation_error_deg,
    solve_pnp,
)
from reloc.features.orb import OrbConfig, extract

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


def _q(axis, deg) -> np.ndarray:
    """xyzw quaternion of a rotation by ``deg`` about ``axis``."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    return Rotation.from_rotvec(np.radians(deg) * axis).as_quat()


def _pose(xyz, q) -> np.ndarray:
    return np.concatenate([np.asarray(xyz, float), np.asarray(q, float)])


# --------------------------------------------------------------------- rotations


def test_quat_angle_sign_invariant():
    q = _q([1, 2, 3], 37.0)
    a = quat_angles_deg(np.stack([q, q, -q]), np.stack([-q, q, q]))
    np.testing.assert_allclose(a, 0.0, atol=1e-6)
    # q vs -q of a different rotation: the same angle either way
    p = _q([0, 0, 1], 20.0)
    b = quat_angles_deg(np.stack([q, q, -q, -q]), np.stack([p, -p, p, -p]))
    np.testing.assert_allclose(b, b[0], atol=1e-9)
    assert b[0] == pytest.approx(quat_angle_deg(q, p), abs=1e-9)


@pytest.mark.parametrize("deg", [0.0, 1e-4, 0.5, 45.0, 90.0, 179.0, 179.9, 179.999, 180.0])
def test_quat_angle_known_angles(deg):
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    q = _q([0.3, -1.0, 0.2], deg) if deg > 0 else identity
    got = quat_angles_deg(q[None], identity[None])[0]
    assert got == pytest.approx(deg, abs=1e-6)
    # the order does not matter, nor the sign of either quaternion
    assert quat_angles_deg(-identity[None], q[None])[0] == pytest.approx(deg, abs=1e-6)


def test_quat_angle_near_180_between_two_rotations():
    # 179.5 deg apart but each far from identity: R_b = R_a * Rz(179.5)
    a = Rotation.from_rotvec([0.4, -0.2, 1.1])
    b = a * Rotation.from_rotvec([0.0, 0.0, np.radians(179.5)])
    got = quat_angles_deg(a.as_quat()[None], b.as_quat()[None])[0]
    assert got == pytest.approx(179.5, abs=1e-6)
    # rotations of 170 and -170 deg about one axis are 20 deg apart, not 340
    c, d = _q([0, 1, 0], 170.0), _q([0, 1, 0], -170.0)
    assert quat_angles_deg(c[None], d[None])[0] == pytest.approx(20.0, abs=1e-6)


def test_quat_angle_matches_scipy_and_geometry():
    rng = np.random.default_rng(3)
    a = Rotation.random(200, random_state=rng)
    b = Rotation.random(200, random_state=rng)
    got = quat_angles_deg(a.as_quat(), b.as_quat())
    want = np.degrees((a.inv() * b).magnitude())
    np.testing.assert_allclose(got, want, atol=1e-7)
    for i in range(5):
        assert got[i] == pytest.approx(quat_angle_deg(a[i].as_quat(), b[i].as_quat()), abs=1e-9)


def test_quat_angle_unnormalised_nan_and_shape():
    q = _q([1, 0, 0], 30.0)
    assert quat_angles_deg((3 * q)[None], q[None])[0] == pytest.approx(0.0, abs=1e-6)
    out = quat_angles_deg(np.array([[np.nan] * 4, q]), np.array([q, q]))
    assert math.isnan(out[0]) and out[1] == pytest.approx(0.0, abs=1e-6)
    assert quat_angles_deg(np.zeros((0, 4)), np.zeros((0, 4))).shape == (0,)
    with pytest.raises(ValueError):
        quat_angles_deg(np.zeros((2, 4)), np.zeros((3, 4)))


def test_pose_errors_vectorised():
    q = _q([0, 0, 1], 10.0)
    est = np.stack([_pose([3, 4, 0], q), _pose([0, 0, 0], -q), np.full(7, np.nan)])
    gt = np.stack([_pose([0, 0, 0], q), _pose([0, 0, 1], _q([0, 0, 1], 12.0)),
                   _pose([0, 0, 0], q)])
    t, r = pose_errors(est, gt)
    np.testing.assert_allclose(t[:2], [5.0, 1.0])
    np.testing.assert_allclose(r[:2], [0.0, 2.0], atol=1e-6)
    assert math.isnan(t[2]) and math.isnan(r[2])




# ----------------------------------------------------------------- rotation helpers


def test_matrix_quaternion_round_trip_against_scipy():
    from reloc.core.geometry import axis_angle, matrix_to_quat_xyzw, quat_xyzw_to_matrix

    rng = np.random.default_rng(5)
    rots = Rotation.random(500, random_state=rng)
    # include the awkward ones: identity, 180 degrees about each axis, near 180
    extra = Rotation.from_rotvec([[0, 0, 0], [np.pi, 0, 0], [0, np.pi, 0], [0, 0, np.pi],
                                  [0, 0, np.pi - 1e-7], [1e-9, 0, 0]])
    for r in list(rots) + list(extra):
        q_ref = r.as_quat()
        q_ref = -q_ref if q_ref[3] < 0 else q_ref
        R = Rotation.from_quat(r.as_quat()).as_matrix()
        q = matrix_to_quat_xyzw(R)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        # same rotation (q and -q are equal when w = 0)
        assert min(np.abs(q - q_ref).max(), np.abs(q + q_ref).max()) < 1e-9
        np.testing.assert_array_equal(quat_xyzw_to_matrix(r.as_quat()), R)  # scipy's, bitwise
        axis, angle = axis_angle(R)
        assert angle == pytest.approx(np.degrees(r.magnitude()), abs=1e-6)
        if angle > 1e-3:
            np.testing.assert_allclose(Rotation.from_rotvec(np.radians(angle) * axis).as_matrix(),
                                       R, atol=1e-9)


def test_refine_pose_jacobian_and_convergence():
    """Gauss-Newton from a pose 5 cm / 2 deg off reaches the true pose within the noise,
    ignores gross outliers, and its covariance matches the scatter of repeated trials."""
    from reloc.core.geometry import cam_from_world_to_tum, refine_pose

    rng = np.random.default_rng(2)
    R0 = Rotation.from_rotvec([0.05, -0.1, 0.02]).as_matrix()
    t0 = np.array([0.1, -0.05, 0.2])
    X = rng.uniform([-1, -1, 1], [1, 1, 3], (300, 3))
    Xc = X @ R0.T + t0
    clean = np.stack([K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2],
                      K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]], axis=1)
    errs, stds = [], []
    for _ in range(30):
        uv = clean + rng.normal(0, 0.5, clean.shape)
        uv[:30] += rng.uniform(20, 60, (30, 2))  # 10 % gross outliers
        R1 = Rotation.from_rotvec([0.02, 0.03, -0.01]).as_matrix() @ R0
        t1 = t0 + np.array([0.03, 0.02, -0.04])
        res = refine_pose(X, uv, K, R1, t1, chi2=9.0)
        assert not res.inliers[:30].any() and res.inliers[30:].mean() > 0.95
        te, re = pose_errors(cam_from_world_to_tum(res.R_cam_world, res.t_cam_world),
                             cam_from_world_to_tum(R0, t0))
        assert te < 0.003 and re < 0.1
        errs.append(cam_from_world_to_tum(res.R_cam_world, res.t_cam_world)[:3])
        stds.append(res.position_std_m)
    scatter = np.sqrt(np.linalg.eigvalsh(np.cov(np.array(errs).T)).max())
    assert 0.5 < np.median(stds) / scatter < 2.0


def test_refine_pose_scales_residuals_by_sigma():
    """A point with sigma 4 px and a 6 px residual is an inlier at chi2 9 (6/4 < 3), one
    with sigma 1 px is not."""
    from reloc.core.geometry import refine_pose

    rng = np.random.default_rng(0)
    X = rng.uniform([-1, -1, 2], [1, 1, 4], (60, 3))
    uv = np.stack([K[0, 0] * X[:, 0] / X[:, 2] + K[0, 2], K[1, 1] * X[:, 1] / X[:, 2] + K[1, 2]],
                  axis=1)
    uv[0, 0] += 6.0
    uv[1, 0] += 6.0
    sigma = np.ones(60)
    sigma[0] = 4.0
    res = refine_pose(X, uv, K, np.eye(3), np.zeros(3), sigma_px=sigma, chi2=9.0)
    assert res.inliers[0] and not res.inliers[1] and res.inliers[2:].all()


def test_refine_pose_rejects_outliers_and_recovers_the_pose():
    """The robust refinement (weights, per-point sigmas, 10 % gross outliers) starts 5 cm
    and ~2 degrees off and ends at the true pose with the outliers out; PnP + RANSAC on
    the same points too."""
    from reloc.core.geometry import refine_pose

    rng = np.random.default_rng(5)
    R0 = Rotation.from_rotvec([0.05, -0.1, 0.02]).as_matrix()
    t0 = np.array([0.1, -0.05, 0.2])
    X = rng.uniform([-1, -1, 1], [1, 1, 3], (400, 3))
    Xc = X @ R0.T + t0
    uv = np.stack([K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2],
                   K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]], axis=1)
    uv += rng.normal(0, 0.7, uv.shape)
    uv[:40] += rng.uniform(10, 40, (40, 2))
    sigma, weights = 1.2 ** rng.integers(0, 8, 400), rng.uniform(0.3, 1.0, 400)
    R1 = Rotation.from_rotvec([0.02, 0.03, -0.01]).as_matrix() @ R0
    t1 = t0 + np.array([0.03, 0.02, -0.04])
    a = refine_pose(X, uv, K, R1, t1, sigma_px=sigma, weights=weights, chi2=9.0)
    assert not a.inliers[:40].any() and a.inliers[40:].mean() > 0.95
    assert rotation_error_deg(a.R_cam_world, R0) < 0.1
    assert np.linalg.norm(a.t_cam_world - t0) < 0.005
    assert 0 < a.position_std_m < 0.05
    pnp = solve_pnp(X, uv, K, ransac_px=3.0)
    assert len(pnp.inliers) > 300 and not np.isin(np.arange(40), pnp.inliers).any()
    assert rotation_error_deg(pnp.R_cam_world, R0) < 0.1
    assert np.linalg.norm(pnp.t_cam_world - t0) < 0.005
    assert np.linalg.norm(a.t_cam_world - t0) < 0.01
