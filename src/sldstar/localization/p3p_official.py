"""The official SLD* pose solver (3dv24 ``P3PKe_Ransac`` + ``RunPnPNL``), as reference and compat mode.

What it does (``utils/pnp.py``; docs/official_code.md §9):

- 125 RANSAC iterations, no early exit. Each draws the 4 correspondences with the largest
  ``exp(w_i) * U_i(0, 1)`` (weighted random sampling, not PROSAC), solves P3P (Ke & Roumeliotis, CVPR'17,
  algebraic quartic) on the first 3 and keeps the first real root whose pose makes all 4 sample bearings
  agree within the threshold.
- Inlier iff ``normalize(R X + t) . b > 1 - tau`` with tau = 1e-3 (angular error < 2.56 deg); points behind
  the camera fail automatically. Hypothesis score = sum of the inliers' weights; the best (strictly
  greater) wins.
- Refinement on that fixed inlier set (>= 4 inliers): ``scipy.optimize.least_squares`` over
  z = [t (3), q (4, w x y z, normalised inside the residual)], residuals
  ``w_i * (normalize(R X_i + t) - b_i)`` (3 per inlier), Huber loss with f_scale 1e-3 applied per
  component, ftol 1e-4, xtol 1e-8, max_nfev 50, TRF with a finite-difference Jacobian.

This is the slow baseline of ``benchmarks/bench_solver.py``: plain NumPy with the official per-hypothesis
Python loop. Two deliberate differences, neither of which changes the result: the randomness comes from an
explicit ``numpy.random.Generator`` (the official code used the global NumPy state) and the refinement
residual is evaluated with array operations instead of the official per-point Python loop (so the
baseline is, if anything, faster than the original).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from sldstar.geometry import matrix_to_quat_wxyz, quat_wxyz_to_matrix

OFFICIAL_ITERATIONS = 125
OFFICIAL_COS_TOLERANCE = 1e-3  # tau: inlier iff 1 - cos(angle) < tau
OFFICIAL_HUBER_SCALE = 1e-3  # least_squares f_scale, in unit-bearing units
SAMPLE_SIZE = 4
# Degeneracy guards of the official P3P (``utils/pnp.py`` ``P3PKe``): |w1 - w2|, |b1 x b2|, |k3 . b3|, delta.
_P3P_DEGENERACY_EPS = 1e-4


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def p3p_ke(bearings_33: np.ndarray, points_33: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """P3P of Ke & Roumeliotis (CVPR 2017): all poses mapping 3 world points onto 3 bearing rays.

    Args:
        bearings_33: (3, 3) unit bearing vectors in the camera frame, one per row.
        points_33: (3, 3) corresponding world points, one per row.

    Returns:
        A list of cam_from_world poses (R (3, 3), t (3,)), in the order of the quartic's real roots
        (``numpy.roots`` order, as the official code); empty for the official degenerate cases.
    """
    b1, b2, b3 = np.asarray(bearings_33, dtype=np.float64)
    w1, w2, w3 = np.asarray(points_33, dtype=np.float64)

    # World frame attached to the first two points (k1 along w1 - w2).
    u0 = w1 - w2
    norm_u0 = np.linalg.norm(u0)
    if norm_u0 < _P3P_DEGENERACY_EPS:
        return []
    k1 = u0 / norm_u0
    # Camera frame attached to the first two bearings (k3 normal to their plane).
    k3 = np.cross(b1, b2)
    norm_k3 = np.linalg.norm(k3)
    if norm_k3 < _P3P_DEGENERACY_EPS:
        return []
    k3 = k3 / norm_k3
    tz = np.cross(b1, k3)
    v1 = np.cross(b1, b3)
    v2 = np.cross(b2, b3)

    u1 = w1 - w3
    u1_k1 = u1 @ k1
    k3_b3 = k3 @ b3
    if abs(k3_b3) < _P3P_DEGENERACY_EPS:
        return []
    n1 = np.cross(u1, k1)
    delta = np.linalg.norm(n1)
    if delta < _P3P_DEGENERACY_EPS:
        return []
    n1 = n1 / delta

    # Coefficients of the two constraint equations in (cos theta1, sin theta1, cos theta3, sin theta3).
    f11 = delta * k3_b3
    f13 = delta * (k3 @ v1)
    f15 = -u1_k1 * k3_b3
    u2_k1 = u1_k1 - norm_u0
    f21 = tz @ v2
    f22 = norm_k3 * k3_b3
    f23 = k3 @ v2
    f24 = u2_k1 * f22
    f25 = -u2_k1 * f21
    f21, f22, f23 = delta * f21, delta * f22, delta * f23

    g1 = f13 * f22
    g2 = f13 * f25 - f15 * f23
    g3 = f11 * f23 - f13 * f21
    g4 = -f13 * f24
    g5 = f11 * f22
    g6 = f11 * f25 - f15 * f21
    g7 = -f15 * f24
    quartic = np.array([
        g5 * g5 + g1 * g1 + g3 * g3,
        2.0 * (g5 * g6 + g1 * g2 + g3 * g4),
        g6 * g6 + 2.0 * g5 * g7 + g2 * g2 + g4 * g4 - g1 * g1 - g3 * g3,
        2.0 * (g6 * g7 - g1 * g2 - g3 * g4),
        g7 * g7 - g2 * g2 - g4 * g4,
    ])
    if not np.all(np.isfinite(quartic)):
        return []

    world_basis = np.stack([k1, n1, np.cross(k1, n1)], axis=1)  # columns
    camera_basis = np.stack([b1, k3, tz], axis=0)  # rows
    b3_scaled = (delta / k3_b3) * b3
    poses = []
    for root in np.roots(quartic):
        # LAPACK returns real eigenvalues with an exactly zero imaginary part; the official test is exact.
        if np.imag(root) != 0:
            continue
        cos1 = float(np.real(root))
        if abs(cos1) > 1.0:
            continue
        sin1 = np.sqrt(1.0 - cos1 * cos1)
        if k3_b3 < 0:
            sin1 = -sin1
        scale3 = sin1 / ((g5 * cos1 + g6) * cos1 + g7)
        cos3 = scale3 * (g1 * cos1 + g2)
        sin3 = scale3 * (g3 * cos1 + g4)
        C13 = np.array([
            [cos3, 0.0, -sin3],
            [sin1 * sin3, cos1, sin1 * cos3],
            [cos1 * sin3, -sin1, cos1 * cos3],
        ])
        R = (world_basis @ C13 @ camera_basis).T
        t = sin1 * b3_scaled - R @ w3
        poses.append((R, t))
    return poses


def bearing_inliers(R: np.ndarray, t: np.ndarray, bearings_D3: np.ndarray, points_D3: np.ndarray,
                    cos_tolerance: float) -> np.ndarray:
    """Official inlier test: ``normalize(R X + t) . b > 1 - tau`` (points behind the camera fail)."""
    predicted = _unit(points_D3 @ R.T + t)
    return np.sum(predicted * bearings_D3, axis=1) > 1.0 - cos_tolerance


def official_ransac(
    bearings_D3: np.ndarray,
    points_D3: np.ndarray,
    weights_D: np.ndarray,
    rng: np.random.Generator,
    iterations: int = OFFICIAL_ITERATIONS,
    cos_tolerance: float = OFFICIAL_COS_TOLERANCE,
):
    """The official weighted-sampling P3P RANSAC (``P3PKe_Ransac``).

    Args:
        bearings_D3: (D, 3) unit bearings; points_D3: (D, 3) world points; weights_D: (D,) weights w.
        rng: source of the U(0, 1) draws.
        iterations: number of hypotheses (no early exit).
        cos_tolerance: tau of the inlier test (1 - cos of the angular error).

    Returns:
        (R, t, inliers (D,) bool), or (None, None, all-False) when no hypothesis was found.
    """
    num = len(points_D3)
    best_R, best_t = None, None
    best_inliers = np.zeros(num, dtype=bool)
    best_score = 0.0
    if num < SAMPLE_SIZE:
        return best_R, best_t, best_inliers
    priority = np.exp(weights_D)
    for _ in range(iterations):
        sample = np.argpartition(priority * rng.random(num), -SAMPLE_SIZE)[-SAMPLE_SIZE:]
        sample_bearings, sample_points = bearings_D3[sample], points_D3[sample]
        hypothesis = None
        for R, t in p3p_ke(sample_bearings[:3], sample_points[:3]):
            if bearing_inliers(R, t, sample_bearings, sample_points, cos_tolerance).all():
                hypothesis = (R, t)
                break
        if hypothesis is None:
            continue
        inliers = bearing_inliers(*hypothesis, bearings_D3, points_D3, cos_tolerance)
        score = float(np.sum(weights_D[inliers]))
        if score > best_score:
            best_R, best_t = hypothesis
            best_inliers, best_score = inliers, score
    return best_R, best_t, best_inliers


def official_refine(
    R: np.ndarray,
    t: np.ndarray,
    bearings_D3: np.ndarray,
    points_D3: np.ndarray,
    weights_D: np.ndarray,
    huber_scale: float = OFFICIAL_HUBER_SCALE,
) -> tuple[np.ndarray, np.ndarray]:
    """The official non-linear refinement (``RunPnPNL``) on a fixed set of correspondences.

    Args:
        R, t: initial cam_from_world pose; bearings_D3, points_D3, weights_D: the inliers only.
        huber_scale: least_squares ``f_scale`` of the per-component Huber loss.

    Returns:
        The refined (R (3, 3), t (3,)).
    """
    q0 = matrix_to_quat_wxyz(R)

    def residuals(z: np.ndarray) -> np.ndarray:
        rotation = quat_wxyz_to_matrix(z[3:])  # normalises q, as the official code
        predicted = _unit(points_D3 @ rotation.T + z[:3])
        return (weights_D[:, None] * (predicted - bearings_D3)).ravel()

    result = least_squares(residuals, np.concatenate([t, q0]), loss="huber", f_scale=huber_scale,
                           ftol=1e-4, xtol=1e-8, max_nfev=50, method="trf")
    return quat_wxyz_to_matrix(result.x[3:]), result.x[:3].copy()
