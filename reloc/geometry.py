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
from scipy.spatial.transform import Rotation

# ----------------------------------------------------------------------- rotations


def quat_angle_deg(q1_xyzw: np.ndarray, q2_xyzw: np.ndarray) -> float:
    """The paper's angle between two orientations: q3 = q1 * conj(q2), theta = 2 acos(|w3|).

    Sign-invariant (q and -q give the same theta); result in [0, 180] degrees.
    """
    q1 = np.asarray(q1_xyzw, dtype=np.float64)
    q2 = np.asarray(q2_xyzw, dtype=np.float64)
    q1 = q1 / np.linalg.norm(q1)
    q2 = q2 / np.linalg.norm(q2)
    x1, y1, z1, w1 = q1
    x2, y2, z2, w2 = -q2[0], -q2[1], -q2[2], q2[3]  # conj(q2)
    w3 = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    # |w3| = |<q1, q2>|; 2 acos is ill-conditioned near 0, use atan2 of the vector part
    x3 = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    y3 = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    z3 = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2
    vec = np.sqrt(x3 * x3 + y3 * y3 + z3 * z3)
    return float(np.degrees(2.0 * np.arctan2(vec, abs(w3))))


def rotation_angle_deg(R: np.ndarray) -> float:
    """Rotation angle of a 3x3 rotation matrix, in [0, 180] degrees.

    atan2(|axis part|, cos part) stays accurate near 0 and 180 degrees (arccos of the
    trace alone does not), and is ~30x cheaper than going through scipy.
    """
    R = np.asarray(R, dtype=np.float64)
    sin_part = 0.5 * np.sqrt((R[2, 1] - R[1, 2]) ** 2 + (R[0, 2] - R[2, 0]) ** 2
                             + (R[1, 0] - R[0, 1]) ** 2)
    cos_part = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    return float(np.degrees(np.arctan2(sin_part, cos_part)))


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Angle of R_a^T R_b in degrees."""
    return rotation_angle_deg(np.asarray(R_a).T @ np.asarray(R_b))


def matrix_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """3x3 rotation -> unit quaternion (x, y, z, w) with w >= 0."""
    q = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_quat()
    return -q if q[3] < 0 else q


def quat_xyzw_to_matrix(q_xyzw: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(np.asarray(q_xyzw, dtype=np.float64)).as_matrix()


def axis_angle(R: np.ndarray) -> tuple[np.ndarray, float]:
    """Unit axis (3,) and angle in degrees of a rotation matrix (axis z for identity)."""
    rotvec = Rotation.from_matrix(np.asarray(R, dtype=np.float64)).as_rotvec()
    angle = float(np.linalg.norm(rotvec))
    axis = rotvec / angle if angle > 1e-12 else np.array([0.0, 0.0, 1.0])
    return axis, float(np.degrees(angle))


def pose_tum_to_matrix(t_world_cam: np.ndarray) -> np.ndarray:
    """(7,) tx ty tz qx qy qz qw -> 4x4 T_world_cam."""
    p = np.asarray(t_world_cam, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = quat_xyzw_to_matrix(p[3:7])
    T[:3, 3] = p[:3]
    return T


def cam_from_world_to_tum(R_cam_world: np.ndarray, t_cam_world: np.ndarray) -> np.ndarray:
    """(R, t) with X_cam = R X_world + t -> (7,) t_world_cam tx ty tz qx qy qz qw."""
    R_wc = np.asarray(R_cam_world, dtype=np.float64).T
    position = -R_wc @ np.asarray(t_cam_world, dtype=np.float64).reshape(3)
    return np.concatenate([position, matrix_to_quat_xyzw(R_wc)])


def relative_rotation(t_world_m: np.ndarray, t_world_q: np.ndarray) -> np.ndarray:
    """R_q_m (X_q = R_q_m X_m + t) from the two TUM poses."""
    return quat_xyzw_to_matrix(t_world_q[3:7]).T @ quat_xyzw_to_matrix(t_world_m[3:7])


def pose_errors(est_t_world_cam: np.ndarray, gt_t_world_cam: np.ndarray) -> tuple[float, float]:
    """Translation error (m) and rotation error (deg) between two TUM poses."""
    est = np.asarray(est_t_world_cam, dtype=np.float64)
    gt = np.asarray(gt_t_world_cam, dtype=np.float64)
    return float(np.linalg.norm(est[:3] - gt[:3])), quat_angle_deg(est[3:7], gt[3:7])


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
    """PnP with RANSAC (P3P samples) then Levenberg-Marquardt refinement on the inliers.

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
        for _ in range(2):
            rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
            R = cv2.Rodrigues(rvec)[0]
            t = tvec.reshape(3)
            err = reprojection_errors_px(obj.reshape(-1, 3), img.reshape(-1, 2), K, R, t)
            new = np.flatnonzero(err <= ransac_px)
            if len(new) < 4:
                return None
            if np.array_equal(new, inl):
                break
            inl = new
    err = reprojection_errors_px(obj.reshape(-1, 3)[inl], img.reshape(-1, 2)[inl], K, R, t)
    return PnPResult(R, t, inl, float(np.sqrt(np.mean(err**2))))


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


def homography_pose(
    points_m_px: np.ndarray, points_q_px: np.ndarray, K_m: np.ndarray, K_q: np.ndarray, *,
    ransac_px: float = 3.0, reference_R: np.ndarray | None = None,
) -> RelativePose | None:
    """Relative rotation from a RANSAC homography (map view -> query), decomposed.

    H maps map-view pixels to query pixels. The decompositions are filtered by
    visibility (cv2.filterHomographyDecompByVisibleRefpoints: the inlier points
    lie in front of both cameras). Of what remains, the solution closest to
    ``reference_R`` (e.g. the essential-matrix rotation) is kept, or, without
    one, the one whose plane normal is most frontal.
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
    before = _normalized(pm[inl], K_m).reshape(-1, 1, 2)
    after = _normalized(pq[inl], K_q).reshape(-1, 1, 2)
    keep = list(range(n_sol))
    try:
        good = cv2.filterHomographyDecompByVisibleRefpoints(Rs, normals, before, after)
        if good is not None and len(good):
            keep = [int(i) for i in np.asarray(good).reshape(-1)]
    except cv2.error:
        pass
    if reference_R is not None:
        best = min(keep, key=lambda i: rotation_error_deg(Rs[i], reference_R))
    else:
        best = max(keep, key=lambda i: abs(float(normals[i].reshape(3)[2])))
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
