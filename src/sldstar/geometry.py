"""Camera and pose conventions, used everywhere else (one home for each formula).

Conventions (as pycolmap and Indoor-6 use them):
- A pose is ``cam_from_world``: rotation ``R`` (3, 3) and translation ``t`` (3,), ``x_cam = R @ x_world + t``.
  Indoor-6 ``*.pose.txt`` stores exactly ``[R | t]`` (the official code calls it ``C_T_G``).
- Intrinsics ``K`` (3, 3) in pixels; a pixel coordinate ``(x, y)`` has x to the right and y down.
- Units: metres for positions, degrees for angles in metrics.
- Rotations: matrices (3, 3); quaternions (w, x, y, z), scalar first as COLMAP and the official code; twists
  (translation, rotation vector) for the solver's updates.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """The 3x3 pinhole matrix K."""
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def to_camera(points_N3: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World points (N, 3) -> camera-frame points (N, 3)."""
    return np.asarray(points_N3) @ np.asarray(R).T + np.asarray(t)


def project(points_N3: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray):
    """Project world points (N, 3). Returns pixel coordinates (N, 2) and depth z (N,) in metres.

    Points behind the camera get finite but meaningless pixels; test ``z > 0`` yourself.
    """
    p = to_camera(points_N3, R, t)
    z = p[:, 2]
    safe_z = np.where(np.abs(z) < 1e-12, 1e-12, z)
    uv = (p[:, :2] / safe_z[:, None]) * np.array([K[0, 0], K[1, 1]]) + np.array([K[0, 2], K[1, 2]])
    return uv, z


def project_many(points_N3: np.ndarray, R_M33: np.ndarray, t_M3: np.ndarray, K_M33: np.ndarray):
    """Project N world points into M cameras at once. Returns uv (M, N, 2) and z (M, N)."""
    p = np.einsum("mij,nj->mni", R_M33, points_N3) + t_M3[:, None, :]
    z = p[..., 2]
    safe_z = np.where(np.abs(z) < 1e-12, 1e-12, z)
    f = np.stack([K_M33[:, 0, 0], K_M33[:, 1, 1]], -1)[:, None, :]
    c = np.stack([K_M33[:, 0, 2], K_M33[:, 1, 2]], -1)[:, None, :]
    uv = p[..., :2] / safe_z[..., None] * f + c
    return uv, z


def inside_image(uv_N2: np.ndarray, width: int, height: int) -> np.ndarray:
    """True where 0 <= x < width and 0 <= y < height."""
    x, y = uv_N2[..., 0], uv_N2[..., 1]
    return (x >= 0) & (x < width) & (y >= 0) & (y < height)


def bearings(uv_N2: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixel coordinates (N, 2) -> unit bearing vectors (N, 3) in the camera frame."""
    uv1 = np.concatenate([np.asarray(uv_N2, dtype=np.float64), np.ones((len(uv_N2), 1))], axis=1)
    rays = uv1 @ np.linalg.inv(K).T
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def camera_center(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Camera centre in world coordinates, C = -R^T t."""
    return -np.asarray(R).T @ np.asarray(t)


def angle_between_deg(a_N3: np.ndarray, b_N3: np.ndarray) -> np.ndarray:
    """Angle in degrees between corresponding vectors (N, 3) (need not be unit)."""
    a = a_N3 / np.linalg.norm(a_N3, axis=-1, keepdims=True)
    b = b_N3 / np.linalg.norm(b_N3, axis=-1, keepdims=True)
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Paper's Delta R = arccos((tr(R_gt^T R_est) - 1) / 2), in degrees."""
    c = (np.trace(np.asarray(R_gt).T @ np.asarray(R_est)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error_m(R_est, t_est, R_gt, t_gt) -> float:
    """Paper's Delta t = || R_est^T t_est - R_gt^T t_gt ||: camera-centre distance in metres."""
    return float(np.linalg.norm(camera_center(R_est, t_est) - camera_center(R_gt, t_gt)))


def pose_error(R_est, t_est, R_gt, t_gt) -> tuple[float, float]:
    """(rotation error in degrees, translation error in metres)."""
    return rotation_error_deg(R_est, R_gt), translation_error_m(R_est, t_est, R_gt, t_gt)


def is_rotation(R: np.ndarray, tol: float = 1e-3) -> bool:
    """True if R is orthonormal with determinant +1 (within tol)."""
    R = np.asarray(R, dtype=np.float64)
    return R.shape == (3, 3) and np.allclose(R @ R.T, np.eye(3), atol=tol) and abs(np.linalg.det(R) - 1) < tol


def quat_wxyz_to_matrix(q) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> rotation matrix (normalises q)."""
    w, x, y, z = np.asarray(q, dtype=np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) -> unit quaternion (w, x, y, z) (COLMAP's order), or four NaNs for a non-finite R (a
    failed pose)."""
    R = np.asarray(R, dtype=np.float64)
    if not np.all(np.isfinite(R)):
        return np.full(4, np.nan)
    return Rotation.from_matrix(R).as_quat(scalar_first=True)


def skew(v: np.ndarray) -> np.ndarray:
    """The cross-product matrix [v]_x (3, 3) of a 3-vector: ``skew(v) @ w == np.cross(v, w)``."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def se3_exp(delta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exponential map of a twist (rho (3), phi (3)) -> (R (3, 3), t (3,)); rho translation, phi rotation vector
    (radians)."""
    rho, phi = delta[:3], delta[3:]
    theta = float(np.linalg.norm(phi))
    W = skew(phi)
    W2 = W @ W
    if theta < 1e-8:
        # Taylor expansions of the Rodrigues and left-Jacobian coefficients.
        a, b, c = 1.0 - theta**2 / 6.0, 0.5 - theta**2 / 24.0, 1.0 / 6.0 - theta**2 / 120.0
    else:
        a = np.sin(theta) / theta
        b = (1.0 - np.cos(theta)) / theta**2
        c = (theta - np.sin(theta)) / theta**3
    R = np.eye(3) + a * W + b * W2
    V = np.eye(3) + b * W + c * W2
    return R, V @ rho


def look_at(eye, target, up=(0.0, 0.0, 1.0)):
    """cam_from_world (R, t) of a camera at ``eye`` looking at ``target`` (x right, y down, z forward)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return R, -R @ eye


def resized_size(width: int, height: int, downsample: int = 1, multiple: int = 32) -> tuple[int, int]:
    """Indoor-6 resize rule: W' = (W // (multiple*s)) * multiple, same for H (1280x720, s=2 -> 640x352)."""
    return (width // (multiple * downsample)) * multiple, (height // (multiple * downsample)) * multiple


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K after stretching the image by sx horizontally and sy vertically (fx, cx by sx; fy, cy by sy)."""
    S = np.diag([sx, sy, 1.0])
    return S @ np.asarray(K, dtype=np.float64)
