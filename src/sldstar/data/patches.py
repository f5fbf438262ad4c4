"""SLD* training patches (official ``Indoor6Patches`` in ``dataloader/indoor6.py``), vectorised over a batch and
able to run on the training device.

One item = ``positives`` landmark-centred patches (each from a train image that sees the landmark, through
a random virtual rotation and focal scale) + ``randoms`` uniform crops of the item's own image; every patch
is labelled for ALL L landmarks of the member (1 visible / 0.5 inside but not visible / 0 outside).

The work is split in two:

* CPU (:class:`PatchDataset`, DataLoader workers): draw the random parameters of an item from a generator
  seeded by (seed, epoch, item) (:meth:`PatchSampler.draw_parameters`), compute each patch's camera,
  placement, the >25 %-outside fallback and the source WINDOW that holds every bilinear tap of the patch
  (:meth:`PatchSampler.patch_geometry`), and crop these windows from the cached uint8 images. Only the
  small windows and a few matrices travel to the device.
* device (:meth:`PatchSampler.build_batch`, called from ``on_after_batch_transfer``): per-patch homography
  ``H = K R_g^T K_s^-1``, one batched ``grid_sample`` (bilinear, zero padding, ``align_corners=False``),
  projection of all landmarks into all patches, Gaussian targets, loss mask and photometric jitter.

The fallback decision lives on the CPU side because it decides which pixels to crop; the device part warps
every patch with the camera the CPU part chose (an unwarped patch is copied from its window exactly).
:mod:`sldstar.data.reference` is the per-patch implementation of the same procedure, used to test this one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset, Sampler

from sldstar.data.heatmaps import INSIDE_NOT_VISIBLE, default_sigma, gaussian_heatmaps, loss_mask
from sldstar.data.image_cache import ImageCache
from sldstar.geometry import project_many, quat_wxyz_to_matrix

# Independent random streams of one seed (numpy SeedSequence spawn keys).
SHUFFLE_STREAM = 0
ITEM_STREAM = 1


def item_rng(seed: int, epoch: int, item: int) -> np.random.Generator:
    """The generator of one training item: a pure function of (seed, epoch, item)."""
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(ITEM_STREAM, int(epoch), int(item))))


def epoch_permutation(num_items: int, seed: int, epoch: int) -> np.ndarray:
    """The shuffled item order of one epoch: a pure function of (seed, epoch)."""
    rng = np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(SHUFFLE_STREAM, int(epoch))))
    return rng.permutation(num_items)


def item_parameters(sampler: PatchSampler, seed: int, key) -> PatchParameters:
    """The random parameters of the item ``key`` = ``(epoch, item)`` or a bare item (epoch 0)."""
    epoch, item = key if isinstance(key, tuple | list) else (0, key)
    num_items = len(sampler.train_frames)
    if not 0 <= int(item) < num_items:
        raise IndexError(f"item {item} out of range for {num_items} train images")
    return sampler.draw_parameters(item_rng(seed, epoch, item), int(item))


@dataclass(frozen=True)
class PatchParameters:
    """Every random draw of one item; P = Q positives followed by R random patches.

    Fields: ``item`` (position in the train list), ``landmarks`` (Q,) local landmark index of each positive,
    ``frames`` (P,) global image index of each patch, ``quaternions`` (Q, 4) unit (w, x, y, z) virtual
    rotations, ``focal_scales`` (Q,), ``shift`` (Q, 2) and ``fallback_shift`` (Q, 2) uniforms u in [0, 1)
    (the landmark lands u * patch_size from the patch's left/top edge, x then y), ``random_corner`` (R, 2)
    uniforms of the random crops' left/top, ``photometric_offset`` (P, 3) colour offsets in [0, 1] units,
    ``gain`` (P, 3) factors on each channel's linear light (exposure times colour cast), ``noise_std`` (P,)
    sensor-noise standard deviations in [0, 1] units (1 and 0 unless ``exposure_stops`` / ``colour_stops`` /
    ``noise_std`` are set) and ``noise_seed`` the item's seed of the per-pixel noise.
    """

    item: int
    landmarks: np.ndarray
    frames: np.ndarray
    quaternions: np.ndarray
    focal_scales: np.ndarray
    shift: np.ndarray
    fallback_shift: np.ndarray
    random_corner: np.ndarray
    photometric_offset: np.ndarray
    gain: np.ndarray
    noise_std: np.ndarray
    noise_seed: int


@dataclass(frozen=True)
class PatchGeometry:
    """Deterministic geometry of one item's P patches, derived from :class:`PatchParameters`.

    ``K_source`` (P, 3, 3) intrinsics of the source image, ``K_patch`` / ``R_patch`` / ``t_patch`` the camera
    the patch is cut from (virtual if warped, else the source camera), ``R_aug`` (P, 3, 3) the virtual
    rotation R_g (identity if unwarped), ``origin`` (P, 2) int (left, top) of the patch in the patch camera's
    pixels, ``warped`` (P,) bool, ``window_origin`` (P, 2) and ``window_size`` (P, 2) int (x, y) / (w, h) of the
    source window in source pixels.
    """

    K_source: np.ndarray
    K_patch: np.ndarray
    R_aug: np.ndarray
    R_patch: np.ndarray
    t_patch: np.ndarray
    origin: np.ndarray
    warped: np.ndarray
    window_origin: np.ndarray
    window_size: np.ndarray


def unwarped_origin(uv_N2: np.ndarray, shift_N2: np.ndarray, patch_size: int, width: int, height: int) -> np.ndarray:
    """Left/top (N, 2) int of crops around projections ``uv`` clamped to the image (official ``_extract_patch``).

    ``left = int(int(x) - u * patch)`` (both truncations as coded), then ``left < 0 -> 0``, else
    ``left + patch >= W -> W - patch``; the same for top.
    """
    corner = np.trunc(np.trunc(uv_N2) - shift_N2 * patch_size)
    # "right >= W -> left = W - patch" only changes lefts beyond W - patch: a clip to [0, W - patch].
    return np.clip(corner, 0, np.array([width, height]) - patch_size).astype(np.int64)


def outside_count(src_xy_NS2: np.ndarray, width: int, height: int) -> np.ndarray:
    """Sampling points (N, S, 2) whose normalised grid coordinate is outside [-1, 1] (``Indoor6Patches``), per
    patch (N,)."""
    scale = np.array([2.0 / width, 2.0 / height])
    centre = 0.5 * (np.array([width, height]) - 1.0)
    normalised = (src_xy_NS2 - centre) * scale
    return np.any((normalised < -1) | (normalised > 1), axis=-1).sum(axis=-1)


class PatchSampler:
    """The official patch sampling of one ensemble member (``Indoor6Patches``), CPU parameters + batched device part.

    Args:
        landmarks_xyz: (L, 3) world coordinates of this member's landmarks (channel order).
        visibility: (L, M) bool, column j = global image j.
        train_frames: (T,) global indices of the train images; item k's random patches come from frame k.
        K: (M, 3, 3) intrinsics at training resolution; R (M, 3, 3), t (M, 3) cam_from_world.
        image_size: training image size (W, H) in pixels.
        patch_size: patch side in pixels (a multiple of ``output_stride``, at most W and H).
        positives, randoms: patches per item of each kind.
        output_stride: ds; heatmaps are patch_size / ds cells wide.
        sigma: Gaussian sigma in heatmap cells (default 20 / ds).
        augment: virtual rotation + focal scale for the positives (else clamped crops).
        rotation_range: the quaternion's x, y, z are rotation_range * (U - 1/2) before normalisation.
        focal_range: fx, fy of the virtual camera are multiplied by U[lo, hi].
        max_outside: fraction of sampling points outside the image above which a warp is discarded.
        photometric: add the official colour jitter.
        exposure_stops: s > 0 multiplies each patch's linear light (sRGB taken as gamma 2.2) by 2^(s (2U - 1)),
            a camera's exposure error of up to s stops either way (not official; 0: off).
        noise_std: n > 0 adds per-pixel, per-channel Gaussian noise of standard deviation n U (in [0, 1] image
            units) to each patch, the sensor noise of dim, auto-exposed sessions (not official; 0: off).
        colour_stops: c > 0 multiplies each patch's linear light, channel by channel, by 2^(c (2U - 1)) (one U
            per channel), the colour cast of light of another colour (tinted bulbs, daylight against lamps; not
            official; 0: off).
    """

    def __init__(self, landmarks_xyz, visibility, train_frames, K, R, t, image_size, patch_size: int = 96,
                 positives: int = 4, randoms: int = 4, output_stride: int = 8, sigma: float | None = None,
                 augment: bool = True, rotation_range: float = 0.1, focal_range=(0.9, 1.1),
                 max_outside: float = 0.25, photometric: bool = True, exposure_stops: float = 0.0,
                 noise_std: float = 0.0, colour_stops: float = 0.0):
        self.landmarks_xyz = np.asarray(landmarks_xyz, dtype=np.float64)
        self.visibility = np.asarray(visibility).astype(bool)
        self.train_frames = np.asarray(train_frames, dtype=np.int64).reshape(-1)
        self.K = np.asarray(K, dtype=np.float64)
        self.R = np.asarray(R, dtype=np.float64)
        self.t = np.asarray(t, dtype=np.float64)
        self.width, self.height = (int(v) for v in image_size)
        self.patch_size, self.positives, self.randoms = int(patch_size), int(positives), int(randoms)
        self.output_stride = int(output_stride)
        self.sigma = default_sigma(self.output_stride) if sigma is None else float(sigma)
        self.augment, self.photometric = bool(augment), bool(photometric)
        self.rotation_range = float(rotation_range)
        self.focal_range = (float(focal_range[0]), float(focal_range[1]))
        self.max_outside = float(max_outside)
        self.exposure_stops, self.noise_std = float(exposure_stops), float(noise_std)
        self.colour_stops = float(colour_stops)
        self._validate()
        # Visible train images of each landmark as CSR lists, for O(1) positive-image draws.
        rows, cols = np.nonzero(self.visibility[:, self.train_frames])
        self._visible_count = np.bincount(rows, minlength=self.num_landmarks)
        self._visible_start = np.concatenate([[0], np.cumsum(self._visible_count)[:-1]])
        self._visible_frames = np.append(self.train_frames[cols], -1)  # sentinel: a valid index for count 0
        self._device_landmarks: dict = {}

    def _validate(self) -> None:
        L, M = len(self.landmarks_xyz), len(self.K)
        if self.landmarks_xyz.ndim != 2 or self.landmarks_xyz.shape[1] != 3 or L == 0:
            raise ValueError(f"landmarks_xyz must have shape (L, 3) with L > 0, got {self.landmarks_xyz.shape}")
        if not np.all(np.isfinite(self.landmarks_xyz)):
            raise ValueError("landmarks_xyz contains NaN or inf")
        if self.K.shape != (M, 3, 3) or self.R.shape != (M, 3, 3) or self.t.shape != (M, 3):
            raise ValueError(f"K, R, t must have shapes (M, 3, 3), (M, 3, 3), (M, 3); got {self.K.shape}, "
                             f"{self.R.shape}, {self.t.shape}")
        if self.visibility.shape != (L, M):
            raise ValueError(f"visibility must have shape (L, M) = ({L}, {M}), got {self.visibility.shape}")
        if len(self.train_frames) == 0 or self.train_frames.min() < 0 or self.train_frames.max() >= M:
            raise ValueError(f"train_frames must be a non-empty list of image indices in [0, {M})")
        ps, ds = self.patch_size, self.output_stride
        if ps <= 0 or ds <= 0 or ps % ds:
            raise ValueError(f"patch_size {ps} must be a positive multiple of the output stride {ds}")
        if ps > self.width or ps > self.height:
            raise ValueError(f"patch_size {ps} exceeds the training image size {self.width}x{self.height}")
        if self.positives < 0 or self.randoms < 0 or self.positives + self.randoms == 0:
            raise ValueError(f"need positives >= 0, randoms >= 0 and at least one patch, got "
                             f"{self.positives}, {self.randoms}")
        lo, hi = self.focal_range
        if not 0 < lo <= hi:
            raise ValueError(f"focal_range must satisfy 0 < lo <= hi, got {self.focal_range}")
        if not 0 <= self.max_outside <= 1:
            raise ValueError(f"max_outside must be a fraction in [0, 1], got {self.max_outside}")
        if not (self.exposure_stops >= 0 and self.noise_std >= 0 and self.colour_stops >= 0):
            raise ValueError(f"exposure_stops, noise_std and colour_stops must be >= 0, got {self.exposure_stops}, "
                             f"{self.noise_std}, {self.colour_stops}")

    # -- sizes ------------------------------------------------------------------------------------
    @property
    def num_landmarks(self) -> int:
        return len(self.landmarks_xyz)

    @property
    def patches_per_item(self) -> int:
        return self.positives + self.randoms

    @property
    def heatmap_size(self) -> tuple[int, int]:
        """(h, w) of a patch's heatmaps."""
        return self.patch_size // self.output_stride, self.patch_size // self.output_stride

    @property
    def landmarks_without_train_view(self) -> np.ndarray:
        """Local indices of landmarks no train image sees (their positives come from a random train image)."""
        return np.flatnonzero(self._visible_count == 0)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_device_landmarks"] = {}  # never ship device tensors to DataLoader workers
        return state

    # -- CPU part ---------------------------------------------------------------------------------
    def draw_parameters(self, rng: np.random.Generator, item: int) -> PatchParameters:
        """All random draws of train item ``item`` (``Indoor6Patches.__getitem__``). The same draws are made
        whatever the flags."""
        Q, Rn, L = self.positives, self.randoms, self.num_landmarks
        # Distinct landmarks as the official permutation(L)[:4]; with L < Q repeats keep 8 patches per item.
        landmarks = rng.permutation(L)[:Q] if L >= Q else rng.integers(0, L, Q)
        # A uniform train image among those that see the landmark; if none does, a uniform train image.
        u_image = rng.random(Q)
        count = self._visible_count[landmarks]
        pick = np.minimum((u_image * count).astype(np.int64), np.maximum(count - 1, 0))
        seen = self._visible_frames[self._visible_start[landmarks] + pick]
        T = len(self.train_frames)
        unseen = self.train_frames[np.minimum((u_image * T).astype(np.int64), T - 1)]
        positive_frames = np.where(count > 0, seen, unseen)
        quaternions = np.ones((Q, 4))
        quaternions[:, 1:] = self.rotation_range * (rng.random((Q, 3)) - 0.5)
        quaternions /= np.linalg.norm(quaternions, axis=1, keepdims=True)
        lo, hi = self.focal_range
        focal_scales = lo + (hi - lo) * rng.random(Q)
        shift, fallback_shift = rng.random((Q, 2)), rng.random((Q, 2))
        random_corner = rng.random((Rn, 2))
        P = Q + Rn
        per_channel = rng.random() < 0.5
        channel_offset = 0.02 * (rng.random((P, 3)) - 0.5)  # +-0.01 per channel (p = 1/2)
        common_offset = 0.2 * (rng.random((P, 1)) - 0.5)  # else +-0.1 shared by the three channels
        offset = channel_offset if per_channel else np.repeat(common_offset, 3, axis=1)
        # Drawn after every official draw, so that those stay the same whether the sensor jitter is on or off.
        gain = 2.0 ** (self.exposure_stops * (2.0 * rng.random(P) - 1.0))
        noise_std = self.noise_std * rng.random(P)
        noise_seed = int(rng.integers(0, 2**40))
        # Last, so that the sensor jitter's draws stay the same whether the colour cast is on or off.
        gain = gain[:, None] * 2.0 ** (self.colour_stops * (2.0 * rng.random((P, 3)) - 1.0))
        if not self.augment:
            quaternions = np.tile([1.0, 0.0, 0.0, 0.0], (Q, 1))
            focal_scales = np.ones(Q)
        if not self.photometric:
            offset = np.zeros((P, 3))
        frames = np.concatenate([positive_frames, np.full(Rn, self.train_frames[item])]).astype(np.int64)
        return PatchParameters(int(item), landmarks.astype(np.int64), frames, quaternions, focal_scales, shift,
                               fallback_shift, random_corner, offset, gain, noise_std, noise_seed)

    def patch_geometry(self, params: PatchParameters) -> PatchGeometry:
        """Cameras, placement, fallback and source windows of the item's patches (numpy, float64)."""
        Q, ps, W, H = self.positives, self.patch_size, self.width, self.height
        frames = params.frames
        P = len(frames)
        K_source, R_source, t_source = self.K[frames], self.R[frames], self.t[frames]
        K_patch, R_patch, t_patch = K_source.copy(), R_source.copy(), t_source.copy()
        R_aug = np.tile(np.eye(3), (P, 1, 1))
        origin = np.zeros((P, 2), np.int64)
        warped = np.zeros(P, bool)
        window_origin = np.zeros((P, 2), np.int64)
        window_size = np.full((P, 2), ps, np.int64)
        xyz = self.landmarks_xyz[params.landmarks]

        if self.augment and Q:
            R_g = np.stack([quat_wxyz_to_matrix(q) for q in params.quaternions])
            K_s = K_source[:Q].copy()
            K_s[:, :2, :2] *= params.focal_scales[:, None, None]
            R_v = R_g @ R_source[:Q]
            t_v = np.einsum("qij,qj->qi", R_g, t_source[:Q])
            uv_v = _project_each(xyz, R_v, t_v, K_s)
            origin_v = np.trunc(np.trunc(uv_v) - params.shift * ps).astype(np.int64)
            src = warp_points(K_source[:Q] @ np.transpose(R_g, (0, 2, 1)) @ np.linalg.inv(K_s), origin_v, ps)
            warped[:Q] = outside_count(src, W, H) <= self.max_outside * ps * ps
            w = np.flatnonzero(warped[:Q])
            K_patch[w], R_patch[w], t_patch[w], R_aug[w], origin[w] = K_s[w], R_v[w], t_v[w], R_g[w], origin_v[w]
            # Every bilinear tap inside the image (floor and floor + 1 of each point) must be in the window.
            lo = np.floor(np.nanmin(src[w], axis=1))
            hi = np.floor(np.nanmax(src[w], axis=1)) + 1
            limit = np.array([W - 1, H - 1])
            lo, hi = np.clip(lo, 0, limit), np.clip(hi, 0, limit)
            window_origin[w] = lo.astype(np.int64)
            window_size[w] = np.maximum(hi - lo + 1, 1).astype(np.int64)

        crop = np.flatnonzero(~warped[:Q])
        if len(crop):
            uv = _project_each(xyz[crop], R_source[crop], t_source[crop], K_source[crop])
            shift = params.fallback_shift[crop] if self.augment else params.shift[crop]
            origin[crop] = unwarped_origin(uv, shift, ps, W, H)
        # Random crops: top = int(U (H - ps)), left = int(U (W - ps)), no augmentation.
        origin[Q:] = np.trunc(params.random_corner * np.array([W - ps, H - ps])).astype(np.int64)
        window_origin[~warped] = origin[~warped]
        return PatchGeometry(K_source, K_patch, R_aug, R_patch, t_patch, origin, warped, window_origin, window_size)

    def dataset(self, images: ImageCache | np.ndarray, seed: int = 0) -> PatchDataset:
        """The CPU part over cached images: an :class:`ImageCache` or an (M, H, W, 3) uint8 array."""
        return PatchDataset(self, images, seed)

    # -- device part ------------------------------------------------------------------------------
    def _landmarks_on(self, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
        key = (str(device), dtype)
        if key not in self._device_landmarks:
            self._device_landmarks[key] = torch.as_tensor(self.landmarks_xyz, dtype=dtype, device=device)
        return self._device_landmarks[key]

    @property
    def sensor_jitter(self) -> bool:
        """Whether exposure, colour-cast or noise jitter is on (off: the batches are the official ones bit for
        bit)."""
        return self.exposure_stops > 0 or self.colour_stops > 0 or self.noise_std > 0

    def _sensor_jitter(self, image: torch.Tensor, b: dict) -> torch.Tensor:
        """Exposure and colour-cast gains on linear light, then Gaussian sensor noise (each only if on);
        ``image`` (P, 3, h, w) in [0, 1]."""
        if self.exposure_stops > 0 or self.colour_stops > 0:
            gain = b["gain"].float()[:, :, None, None]
            image = (image.clamp(0.0, 1.0).pow(2.2) * gain).clamp_(0.0, 1.0).pow_(1.0 / 2.2)
        if self.noise_std > 0:
            # One generator per batch, seeded by its items' seeds: the same batch gets the same noise.
            seed = int(b["noise_seed"].sum()) % 2**62
            generator = torch.Generator(device=image.device).manual_seed(seed)
            noise = torch.randn(image.shape, generator=generator, device=image.device, dtype=image.dtype)
            image = image + noise * b["noise_std"].float()[:, None, None, None]
        return image

    def build_batch(self, batch: dict, device: torch.device | str | None = None,
                    channels_last: bool = False) -> dict:
        """Warp, label and jitter a collated batch of items (:func:`collate_patch_items`) on ``device``.

        Returns ``image`` (P, 3, ps, ps) float32 in [0, 1], ``heatmap`` (P, L, ps/ds, ps/ds) float32,
        ``mask`` (P, L) bool (maps in the loss), ``visibility`` (P, L) float32 (1 / 0.5 / 0),
        ``landmark_uv`` (P, L, 2) patch pixel coordinates of every landmark, ``patch_landmark`` (P,) the
        positive's local landmark index (-1 for random patches), ``frame`` (P,) and ``warped`` (P,).
        """
        device = torch.device(device) if device is not None else batch["window"].device
        # Cameras and labels in float64 (MPS has none: float32) so targets match the reference bit for bit.
        gdtype = torch.float32 if device.type == "mps" else torch.float64
        b = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
        ps = self.patch_size
        P = b["window"].shape[0]

        window = b["window"].permute(0, 3, 1, 2).float().div_(255.0)  # (P, 3, h, w)
        K_source, K_patch = b["K_source"].to(gdtype), b["K_patch"].to(gdtype)
        origin = b["origin"].to(gdtype)  # (P, 2) left, top
        eye = torch.eye(3, device=device, dtype=gdtype).expand(P, 3, 3)
        # One (P, 3, 3) matrix per patch, composed in float64: patch pixel (j, i) -> virtual pixel (left + j,
        # top + i) -> source pixel by H = K R_g^T K_s^-1 -> window pixel -> grid_sample's normalised
        # coordinate (align_corners=False: x_n = (2 x + 1) / w - 1). Applying it in float32 is then accurate
        # to ~1e-5 px because the patch coordinates are small.
        to_patch = eye.clone()
        to_patch[:, :2, 2] = origin
        win_wh = torch.tensor([window.shape[3], window.shape[2]], device=device, dtype=gdtype)
        to_grid = eye.clone()
        to_grid[:, [0, 1], [0, 1]] = 2 / win_wh
        to_grid[:, :2, 2] = (1 - 2 * b["window_origin"].to(gdtype)) / win_wh - 1
        homography = K_source @ b["R_aug"].to(gdtype).transpose(1, 2) @ torch.linalg.inv(K_patch)
        M = (to_grid @ homography @ to_patch).float()
        steps = torch.arange(ps, device=device, dtype=torch.float32)
        x_h, y_h, w_h = (M[:, r, 0, None, None] * steps + (M[:, r, 1, None] * steps + M[:, r, 2, None])[:, :, None]
                         for r in range(3))  # each (P, ps rows, ps cols), broadcast: no pixel tensor
        grid = torch.stack([x_h / w_h, y_h / w_h], dim=-1)
        sampled = F.grid_sample(window, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        image = torch.where(b["warped"][:, None, None, None], sampled, window[:, :, :ps, :ps])
        if self.sensor_jitter:
            image = self._sensor_jitter(image, b)
        image = (image + b["photometric_offset"].float()[:, :, None, None]).clamp_(0.0, 1.0)
        if channels_last:
            image = image.contiguous(memory_format=torch.channels_last)

        cam = torch.einsum("pij,lj->pli", b["R_patch"].to(gdtype), self._landmarks_on(device, gdtype))
        cam = cam + b["t_patch"].to(gdtype)[:, None, :]
        z = cam[..., 2]
        safe_z = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)  # as geometry.project
        focal = torch.stack([K_patch[:, 0, 0], K_patch[:, 1, 1]], dim=-1)[:, None, :]
        centre = torch.stack([K_patch[:, 0, 2], K_patch[:, 1, 2]], dim=-1)[:, None, :]
        uv = cam[..., :2] / safe_z[..., None] * focal + centre
        corner = origin[:, None, :]
        inside = ((uv >= corner) & (uv < corner + ps)).all(dim=-1) & (z > 0)
        value = torch.where(b["visible"], 1.0, INSIDE_NOT_VISIBLE) * inside
        uv_patch = uv - corner
        heatmap = gaussian_heatmaps(uv_patch, value, ps, ps, self.output_stride, self.sigma)
        return {"image": image, "heatmap": heatmap, "mask": loss_mask(value), "visibility": value.float(),
                "landmark_uv": uv_patch.float(), "patch_landmark": b["patch_landmark"], "frame": b["frame"],
                "warped": b["warped"]}


def _project_each(points_N3: np.ndarray, R_N33: np.ndarray, t_N3: np.ndarray, K_N33: np.ndarray) -> np.ndarray:
    """Pixel (N, 2) of point n in camera n (N is a handful of positives: the N x N projection is cheap)."""
    n = np.arange(len(points_N3))
    return project_many(points_N3, R_N33, t_N3, K_N33)[0][n, n]


def warp_points(homography_N33: np.ndarray, origin_N2: np.ndarray, patch_size: int) -> np.ndarray:
    """Source pixels (N, patch^2, 2) of a patch's pixel grid (row-major) under ``H`` (virtual -> source)."""
    steps = np.arange(patch_size, dtype=np.float64)
    gx, gy = np.meshgrid(steps, steps)  # (ps, ps): x varies along columns
    grid = np.stack([gx.ravel(), gy.ravel(), np.ones(patch_size * patch_size)])  # (3, S)
    grid = grid[None].repeat(len(origin_N2), 0)
    grid[:, :2] += origin_N2[:, :, None]
    src = homography_N33 @ grid  # (N, 3, S)
    return np.transpose(src[:, :2] / src[:, 2:], (0, 2, 1))


class PatchDataset(Dataset):
    """The CPU part: item -> random parameters -> source windows cropped from the cached images.

    Keys are ``(epoch, item)`` pairs (as yielded by :class:`EpochShuffleSampler`) or a bare item (epoch 0).
    Returns a dict of numpy arrays, all with the item's P patches first: ``window`` (P, h, w, 3) uint8
    (zero padded to the largest window), ``window_origin``, ``origin`` (P, 2) int64, ``K_source``, ``K_patch``,
    ``R_aug``, ``R_patch`` (P, 3, 3), ``t_patch`` (P, 3) float64, ``warped`` (P,) bool, ``visible`` (P, L) bool,
    ``photometric_offset`` (P, 3), ``gain`` (P, 3), ``noise_std`` (P,) float32, ``noise_seed`` (P,) (the item's seed,
    once per patch), ``frame`` (P,) and ``patch_landmark`` (P,) int64.
    """

    def __init__(self, sampler: PatchSampler, images: ImageCache | np.ndarray, seed: int = 0):
        shape = ((len(images), images.height, images.width, 3) if isinstance(images, ImageCache)
                 else tuple(images.shape))
        expected = (len(sampler.K), sampler.height, sampler.width, 3)
        if shape != expected:
            raise ValueError(f"images must have shape {expected} to match the sampler, got {shape}")
        # An ImageCache is kept as is: it pickles without its pixels and each worker maps the file itself.
        self.sampler, self.source, self.seed = sampler, images, int(seed)

    @property
    def images(self) -> np.ndarray:
        return self.source.images if isinstance(self.source, ImageCache) else self.source

    def __len__(self) -> int:
        return len(self.sampler.train_frames)

    def __getitem__(self, key) -> dict:
        params = item_parameters(self.sampler, self.seed, key)
        geom = self.sampler.patch_geometry(params)
        P = len(params.frames)
        # At least patch-sized: the device part copies unwarped patches as window[:ps, :ps].
        w_max, h_max = np.maximum(geom.window_size.max(axis=0), self.sampler.patch_size)
        windows = np.zeros((P, h_max, w_max, 3), np.uint8)
        for k in range(P):
            (x0, y0), (w, h) = geom.window_origin[k], geom.window_size[k]
            windows[k, :h, :w] = self.images[params.frames[k], y0:y0 + h, x0:x0 + w]
        patch_landmark = np.full(P, -1, np.int64)
        patch_landmark[: len(params.landmarks)] = params.landmarks
        return {"window": windows, "window_origin": geom.window_origin, "origin": geom.origin,
                "K_source": geom.K_source, "K_patch": geom.K_patch, "R_aug": geom.R_aug,
                "R_patch": geom.R_patch, "t_patch": geom.t_patch, "warped": geom.warped,
                "visible": self.sampler.visibility[:, params.frames].T.copy(),
                "photometric_offset": params.photometric_offset.astype(np.float32),
                "gain": params.gain.astype(np.float32), "noise_std": params.noise_std.astype(np.float32),
                "noise_seed": np.full(P, params.noise_seed, np.int64),
                "frame": params.frames, "patch_landmark": patch_landmark}


def collate_patch_items(items: list[dict]) -> dict:
    """Concatenate :class:`PatchDataset` items along the patch axis as torch tensors (windows zero padded)."""
    h = max(it["window"].shape[1] for it in items)
    w = max(it["window"].shape[2] for it in items)
    out = {}
    for key in items[0]:
        if key == "window":
            windows = np.zeros((sum(len(it["window"]) for it in items), h, w, 3), np.uint8)
            start = 0
            for it in items:
                n, ih, iw = it["window"].shape[:3]
                windows[start:start + n, :ih, :iw] = it["window"]
                start += n
            out[key] = torch.from_numpy(windows)
        else:
            out[key] = torch.from_numpy(np.concatenate([it[key] for it in items]))
    return out


class EpochShuffleSampler(Sampler):
    """Yields ``(epoch, item)`` for a fresh permutation of the items each epoch, seeded by (seed, epoch).

    Lightning calls :meth:`set_epoch` before every epoch; the epoch travels with each key, so workers
    (persistent or not) derive the same item generators as a single process would.
    """

    def __init__(self, num_items: int, seed: int = 0, shuffle: bool = True):
        self.num_items, self.seed, self.shuffle = int(num_items), int(seed), bool(shuffle)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __iter__(self):
        order = epoch_permutation(self.num_items, self.seed, self.epoch) if self.shuffle else range(self.num_items)
        for item in order:
            yield self.epoch, int(item)

    def __len__(self) -> int:
        return self.num_items
