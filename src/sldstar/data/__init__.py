"""Training data of SLD*: heatmap targets, decoded-once image cache, patch sampling, the DataModule."""

from sldstar.data.datamodule import FullImageDataset, LandmarkDataError, LandmarkDataModule
from sldstar.data.heatmaps import default_sigma, gaussian_heatmaps, loss_mask
from sldstar.data.image_cache import (
    ImageCache,
    load_or_build_image_cache,
    load_resized_image,
    training_intrinsics,
)
from sldstar.data.patches import (
    EpochShuffleSampler,
    PatchDataset,
    PatchGeometry,
    PatchParameters,
    PatchSampler,
    collate_patch_items,
    epoch_permutation,
    item_parameters,
    item_rng,
)

__all__ = [
    "EpochShuffleSampler",
    "FullImageDataset",
    "ImageCache",
    "LandmarkDataError",
    "LandmarkDataModule",
    "PatchDataset",
    "PatchGeometry",
    "PatchParameters",
    "PatchSampler",
    "collate_patch_items",
    "default_sigma",
    "epoch_permutation",
    "gaussian_heatmaps",
    "item_parameters",
    "item_rng",
    "load_or_build_image_cache",
    "load_resized_image",
    "loss_mask",
    "training_intrinsics",
]
