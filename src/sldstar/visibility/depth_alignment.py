"""Register per-image (monocular) depth maps to the SfM model by a robust affine depth transform.

The paper (3DV'24 section 3.3, docs/official_code.md §3) registers DPT depth to the sparse SfM points with a robust
affine fit, prunes SfM points seen in fewer than 50 images and images with too few points, and drops
images whose mean depth residual after alignment exceeds 5 cm. The official code's generator of
``*.scaled_depth.npy`` (commented out in ``utils/generate_visibility_depth_normal.py``) fits
``d_scaled = a * d_mono + b`` by plain least squares against SfM depths with ``z < 15 m`` whose projection lies
within 5 px of the keypoint, needing >= 10 points. Here the fit is robust: a RANSAC over two-point samples (MSAC
score, threshold in metres), then least squares on the inliers, re-selecting inliers and refitting a few times.

This module also holds the camera-array validation and the depth-loader contract shared by the whole
``sldstar.visibility`` package:

- ``load_depth(j)`` returns the (H, W) depth map of image ``j`` (global index), or ``None`` when the
  image has no depth file. Raising ``FileNotFoundError``, or a ``SceneFormatError`` for a path that does not
  exist (what :func:`sldstar.scene.indoor6.read_depth` raises), also means "no depth file"; any other error
  propagates, so a corrupt file is reported rather than silently skipped.
- A depth map of another resolution than its image (monocular networks predict at their own size, e.g. DPT at a
  multiple of 32 px) is resampled to the image by :func:`depth_at_image_size`, or rejected with the file and
  both sizes when its aspect ratio is not the image's.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np
from tqdm import tqdm

from sldstar.geometry import project
from sldstar.scene.indoor6 import SceneFormatError

DepthLoader = Callable[[int], "np.ndarray | None"]


class DepthDataError(ValueError):
    """Depth maps are missing, of the wrong shape, or unusable for the requested operation.

    ``frame``: the global index of the image whose depth map is at fault, when there is one (the caller knows
    its file and names it: sldstar.pipelines.prepare)."""

    def __init__(self, message: str, frame: int | None = None):
        super().__init__(message)
        self.frame = frame


# ----------------------------------------------------------------------------------------------
# Shared input handling (cameras, depth loader)
# ----------------------------------------------------------------------------------------------


class Cameras(NamedTuple):
    """Validated per-image camera arrays: K (M, 3, 3), R (M, 3, 3), t (M, 3), width (M,), height (M,) px."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width: np.ndarray
    height: np.ndarray

    @property
    def num_images(self) -> int:
        return self.K.shape[0]


def as_cameras(K, R, t, width=None, height=None, require_size: bool = False) -> Cameras:
    """Check and stack camera arrays (cam_from_world: x_cam = R x_world + t).

    ``K`` may be one (3, 3) matrix shared by all M images; ``width``/``height`` may be scalars or (M,)
    arrays (pixels); when omitted (allowed unless ``require_size``) they are returned as -1 (unknown).
    Raises ValueError naming the bad input.
    """
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3):
        raise ValueError(f"R must have shape (M, 3, 3) (cam_from_world rotations), got {R.shape}")
    m = R.shape[0]
    if t.shape != (m, 3):
        raise ValueError(f"t must have shape ({m}, 3) to match R, got {t.shape}")
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (3, 3):
        K = np.broadcast_to(K, (m, 3, 3))
    if K.shape != (m, 3, 3):
        raise ValueError(f"K must have shape ({m}, 3, 3) or (3, 3), got {K.shape}")
    for name, arr in (("K", K), ("R", R), ("t", t)):
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{name} contains NaN or inf")
    if np.any(K[:, 0, 0] <= 0) or np.any(K[:, 1, 1] <= 0):
        raise ValueError("K must have positive focal lengths fx = K[0, 0] and fy = K[1, 1]")
    sizes = []
    for name, value in (("width", width), ("height", height)):
        if value is None and require_size:
            raise ValueError(f"the image {name} (pixels) is required")
        if value is None:
            sizes.append(np.full(m, -1, dtype=np.int64))
            continue
        arr = np.broadcast_to(np.asarray(value), (m,)) if np.ndim(value) == 0 else np.asarray(value)
        if arr.shape != (m,) or np.any(arr != np.round(arr)) or np.any(arr <= 0):
            raise ValueError(f"{name} must be a positive integer or {m} positive integers (pixels), got {value!r}")
        sizes.append(arr.astype(np.int64))
    return Cameras(K, R, t, sizes[0], sizes[1])


def try_load_depth(load_depth: DepthLoader, j: int) -> np.ndarray | None:
    """Depth map (H, W) float of image ``j``, or None if it has no depth file (see the module docstring)."""
    try:
        depth = load_depth(j)
    except FileNotFoundError:
        return None
    except SceneFormatError as err:
        if not err.path.exists():
            return None
        raise
    if depth is None:
        return None
    depth = np.asarray(depth)
    if depth.ndim != 2:
        raise DepthDataError(f"depth map of image {j} must be 2-D (H, W), got shape {depth.shape}", frame=j)
    return depth


#: Largest relative difference between the aspect ratios (W / H) of a depth map and its image that is resampled
#: rather than rejected: depth networks predict at multiples of 32 px (DPT: 384 x 672 for 720 x 1280, 1.6 % off)
#: and their own scripts stretch the prediction back to the image; a larger difference means a crop or a
#: rotated map, which no resampling makes right.
MAX_ASPECT_DIFFERENCE = 0.05


def depth_at_image_size(depth_HW: np.ndarray, width: int, height: int, source: str = "depth map") -> np.ndarray:
    """The depth map (h, w) at its image's resolution (height, width): itself when the sizes agree, else
    resampled bilinearly with pixel centres aligned (``cv2.resize``, the convention of sample_depth_bilinear).
    A resampled pixel with an invalid neighbour (<= 0 or non-finite: no depth) is NaN, so depths across a hole
    are never invented. Raises DepthDataError naming ``source`` (the file) and both sizes when the aspect ratios
    differ by more than MAX_ASPECT_DIFFERENCE.
    """
    depth_HW = np.asarray(depth_HW)
    h, w = depth_HW.shape[:2]
    if (h, w) == (height, width):
        return depth_HW
    if depth_HW.ndim != 2 or abs((w / h) / (width / height) - 1.0) > MAX_ASPECT_DIFFERENCE:
        raise DepthDataError(f"{source}: depth map is {w}x{h} (shape {depth_HW.shape}) but its image is "
                             f"{width}x{height}; a depth map must be 2-D with the image's aspect ratio (within "
                             f"{MAX_ASPECT_DIFFERENCE:.0%}) to be resampled to it")
    depth = depth_HW.astype(np.float32)
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan  # NaN spreads to every sample that touches it
    return cv2.resize(depth, (int(width), int(height)), interpolation=cv2.INTER_LINEAR)


def sample_depth_bilinear(depth_HW: np.ndarray, xy_N2: np.ndarray) -> np.ndarray:
    """Bilinearly sample a depth map at COLMAP pixel coordinates (N, 2) -> (N,), NaN where unusable.

    COLMAP puts the centre of the top-left pixel at (0.5, 0.5), so array index = coordinate - 0.5.
    Points inside the image's outer half-pixel border are clamped to the edge pixel centres. A sample is
    unusable (NaN) outside the image or when any of its four neighbours is non-finite or <= 0 (0 = no depth).
    """
    h, w = depth_HW.shape
    x = np.asarray(xy_N2[:, 0], dtype=np.float64) - 0.5
    y = np.asarray(xy_N2[:, 1], dtype=np.float64) - 0.5
    inside = (x >= -0.5) & (x <= w - 0.5) & (y >= -0.5) & (y <= h - 0.5)
    x = np.clip(x, 0.0, w - 1.0)
    y = np.clip(y, 0.0, h - 1.0)
    x0 = np.clip(np.floor(x).astype(np.int64), 0, max(w - 2, 0))
    y0 = np.clip(np.floor(y).astype(np.int64), 0, max(h - 2, 0))
    x1 = np.minimum(x0 + 1, w - 1)
    y1 = np.minimum(y0 + 1, h - 1)
    fx, fy = x - x0, y - y0
    d00, d01 = depth_HW[y0, x0], depth_HW[y0, x1]
    d10, d11 = depth_HW[y1, x0], depth_HW[y1, x1]
    corners = np.stack([d00, d01, d10, d11]).astype(np.float64)
    valid = inside & np.all(np.isfinite(corners) & (corners > 0), axis=0)
    value = (d00 * (1 - fx) + d01 * fx) * (1 - fy) + (d10 * (1 - fx) + d11 * fx) * fy
    return np.where(valid, value, np.nan)


# ----------------------------------------------------------------------------------------------
# Affine depth alignment
# ----------------------------------------------------------------------------------------------


@dataclass
class DepthAlignmentConfig:
    """Settings of :func:`align_depths` (distances in metres, pixels for reprojection).

    Robust estimator: RANSAC over two-point samples of ``d_sfm = a * d_mono + b`` scored by MSAC (truncated
    squared residual, threshold ``inlier_threshold_m``), then ``refine_iterations`` rounds of least squares
    on the current inliers and re-selection of the inliers.
    """

    min_point_track_length: int = 50  # paper: prune 3D points seen in < 50 images (see track_length_mask)
    min_points_per_image: int = 20  # images with fewer usable SfM points are dropped ('too few points')
    max_mean_residual_m: float = 0.05  # paper: drop images whose mean |residual| after alignment exceeds 5 cm
    max_reprojection_error_px: float = 5.0  # official generator: keypoint within 5 px of the projection (1.8)
    min_sfm_depth_m: float = 0.0  # SfM depth range used for the fit (official: z < 15 m)
    max_sfm_depth_m: float = 15.0
    ransac_iterations: int = 256
    inlier_threshold_m: float = 0.10
    refine_iterations: int = 3
    min_scale: float = 1e-6  # a <= min_scale (inverted or collapsed depth) is rejected
    seed: int = 0

    def __post_init__(self):
        if self.min_points_per_image < 2:
            raise ValueError(f"min_points_per_image must be >= 2 (an affine fit), got {self.min_points_per_image}")
        for name in ("max_mean_residual_m", "inlier_threshold_m", "max_reprojection_error_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.ransac_iterations < 1 or self.refine_iterations < 0:
            raise ValueError("ransac_iterations must be >= 1 and refine_iterations >= 0")
        if not 0 <= self.min_sfm_depth_m < self.max_sfm_depth_m:
            raise ValueError(f"need 0 <= min_sfm_depth_m < max_sfm_depth_m, got {self.min_sfm_depth_m}, "
                             f"{self.max_sfm_depth_m}")


@dataclass
class DepthAlignmentResult:
    """Per-image outcome of :func:`align_depths`; all arrays have shape (M,).

    ``scale``/``shift`` (a, b) map mono depth to metres: ``d = a * d_mono + b`` (NaN where no fit was made).
    ``num_points``: usable SfM points of the image (for an image with fewer observations than
    ``min_points_per_image``, whose depth is then not loaded: its number of observations);
    ``num_inliers``: those within the inlier threshold;
    ``mean_residual_m``: mean |d_sfm - (a d_mono + b)| over all usable points, in metres;
    ``reason``: 'ok' for kept images, else why the image was dropped.
    """

    scale: np.ndarray
    shift: np.ndarray
    kept: np.ndarray
    num_points: np.ndarray
    num_inliers: np.ndarray
    mean_residual_m: np.ndarray
    reason: np.ndarray

    @property
    def kept_frames(self) -> np.ndarray:
        """Indices of the kept images (the frames to fuse)."""
        return np.flatnonzero(self.kept)

    def summary(self) -> dict[str, int]:
        """Number of images per reason ('residual ...' reasons are pooled under 'residual too large')."""
        pooled = ["residual too large" if r.startswith("residual") else r for r in self.reason]
        keys, counts = np.unique(np.asarray(pooled, dtype=str), return_counts=True)
        return {str(k): int(c) for k, c in zip(keys, counts, strict=True)}


def track_length_mask(obs_point_id: np.ndarray, obs_frame: np.ndarray, min_track_length: int) -> np.ndarray:
    """(T,) bool: observations whose 3D point is seen in >= ``min_track_length`` distinct images.

    For callers that have the SfM observations but not the track lengths (paper: prune points seen in
    fewer than 50 images; ``DepthAlignmentConfig.min_point_track_length``).
    """
    obs_point_id = np.asarray(obs_point_id)
    obs_frame = np.asarray(obs_frame)
    if obs_point_id.shape != obs_frame.shape or obs_point_id.ndim != 1:
        raise ValueError(f"obs_point_id and obs_frame must be matching (T,) arrays, got {obs_point_id.shape} "
                         f"and {obs_frame.shape}")
    pairs = np.unique(np.stack([obs_point_id, obs_frame], axis=1), axis=0)  # one entry per (point, image)
    ids, counts = np.unique(pairs[:, 0], return_counts=True)
    length = counts[np.searchsorted(ids, obs_point_id)]
    return length >= min_track_length


def apply_alignment(depth_HW: np.ndarray, scale: float, shift: float) -> np.ndarray:
    """Metric depth ``scale * depth + shift`` as float32 (H, W); invalid pixels (input non-finite or <= 0,
    or output <= 0) become 0, the "no depth" value TSDF fusion skips."""
    depth = np.asarray(depth_HW, dtype=np.float64)
    if not (np.isfinite(scale) and np.isfinite(shift)):
        raise ValueError(f"alignment scale and shift must be finite, got {scale}, {shift}")
    valid = np.isfinite(depth) & (depth > 0)
    out = np.where(valid, scale * np.where(valid, depth, 0.0) + shift, 0.0)
    return np.where(out > 0, out, 0.0).astype(np.float32)


def _least_squares_affine(d_mono: np.ndarray, d_sfm: np.ndarray) -> tuple[float, float]:
    """(a, b) minimising sum (d_sfm - a d_mono - b)^2; NaN if d_mono is constant."""
    A = np.stack([d_mono, np.ones_like(d_mono)], axis=1)
    if np.ptp(d_mono) <= 1e-12:
        return np.nan, np.nan
    (a, b), *_ = np.linalg.lstsq(A, d_sfm, rcond=None)
    return float(a), float(b)


def fit_affine_depth(d_mono: np.ndarray, d_sfm: np.ndarray, cfg: DepthAlignmentConfig,
                     rng: np.random.Generator) -> tuple[float, float, np.ndarray]:
    """Robust fit of ``d_sfm ~ a * d_mono + b`` for one image: returns (a, b, inlier mask (n,)).

    RANSAC with all two-point hypotheses scored at once (vectorised over hypotheses), MSAC score, then
    least-squares refinement on the inliers. Returns NaNs when no non-degenerate sample exists.
    """
    n = len(d_mono)
    thr2 = cfg.inlier_threshold_m**2
    i = rng.integers(0, n, cfg.ransac_iterations)
    j = rng.integers(0, n - 1, cfg.ransac_iterations)
    j = j + (j >= i)  # a second, different index
    dm = d_mono[i] - d_mono[j]
    ok = np.abs(dm) > 1e-9
    if not np.any(ok):
        return np.nan, np.nan, np.zeros(n, dtype=bool)
    i, j, dm = i[ok], j[ok], dm[ok]
    a = (d_sfm[i] - d_sfm[j]) / dm
    b = d_sfm[i] - a * d_mono[i]
    sq = (d_sfm[None, :] - (a[:, None] * d_mono[None, :] + b[:, None])) ** 2  # (hypotheses, n)
    cost = np.minimum(sq, thr2).sum(axis=1) + np.where(a > cfg.min_scale, 0.0, np.inf)  # positive scales only
    best = int(np.argmin(cost))
    best_a, best_b = float(a[best]), float(b[best])
    inliers = sq[best] < thr2
    for _ in range(cfg.refine_iterations):
        if inliers.sum() < 2:
            break
        ra, rb = _least_squares_affine(d_mono[inliers], d_sfm[inliers])
        if not np.isfinite(ra):
            break
        best_a, best_b = ra, rb
        new_inliers = (d_sfm - (best_a * d_mono + best_b)) ** 2 < thr2
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
    return best_a, best_b, inliers


def align_depths(load_depth: DepthLoader, K, R, t, obs_frame, obs_xy, obs_xyz,
                 cfg: DepthAlignmentConfig | None = None, obs_mask=None, width=None, height=None,
                 progress: bool = False) -> DepthAlignmentResult:
    """Fit ``d_sfm ~ a * d_mono + b`` per image from the SfM observations in that image.

    Args:
        load_depth: ``j -> (H, W)`` depth map of image j (mono, unknown scale) or None (module docstring).
        K, R, t: (M, 3, 3), (M, 3, 3), (M, 3) intrinsics and cam_from_world poses of all M images.
        obs_frame: (T,) image index of each SfM observation; obs_xy: (T, 2) its keypoint in COLMAP pixel
            coordinates (top-left pixel centre at (0.5, 0.5)); obs_xyz: (T, 3) its 3D point (world, metres).
        cfg: settings; the caller prunes points by track length (``track_length_mask``) and passes
            ``obs_mask`` (T,) bool to keep only the observations to use.
        width, height: image size (M,) or scalar in pixels; a depth map of another resolution is resampled
            to it (depth_at_image_size). Without them every depth map must have its image's resolution.
    Returns:
        :class:`DepthAlignmentResult`. The SfM depth is z of the point in the camera; the mono depth is
        sampled bilinearly at the keypoint. Observations whose projection is more than
        ``cfg.max_reprojection_error_px`` from the keypoint, or outside the SfM depth range, are not used.
    Raises:
        DepthDataError if some image had enough points to try but no depth map could be loaded at all.
    """
    cfg = cfg or DepthAlignmentConfig()
    cams = as_cameras(K, R, t, width, height)
    m = cams.num_images
    obs_frame = np.asarray(obs_frame)
    obs_xy = np.asarray(obs_xy, dtype=np.float64)
    obs_xyz = np.asarray(obs_xyz, dtype=np.float64)
    n_obs = obs_frame.shape[0] if obs_frame.ndim == 1 else -1
    if n_obs < 0 or obs_xy.shape != (n_obs, 2) or obs_xyz.shape != (n_obs, 3):
        raise ValueError(f"obs_frame (T,), obs_xy (T, 2), obs_xyz (T, 3) must agree; got {obs_frame.shape}, "
                         f"{obs_xy.shape}, {obs_xyz.shape}")
    if n_obs and (not np.issubdtype(obs_frame.dtype, np.integer) or obs_frame.min() < 0 or obs_frame.max() >= m):
        raise ValueError(f"obs_frame must hold integer image indices in [0, {m})")
    if obs_mask is not None:
        obs_mask = np.asarray(obs_mask, dtype=bool)
        if obs_mask.shape != (n_obs,):
            raise ValueError(f"obs_mask must have shape ({n_obs},), got {obs_mask.shape}")
        obs_frame, obs_xy, obs_xyz = obs_frame[obs_mask], obs_xy[obs_mask], obs_xyz[obs_mask]

    scale = np.full(m, np.nan)
    shift = np.full(m, np.nan)
    kept = np.zeros(m, dtype=bool)
    num_points = np.zeros(m, dtype=np.int64)
    num_inliers = np.zeros(m, dtype=np.int64)
    mean_residual = np.full(m, np.nan)
    reason = np.full(m, "too few points", dtype=object)

    order = np.argsort(obs_frame, kind="stable")
    starts = np.searchsorted(obs_frame[order], np.arange(m + 1))
    attempted = loaded = 0
    frames = range(m)
    if progress:
        frames = tqdm(frames, desc="align depth", unit="img")
    for j in frames:
        sel = order[starts[j]:starts[j + 1]]
        if len(sel) < cfg.min_points_per_image:
            num_points[j] = len(sel)
            continue  # cannot reach the minimum: skip the (expensive) depth load
        attempted += 1
        depth = try_load_depth(load_depth, j)
        if depth is None:
            reason[j] = "no depth file"
            continue
        loaded += 1
        uv, z = project(obs_xyz[sel], cams.R[j], cams.t[j], cams.K[j])
        xy = obs_xy[sel]
        usable = ((z > cfg.min_sfm_depth_m) & (z < cfg.max_sfm_depth_m)
                  & (np.linalg.norm(uv - xy, axis=1) <= cfg.max_reprojection_error_px))
        if cams.width[j] > 0:
            depth = depth_at_image_size(depth, cams.width[j], cams.height[j], f"depth map of image {j}")
        d_mono = sample_depth_bilinear(depth, xy)
        usable &= np.isfinite(d_mono)
        d_mono, d_sfm = d_mono[usable], z[usable]
        num_points[j] = len(d_sfm)
        if len(d_sfm) < cfg.min_points_per_image:
            continue
        rng = np.random.default_rng([cfg.seed, j])  # per-image stream: result independent of the loop order
        a, b, inliers = fit_affine_depth(d_mono, d_sfm, cfg, rng)
        if not (np.isfinite(a) and a > cfg.min_scale):
            reason[j] = "degenerate fit (constant mono depth or non-positive scale)"
            continue
        scale[j], shift[j] = a, b
        num_inliers[j] = int(inliers.sum())
        mean_residual[j] = float(np.mean(np.abs(d_sfm - (a * d_mono + b))))
        if mean_residual[j] > cfg.max_mean_residual_m:
            reason[j] = f"residual {mean_residual[j]:.2f} m > {cfg.max_mean_residual_m:.2f} m"
            continue
        kept[j] = True
        reason[j] = "ok"
    if attempted and not loaded:
        raise DepthDataError(f"no depth map could be loaded for any of the {attempted} images with at least "
                             f"{cfg.min_points_per_image} SfM points; check the depth folder and the loader")
    return DepthAlignmentResult(scale, shift, kept, num_points, num_inliers, mean_residual,
                                reason.astype(str))
