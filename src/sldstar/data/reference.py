"""The straightforward per-patch training input, as the official ``Indoor6Patches.__getitem__`` builds it.

Per item it opens and decodes the JPEG of every patch with PIL, resizes it, warps each positive patch on
its own through its homography with ``grid_sample`` on the full image, and labels each patch separately
(``utils/heatmap.py`` ``generate_heat_maps_gpu``). It replays the random parameters of
:class:`sldstar.data.patches.PatchSampler`, so it serves two purposes: the tests assert that the fast path gives
identical targets (and images up to interpolation rounding), and the training-input benchmark uses it as the baseline.
It deliberately shares no geometry code with the fast path beyond :mod:`sldstar.geometry`.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from sldstar.data.heatmaps import gaussian_heatmaps, loss_mask
from sldstar.data.image_cache import load_resized_image, training_intrinsics
from sldstar.data.patches import PatchParameters, PatchSampler, item_parameters
from sldstar.geometry import project, quat_wxyz_to_matrix
from sldstar.scene.indoor6 import Indoor6Scene


def _decode(scene: Indoor6Scene, frame_index: int, downsample: int, size: tuple[int, int]):
    """Float image (3, H, W) in [0, 1] (as torchvision ToTensor) and K at training resolution."""
    frame = scene.frames[frame_index]
    K, frame_size = training_intrinsics(frame, downsample)
    if frame_size != size:
        raise ValueError(f"{frame.name} resizes to {frame_size}, but the sampler expects {size}")
    pixels = load_resized_image(scene.image_path(frame.name), (frame.width, frame.height), size)
    return torch.from_numpy(pixels).permute(2, 0, 1).float() / 255.0, K, frame.R, frame.t


def _clamped_crop_corner(x: float, y: float, u: np.ndarray, ps: int, W: int, H: int) -> tuple[int, int]:
    """Official ``_extract_patch(adjust_boundary=True)``: left/top around (x, y), moved inside the image."""
    left, top = int(int(x) - u[0] * ps), int(int(y) - u[1] * ps)
    if top < 0:
        top = 0
    elif top + ps >= H:
        top = H - ps
    if left < 0:
        left = 0
    elif left + ps >= W:
        left = W - ps
    return left, top


def _labels(sampler: PatchSampler, K, R, t, left: int, top: int, frame_index: int):
    """Patch coordinates (L, 2) of all landmarks and their visibility value (L,) in one patch."""
    ps = sampler.patch_size
    uv, z = project(sampler.landmarks_xyz, R, t, K)
    x, y = uv[:, 0], uv[:, 1]
    inside = (x < left + ps) & (x >= left) & (y < top + ps) & (y >= top) & (z > 0)
    visible = sampler.visibility[:, frame_index]
    value = 1.0 * (visible & inside) + 0.5 * (~visible & inside)
    return uv - np.array([left, top]), value


def reference_item(sampler: PatchSampler, scene: Indoor6Scene, downsample: int, params: PatchParameters) -> dict:
    """One item built patch by patch from the JPEGs. Same keys and shapes as ``PatchSampler.build_batch``
    (``image``, ``heatmap``, ``mask``, ``visibility``, ``landmark_uv``, ``warped``, ``frame``) for P patches."""
    ps, W, H = sampler.patch_size, sampler.width, sampler.height
    Q = len(params.landmarks)
    patches, uvs, values, warped = [], [], [], []

    for k in range(Q):
        frame_index = int(params.frames[k])
        image, K, R, t = _decode(scene, frame_index, downsample, (W, H))
        xyz = sampler.landmarks_xyz[params.landmarks[k]][None]
        use_warp = False
        if sampler.augment:
            R_g = quat_wxyz_to_matrix(params.quaternions[k])
            K_s = K.copy()
            K_s[:2, :2] *= params.focal_scales[k]
            R_v, t_v = R_g @ R, R_g @ t
            uv, _ = project(xyz, R_v, t_v, K_s)
            left = int(int(uv[0, 0]) - params.shift[k, 0] * ps)
            top = int(int(uv[0, 1]) - params.shift[k, 1] * ps)
            yy, xx = np.meshgrid(np.arange(top, top + ps), np.arange(left, left + ps), indexing="ij")
            pts = np.stack([xx.ravel(), yy.ravel(), np.ones(ps * ps)])
            src = K @ R_g.T @ np.linalg.inv(K_s) @ pts
            src = src[:2] / src[2:]
            normalised = np.diag([2.0 / W, 2.0 / H]) @ (src - np.array([[0.5 * (W - 1)], [0.5 * (H - 1)]]))
            invalid = (normalised[0] < -1) | (normalised[0] > 1) | (normalised[1] < -1) | (normalised[1] > 1)
            use_warp = invalid.sum() <= sampler.max_outside * ps * ps
        if use_warp:
            grid = torch.from_numpy(normalised.T.reshape(1, ps, ps, 2)).float()
            patch = F.grid_sample(image[None], grid, mode="bilinear", padding_mode="zeros", align_corners=False)[0]
            uv_patch, value = _labels(sampler, K_s, R_v, t_v, left, top, frame_index)
        else:
            uv, _ = project(xyz, R, t, K)
            u = params.fallback_shift[k] if sampler.augment else params.shift[k]
            left, top = _clamped_crop_corner(uv[0, 0], uv[0, 1], u, ps, W, H)
            patch = image[:, top:top + ps, left:left + ps]
            uv_patch, value = _labels(sampler, K, R, t, left, top, frame_index)
        patches.append(patch)
        uvs.append(uv_patch)
        values.append(value)
        warped.append(use_warp)

    if len(params.frames) > Q:
        frame_index = int(params.frames[Q])
        image, K, R, t = _decode(scene, frame_index, downsample, (W, H))
        for corner in params.random_corner:
            top, left = int(corner[1] * (H - ps)), int(corner[0] * (W - ps))
            patches.append(image[:, top:top + ps, left:left + ps])
            uv_patch, value = _labels(sampler, K, R, t, left, top, frame_index)
            uvs.append(uv_patch)
            values.append(value)
            warped.append(False)

    images = torch.stack(patches) + torch.from_numpy(params.photometric_offset).float()[:, :, None, None]
    images = images.clamp(0.0, 1.0)
    heatmaps, uv_out, value_out = [], torch.from_numpy(np.stack(uvs)), torch.from_numpy(np.stack(values))
    for k in range(len(patches)):
        heatmaps.append(gaussian_heatmaps(uv_out[k:k + 1], value_out[k:k + 1], ps, ps,
                                          sampler.output_stride, sampler.sigma)[0])
    return {"image": images, "heatmap": torch.stack(heatmaps), "mask": loss_mask(value_out),
            "visibility": value_out.float(), "landmark_uv": uv_out.float(),
            "warped": torch.tensor(warped), "frame": torch.from_numpy(params.frames)}


class ReferencePatchDataset(Dataset):
    """Per-item reference pipeline over the scene's JPEGs; keys as :class:`sldstar.data.patches.PatchDataset`."""

    def __init__(self, sampler: PatchSampler, scene: Indoor6Scene, downsample: int, seed: int = 0):
        self.sampler, self.scene, self.downsample, self.seed = sampler, scene, int(downsample), int(seed)

    def __len__(self) -> int:
        return len(self.sampler.train_frames)

    def __getitem__(self, key) -> dict:
        return reference_item(self.sampler, self.scene, self.downsample, item_parameters(self.sampler, self.seed, key))


def collate_reference_items(items: list[dict]) -> dict:
    """Concatenate reference items along the patch axis."""
    return {key: torch.cat([it[key] for it in items]) for key in items[0]}
