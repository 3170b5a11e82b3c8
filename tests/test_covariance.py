"""The pose covariance: its Jacobians against finite differences, its independence of the
world frame, and its calibration on a Monte-Carlo with known pixel and depth noise."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from reloc.core.geometry import (
    _jacobian,
    _pixel_residuals,
    _whitening,
    cam_from_world_to_tum,
    depth_point_cov_world,
    pose_cov_world,
    pose_difference,
    refine_pose,
)

K = np.array([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])
CHI2_3DOF_95 = 7.815


def _perturbed(R, t, d):
    """The cam_from_world pose (R, t) moved by d = (w, v): X_cam' = exp(w) X_cam + v."""
    dR = Rotation.from_rotvec(d[:3]).as_matrix()
    return dR @ R, dR @ t + d[3:]


def _scene(rng, n=200, R=None, t=None):
    R = Rotation.from_rotvec([0.1, -0.2, 0.05]).as_matrix() if R is None else R
    t = np.array([0.2, -0.1, 0.3]) if t is None else t
    Xc = rng.uniform([-1.2, -0.9, 1.0], [1.2, 0.9, 4.0], (n, 3))
    X = (Xc - t) @ R  # world points: X_cam = R X + t
    return R, t, X


def _project(X, R, t):
    Xc = X @ R.T + t
    return np.stack([K[0, 0] * Xc[:, 0] / Xc[:, 2] + K[0, 2],
                     K[1, 1] * Xc[:, 1] / Xc[:, 2] + K[1, 2]], axis=1)


def test_residual_jacobian_matches_finite_differences():
    rng = np.random.default_rng(0)
    R, t, X = _scene(rng, 30)
    uv = _project(X, R, t) + rng.normal(0, 1, (30, 2))
    sig = rng.uniform(1, 2, 30)
    pcov = depth_point_cov_world(X @ R.T + t, sig, K[0, 0], K[1, 1], R.T)
    Xc, _ = _pixel_residuals(X, uv, R, t, K)
    W = _whitening(Xc, sig, pcov, R, K)
    J = _jacobian(Xc, W, K)
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        r = [(W @ _pixel_residuals(X, uv, *_perturbed(R, t, s * d), K)[1][:, :, None])[:, :, 0]
             for s in (1, -1)]
        fd = (r[0] - r[1]).reshape(-1) / (2 * eps)
        np.testing.assert_allclose(J[:, k], fd, rtol=1e-5, atol=1e-6)


def test_pose_cov_jacobian_matches_finite_differences():
    """pose_cov_world maps (w, v) to (camera centre, world rotation vector): the camera
    centre does not move with w (the term R^T [t]_x of old was wrong)."""
    R = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    t = np.array([3.0, -2.0, 7.0])  # far from the origin: a spurious [t]_x term would show
    C0 = -R.T @ t
    eps = 1e-6
    J = np.zeros((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        Ra, ta = _perturbed(R, t, d)
        Rb, tb = _perturbed(R, t, -d)
        J[:3, k] = (-Ra.T @ ta - (-Rb.T @ tb)) / (2 * eps)
        # world-frame rotation of R_world_cam: R_wc' = exp(phi) R_wc
        phi_a = Rotation.from_matrix(Ra.T @ R).as_rotvec()
        phi_b = Rotation.from_matrix(Rb.T @ R).as_rotvec()
        J[3:, k] = (phi_a - phi_b) / (2 * eps)
    assert np.allclose(J[:3, :3], 0, atol=1e-6)  # rotation columns: the centre stays
    cov = np.diag(np.arange(1.0, 7.0)) * 1e-4
    np.testing.assert_allclose(pose_cov_world(cov, R), J @ cov @ J.T, rtol=1e-5, atol=1e-12)
    assert np.allclose(-R.T @ t, C0)


@pytest.mark.parametrize("noise_model", [False, True])
def test_position_std_does_not_depend_on_the_world_frame(noise_model):
    """The same camera, points and noise, with the world origin shifted by 0, 5 and 20 m
    and the world axes rotated: the same position_std_m (to 1 %) and a position covariance
    that turns with the axes."""
    rng = np.random.default_rng(3)
    R, t, X = _scene(rng)
    uv = _project(X, R, t) + rng.normal(0, 0.7, (len(X), 2))
    Xc = X @ R.T + t
    sig = np.ones(len(X))
    stds, covs = [], []
    for shift, rot in ((0.0, np.zeros(3)), (5.0, [0.0, 0.0, 0.0]), (20.0, [0.4, -1.0, 2.0])):
        Q = Rotation.from_rotvec(rot).as_matrix()
        s = np.array([1.0, -0.6, 0.3]) * shift
        Xw = X @ Q.T + s  # new world: X' = Q X + s
        Rw = R @ Q.T
        tw = t - Rw @ s
        pcov = (depth_point_cov_world(Xc, sig, K[0, 0], K[1, 1], Rw.T) if noise_model
                else None)
        res = refine_pose(Xw, uv, K, Rw, tw, chi2=1e6, point_cov_world=pcov)
        stds.append(res.position_std_m)
        covs.append(Q.T @ res.position_cov_m2 @ Q)  # back to the first world's axes
    assert stds[0] > 0
    np.testing.assert_allclose(stds, stds[0], rtol=0.01)
    np.testing.assert_allclose(covs[2], covs[0], rtol=0.02, atol=1e-3 * np.abs(covs[0]).max())


def test_covariance_is_calibrated_on_known_pixel_and_depth_noise():
    """Monte-Carlo: map points back-projected from depth with Kinect-style noise
    (sigma_z = k z^2) and pixel noise, seen by a query camera 30 cm and 10 degrees away
    with pixel noise. The 95 % ellipsoid of position_cov_m2 holds 93-97 % of the camera
    centre errors. (With sigma_z = k z^2 the depth error of a point shifts its image by
    about f b k for a baseline b, whatever its depth: in pixels the noise is nearly the
    same for near and far points, which is why the scatter-scaled pixel model alone is
    not far off either.)"""
    rng = np.random.default_rng(7)
    k_depth = 0.01  # (exaggerated so that depth noise dominates the error)
    sigma_px = 1.0
    R_m = Rotation.from_rotvec([0.05, 0.1, 0.0]).as_matrix()  # map camera (cam_from_world)
    t_m = np.array([0.5, 0.2, 1.0])
    R_q = Rotation.from_rotvec([0.0, 0.17, 0.05]).as_matrix() @ R_m
    t_q = np.array([0.3, 0.0, 0.1]) + t_m
    C_q = -R_q.T @ t_q
    n, trials = 120, 400
    inside = {True: 0, False: 0}
    for _ in range(trials):
        Xc_true = rng.uniform([-1.5, -1.1, 1.0], [1.5, 1.1, 4.5], (n, 3))
        X_true = (Xc_true - t_m) @ R_m
        # the map's measurement: pixel and depth noise in the map camera
        z = Xc_true[:, 2] + rng.normal(0, 1, n) * k_depth * Xc_true[:, 2] ** 2
        px = _project(X_true, R_m, t_m) + rng.normal(0, sigma_px, (n, 2))
        Xc_meas = np.stack([(px[:, 0] - K[0, 2]) / K[0, 0] * z,
                            (px[:, 1] - K[1, 2]) / K[1, 1] * z, z], axis=1)
        X_meas = (Xc_meas - t_m) @ R_m
        uv = _project(X_true, R_q, t_q) + rng.normal(0, sigma_px, (n, 2))
        pcov = depth_point_cov_world(Xc_meas, np.full(n, sigma_px), K[0, 0], K[1, 1], R_m.T,
                                     depth_noise_per_m=k_depth)
        for model in (True, False):
            res = refine_pose(X_meas, uv, K, R_q, t_q, sigma_px=sigma_px, chi2=1e6,
                              point_cov_world=pcov if model else None, rounds=2,
                              iterations=5)
            e = -res.R_cam_world.T @ res.t_cam_world - C_q
            nees = e @ np.linalg.solve(res.position_cov_m2, e)
            inside[model] += nees <= CHI2_3DOF_95
    assert 0.93 <= inside[True] / trials <= 0.97, inside
    assert 0.85 <= inside[False] / trials <= 0.99, inside


def test_pose_difference_inverts_the_perturbation():
    R = Rotation.from_rotvec([0.3, -0.5, 0.2]).as_matrix()
    t = np.array([3.0, -2.0, 7.0])
    d = np.array([0.01, -0.02, 0.005, 0.03, -0.01, 0.02])
    Ra, ta = _perturbed(R, t, d)
    np.testing.assert_allclose(pose_difference(Ra, ta, R, t), d, atol=1e-12)
    assert cam_from_world_to_tum(R, t).shape == (7,)


@pytest.mark.parametrize("noise_model", [True, False])
def test_compiled_refinement_equals_its_numpy_twin(noise_model, kernel_mode):
    """``kernels.refine_pose`` (the whole refinement compiled) and the numpy loop of
    ``refine_pose``: the same inliers, poses and covariances to rounding, on scenes with
    a third of the matches wrong, weighted points and points behind the camera."""
    from reloc.core import kernels

    kernel_mode("numba")
    assert kernels.enabled(), "numba is part of the base install"
    rng = np.random.default_rng(11)
    for trial in range(20):
        R, t, X = _scene(rng, n=int(rng.integers(8, 300)))
        n = len(X)
        uv = _project(X, R, t) + rng.normal(0, 1.5, (n, 2))
        uv[:n // 3] += rng.normal(0, 40, (n // 3, 2))
        X[-2:] = -X[-2:] * 3 if trial % 4 == 0 else X[-2:]  # (behind the camera)
        sig = 1.2 ** rng.integers(0, 8, n)
        wts = rng.uniform(0.3, 1.0, n) if trial % 2 else 1.0
        pcov = (depth_point_cov_world(X @ R.T + t, sig, K[0, 0], K[1, 1], R.T)
                if noise_model else None)
        start = _perturbed(R, t, rng.normal(0, 0.02, 6))
        kw = dict(sigma_px=sig, weights=wts, point_cov_world=pcov)
        got = refine_pose(X, uv, K, *start, **kw)
        kernel_mode("numpy")
        want = refine_pose(X, uv, K, *start, **kw)
        kernel_mode("numba")
        assert np.array_equal(got.inliers, want.inliers)
        np.testing.assert_allclose(got.R_cam_world, want.R_cam_world, atol=1e-12)
        np.testing.assert_allclose(got.t_cam_world, want.t_cam_world, atol=1e-12)
        np.testing.assert_allclose(got.cov, want.cov, rtol=1e-9, atol=1e-15)
