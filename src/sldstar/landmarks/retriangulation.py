"""Landmark 3D points re-triangulated from a trained ensemble's own detections in the posed mapping images.

The networks learn to fire on what a landmark looks like; their labels are the projections of its SfM point,
triangulated from SIFT keypoints with their own small bias (about 1 cm on the synthetic scenes). A label that is off
the visual feature by a view-dependent amount cannot be learnt; the network fires where the feature is. So on
held-out images its detections agree better with a point triangulated from its detections than with the SfM point it
was trained on: each landmark's point is moved to the one that best explains its detections in the mapping images
(known poses), a robust least-squares triangulation started at the SfM point, with detections more than
``gate_px`` from the SfM point's projection left out (another landmark, or the wrong copy of a repeated texture).

Not in the paper (its localizer uses the SfM points); measured on the val sessions of four synthetic scenes in
docs/cpu_training.md ("Landmarks re-triangulated from the detections"). The geometry is scipy's Huber
least squares; what is written here is only the gating and the bookkeeping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from sldstar.geometry import project_many

# Chosen on the val sessions (docs/cpu_training.md): 3 / 5 / 8 / 12 px gates, 5 px the best.
GATE_PX = 5.0
HUBER_SCALE_PX = 2.0
MIN_VIEWS = 3


@dataclass
class Retriangulation:
    """xyz (N, 3) the landmarks' points (metres, world frame): re-triangulated where ``num_views`` >= MIN_VIEWS,
    else the input point; num_views (N,) the detections each was triangulated from (0: kept as it was)."""

    xyz: np.ndarray
    num_views: np.ndarray


def retriangulate(xyz_N3: np.ndarray, uv_nN2: np.ndarray, detected_nN: np.ndarray, R_n33: np.ndarray,
                  t_n3: np.ndarray, K_n33: np.ndarray, gate_px: float = GATE_PX,
                  scale_px: float = HUBER_SCALE_PX, min_views: int = MIN_VIEWS) -> Retriangulation:
    """Each landmark's point from its detections in n posed images.

    Args:
        xyz_N3: the N landmarks' current (SfM) points, metres; the start and the gate's reference.
        uv_nN2: detections in pixels of the images K describes; detected_nN: which of them count (v > threshold).
        R_n33, t_n3: the images' cam_from_world poses; K_n33: their intrinsics.
        gate_px: detections farther than this from the current point's projection are left out.
        scale_px: Huber scale of the reprojection error; min_views: fewer gated detections keep the point.
    """
    xyz_N3 = np.asarray(xyz_N3, dtype=np.float64)
    uv_nN2 = np.asarray(uv_nN2, dtype=np.float64)
    n, N = detected_nN.shape
    if uv_nN2.shape != (n, N, 2) or xyz_N3.shape != (N, 3) or len(R_n33) != n or len(t_n3) != n or len(K_n33) != n:
        raise ValueError(f"retriangulate: xyz {xyz_N3.shape}, uv {uv_nN2.shape}, detected {detected_nN.shape}, "
                         f"{len(R_n33)} / {len(t_n3)} / {len(K_n33)} poses / translations / intrinsics do not agree "
                         "(expected (N, 3), (n, N, 2), (n, N) and n each)")
    projected, depth = project_many(xyz_N3, R_n33, t_n3, K_n33)  # (n, N, 2), (n, N)
    near = np.linalg.norm(projected - uv_nN2, axis=2) < gate_px
    use = np.asarray(detected_nN, dtype=bool) & near & (depth > 0) & np.isfinite(uv_nN2).all(2)
    xyz = xyz_N3.copy()
    num_views = np.zeros(N, dtype=int)
    for k in np.flatnonzero(use.sum(0) >= min_views):
        rows = np.flatnonzero(use[:, k])
        R, t, K, uv = R_n33[rows], t_n3[rows], K_n33[rows], uv_nN2[rows, k]

        def residuals(X, R=R, t=t, K=K, uv=uv):
            return (project_many(X[None], R, t, K)[0][:, 0] - uv).ravel()

        xyz[k] = least_squares(residuals, xyz_N3[k], loss="huber", f_scale=scale_px).x
        num_views[k] = len(rows)
    return Retriangulation(xyz=xyz, num_views=num_views)
