"""Pose and rotation math, and the geometric estimators (PnP, homography, essential matrix).

Conventions
-----------
* ``cam_from_world`` = (R, t) with X_cam = R @ X_world + t (OpenCV's rvec/tvec).
* ``t_world_cam`` = the camera's pose in the world as TUM writes it: position
  (x, y, z) of the optical centre and ``quat_world_cam_xyzw`` of R_world_cam.
* Relative motion from a map view m to the query q: X_q = R_q_m @ X_m + t_q_m.
* Quaternions are scalar-last (x, y, z, w); q and -q are the same rotation.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from reloc.core import kernels

# ----------------------------------------------------------------------- rotations
# (no scipy here: the build workers import this module, and scipy costs them ~0.3 s)


def quat_xyzw_to_matrix(quat_xyzw: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w), normalized first -> (3, 3) float64 rotation matrix.

    The same operations as scipy's ``Rotation.from_quat(q).as_matrix()`` (bitwise
    equal results, tested).
    """
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(4)
    x, y, z, w = (q / np.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])).tolist()
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.array([
        [x2 - y2 - z2 + w2, 2.0 * (xy - zw), 2.0 * (xz + yw)],
        [2.0 * (xy + zw), -x2 + y2 - z2 + w2, 2.0 * (yz - xw)],
        [2.0 * (xz - yw), 2.0 * (yz + xw), -x2 - y2 + z2 + w2],
    ], dtype=np.float64)


def quats_xyzw_to_matrices(quat_xyzw: np.ndarray) -> np.ndarray:
    """(N, 4) quaternions (x, y, z, w), normalized first -> (N, 3, 3) float64 rotations
    (the operations of ``quat_xyzw_to_matrix``, row by row)."""
    q = np.asarray(quat_xyzw, dtype=np.float64).reshape(-1, 4)
    q = q / np.sqrt((q * q).sum(axis=1, keepdims=True))
    x, y, z, w = q.T
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return np.stack([
        np.stack([x2 - y2 - z2 + w2, 2.0 * (xy - zw), 2.0 * (xz + yw)], axis=-1),
        np.stack([2.0 * (xy + zw), -x2 + y2 - z2 + w2, 2.0 * (yz - xw)], axis=-1),
        np.stack([2.0 * (xz - yw), 2.0 * (yz + xw), -x2 - y2 + z2 + w2], axis=-1),
    ], axis=1)


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (x, y, z, w) with w >= 0 (Shepperd's method:
    the largest of w, x, y, z is computed from the diagonal, the rest from it)."""
    m = np.asarray(R, dtype=np.float64).reshape(3, 3)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    cands = (tr, m[0, 0], m[1, 1], m[2, 2])
    i = int(np.argmax(cands))
    if i == 0:
        w = 0.5 * np.sqrt(max(1.0 + tr, 0.0))
        f = 0.25 / w
        q = np.array([(m[2, 1] - m[1, 2]) * f, (m[0, 2] - m[2, 0]) * f,
                      (m[1, 0] - m[0, 1]) * f, w])
    else:
        a = i - 1
        b, c = (a + 1) % 3, (a + 2) % 3
        v = np.zeros(3)
        v[a] = 0.5 * np.sqrt(max(1.0 + m[a, a] - m[b, b] - m[c, c], 0.0))
        f = 0.25 / v[a]
        v[b] = (m[b, a] + m[a, b]) * f
        v[c] = (m[c, a] + m[a, c]) * f
        q = np.array([v[0], v[1], v[2], (m[c, b] - m[b, c]) * f])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def quat_angles_deg(q1_xyzw: np.ndarray, q2_xyzw: np.ndarray) -> np.ndarray:
    """Angles in degrees between orientations given as (..., 4) xyzw quaternions.

    The seed paper's angle: q3 = q1 * conj(q2), theta = 2 acos(|w3|), computed as
    2 atan2(|vec(q3)|, |w3|) (both normalised first) so that it stays accurate near
    0 and 180 degrees. Sign-invariant (q and -q give the same angle), in [0, 180].
    Rows with a NaN (or a zero quaternion) give NaN.
    """
    q1 = np.asarray(q1_xyzw, dtype=np.float64)
    q2 = np.asarray(q2_xyzw, dtype=np.float64)
    if q1.shape != q2.shape or q1.shape[-1:] != (4,):
        raise ValueError(f"quaternion arrays must be (..., 4) of one shape: {q1.shape} vs "
                         f"{q2.shape}")
    with np.errstate(invalid="ignore", divide="ignore"):
        q1 = q1 / np.linalg.norm(q1, axis=-1, keepdims=True)
        q2 = q2 / np.linalg.norm(q2, axis=-1, keepdims=True)
    x1, y1, z1, w1 = np.moveaxis(q1, -1, 0)
    x2, y2, z2, w2 = -q2[..., 0], -q2[..., 1], -q2[..., 2], q2[..., 3]  # conj(q2)
    w3 = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    x3 = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y3 = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z3 = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    vec = np.sqrt(x3 * x3 + y3 * y3 + z3 * z3)
    return np.degrees(2.0 * np.arctan2(vec, np.abs(w3)))


def quat_angle_deg(q1_xyzw: np.ndarray, q2_xyzw: np.ndarray) -> float:
    """``quat_angles_deg`` of two single quaternions, as a float."""
    return float(quat_angles_deg(np.reshape(q1_xyzw, 4), np.reshape(q2_xyzw, 4)))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a 3x3 rotation matrix, in [0, 180] degrees.

    atan2(|axis part|, cos part) stays accurate near 0 and 180 degrees (arccos of the
    trace alone does not).
    """
    R = np.asarray(R, dtype=np.float64)
    sin_part = 0.5 * np.sqrt((R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2
                             + (R[1, 0] - R[0, 1]) ** 2)
    cos_part = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    return float(np.degrees(np.arctan2(sin_part, cos_part)))


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a^T R_b in degrees."""
    return rotation_angle_deg(np.asarray(R_a).T @ np.asarray(R_b))


def axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit axis (3,) and angle in degrees of a rotation matrix (axis z for identity)."""
    q = matrix_to_quat_xyzw(R)
    norm = float(np.linalg.norm(q[:3]))
    angle = 2.0 * np.arctan2(norm, q[3])
    axis = q[:3] / norm if norm > 1e-12 else np.array([0.0, 0.0, 1.0])
    return axis, float(np.degrees(angle))


RIGID_TOL = 1e-3  # |R^T R - I| and |det R - 1| above this: not a rotation


def rigidity_problem(T: np.ndarray, tol: float = RIGID_TOL) -> tuple[str, int] | None:
    """Why a 4x4 matrix is not a rigid transform (rotation + translation), with the
    0-based row to blame; None when it is one (R orthonormal and det R = +1 within
    ``tol``, last row 0 0 0 1 within 1e-6)."""
    M = np.asarray(T, dtype=np.float64).reshape(4, 4)
    if not np.isfinite(M).all():
        row = int(np.flatnonzero(~np.isfinite(M).all(axis=1))[0])
        return "holds a non-finite value", row
    if np.abs(M[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-6:
        return f"last row is {' '.join(f'{v:g}' for v in M[3])}, expected 0 0 0 1", 3
    R = M[:3, :3]
    off = float(np.abs(R.T @ R - np.eye(3)).max())
    if off > tol:
        return (f"rotation is not orthonormal (max |R^T R - I| = {off:.3g} > {tol:g}); "
                "is it a camera-to-world pose in metres?"), 0
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        return f"rotation has determinant {det:.4g}, expected +1 (a reflection)", 0
    return None


def matrix_to_pose_tum(T_world_cam_4x4: np.ndarray) -> np.ndarray:
    """4x4 T_world_cam -> (7,) tx ty tz qx qy qz qw (TUM order, qw >= 0)."""
    M = np.asarray(T_world_cam_4x4, dtype=np.float64).reshape(4, 4)
    return np.concatenate([M[:3, 3], matrix_to_quat_xyzw(M[:3, :3])])


def pose_tum_to_matrix(t_world_cam: np.ndarray) -> np.ndarray:
    """(7,) tx ty tz qx qy qz qw -> 4x4 T_world_cam."""
    p = np.asarray(t_world_cam, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(p[3:7])
    T[:3, 3] = p[:3]
    return T


def cam_from_world(t_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(7,) TUM pose -> (R_cam_world, t_cam_world) with X_cam = R X_world + t."""
    p = np.asarray(t_world_cam, dtype=np.float64)
    R_wc = quat_xyzw_to_matrix(p[3:7])
    return R_wc.T, -R_wc.T @ p[:3]


def cam_from_world_to_tum(R_cam_world: np.ndarray, t_cam_world: np.ndarray) -> np.ndarray:
    """(R, t) with X_cam = R X_world + t -> (7,) t_world_cam tx ty tz qx qy qz qw."""
    R_wc = np.asarray(R_cam_world, dtype=np.float64).T
    position = -R_wc @ np.asarray(t_cam_world, dtype=np.float64).reshape(3)
    return np.concatenate([position, matrix_to_quat_xyzw(R_wc)])


def camera_to_world(points_cam: np.ndarray, t_world_cam: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) -> world-frame points (N, 3) float64, metres.

    t_world_cam: (7,) tx ty tz qx qy qz qw. Equals scipy's
    ``Rotation.from_quat(q).apply(points) + t`` bit for bit (tested).
    """
    pose = np.asarray(t_world_cam, dtype=np.float64).reshape(7)
    pts = np.asarray(points_cam, dtype=np.float64).reshape(-1, 3)
    return pts @ quat_xyzw_to_matrix(pose[3:7]).T + pose[:3]


def world_to_camera(points_world: np.ndarray, t_world_cam: np.ndarray) -> np.ndarray:
    """World-frame points (N, 3) -> points (N, 3) float64 in the frame of the camera
    whose TUM pose is ``t_world_cam``."""
    pose = np.asarray(t_world_cam, dtype=np.float64).reshape(7)
    pts = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    return (pts - pose[:3]) @ quat_xyzw_to_matrix(pose[3:7])


def relative_rotation(t_world_m: np.ndarray, t_world_q: np.ndarray) -> np.ndarray:
    """R_q_m (X_q = R_q_m X_m + t) from the two TUM poses."""
    return quat_xyzw_to_matrix(t_world_q[3:7]).T @ quat_xyzw_to_matrix(t_world_m[3:7])


def pose_errors(est_t_world_cam: np.ndarray, gt_t_world_cam: np.ndarray):
    """Translation error (m) and rotation error (deg) between TUM poses.

    Inputs (7,) give two floats; (N, 7) give two (N,) arrays. Translation: distance
    of the camera centres, no alignment; rotation: ``quat_angles_deg``. A row with a
    NaN (no estimate, or no ground truth) gives NaN errors.
    """
    est = np.asarray(est_t_world_cam, dtype=np.float64)
    gt = np.asarray(gt_t_world_cam, dtype=np.float64)
    if est.shape != gt.shape or est.shape[-1:] != (7,):
        raise ValueError(f"pose arrays must be (..., 7) of one shape: {est.shape} vs "
                         f"{gt.shape}")
    trans = np.linalg.norm(est[..., :3] - gt[..., :3], axis=-1)
    rot = quat_angles_deg(est[..., 3:7], gt[..., 3:7])
    if est.ndim == 1:
        return float(trans), float(rot)
    return trans, rot


# ---------------------------------------------------------------------------- PnP


@dataclass
class PnPResult:
    """cam_from_world pose from 2D-3D matches; inliers index the input arrays."""

    R_cam_world: np.ndarray
    t_cam_world: np.ndarray
    inliers: np.ndarray
    reproj_rmse_px: float

    @property
    def t_world_cam(self) -> np.ndarray:
        return cam_from_world_to_tum(self.R_cam_world, self.t_cam_world)

    @property
    def n_inliers(self) -> int:
        return len(self.inliers)


def reprojection_errors_px(
    points_world: np.ndarray, points_px: np.ndarray, K: np.ndarray,
    R_cam_world: np.ndarray, t_cam_world: np.ndarray,
) -> np.ndarray:
    """Pixel distance (N,) between projected world points and undistorted observations.

    Points behind the camera get +inf.
    """
    X = np.asarray(points_world, np.float64) @ R_cam_world.T + t_cam_world.reshape(1, 3)
    z = X[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * X[:, 0] / z + K[0, 2]
        v = K[1, 1] * X[:, 1] / z + K[1, 2]
    err = np.hypot(u - points_px[:, 0], v - points_px[:, 1])
    err[~(z > 1e-6)] = np.inf
    return err


def solve_pnp(
    points_world: np.ndarray, points_px: np.ndarray, K: np.ndarray, *,
    ransac_px: float = 3.0, iterations: int = 300, confidence: float = 0.999,
    min_points: int = 6, refine: bool = True,
) -> PnPResult | None:
    """PnP with RANSAC (P3P samples) then least-squares refinement on the inliers.

    points_world (N, 3) metres, points_px (N, 2) undistorted pixels. Returns None
    if RANSAC finds no pose. The final inliers are re-selected with the refined pose.
    """
    obj = np.ascontiguousarray(points_world, dtype=np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(points_px, dtype=np.float64).reshape(-1, 1, 2)
    if len(obj) < max(4, min_points):
        return None
    try:
        ok, rvec, tvec, inliers = cv2.solvePnPRansac(
            obj, img, K, None, iterationsCount=iterations, reprojectionError=ransac_px,
            confidence=confidence, flags=cv2.SOLVEPNP_AP3P,
        )
    except cv2.error:
        return None
    if not ok or inliers is None or len(inliers) < 4:
        return None
    inl = inliers.reshape(-1)
    R = cv2.Rodrigues(rvec)[0]
    t = tvec.reshape(3)
    if refine:
        X, uv = obj.reshape(-1, 3), img.reshape(-1, 2)
        for _ in range(2):
            # least squares on the inliers from the RANSAC pose (OpenCV's Levenberg-Marquardt;
            # bench_libraries: the pose of our Gauss-Newton to 0.001 mm, faster)
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None,
                                              cv2.Rodrigues(R)[0], t.reshape(3, 1).copy())
            R, t = cv2.Rodrigues(rvec)[0], tvec.reshape(3)
            err = reprojection_errors_px(X, uv, K, R, t)
            new = np.flatnonzero(err <= ransac_px)
            if len(new) < 4:
                return None
            if np.array_equal(new, inl):
                break
            inl = new
    err = reprojection_errors_px(obj.reshape(-1, 3)[inl], img.reshape(-1, 2)[inl], K, R, t)
    return PnPResult(R, t, inl, float(np.sqrt(np.mean(err**2))))


@dataclass
class RefinedPose:
    """A refined cam_from_world pose, its inlier mask and its uncertainty.

    ``cov`` (6, 6): covariance of the perturbation (w, v) -- rotation vector rad, then
    translation m -- of the refinement, X_cam' = exp(w) X_cam + v (camera frame), from the
    inliers' information matrix (``refine_pose``). ``pose_cov`` is the same uncertainty of
    the camera-to-world pose, as a robot's state estimator takes it (ROS
    PoseWithCovariance): order (x, y, z, rx, ry, rz), the camera centre in the world frame
    (m), then the rotation vector of a perturbation of R_world_cam about the world axes
    (rad). It does not depend on where the world origin is.
    """

    R_cam_world: np.ndarray
    t_cam_world: np.ndarray
    inliers: np.ndarray
    cov: np.ndarray

    @property
    def pose_cov(self) -> np.ndarray:
        return pose_cov_world(self.cov, self.R_cam_world)

    @property
    def position_cov_m2(self) -> np.ndarray:
        """(3, 3) covariance of the camera centre in the world frame, m^2."""
        return self.pose_cov[:3, :3]

    @property
    def position_std_m(self) -> float:
        """The largest standard deviation of the camera centre along any direction."""
        return largest_std(self.position_cov_m2)

    @property
    def rotation_std_deg(self) -> float:
        """The largest standard deviation of the rotation about any axis, degrees."""
        return float(np.degrees(largest_std(self.pose_cov[3:, 3:])))


def pose_cov_world(cov_cam: np.ndarray, R_cam_world: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of the camera-to-world pose, order (x, y, z, rx, ry, rz) (see
    ``RefinedPose``), from ``cov_cam``, that of the perturbation (w, v) with
    R' = exp(w) R, t' = exp(w) t + v of the cam_from_world pose (R, t). The camera centre
    C = -R^T t moves by dC = -R^T v (exp(w) cancels: C' = -R^T exp(-w)(exp(w) t + v)), the
    world-frame rotation of R_world_cam = R^T by -R^T w."""
    cov_cam = np.asarray(cov_cam, np.float64)
    if not np.isfinite(cov_cam).all():
        return np.full((6, 6), np.inf)
    Rt = np.asarray(R_cam_world, np.float64).T
    J = np.zeros((6, 6))
    J[:3, 3:] = -Rt
    J[3:, :3] = -Rt
    out = J @ cov_cam @ J.T
    return 0.5 * (out + out.T)


def largest_std(cov: np.ndarray) -> float:
    """sqrt of the largest eigenvalue of a covariance (inf when it is not finite)."""
    cov = np.asarray(cov, np.float64)
    if not np.isfinite(cov).all():
        return float("inf")
    return float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0)))


CHI2_3DOF_95 = 7.815  # the 95 % quantile of chi-square with 3 degrees of freedom

# Kinect-style depth noise: sigma_z = k z^2 (Khoshelham & Elberink 2012: ~1.5 mm at 1 m,
# 4 cm at 5 m for the Kinect v1 that recorded TUM RGB-D and 7-Scenes). A physical figure of
# the sensor, not fitted to any of our data.
DEPTH_NOISE_PER_M = 0.0015


def depth_point_cov_world(points_cam: np.ndarray, sigma_px: np.ndarray | float,
                          fx: np.ndarray | float, fy: np.ndarray | float,
                          R_world_cam: np.ndarray, *,
                          depth_noise_per_m: float = DEPTH_NOISE_PER_M) -> np.ndarray:
    """(N, 3, 3) covariance (m^2, world frame) of 3D points back-projected from depth:
    points_cam (N, 3) in the frame of the camera that measured them (rotations
    R_world_cam (N, 3, 3) or (3, 3); focal lengths fx, fy scalars or (N,)), a depth error
    sigma_z = k z^2 along the pixel's ray (X = z (x_n, y_n, 1), so dX = (X / z) dz) and
    the keypoint's pixel error sigma_px (N,) across it (z sigma_px / f)."""
    Xc = np.asarray(points_cam, np.float64).reshape(-1, 3)
    z = Xc[:, 2]
    sig = np.asarray(sigma_px, np.float64)
    R = np.asarray(R_world_cam, np.float64)
    # R cov R^T = (k z^2)^2 (R ray)(R ray)^T + (z s / fx)^2 c0 c0^T + (z s / fy)^2 c1 c1^T,
    # with ray = X / z and c0, c1 the first two columns of R (the camera's x and y axes)
    ray = Xc / z[:, None]
    if R.ndim == 2:
        ray_w, c0, c1 = ray @ R.T, R[None, :, 0], R[None, :, 1]
    else:
        ray_w = np.einsum("nij,nj->ni", R, ray)
        c0, c1 = R[:, :, 0], R[:, :, 1]
    a = (depth_noise_per_m * z * z) ** 2
    b0 = (z * sig / np.asarray(fx, np.float64)) ** 2
    b1 = (z * sig / np.asarray(fy, np.float64)) ** 2
    return (_outer(a[:, None] * ray_w, ray_w) + _outer(b0[:, None] * c0, c0)
            + _outer(b1[:, None] * c1, c1))


def _outer(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3, 3) outer products of the rows of a and b (N, 3) (or (1, 3): broadcast)."""
    return a[:, :, None] * b[:, None, :]


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross products of (N, 3) arrays (np.cross, without its overhead)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


def _projection_rows(Xc: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two rows, (n, 3) each, of d(pixel) / d(camera-frame point) of the pinhole
    projection at Xc (n, 3)."""
    iz = 1.0 / Xc[:, 2]
    p0 = np.zeros_like(Xc)
    p1 = np.zeros_like(Xc)
    p0[:, 0] = K[0, 0] * iz
    p0[:, 2] = -K[0, 0] * Xc[:, 0] * iz * iz
    p1[:, 1] = K[1, 1] * iz
    p1[:, 2] = -K[1, 1] * Xc[:, 1] * iz * iz
    return p0, p1


def _jacobian(Xu: np.ndarray, W: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(2n, 6) d(whitened residual) / d(w, v) at camera-frame points Xu (n, 3), with the
    residuals' whitening matrices W (n, 2, 2), for X_cam' = exp(w) X_cam + v."""
    p0, p1 = _projection_rows(Xu, K)
    # for a row p of d(pixel)/dX: d/dv = p and d/dw = -p [X]_x = X x p
    j0 = np.concatenate([_cross(Xu, p0), p0], axis=1)
    j1 = np.concatenate([_cross(Xu, p1), p1], axis=1)
    J = np.empty((len(Xu), 2, 6))
    J[:, 0] = W[:, 0, 0, None] * j0 + W[:, 0, 1, None] * j1
    J[:, 1] = W[:, 1, 0, None] * j0 + W[:, 1, 1, None] * j1
    return J.reshape(-1, 6)


def _whiten(W: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(n, 2) whitened residuals W r of pixel residuals r (n, 2)."""
    return np.stack([W[:, 0, 0] * r[:, 0] + W[:, 0, 1] * r[:, 1],
                     W[:, 1, 0] * r[:, 0] + W[:, 1, 1] * r[:, 1]], axis=1)


def _pixel_residuals(X: np.ndarray, uv: np.ndarray, R: np.ndarray, t: np.ndarray,
                     K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame points (N, 3) and pixel residuals (N, 2) (+inf rows behind the camera)."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    Xc = X @ R.T + t
    z = Xc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.stack([fx * Xc[:, 0] / z + cx - uv[:, 0],
                      fy * Xc[:, 1] / z + cy - uv[:, 1]], axis=1)
    r[~(z > 1e-6)] = np.inf
    return Xc, r


def _whitening(Xc: np.ndarray, sig: np.ndarray, point_cov: np.ndarray | None, R: np.ndarray,
               K: np.ndarray) -> np.ndarray:
    """(N, 2, 2) W with W^T W = S^-1, S the covariance of a point's pixel residual: the
    keypoint's sigma_px^2 I plus, with ``point_cov`` (N, 3, 3, world frame), the map
    point's uncertainty projected into the image at camera-frame positions Xc. W is the
    inverse of S's lower Cholesky factor."""
    n = len(Xc)
    W = np.zeros((n, 2, 2))
    if point_cov is None:
        W[:, 0, 0] = W[:, 1, 1] = 1.0 / sig
        return W
    p0, p1 = _projection_rows(np.where(Xc[:, 2:3] > 1e-6, Xc, [0.0, 0.0, 1.0]), K)
    q0, q1 = p0 @ R, p1 @ R  # rows of d(pixel) / d(world point)
    c0 = np.einsum("nij,nj->ni", point_cov, q0)
    s00 = np.einsum("ni,ni->n", q0, c0) + sig ** 2
    s10 = np.einsum("ni,ni->n", q1, c0)
    s11 = np.einsum("ni,nij,nj->n", q1, point_cov, q1) + sig ** 2
    l00 = np.sqrt(s00)
    l10 = s10 / l00
    l11 = np.sqrt(s11 - l10 * l10)
    W[:, 0, 0] = 1.0 / l00
    W[:, 1, 0] = -l10 / (l00 * l11)
    W[:, 1, 1] = 1.0 / l11
    return W


def _gauss_newton(X: np.ndarray, uv: np.ndarray, W: np.ndarray, wts: np.ndarray,
                  use: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, delta: float,
                  iterations: int) -> tuple[np.ndarray, np.ndarray, bool]:
    """Up to ``iterations`` Gauss-Newton steps of the Huber-weighted (at ``delta``),
    whitened (``W``) reprojection error of the points ``use``; returns the pose and
    whether the last step was below 0.1 urad / 0.1 um."""
    for _ in range(iterations):
        Xc, r = _pixel_residuals(X, uv, R, t, K)
        ok = use & np.isfinite(r).all(axis=1)
        if ok.sum() < 4:
            break
        Xu, Wu = Xc[ok], W[ok]
        ru = _whiten(Wu, r[ok])
        J = _jacobian(Xu, Wu, K)
        e = np.linalg.norm(ru, axis=1)
        w = np.where(e <= delta, 1.0, delta / np.maximum(e, 1e-12)) * wts[ok]
        wr = np.repeat(w, 2)
        H = J.T @ (J * wr[:, None])
        g = J.T @ (wr * ru.reshape(-1))
        try:
            step = -np.linalg.solve(H + 1e-9 * np.eye(6), g)
        except np.linalg.LinAlgError:
            break
        dR = cv2.Rodrigues(step[:3])[0]
        R = dR @ R
        t = dR @ t + step[3:]
        if np.abs(step).max() < 1e-7:  # (0.1 urad, 0.1 um)
            return R, t, True
    return R, t, False


def refine_pose(
    points_world: np.ndarray, points_px: np.ndarray, K: np.ndarray, R_cam_world: np.ndarray,
    t_cam_world: np.ndarray, *, sigma_px: np.ndarray | float = 1.0, chi2: float = 5.991,
    weights: np.ndarray | float = 1.0, rounds: int = 3, iterations: int = 3,
    point_cov_world: np.ndarray | None = None,
) -> RefinedPose:
    """Robust Gauss-Newton refinement of a cam_from_world pose (ORB-SLAM's pose
    optimisation): a Huber kernel at sqrt(chi2), and ``rounds`` rounds that each
    re-classify points as inliers and refine on them. A point is an inlier when its
    pixel residual, scaled by ``sigma_px`` (per point: the keypoint's pyramid scale), has
    a squared norm <= chi2; points behind the camera are outliers. ``weights`` (per point)
    scale each point's share of the cost (e.g. 1/n for n observations of one keypoint).

    ``point_cov_world`` (N, 3, 3), m^2: the uncertainty of each 3D point (its noise
    model, ``depth_point_cov_world``). Projected into the image at the
    current pose and added to sigma_px^2, it weighs each residual by its whole
    uncertainty (a noisy far point counts less) and enters the covariance. It does not
    change which points are inliers.

    The covariance (``RefinedPose.cov``) is the inverse information matrix of the
    whitened residuals of the inliers, times their reduced chi-square (so that it
    follows the scatter observed, whatever the absolute scale of the noise given).

    points_world (N, 3) metres, points_px (N, 2) undistorted pixels.
    """
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    uv = np.asarray(points_px, np.float64).reshape(-1, 2)
    sig = np.ascontiguousarray(np.broadcast_to(np.asarray(sigma_px, np.float64), (len(X),)))
    wts = np.ascontiguousarray(np.broadcast_to(np.asarray(weights, np.float64), (len(X),)))
    pcov = (None if point_cov_world is None
            else np.asarray(point_cov_world, np.float64).reshape(-1, 3, 3))
    R = np.asarray(R_cam_world, np.float64).copy()
    t = np.asarray(t_cam_world, np.float64).reshape(3).copy()
    if kernels.enabled():  # the same loop compiled (kernels.refine_pose)
        R, t, inl, info, rss = kernels.refine_pose(X, uv, sig, wts, pcov, R, t, K, chi2,
                                                   rounds, iterations)
        cov = (_scaled_inverse(info, rss, float(wts[inl].sum())) if inl.sum() >= 4
               else np.full((6, 6), np.inf))
        return RefinedPose(R, t, inl, cov)
    delta = np.sqrt(chi2)
    inl = np.ones(len(X), bool)
    for _ in range(rounds):
        W = _whitening(X @ R.T + t, sig, pcov, R, K)
        R, t, converged = _gauss_newton(X, uv, W, wts, inl, R, t, K, delta, iterations)
        _, r = _pixel_residuals(X, uv, R, t, K)
        with np.errstate(invalid="ignore"):
            new_inl = (r ** 2).sum(axis=1) / sig ** 2 <= chi2
        settled = converged and np.array_equal(new_inl, inl)
        inl = new_inl
        if settled or inl.sum() < 4:  # (converged on the same inliers: no round would move)
            break
    return RefinedPose(R, t, inl, _covariance(X, uv, sig, pcov, wts, inl, R, t, K))


def pose_covariance(points_world: np.ndarray, points_px: np.ndarray, K: np.ndarray,
                    R_cam_world: np.ndarray, t_cam_world: np.ndarray, *,
                    sigma_px: np.ndarray | float = 1.0,
                    point_cov_world: np.ndarray | None = None) -> np.ndarray:
    """(6, 6) covariance of the perturbation (w, v) of a cam_from_world pose from the
    given correspondences (all inliers), as ``refine_pose`` computes it for its own."""
    X = np.asarray(points_world, np.float64).reshape(-1, 3)
    uv = np.asarray(points_px, np.float64).reshape(-1, 2)
    sig = np.ascontiguousarray(np.broadcast_to(np.asarray(sigma_px, np.float64), (len(X),)))
    pcov = (None if point_cov_world is None
            else np.asarray(point_cov_world, np.float64).reshape(-1, 3, 3))
    R = np.asarray(R_cam_world, np.float64)
    t = np.asarray(t_cam_world, np.float64).reshape(3)
    _, r = _pixel_residuals(X, uv, R, t, K)
    use = np.isfinite(r).all(axis=1)
    return _covariance(X, uv, sig, pcov, np.ones(len(X)), use, R, t, K)


def pose_difference(R_a: np.ndarray, t_a: np.ndarray, R_b: np.ndarray, t_b: np.ndarray
                    ) -> np.ndarray:
    """(6,) perturbation (w, v) that takes cam_from_world pose b to pose a
    (R_a = exp(w) R_b, t_a = exp(w) t_b + v), the parametrisation of ``RefinedPose.cov``."""
    dR = np.asarray(R_a, np.float64) @ np.asarray(R_b, np.float64).T
    w = cv2.Rodrigues(dR)[0].reshape(3)
    v = np.asarray(t_a, np.float64).reshape(3) - dR @ np.asarray(t_b, np.float64).reshape(3)
    return np.concatenate([w, v])


def _covariance(X: np.ndarray, uv: np.ndarray, sig: np.ndarray, pcov: np.ndarray | None,
                wts: np.ndarray, use: np.ndarray, R: np.ndarray, t: np.ndarray,
                K: np.ndarray) -> np.ndarray:
    """(6, 6) covariance of (w, v) from the inliers ``use`` (see ``refine_pose``); inf
    with fewer than 4."""
    if use.sum() < 4:
        return np.full((6, 6), np.inf)
    Xc, r = _pixel_residuals(X[use], uv[use], R, t, K)
    W = _whitening(Xc, sig[use], None if pcov is None else pcov[use], R, K)
    J = _jacobian(Xc, W, K)
    info = J.T @ (J * np.repeat(wts[use], 2)[:, None])
    rw = _whiten(W, r)
    return _scaled_inverse(info, float((wts[use] * (rw ** 2).sum(axis=1)).sum()),
                           float(wts[use].sum()))


def _scaled_inverse(info: np.ndarray, rss: float, weight_sum: float) -> np.ndarray:
    """The covariance: the inverse information matrix times the reduced chi-square of
    the residuals (weighted sum of squares rss over 2 * weight_sum - 6 degrees of
    freedom); inf when the information is singular."""
    scale = rss / max(2 * weight_sum - 6, 1.0)
    try:
        return np.linalg.inv(info) * scale
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.inf)


# ------------------------------------------------------------- homography / essential


@dataclass
class RelativePose:
    """Rotation R_q_m and unit translation direction from a two-view estimator."""

    R_q_m: np.ndarray
    translation_dir: np.ndarray
    n_inliers: int
    H: np.ndarray | None = None
    normal: np.ndarray | None = None
    degenerate: bool = False  # small baseline: rotation chosen without cheirality (E only)

    @property
    def rotation_deg(self) -> float:
        return rotation_angle_deg(self.R_q_m)

    @property
    def quat_xyzw(self) -> np.ndarray:
        return matrix_to_quat_xyzw(self.R_q_m)


def _normalized(points_px: np.ndarray, K: np.ndarray) -> np.ndarray:
    p = np.asarray(points_px, np.float64).reshape(-1, 2)
    return np.stack([(p[:, 0] - K[0, 2]) / K[0, 0], (p[:, 1] - K[1, 2]) / K[1, 1]], axis=1)


def _cheirality_support(R: np.ndarray, t: np.ndarray, before: np.ndarray,
                        after: np.ndarray) -> int:
    """How many normalized correspondences triangulate in front of both cameras
    (P1 = [I|0], P2 = [R|t])."""
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = np.hstack([R, t.reshape(3, 1)])
    X = cv2.triangulatePoints(P1, P2, before.T, after.T)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = X[:3] / X[3]
        z1 = X[2]
        z2 = (R @ X + t.reshape(3, 1))[2]
    return int(np.count_nonzero((z1 > 0) & (z2 > 0)))


def homography_pose(
    points_m_px: np.ndarray, points_q_px: np.ndarray, K_m: np.ndarray, K_q: np.ndarray, *,
    ransac_px: float = 3.0,
) -> RelativePose | None:
    """Relative rotation from a RANSAC homography (map view -> query), decomposed.

    H maps map-view pixels to query pixels, fitted with its own RANSAC on the given
    correspondences (the best view's ratio-tested matches). Of the (up to four)
    decompositions, the ones under which the inliers lie in front of both cameras
    (cv2.filterHomographyDecompByVisibleRefpoints) are kept; of those, the one whose
    inliers triangulate in front of both cameras most often is chosen, ties going to
    the plane normal that faces the camera most directly. Nothing but the
    homography's own evidence decides.
    """
    pm = np.asarray(points_m_px, np.float64).reshape(-1, 2)
    pq = np.asarray(points_q_px, np.float64).reshape(-1, 2)
    if len(pm) < 8:
        return None
    H, mask = cv2.findHomography(pm, pq, cv2.RANSAC, ransac_px, maxIters=2000, confidence=0.999)
    if H is None or mask is None or int(mask.sum()) < 8:
        return None
    inl = mask.reshape(-1).astype(bool)
    H_n = np.linalg.inv(K_q) @ H @ K_m
    n_sol, Rs, ts, normals = cv2.decomposeHomographyMat(H_n, np.eye(3))
    before = _normalized(pm[inl], K_m)
    after = _normalized(pq[inl], K_q)
    keep = list(range(n_sol))
    try:
        good = cv2.filterHomographyDecompByVisibleRefpoints(
            Rs, normals, before.reshape(-1, 1, 2), after.reshape(-1, 1, 2))
        if good is not None and len(good):
            keep = [int(i) for i in np.asarray(good).reshape(-1)]
    except cv2.error:
        pass

    def evidence(i: int) -> tuple[int, float]:
        support = _cheirality_support(np.asarray(Rs[i]), np.asarray(ts[i]).reshape(3),
                                      before, after)
        return support, abs(float(normals[i].reshape(3)[2]))

    best = max(keep, key=evidence)
    t = ts[best].reshape(3)
    norm = np.linalg.norm(t)
    return RelativePose(
        R_q_m=np.asarray(Rs[best]), translation_dir=t / norm if norm > 1e-12 else t,
        n_inliers=int(inl.sum()), H=H, normal=normals[best].reshape(3),
    )


def essential_pose(
    points_m_px: np.ndarray, points_q_px: np.ndarray, K_m: np.ndarray, K_q: np.ndarray, *,
    ransac_px: float = 1.0,
) -> RelativePose | None:
    """Relative rotation and translation direction from the essential matrix (RANSAC)."""
    nm = _normalized(points_m_px, K_m)
    nq = _normalized(points_q_px, K_q)
    if len(nm) < 8:
        return None
    f = 0.5 * (K_q[0, 0] + K_q[1, 1])
    try:
        # USAC (OpenCV >= 4.5) is 2-3x faster than classic RANSAC here
        method = getattr(cv2, "USAC_DEFAULT", cv2.RANSAC)
        E, mask = cv2.findEssentialMat(nm, nq, np.eye(3), method=method, prob=0.999,
                                       threshold=ransac_px / f, maxIters=1000)
    except cv2.error:
        return None
    if E is None or mask is None or E.shape[0] < 3 or E.shape[1] != 3:
        return None
    E = E[:3]  # several solutions may be stacked; the first is the best scored
    n_inliers = int(mask.sum())
    n_good, R, t, _ = cv2.recoverPose(E, nm, nq, np.eye(3), mask=mask.copy())
    degenerate = False
    if n_good < max(5, n_inliers // 2):
        # Cheirality is inconclusive: the baseline is too small against the scene depth
        # (neighbouring views a centimetre apart) for triangulated points to tell the
        # twisted-pair solutions apart. Keep the smaller of the two rotations of E (views
        # that share features do not differ by ~180 degrees) and flag the result.
        R1, R2, t = cv2.decomposeEssentialMat(E)
        R = R1 if rotation_angle_deg(R1) <= rotation_angle_deg(R2) else R2
        degenerate = True
        if n_inliers < 8:
            return None
    t = t.reshape(3)
    return RelativePose(R_q_m=R, translation_dir=t / max(np.linalg.norm(t), 1e-12),
                        n_inliers=max(int(n_good), n_inliers if degenerate else 0),
                        degenerate=degenerate)
