"""Weighted robust camera pose from 2D-3D landmark matches (paper: "Weighted pose estimation").

Each detection d has a pixel uv_d, a world point X_d and a heatmap peak v_d. Callers turn the peaks into
weights w_d = v_d ** e with ``detection_weights(peak, cfg.weight_exponent)`` (e = 2 in the paper, Table 3)
and the solver uses them twice, as the paper does:

1. robust estimation: the matches are sorted by w, highest first, and PROSAC draws its samples from the
   top of that order (``method="prosac"``: OpenCV USAC with ``sampler=SAMPLING_PROSAC``, reprojection
   threshold in pixels);
2. pose optimisation: :func:`refine_pose_weighted` minimises sum_d w_d * rho(||reprojection error_d||^2)
   over the inliers (Levenberg-Marquardt on se(3), robust loss rho). The inliers are first re-selected at
   wider thresholds, f x the RANSAC threshold for each f of ``refine_threshold_factors`` (widest first), each
   time followed by a refinement, then at the RANSAC threshold itself until they stop changing (at most 3
   rounds): the shrinking threshold of LO-RANSAC's iterative least squares (Lebeda, Matas, Chum, "Fixing the
   Locally Optimized RANSAC", BMVC 2012). A minimal-sample pose can fit the far landmarks and miss the near
   ones by more than the threshold; refined on the far ones alone, it stays where it is.

``ransac_samplers`` (not in the paper) runs the robust estimation once per sampler given, each followed by the
refinement, and keeps the pose with the most inliers (ties: the larger sum of inlier weights). PROSAC alone can
settle on a wrong pose when the highest-weighted detections are confident false ones that agree with each other
(a repeated structure seen from where no training camera stood): its progressive sampling stops before it draws
from the lower-weighted true detections, whatever the iteration budget. A second, uniform run samples those too.

``groups`` (not in the paper): matches of one landmark at several image positions (the candidates across input
scales, sldstar.localization.detections) share a group; the inliers keep at most one match a group, the one the
pose reprojects best, so that the refinement and the inlier count see each landmark once whichever of its
positions RANSAC agreed with.

``method="official"`` runs the official 3dv24 baseline instead (weighted-sampling P3P RANSAC in bearing
space + scipy refinement, :mod:`sldstar.localization.p3p_official`). ``method="poselib"`` uses
PoseLib's LO-RANSAC with progressive sampling when the optional ``poselib`` package is installed.

Every solver failure (too few matches, NaNs, degenerate geometry, RANSAC finding nothing) is returned as a
:class:`PoseResult` with ``success=False`` and a ``reason``; only a malformed call (wrong shapes, bad
config) raises :class:`SolverInputError`.
"""

from __future__ import annotations

import importlib.util
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from sldstar.geometry import bearings, is_rotation, project, se3_exp
from sldstar.localization import p3p_official

SOLVER_METHODS = ("prosac", "poselib", "official")
#: How a RANSAC run draws its minimal samples: "prosac" from the top of the weight order (the paper), "uniform"
#: from all matches alike (plain RANSAC).
RANSAC_SAMPLERS = ("prosac", "uniform")
REFINE_LOSSES = ("huber", "cauchy", "l2")
# A pose from fewer correspondences is not determined (P3P has up to 4 solutions).
MIN_CORRESPONDENCES = 4
# Refine, re-select the inliers under the refined pose, and refine again until they stop changing.
MAX_REFINE_ROUNDS = 3
# Chosen on the val sessions of four synthetic scenes (docs/cpu_training.md, "The solver's inlier schedule").
DEFAULT_REFINE_THRESHOLD_FACTORS = (4.0, 3.0, 2.0, 1.5)
# Residual norm (pixels) charged to a point that a refinement step moves behind the camera, so that
# such steps raise the cost and are rejected.
_BEHIND_CAMERA_RESIDUAL_PX = 1e6
_MIN_DEPTH = 1e-9
# LM stops when a step moves the pose by less than this (metres / radians: far below any pose error
# we measure) or lowers the cost by less than this fraction.
_STEP_TOLERANCE = 1e-9
_COST_TOLERANCE = 1e-10


class SolverInputError(ValueError):
    """A solver call or SolverConfig is malformed (wrong shapes or unknown options)."""


@dataclass
class SolverConfig:
    """Pose solver settings (Hydra keys ``solver.*``).

    Attributes:
        method: "prosac" (OpenCV USAC PROSAC + our weighted refinement), "poselib" (optional package,
            progressive sampling + our weighted refinement) or "official" (the 3dv24 P3P baseline).
        ransac_threshold_px: RANSAC inlier threshold on the reprojection error, pixels of the image the
            detections live in. 4 px at 640x352 (f ~ 450-550 px) is ~0.5 deg: about 2.5x the median
            detection error of the released models (1.6 px on scene6, official README), far tighter than the official
            2.56 deg (tau = 1e-3, ~20 px).
        ransac_threshold_deg: if set, overrides ``ransac_threshold_px`` with an angular threshold,
            converted through the mean focal length: px = f * tan(deg).
        ransac_iterations: maximum RANSAC iterations ("prosac", "poselib").
        confidence: RANSAC success probability for the adaptive stop ("prosac", "poselib").
        ransac_samplers: one robust estimation per sampler of RANSAC_SAMPLERS, in this order, the pose with the
            most inliers kept (module docstring) ("prosac", "poselib"); ["prosac"]: the paper's single PROSAC.
        ransac_local_optimization: OpenCV USAC inner local optimisation ("prosac"). Off by default: on
            synthetic benchmarks it triples the RANSAC time without changing the refined pose, since
            :func:`refine_pose_weighted` re-optimises on the inliers anyway.
        weight_exponent: e in w = v ** e; 0 gives the unweighted solver. Applied by the caller
            (``detection_weights(peak, cfg.weight_exponent)``) when it builds the weights for
            :func:`solve_pose`, so that one key of the solver group sets the paper's Table 3 ablation.
        refine: run the weighted refinement after RANSAC (the official refinement for "official").
        refine_loss: "huber", "cauchy" or "l2" on the reprojection-error norm.
        refine_scale_px: robust loss scale in pixels (Huber corner / Cauchy scale).
        refine_iterations: maximum Levenberg-Marquardt iterations.
        refine_threshold_factors: the wider inlier thresholds, as factors of the RANSAC threshold, widest
            first, at which the inliers are re-selected and the pose refined before the rounds at the threshold
            itself ("prosac", "poselib"); empty: only those rounds (what every run before this key did).
        min_detections: fewer matches than this fail without trying (>= 4).
        seed: seed of the RANSAC random generators (same seed, same result).
        official_iterations: RANSAC hypotheses of the official baseline (125, no early exit).
        official_cos_tolerance: official inlier tolerance tau on 1 - cos(angle) (1e-3).
        official_huber_scale: official refinement Huber f_scale on unit bearings (1e-3).
    """

    method: str = "prosac"
    ransac_threshold_px: float = 4.0
    ransac_threshold_deg: float | None = None
    ransac_iterations: int = 10000
    confidence: float = 0.9999
    ransac_samplers: list[str] = field(default_factory=lambda: ["prosac"])
    ransac_local_optimization: bool = False
    weight_exponent: float = 2.0
    refine: bool = True
    refine_loss: str = "huber"
    refine_scale_px: float = 2.0
    refine_iterations: int = 20
    refine_threshold_factors: list[float] = field(default_factory=lambda: list(DEFAULT_REFINE_THRESHOLD_FACTORS))
    min_detections: int = 4
    seed: int = 0
    official_iterations: int = p3p_official.OFFICIAL_ITERATIONS
    official_cos_tolerance: float = p3p_official.OFFICIAL_COS_TOLERANCE
    official_huber_scale: float = p3p_official.OFFICIAL_HUBER_SCALE

    def validate(self) -> None:
        """Raise :class:`SolverInputError` naming the first field that is out of range."""
        if self.method not in SOLVER_METHODS:
            raise SolverInputError(f"solver.method must be one of {SOLVER_METHODS}, got {self.method!r}")
        if self.method == "poselib" and importlib.util.find_spec("poselib") is None:
            raise SolverInputError("solver.method='poselib' needs the optional 'poselib' package "
                                   "(pip install poselib); use 'prosac' otherwise")
        if self.refine_loss not in REFINE_LOSSES:
            raise SolverInputError(f"solver.refine_loss must be one of {REFINE_LOSSES}, "
                                   f"got {self.refine_loss!r}")
        positive = {
            "ransac_threshold_px": self.ransac_threshold_px,
            "refine_scale_px": self.refine_scale_px,
            "official_cos_tolerance": self.official_cos_tolerance,
            "official_huber_scale": self.official_huber_scale,
        }
        for name, value in positive.items():
            if not value > 0:
                raise SolverInputError(f"solver.{name} must be > 0, got {value}")
        if self.ransac_threshold_deg is not None and not 0 < self.ransac_threshold_deg < 90:
            raise SolverInputError(f"solver.ransac_threshold_deg must be in (0, 90), "
                                   f"got {self.ransac_threshold_deg}")
        samplers = self.ransac_samplers
        if (isinstance(samplers, str) or not len(samplers) or len(set(samplers)) != len(samplers)
                or not set(samplers) <= set(RANSAC_SAMPLERS)):
            raise SolverInputError(f"solver.ransac_samplers must be a list of distinct samplers of {RANSAC_SAMPLERS} "
                                   f"(e.g. [prosac] or [prosac, uniform]), got {samplers!r}")
        if not 0 < self.confidence < 1:
            raise SolverInputError(f"solver.confidence must be in (0, 1), got {self.confidence}")
        if not self.weight_exponent >= 0:
            raise SolverInputError(f"solver.weight_exponent must be >= 0, got {self.weight_exponent}")
        for name in ("ransac_iterations", "official_iterations"):
            if getattr(self, name) < 1:
                raise SolverInputError(f"solver.{name} must be >= 1, got {getattr(self, name)}")
        if self.refine_iterations < 0:
            raise SolverInputError(f"solver.refine_iterations must be >= 0, got {self.refine_iterations}")
        factors = tuple(self.refine_threshold_factors)
        if not all(f >= 1 for f in factors) or list(factors) != sorted(factors, reverse=True):
            raise SolverInputError(f"solver.refine_threshold_factors must be factors >= 1 of the RANSAC threshold, "
                                   f"widest first, got {list(factors)}")
        if self.min_detections < MIN_CORRESPONDENCES:
            raise SolverInputError(f"solver.min_detections must be >= {MIN_CORRESPONDENCES}, "
                                   f"got {self.min_detections}")


@dataclass
class PoseResult:
    """Outcome of :func:`solve_pose`.

    Attributes:
        success: whether a pose was found.
        R: (3, 3) cam_from_world rotation (NaN when not successful).
        t: (3,) cam_from_world translation in metres (NaN when not successful).
        inliers: (D,) bool over the input matches: reprojection error below the RANSAC threshold under
            the returned pose ("official": the fixed bearing-test inlier set of its RANSAC, ``P3PKe_Ransac``).
        num_inliers: inliers.sum().
        reason: empty on success, otherwise why it failed.
        timings: seconds spent in "ransac" and "refine".
    """

    success: bool
    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    num_inliers: int
    reason: str = ""
    timings: dict = field(default_factory=lambda: {"ransac": 0.0, "refine": 0.0})


def _failure(num: int, reason: str, timings: dict | None = None) -> PoseResult:
    return PoseResult(success=False, R=np.full((3, 3), np.nan), t=np.full(3, np.nan),
                      inliers=np.zeros(num, dtype=bool), num_inliers=0, reason=reason,
                      timings=timings if timings is not None else {"ransac": 0.0, "refine": 0.0})


def ransac_threshold_px(cfg: SolverConfig, K: np.ndarray) -> float:
    """The RANSAC reprojection threshold in pixels (converts ``ransac_threshold_deg`` through f)."""
    if cfg.ransac_threshold_deg is None:
        return float(cfg.ransac_threshold_px)
    focal = 0.5 * (K[0, 0] + K[1, 1])
    return float(focal * np.tan(np.radians(cfg.ransac_threshold_deg)))


def reprojection_errors(R: np.ndarray, t: np.ndarray, uv_D2: np.ndarray, xyz_D3: np.ndarray,
                        K: np.ndarray) -> np.ndarray:
    """Pixel distance between each projected point and its observation (D,); inf behind the camera."""
    projected, depth = project(xyz_D3, R, t, K)
    errors = np.linalg.norm(projected - uv_D2, axis=1)
    return np.where(depth > _MIN_DEPTH, errors, np.inf)


# ----------------------------------------------------------------------------------------------
# Weighted robust refinement
# ----------------------------------------------------------------------------------------------


def _robust_cost_and_weight(squared_px: np.ndarray, loss: str, scale: float):
    """rho(s^2) and the IRLS weight rho'(s^2) per residual (Ceres' convention, rho(s^2) ~ s^2 near 0)."""
    if loss == "l2":
        return squared_px, np.ones_like(squared_px)
    if loss == "huber":
        norm = np.sqrt(squared_px)
        inside = norm <= scale
        cost = np.where(inside, squared_px, 2.0 * scale * norm - scale * scale)
        weight = np.where(inside, 1.0, scale / np.maximum(norm, 1e-300))
        return cost, weight
    # cauchy
    ratio = squared_px / (scale * scale)
    return scale * scale * np.log1p(ratio), 1.0 / (1.0 + ratio)


def refine_pose_weighted(
    R: np.ndarray,
    t: np.ndarray,
    uv_D2: np.ndarray,
    xyz_D3: np.ndarray,
    K: np.ndarray,
    weights_D: np.ndarray,
    mask_D: np.ndarray | None = None,
    loss: str = "huber",
    scale: float = 2.0,
    iterations: int = 20,
) -> tuple[np.ndarray, np.ndarray]:
    """Weighted robust Levenberg-Marquardt refinement of a cam_from_world pose.

    Minimises sum_d w_d * rho(||pi(R X_d + t) - uv_d||^2) over the masked matches, rho = ``loss`` with
    scale ``scale`` pixels. Each iteration solves one 6x6 damped normal equation built with IRLS weights
    w_d * rho'(s_d^2) and the analytic Jacobian on the left se(3) tangent (d(RX+t) = rho + phi x (RX+t));
    the update is applied with the SE(3) exponential. A step is accepted only if it lowers the cost.

    Written by hand because no library we use takes per-match weights: OpenCV's solvePnPRefineLM/VVS and
    pycolmap's absolute-pose refinement minimise unweighted (robust) reprojection errors only.

    Args:
        R, t: initial pose, (3, 3) and (3,).
        uv_D2: (D, 2) observed pixels; xyz_D3: (D, 3) world points; K: (3, 3) intrinsics.
        weights_D: (D,) non-negative weights w (e.g. v ** e).
        mask_D: (D,) bool, the matches to use (e.g. RANSAC inliers); None uses all.
        loss: "huber", "cauchy" or "l2"; scale: robust scale in pixels; iterations: maximum LM iterations.

    Returns:
        The refined (R, t). With fewer than 3 usable matches the input pose is returned unchanged.
    """
    if loss not in REFINE_LOSSES:
        raise SolverInputError(f"loss must be one of {REFINE_LOSSES}, got {loss!r}")
    if not scale > 0:
        raise SolverInputError(f"scale must be > 0 pixels, got {scale}")
    uv_D2 = np.asarray(uv_D2, dtype=np.float64)
    xyz_D3 = np.asarray(xyz_D3, dtype=np.float64)
    weights_D = np.asarray(weights_D, dtype=np.float64)
    use = np.ones(len(uv_D2), dtype=bool) if mask_D is None else np.asarray(mask_D, dtype=bool).copy()
    use &= np.isfinite(uv_D2).all(1) & np.isfinite(xyz_D3).all(1) & np.isfinite(weights_D) & (weights_D > 0)
    R = np.asarray(R, dtype=np.float64).copy()
    t = np.asarray(t, dtype=np.float64).copy()
    if use.sum() < 3:
        return R, t
    uv, X, w = uv_D2[use], xyz_D3[use], weights_D[use]
    fx, fy = K[0, 0], K[1, 1]
    focal, principal = np.array([fx, fy]), np.array([K[0, 2], K[1, 2]])

    def evaluate(R_: np.ndarray, t_: np.ndarray):
        P = X @ R_.T + t_
        z = P[:, 2]
        in_front = z > _MIN_DEPTH
        safe_z = np.where(in_front, z, 1.0)
        residual = P[:, :2] / safe_z[:, None] * focal + principal - uv
        squared = np.where(in_front, np.sum(residual**2, axis=1), _BEHIND_CAMERA_RESIDUAL_PX**2)
        rho, irls = _robust_cost_and_weight(squared, loss, scale)
        return float(np.sum(w * rho)), P, safe_z, in_front, residual, irls

    cost, P, z, in_front, residual, irls = evaluate(R, t)
    damping = 1e-4
    for _ in range(iterations):
        # Jacobian of the pixel residual w.r.t. the twist (rho, phi), dpi/dP @ [I | -[P]x], written out in
        # normalised coordinates x = X/Z, y = Y/Z (the textbook PnP Jacobian).
        inv_z = 1.0 / z
        x, y = P[:, 0] * inv_z, P[:, 1] * inv_z
        J = np.zeros((len(P), 2, 6))
        J[:, 0, 0] = fx * inv_z
        J[:, 0, 2] = -fx * x * inv_z
        J[:, 0, 3] = -fx * x * y
        J[:, 0, 4] = fx * (1.0 + x * x)
        J[:, 0, 5] = -fx * y
        J[:, 1, 1] = fy * inv_z
        J[:, 1, 2] = -fy * y * inv_z
        J[:, 1, 3] = -fy * (1.0 + y * y)
        J[:, 1, 4] = fy * x * y
        J[:, 1, 5] = fy * x
        omega = np.where(in_front, w * irls, 0.0)
        J_flat = J.reshape(-1, 6)
        weighted = J_flat * np.repeat(omega, 2)[:, None]
        H = weighted.T @ J_flat
        g = weighted.T @ residual.reshape(-1)
        improved = False
        while damping < 1e12:
            A = H + damping * np.diag(np.diag(H) + 1e-12)
            try:
                step = np.linalg.solve(A, -g)
            except np.linalg.LinAlgError:
                damping *= 10.0
                continue
            R_step, t_step = se3_exp(step)
            R_new, t_new = R_step @ R, R_step @ t + t_step
            new = evaluate(R_new, t_new)
            if new[0] < cost:
                improved = True
                relative_decrease = (cost - new[0]) / max(cost, 1e-300)
                R, t = R_new, t_new
                cost, P, z, in_front, residual, irls = new
                damping = max(damping / 10.0, 1e-12)
                break
            damping *= 10.0
        if not improved or relative_decrease < _COST_TOLERANCE or np.linalg.norm(step) < _STEP_TOLERANCE:
            break
    return R, t


# ----------------------------------------------------------------------------------------------
# Robust estimation back ends: each returns (R, t, inlier mask over the given matches) or raises
# _SolverFailure with the reason.
# ----------------------------------------------------------------------------------------------


class _SolverFailure(Exception):
    pass


def _ransac_opencv(uv: np.ndarray, xyz: np.ndarray, K: np.ndarray, threshold_px: float, cfg: SolverConfig,
                   sampler: str):
    """OpenCV USAC with the PROSAC or the uniform sampler; for PROSAC the matches must already be sorted by weight,
    descending."""
    params = cv2.UsacParams()
    params.sampler = cv2.SAMPLING_PROSAC if sampler == "prosac" else cv2.SAMPLING_UNIFORM
    params.threshold = threshold_px
    params.maxIterations = int(cfg.ransac_iterations)
    params.confidence = float(cfg.confidence)
    params.randomGeneratorState = int(cfg.seed)
    params.loMethod = cv2.LOCAL_OPTIM_INNER_LO if cfg.ransac_local_optimization else cv2.LOCAL_OPTIM_NULL
    try:
        found, _, rvec, tvec, inlier_idx = cv2.solvePnPRansac(
            np.ascontiguousarray(xyz), np.ascontiguousarray(uv), np.asarray(K, dtype=np.float64), None,
            params=params)
    except cv2.error as error:
        raise _SolverFailure(f"OpenCV USAC failed: {str(error).strip().splitlines()[-1]}") from None
    if not found or inlier_idx is None or len(inlier_idx) == 0:
        raise _SolverFailure("RANSAC found no pose")
    R = cv2.Rodrigues(rvec)[0]
    inliers = np.zeros(len(uv), dtype=bool)
    inliers[np.asarray(inlier_idx).ravel()] = True
    return R, np.asarray(tvec, dtype=np.float64).ravel(), inliers


def _ransac_poselib(uv: np.ndarray, xyz: np.ndarray, K: np.ndarray, threshold_px: float,
                    cfg: SolverConfig, sampler: str):
    """PoseLib LO-RANSAC with progressive (PROSAC) or uniform sampling; for PROSAC the matches sorted by weight,
    descending."""
    import poselib  # optional dependency, checked by SolverConfig.validate

    camera = {"model": "PINHOLE", "params": [float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])]}
    ransac_options = {"max_reproj_error": threshold_px, "max_iterations": int(cfg.ransac_iterations),
                      "success_prob": float(cfg.confidence), "seed": int(cfg.seed),
                      "progressive_sampling": sampler == "prosac"}
    try:
        pose, info = poselib.estimate_absolute_pose(list(uv), list(xyz), camera, ransac_options, {})
    except Exception as error:  # noqa: BLE001 - any library error is a solver failure, not a crash
        raise _SolverFailure(f"PoseLib failed: {error}") from None
    inliers = np.asarray(info.get("inliers", []), dtype=bool)
    if inliers.shape != (len(uv),) or not inliers.any():
        raise _SolverFailure("RANSAC found no pose")
    return np.asarray(pose.R, dtype=np.float64), np.asarray(pose.t, dtype=np.float64).ravel(), inliers


def _is_degenerate(uv: np.ndarray, xyz: np.ndarray) -> str:
    """Why these matches cannot determine a pose ('' if they can): coincident or collinear geometry."""
    spread_3d = np.linalg.svd(xyz - xyz.mean(0), compute_uv=False)
    if spread_3d[0] < 1e-9 or spread_3d[1] < 1e-6 * spread_3d[0]:
        return "degenerate input: the 3D points are coincident or collinear"
    if np.ptp(uv, axis=0).max() < 1e-6:
        return "degenerate input: all 2D points coincide"
    return ""


def _validate_inputs(uv_D2, xyz_D3, K, weights_D):
    uv = np.asarray(uv_D2, dtype=np.float64)
    xyz = np.asarray(xyz_D3, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    w = np.asarray(weights_D, dtype=np.float64)
    num = len(uv) if uv.ndim >= 1 else -1
    if uv.ndim != 2 or uv.shape[1] != 2:
        raise SolverInputError(f"uv must have shape (D, 2), got {uv.shape}")
    if xyz.shape != (num, 3):
        raise SolverInputError(f"xyz must have shape ({num}, 3) to match uv, got {xyz.shape}")
    if w.shape != (num,):
        raise SolverInputError(f"weights must have shape ({num},) to match uv, got {w.shape}")
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise SolverInputError(f"K must be a finite (3, 3) intrinsics matrix with fx, fy > 0, got\n{K}")
    return uv, xyz, K, w


def one_per_group(errors_D: np.ndarray, mask_D: np.ndarray, groups_D: np.ndarray | None) -> np.ndarray:
    """``mask_D`` (D,) bool with at most one match of each group kept: the smallest of ``errors_D`` (D,) among the
    group's masked matches (the first on ties). ``groups_D`` (D,) int, or None for every match its own group."""
    if groups_D is None:
        return mask_D
    index = np.flatnonzero(mask_D)
    by_group = index[np.lexsort((errors_D[index], groups_D[index]))]  # each group's smallest error first
    first = np.ones(len(by_group), bool)
    first[1:] = groups_D[by_group][1:] != groups_D[by_group][:-1]
    kept = np.zeros_like(mask_D)
    kept[by_group[first]] = True
    return kept


def solve_pose(uv_D2, xyz_D3, K, weights_D, cfg: SolverConfig | None = None, groups_D=None) -> PoseResult:
    """Camera pose from D 2D-3D matches with detection scores.

    Args:
        uv_D2: (D, 2) detected landmark pixels (the image that K describes).
        xyz_D3: (D, 3) world coordinates of the detected landmarks (metres).
        K: (3, 3) intrinsics of that image.
        weights_D: (D,) weights w >= 0 (negatives count as 0), normally
            ``detection_weights(peak, cfg.weight_exponent)``; they set the PROSAC order (highest first)
            and weight the refinement.
        cfg: solver settings (defaults: PROSAC, 4 px, e = 2, Huber refinement).
        groups_D: (D,) int, the landmark of each match where a landmark has several (module docstring); None:
            every match its own landmark. The "official" method ignores it.

    Returns:
        A :class:`PoseResult`; failures have ``success=False`` and a ``reason`` (never an exception for
        bad data: too few matches, NaNs, degenerate geometry, no RANSAC consensus).
    """
    cfg = SolverConfig() if cfg is None else cfg
    cfg.validate()
    uv, xyz, K, all_weights = _validate_inputs(uv_D2, xyz_D3, K, weights_D)
    num = len(uv)
    if groups_D is not None:
        groups_D = np.asarray(groups_D)
        if groups_D.shape != (num,) or not np.issubdtype(groups_D.dtype, np.integer):
            raise SolverInputError(f"groups_D must be ({num},) integers, one per match; got {groups_D.dtype} "
                                   f"{groups_D.shape}")
    finite = np.isfinite(uv).all(1) & np.isfinite(xyz).all(1) & np.isfinite(all_weights)
    usable = np.flatnonzero(finite)
    if len(usable) < cfg.min_detections:
        dropped = f" ({num - len(usable)} of {num} had NaN/inf values)" if len(usable) < num else ""
        return _failure(num, f"too few detections: {len(usable)} usable < min_detections "
                             f"{cfg.min_detections}{dropped}")
    usable_weights = np.clip(all_weights[usable], 0.0, None)
    # Highest weight first: PROSAC samples from the top of this order; stable keeps input order on ties.
    by_weight = np.argsort(-usable_weights, kind="stable")
    order, weights = usable[by_weight], usable_weights[by_weight]
    uv_s, xyz_s = uv[order], xyz[order]
    groups_s = None if groups_D is None else groups_D[order]
    degenerate = _is_degenerate(uv_s, xyz_s)
    if degenerate:
        return _failure(num, degenerate)

    timings = {"ransac": 0.0, "refine": 0.0}
    threshold = ransac_threshold_px(cfg, K)
    try:  # both paths record their own RANSAC and refinement times
        if cfg.method == "official":
            R, t, inliers_s = _solve_official(uv_s, xyz_s, K, weights, cfg, timings)
        else:
            R, t, inliers_s = _estimate_and_refine(uv_s, xyz_s, K, weights, threshold, cfg, timings, groups_s)
    except _SolverFailure as failure:
        return _failure(num, str(failure), timings)

    if not (np.all(np.isfinite(R)) and np.all(np.isfinite(t)) and is_rotation(R)):
        return _failure(num, "solver returned a non-finite or invalid pose", timings)
    if inliers_s.sum() < MIN_CORRESPONDENCES:
        return _failure(num, f"too few inliers: {int(inliers_s.sum())} < {MIN_CORRESPONDENCES}", timings)
    inliers = np.zeros(num, dtype=bool)
    inliers[order] = inliers_s
    return PoseResult(success=True, R=R, t=t, inliers=inliers, num_inliers=int(inliers.sum()), reason="",
                      timings=timings)


def _estimate_and_refine(uv: np.ndarray, xyz: np.ndarray, K: np.ndarray, weights: np.ndarray, threshold: float,
                         cfg: SolverConfig, timings: dict, groups: np.ndarray | None = None):
    """One robust estimation per sampler of ``cfg.ransac_samplers``, each refined; the pose with the most inliers
    (ties: the larger sum of inlier weights, then the earlier sampler). Adds to ``timings``; raises _SolverFailure
    with the first sampler's reason when none finds a pose."""
    ransac = _ransac_opencv if cfg.method == "prosac" else _ransac_poselib
    best, best_score, failure = None, None, None
    for sampler in cfg.ransac_samplers:
        start = time.perf_counter()
        try:
            R, t, inliers = ransac(uv, xyz, K, threshold, cfg, sampler)
        except _SolverFailure as err:
            failure = failure or err
            continue
        finally:
            timings["ransac"] += time.perf_counter() - start
        start = time.perf_counter()
        if cfg.refine:
            R, t, inliers = _refine_reselecting(R, t, uv, xyz, K, weights, inliers, threshold, cfg, groups)
        else:
            errors = reprojection_errors(R, t, uv, xyz, K)
            inliers = one_per_group(errors, errors < threshold, groups)
        timings["refine"] += time.perf_counter() - start
        score = (int(inliers.sum()), float(weights[inliers].sum()))
        if best_score is None or score > best_score:
            best, best_score = (R, t, inliers), score
    if best is None:
        raise failure
    return best


def _refine_reselecting(R: np.ndarray, t: np.ndarray, uv: np.ndarray, xyz: np.ndarray, K: np.ndarray,
                        weights: np.ndarray, inliers: np.ndarray, threshold: float, cfg: SolverConfig,
                        groups: np.ndarray | None = None):
    """Refine the RANSAC pose, re-selecting its inliers (errors below f x ``threshold`` pixels for each f of
    ``cfg.refine_threshold_factors``, then below ``threshold`` until they stop changing), one a group
    (:func:`one_per_group`). Returns (R, t, inliers)."""
    def refine(R_, t_, mask):
        return refine_pose_weighted(R_, t_, uv, xyz, K, weights, mask, cfg.refine_loss, cfg.refine_scale_px,
                                    cfg.refine_iterations)

    def below(R_, t_, px):
        errors = reprojection_errors(R_, t_, uv, xyz, K)
        return one_per_group(errors, errors < px, groups)

    if groups is not None:  # RANSAC counted every match; the refinement sees each group once
        inliers = one_per_group(reprojection_errors(R, t, uv, xyz, K), inliers, groups)
    for factor in cfg.refine_threshold_factors:
        R, t = refine(R, t, below(R, t, factor * threshold))
    if len(cfg.refine_threshold_factors):
        inliers = below(R, t, threshold)
    for _ in range(MAX_REFINE_ROUNDS):
        R, t = refine(R, t, inliers)
        # The minimal-sample pose can miss true inliers; the refined pose finds them again.
        updated = below(R, t, threshold)
        stable = np.array_equal(updated, inliers)
        inliers = updated
        if stable:
            break
    return R, t, inliers


def _solve_official(uv: np.ndarray, xyz: np.ndarray, K: np.ndarray, weights: np.ndarray,
                    cfg: SolverConfig, timings: dict):
    """The official baseline in bearing space; inliers are its fixed RANSAC inlier set (``utils/pnp.py``)."""
    rays = bearings(uv, K)
    start = time.perf_counter()
    R, t, inliers = p3p_official.official_ransac(rays, xyz, weights, np.random.default_rng(cfg.seed),
                                                 cfg.official_iterations, cfg.official_cos_tolerance)
    timings["ransac"] = time.perf_counter() - start
    if R is None:
        raise _SolverFailure("RANSAC found no pose (no P3P hypothesis agreed with its 4th point)")
    if inliers.sum() < MIN_CORRESPONDENCES:
        raise _SolverFailure(f"too few inliers: {int(inliers.sum())} < {MIN_CORRESPONDENCES}")
    if cfg.refine:
        start = time.perf_counter()
        R, t = p3p_official.official_refine(R, t, rays[inliers], xyz[inliers], weights[inliers],
                                            cfg.official_huber_scale)
        timings["refine"] = time.perf_counter() - start
    return R, t, inliers
