"""The official code's depth + normal visibility procedure (``utils/generate_visibility_depth_normal.py``), as the
``sfm_depth`` label source.

Stage 1 (only adds visibility, ``_depth.txt``): a landmark becomes visible in an image with a depth map
if ``0.3 < z < 15 m``, it projects inside the image and ``|z - D[int(y), int(x)]| / z < 0.3``.

Stage 2 (only removes visibility, ``_depth_normal.txt``): per landmark, ``n0 = -sum normalize(X - C_i)`` over its
SfM images; in each SfM image with a depth map whose 100 x 100 window around the projection lies inside the
image, fit a plane to the back-projected window (smallest eigenvector of A A^T, A = [points; 1]) and add its
world normal, sign-aligned with n0, into ``n_ref``; the landmark normal is ``normalize(n_ref)`` (n0 if
n_ref = 0). Every stage-1 visibility whose ``normal . normalize(X - C) > -0.2`` is removed.

``compat=True`` reproduces the official code, bugs included (docs/official_code.md §3):
  - stage 1 projects with K scaled to the Indoor-6 resize rule at downsample 1 (1280x720 -> 1280x704) and
    bounds the projection by that size, while indexing the full-size depth map (only where the rule changes
    the image size);
  - the stage-2 test uses ``normalize(n_ref)``, or the zero vector when n_ref = 0, which removes all the
    landmark's visibilities (0 > -0.2);
  - window pixels are back-projected at their integer index and invalid depths (0) enter the plane fit.
The default fixes these: the unscaled K, the final normal (n0 when n_ref = 0), pixel centres at index + 0.5
(COLMAP convention), windows fitted on their valid pixels only (at least ``min_window_valid_fraction``) and
only for landmarks in front of the camera. A landmark without SfM observations has no normal (NaN); its
stage-1 labels are then kept in the default mode (nothing to test against) and wiped in compat mode.

Unlike the official code, each depth map is loaded once: the loop runs over images and is vectorised
over landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from sldstar.geometry import camera_center, inside_image, project, resized_size, scale_intrinsics
from sldstar.visibility.depth_alignment import DepthDataError, DepthLoader, as_cameras, try_load_depth


@dataclass
class SfmDepthConfig:
    """Constants of the official procedure (``generate_visibility_depth_normal.py``; metres, pixels)."""

    min_depth_m: float = 0.3  # stage 1: 0.3 < z < 15 m
    max_depth_m: float = 15.0
    max_relative_depth_diff: float = 0.3  # stage 1: |z - D| / z < 30 %
    window_half_size_px: int = 50  # stage 2: 100 x 100 window, 50 <= x < W - 50, 50 <= y < H - 50
    max_normal_dot: float = -0.2  # stage 2: keep iff normal . normalize(X - C) <= -0.2 (about 78.5 deg)
    min_window_valid_fraction: float = 0.5  # default mode only: share of valid depth pixels in a window
    landmark_chunk: int = 64  # windows fitted at once (memory: chunk x (2 half)^2 x 4 doubles)

    def __post_init__(self):
        if not 0 <= self.min_depth_m < self.max_depth_m:
            raise ValueError(f"need 0 <= min_depth_m < max_depth_m, got {self.min_depth_m}, {self.max_depth_m}")
        if self.window_half_size_px < 1 or self.landmark_chunk < 1:
            raise ValueError("window_half_size_px and landmark_chunk must be >= 1")
        if not 0 < self.min_window_valid_fraction <= 1:
            raise ValueError(f"min_window_valid_fraction must be in (0, 1], got {self.min_window_valid_fraction}")


def _unit_rows(v: np.ndarray) -> np.ndarray:
    """Rows divided by their norms; zero rows become NaN (as the official normalisation does)."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return v / np.linalg.norm(v, axis=-1, keepdims=True)


def window_plane_normals(depth_HW: np.ndarray, x: np.ndarray, y: np.ndarray, K: np.ndarray, R: np.ndarray,
                         half: int, compat: bool, min_valid_fraction: float, chunk: int = 64) -> np.ndarray:
    """World-frame unit normals (L, 3) of planes fitted to the depth windows ``[y-half, y+half) x
    [x-half, x+half)`` (integer window centres (L,), windows inside the map). NaN where no plane was fitted.

    Plane fit as in the official code: the eigenvector of the smallest eigenvalue of ``A A^T`` with
    ``A = [points; 1]`` (4 x n), camera-frame normal = its first 3 components, rotated by R^T.
    """
    offsets = np.arange(-half, half)
    k_inv = np.linalg.inv(K)
    pixel_offset = 0.0 if compat else 0.5
    out = np.full((len(x), 3), np.nan)
    for c0 in range(0, len(x), chunk):
        rows = (y[c0:c0 + chunk, None] + offsets)[:, :, None]  # (l, 2h, 1)
        cols = (x[c0:c0 + chunk, None] + offsets)[:, None, :]  # (l, 1, 2h)
        d = depth_HW[rows, cols].astype(np.float64)  # (l, 2h, 2h)
        valid = np.isfinite(d) & (d > 0)
        if compat:
            d = np.where(np.isfinite(d), d, 0.0)  # non-finite pixels act like the official "0 = no depth"
            weight = np.ones_like(d)
        else:
            d = np.where(valid, d, 0.0)
            weight = valid.astype(np.float64)
        u = np.broadcast_to(cols + pixel_offset, d.shape)
        v = np.broadcast_to(rows + pixel_offset, d.shape)
        rays = np.stack([u, v, np.ones_like(d)], axis=-1) @ k_inv.T  # (l, 2h, 2h, 3)
        homog = np.concatenate([rays * d[..., None], np.ones(d.shape + (1,))], axis=-1).reshape(len(d), -1, 4)
        w = weight.reshape(len(d), -1, 1)
        moments = np.einsum("lni,lnj->lij", homog * w, homog)  # A A^T, (l, 4, 4)
        _, vecs = np.linalg.eigh(moments)
        normal = _unit_rows(vecs[:, :3, 0] @ R)  # R^T n_cam for each row
        if not compat:
            enough = valid.reshape(len(d), -1).mean(axis=1) >= min_valid_fraction
            normal[~enough] = np.nan
        out[c0:c0 + chunk] = normal
    return out


def _directions_to_points(X: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """normalize(X - C) for all (camera, landmark) pairs: (B, N, 3)."""
    return _unit_rows(X[None, :, :] - centres[:, None, :])


def sfm_depth_visibility(sfm_vis, landmarks, K, R, t, width, height, load_depth_metric: DepthLoader,
                         compat: bool = False, cfg: SfmDepthConfig | None = None, progress: bool = False,
                         image_batch: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Official depth + normal visibility (module docstring). Returns (vis (N, M) bool, normals (N, 3)).

    Args:
        sfm_vis: (N, M) bool SfM-track visibility (the official ``visibility-<N><tag>.txt``).
        landmarks: (N, 3) world points (metres). K, R, t: (M, 3, 3), (M, 3, 3), (M, 3) cam_from_world.
        width, height: image sizes in pixels, (M,) or scalars; each depth map must have that size.
        load_depth_metric: ``j -> (H, W)`` metric depth or None (no depth file: the image is skipped).
        compat: reproduce the official code's quirks (module docstring).
        image_batch: images per vectorised batch of the direction computations (memory).
    Raises:
        DepthDataError if no image has a depth map or a depth map's shape differs from its image size.
    """
    cfg = cfg or SfmDepthConfig()
    cams = as_cameras(K, R, t, width, height, require_size=True)
    X = np.asarray(landmarks, dtype=np.float64)
    n, m = len(X), cams.num_images
    if X.ndim != 2 or X.shape[1] != 3 or not np.all(np.isfinite(X)):
        raise ValueError(f"landmarks must be a finite (N, 3) array, got shape {X.shape}")
    sfm_vis = np.asarray(sfm_vis)
    if sfm_vis.shape != (n, m):
        raise ValueError(f"sfm_vis must have shape ({n}, {m}) (landmarks x images), got {sfm_vis.shape}")
    sfm_vis = sfm_vis.astype(bool)
    centres = np.stack([camera_center(cams.R[j], cams.t[j]) for j in range(m)]) if m else np.zeros((0, 3))

    # Initial normal n0: mean direction from the landmark towards the cameras that observe it in SfM.
    n0 = np.zeros((n, 3))
    for b0 in range(0, m, image_batch):
        b1 = min(b0 + image_batch, m)
        n0 -= np.einsum("bn,bnc->nc", sfm_vis[:, b0:b1].T.astype(np.float64),
                        _directions_to_points(X, centres[b0:b1]))
    n0 = _unit_rows(n0)  # NaN for landmarks without SfM observations, as in the official code

    vis_depth = sfm_vis.copy()
    n_ref = np.zeros((n, 3))
    half = cfg.window_half_size_px
    loaded = 0
    images = range(m)
    if progress:
        images = tqdm(images, desc="sfm_depth visibility", unit="img")
    for j in images:
        depth = try_load_depth(load_depth_metric, j)
        if depth is None:
            continue
        w, h = int(cams.width[j]), int(cams.height[j])
        if depth.shape != (h, w):
            raise DepthDataError(f"depth map of image {j} has shape {depth.shape}, expected ({h}, {w}) = the "
                                 "image size (the official constants are in full-resolution pixels)", frame=j)
        loaded += 1
        # Stage 1: add visibilities where the depth map agrees with the landmark depth.
        if compat:
            w1, h1 = resized_size(w, h, downsample=1)
            K1 = scale_intrinsics(cams.K[j], w1 / w, h1 / h)
        else:
            w1, h1, K1 = w, h, cams.K[j]
        uv, z = project(X, cams.R[j], cams.t[j], K1)
        cand = np.flatnonzero((z > cfg.min_depth_m) & (z < cfg.max_depth_m) & inside_image(uv, w1, h1)
                              & ~vis_depth[:, j])
        d = depth[uv[cand, 1].astype(np.int64), uv[cand, 0].astype(np.int64)]  # truncation = int()
        with np.errstate(invalid="ignore"):
            agree = np.abs(z[cand] - d) / z[cand] < cfg.max_relative_depth_diff
        vis_depth[cand[agree], j] = True

        # Stage 2, part 1: plane normals from depth windows of the landmark's SfM images.
        ls = np.flatnonzero(sfm_vis[:, j])
        if len(ls) == 0:
            continue
        uv0, z0 = project(X[ls], cams.R[j], cams.t[j], cams.K[j])
        px, py = np.trunc(uv0[:, 0]), np.trunc(uv0[:, 1])
        ok = (px >= half) & (px < w - half) & (py >= half) & (py < h - half)
        if not compat:
            ok &= z0 > 0
        if not np.any(ok):
            continue
        normals = window_plane_normals(depth, px[ok].astype(np.int64), py[ok].astype(np.int64), cams.K[j],
                                       cams.R[j], half, compat, cfg.min_window_valid_fraction,
                                       cfg.landmark_chunk)
        lm = ls[ok]
        dot = np.sum(normals * n0[lm], axis=1)
        sign = np.where(dot > 0, 1.0, np.where(dot < 0, -1.0, 0.0))  # NaN (no plane or no n0): skipped
        n_ref[lm] += sign[:, None] * np.nan_to_num(normals)
    if m and not loaded:
        raise DepthDataError(f"none of the {m} images has a depth map; check the depth folder and the loader")

    # Stage 2, part 2: remove visibilities seen against the normal.
    has_ref = np.linalg.norm(n_ref, axis=1) > 0
    unit_ref = np.where(has_ref[:, None], _unit_rows(n_ref), 0.0)
    final = np.where(has_ref[:, None], unit_ref, n0)
    test_normal = unit_ref if compat else final
    vis = vis_depth.copy()
    for b0 in range(0, m, image_batch):
        b1 = min(b0 + image_batch, m)
        dot = np.einsum("nc,bnc->nb", test_normal, _directions_to_points(X, centres[b0:b1]))
        with np.errstate(invalid="ignore"):
            vis[:, b0:b1] &= ~(dot > cfg.max_normal_dot)  # NaN normal: no evidence, nothing removed
    return vis, final
