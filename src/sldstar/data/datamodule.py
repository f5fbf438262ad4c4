"""``LandmarkDataModule``: training patches and full-image validation/test data of one ensemble member.

* train: :class:`sldstar.data.patches.PatchDataset` items (``positives + randoms`` patches each), one epoch =
  one item per train image in a shuffled order; the batched warp/label/target step
  (:meth:`PatchSampler.build_batch`) runs in ``on_after_batch_transfer``, i.e. on the training device.
* val / test: full images at training resolution with their ground truth (official ``Indoor6``).

All images come from the decoded-once cache (:mod:`sldstar.data.image_cache`).
"""

from __future__ import annotations

from pathlib import Path

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset

from sldstar.data.heatmaps import INSIDE_NOT_VISIBLE
from sldstar.data.image_cache import ImageCache, load_or_build_image_cache
from sldstar.data.patches import EpochShuffleSampler, PatchDataset, PatchSampler, collate_patch_items
from sldstar.geometry import inside_image, project, to_camera
from sldstar.scene.indoor6 import Indoor6Scene, SceneFormatError, read_visibility


class LandmarkDataError(ValueError):
    """The landmarks, landmark ids or visibility given to the data module are inconsistent."""


class FullImageDataset(Dataset):
    """Full images of some frames with their ground truth (official ``Indoor6.__getitem__``).

    Item: ``image`` (3, H, W) float32 in [0, 1], ``K`` (3, 3) float32 at training resolution, ``R`` (3, 3) and
    ``t`` (3,) float64 cam_from_world, ``landmarks_cam`` (L, 3) float32 camera-frame landmarks, ``landmark_uv``
    (L, 2) float32 pixels, ``visibility`` (L,) float32 (1 visible and inside, 0.5 inside but not visible, 0
    outside or behind the camera), ``frame`` int64 global image index.
    """

    def __init__(self, cache: ImageCache, frames, landmarks_xyz: np.ndarray, visibility: np.ndarray,
                 R: np.ndarray, t: np.ndarray):
        self.cache, self.frames = cache, np.asarray(frames, dtype=np.int64)
        self.landmarks_xyz, self.visibility, self.R, self.t = landmarks_xyz, visibility, R, t

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        f = int(self.frames[i])
        K, R, t = self.cache.K[f], self.R[f], self.t[f]
        uv, z = project(self.landmarks_xyz, R, t, K)
        # Unlike the official full-image test (no z check), a landmark behind the camera is never "inside".
        inside = inside_image(uv, self.cache.width, self.cache.height) & (z > 0)
        value = np.where(inside, np.where(self.visibility[:, f], 1.0, INSIDE_NOT_VISIBLE), 0.0)
        image = torch.from_numpy(np.array(self.cache.images[f])).permute(2, 0, 1).float().div_(255.0)
        return {"image": image, "K": torch.from_numpy(K).float(), "R": torch.from_numpy(R), "t": torch.from_numpy(t),
                "landmarks_cam": torch.from_numpy(to_camera(self.landmarks_xyz, R, t)).float(),
                "landmark_uv": torch.from_numpy(uv).float(), "visibility": torch.from_numpy(value).float(),
                "frame": torch.tensor(f)}


def evenly_spaced(indices: np.ndarray, max_count: int | None) -> np.ndarray:
    """At most ``max_count`` entries of ``indices`` spread evenly over it (all if None)."""
    if max_count is not None and max_count <= 0:
        raise LandmarkDataError(f"val_max_images must be positive or None, got {max_count}")
    if max_count is None or len(indices) <= max_count:
        return indices
    return indices[np.unique(np.linspace(0, len(indices) - 1, max_count).round().astype(np.int64))]


class LandmarkDataModule(L.LightningDataModule):
    """Data of one ensemble member (landmarks ``landmark_ids``) on an Indoor-6 scene.

    Args:
        scene_root, scene_name: the scene folder ``<scene_root>/<scene_name>``.
        landmark_ids: global landmark ids of this member, in channel order.
        landmarks_xyz: world coordinates, either all N landmarks (N, 3) or this member's subset
            (len(landmark_ids), 3); a matrix with exactly len(landmark_ids) rows is taken as the subset.
        visibility: (N, num_images) bool matrix or the path of an Indoor-6 visibility file.
        image_downsample: input downsample s (2 for Indoor-6 1280x720 -> 640x352; 1 for 640x360 -> 640x352).
        batch_size: training items per batch (each ``positives + randoms`` patches).
        num_workers, pin_memory: DataLoader settings.
        patch_size, positives, randoms, output_stride, sigma, augment, rotation_range, focal_range,
        max_outside, photometric, exposure_stops, noise_std, colour_stops: see
        :class:`sldstar.data.patches.PatchSampler`.
        channels_last: training images in channels-last memory format, and full images (val, test) once on the device.
        cache_dir: parent folder of the image cache (default ``~/.cache/sldstar/images``).
        seed: seeds the epoch shuffles and every item's random draws.
        val_max_images: use at most this many evenly spaced val images (None: all).
        eval_batch_size: full images per val/test batch.
    """

    def __init__(self, scene_root: str | Path, scene_name: str, landmark_ids, landmarks_xyz, visibility,
                 image_downsample: int = 2, batch_size: int = 8, num_workers: int = 4, patch_size: int = 96,
                 positives: int = 4, randoms: int = 4, output_stride: int = 8, sigma: float | None = None,
                 augment: bool = True, rotation_range: float = 0.1, focal_range=(0.9, 1.1),
                 max_outside: float = 0.25, photometric: bool = True, exposure_stops: float = 0.0,
                 noise_std: float = 0.0, colour_stops: float = 0.0, channels_last: bool = False,
                 cache_dir: str | Path | None = None, seed: int = 0, val_max_images: int | None = None,
                 eval_batch_size: int = 1, pin_memory: bool = True):
        super().__init__()
        self.scene = Indoor6Scene(scene_root, scene_name)
        self.image_downsample = int(image_downsample)
        self.batch_size, self.eval_batch_size = int(batch_size), int(eval_batch_size)
        self.num_workers, self.pin_memory, self.channels_last = int(num_workers), bool(pin_memory), bool(channels_last)
        self.cache_dir, self.seed, self.val_max_images = cache_dir, int(seed), val_max_images
        self.sampler_args = dict(patch_size=patch_size, positives=positives, randoms=randoms,
                                 output_stride=output_stride, sigma=sigma, augment=augment,
                                 rotation_range=rotation_range, focal_range=tuple(focal_range),
                                 max_outside=max_outside, photometric=photometric,
                                 exposure_stops=exposure_stops, noise_std=noise_std,
                                 colour_stops=colour_stops)
        if self.batch_size <= 0 or self.eval_batch_size <= 0:
            raise LandmarkDataError(f"batch sizes must be positive, got {batch_size} and {eval_batch_size}")
        self.landmark_ids, self.landmarks_xyz, self.visibility = self._member_landmarks(
            landmark_ids, landmarks_xyz, visibility)
        self.cache: ImageCache | None = None
        self.sampler: PatchSampler | None = None

    # -- input validation -------------------------------------------------------------------------
    def _member_landmarks(self, landmark_ids, landmarks_xyz, visibility):
        """(ids (L,), xyz (L, 3), visibility (L, num_images)) of this member, validated."""
        ids = np.asarray(landmark_ids)
        if ids.ndim != 1 or len(ids) == 0 or not np.issubdtype(ids.dtype, np.integer):
            raise LandmarkDataError(f"landmark_ids must be a non-empty 1-D list of integers, got {ids!r}")
        if len(np.unique(ids)) != len(ids):
            raise LandmarkDataError("landmark_ids contains duplicates")
        xyz = np.asarray(landmarks_xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise LandmarkDataError(f"landmarks_xyz must have shape (N, 3), got {xyz.shape}")
        if not np.all(np.isfinite(xyz)):
            bad = np.flatnonzero(~np.all(np.isfinite(xyz), axis=1))
            raise LandmarkDataError(f"landmarks_xyz has NaN or inf in rows {bad[:10].tolist()}")
        is_subset = len(xyz) == len(ids)
        num_images = self.scene.num_images
        if isinstance(visibility, str | Path):
            path = Path(visibility)
            vis = read_visibility(path, shape=None if is_subset else (len(xyz), num_images))
            if vis.shape[1] != num_images:
                raise SceneFormatError(path, f"expected {num_images} columns (one per image of "
                                             f"{self.scene.name}), found {vis.shape[1]}")
        else:
            vis = np.asarray(visibility)
            expected = f"(N, {num_images})" if is_subset else f"({len(xyz)}, {num_images})"
            if vis.ndim != 2 or vis.shape[1] != num_images or (not is_subset and vis.shape[0] != len(xyz)):
                raise LandmarkDataError(f"visibility must have shape {expected} (landmarks x images of "
                                        f"{self.scene.name}), got {vis.shape}")
            if vis.dtype != bool and not np.all((vis == 0) | (vis == 1)):
                raise LandmarkDataError("visibility must be boolean (0/1)")
            vis = vis.astype(bool)
        num_landmarks = len(vis) if is_subset else len(xyz)
        if ids.min() < 0 or ids.max() >= num_landmarks:
            raise LandmarkDataError(f"landmark_ids must lie in [0, {num_landmarks}), got min {ids.min()} "
                                    f"max {ids.max()}")
        member_xyz = xyz if is_subset else xyz[ids]
        member_vis = vis[ids]
        train = self.scene.split_indices("train")
        if len(train) == 0:
            raise LandmarkDataError(f"scene {self.scene.name} has no train images")
        if not member_vis[:, train].any():
            raise LandmarkDataError(f"no train image of {self.scene.name} sees any of the {len(ids)} landmarks "
                                    f"{ids[0]}..{ids[-1]}: nothing to learn (wrong visibility file or columns?)")
        return ids.astype(np.int64), member_xyz, member_vis

    # -- Lightning hooks --------------------------------------------------------------------------
    @property
    def num_landmarks(self) -> int:
        return len(self.landmark_ids)

    @property
    def image_size(self) -> tuple[int, int]:
        """Training image size (W, H) in pixels (after :meth:`setup`)."""
        if self.cache is None:
            raise RuntimeError("image_size is known after setup()")
        return self.cache.size

    def prepare_data(self) -> None:
        load_or_build_image_cache(self.scene, self.image_downsample, self.cache_dir)

    def setup(self, stage: str | None = None) -> None:
        if self.sampler is not None:
            return
        self.cache = load_or_build_image_cache(self.scene, self.image_downsample, self.cache_dir)
        self.R, self.t = self.scene.poses()
        self.sampler = PatchSampler(self.landmarks_xyz, self.visibility, self.scene.split_indices("train"),
                                    self.cache.K, self.R, self.t, self.cache.size, **self.sampler_args)

    def _loader_args(self) -> dict:
        return dict(num_workers=self.num_workers, pin_memory=self.pin_memory,
                    persistent_workers=self.num_workers > 0)

    def train_dataloader(self) -> DataLoader:
        self.setup("fit")
        dataset = PatchDataset(self.sampler, self.cache, self.seed)
        return DataLoader(dataset, batch_size=self.batch_size, sampler=EpochShuffleSampler(len(dataset), self.seed),
                          collate_fn=collate_patch_items, **self._loader_args())

    def _full_image_loader(self, frames: np.ndarray) -> DataLoader:
        self.setup()
        dataset = FullImageDataset(self.cache, frames, self.landmarks_xyz, self.visibility, self.R, self.t)
        return DataLoader(dataset, batch_size=self.eval_batch_size, shuffle=False, **self._loader_args())

    def val_dataloader(self) -> DataLoader:
        return self._full_image_loader(evenly_spaced(self.scene.split_indices("val"), self.val_max_images))

    def test_dataloader(self) -> DataLoader:
        return self._full_image_loader(self.scene.split_indices("test"))

    def on_after_batch_transfer(self, batch, dataloader_idx: int):
        # Only training batches carry source windows; full-image batches (val, test) pass through, their images in
        # the layout of the network the training made channels-last (one conversion per batch, not per convolution)
        if isinstance(batch, dict) and "window" in batch:
            return self.sampler.build_batch(batch, batch["window"].device, channels_last=self.channels_last)
        if self.channels_last and isinstance(batch, dict) and "image" in batch:
            return {**batch, "image": batch["image"].contiguous(memory_format=torch.channels_last)}
        return batch
