"""Do a detector's heatmap peaks land on the landmarks? (`python src/check_peaks.py <member checkpoint>`)

For every landmark labelled visible (inside the image and visible by the scene's labels) in an image, take the
arg-max cell of its heatmap channel and measure its distance to the landmark's true projection, in heatmap cells
(projection / output stride, cell centres at integer coordinates as :mod:`sldstar.data.heatmaps` draws them).
This is the training-fit check of issue #4: on training images a trained member's peaks should lie within 2 cells.

The checkpoint is used alone (``LandmarkDetectorModule.load_from_checkpoint``); the scene, its labels and the
image cache come from the ensemble's ``config.yaml`` next to the member folder (preparation is cached, so this
does no preparation work for a trained ensemble).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import OmegaConf
from torch.utils.data import DataLoader

from sldstar.data.datamodule import FullImageDataset, evenly_spaced
from sldstar.data.image_cache import load_or_build_image_cache
from sldstar.models.lightning_module import load_detector
from sldstar.pipelines.prepare import prepare_from_config


@dataclass
class PeakOffsets:
    """Peaks of visible landmarks on some images.

    distance_cells: (M,) distance of the channel's arg-max cell from the true projection, heatmap cells.
    peak_value: (M,) the heatmap value at that cell (the detection confidence v).
    landmark_id: (M,) global landmark id; frame: (M,) global image index.
    """

    distance_cells: np.ndarray
    peak_value: np.ndarray
    landmark_id: np.ndarray
    frame: np.ndarray

    def summary(self, max_cells: float = 2.0, threshold: float = 0.3) -> dict:
        """Fractions within ``max_cells`` over all visible landmarks and over those whose peak exceeds ``threshold``."""
        d, v = self.distance_cells, self.peak_value
        detected = v > threshold
        return {
            "visible_landmarks": int(len(d)),
            "images": int(len(np.unique(self.frame))),
            f"within_{max_cells:g}_cells": float(np.mean(d <= max_cells)) if len(d) else float("nan"),
            "median_distance_cells": float(np.median(d)) if len(d) else float("nan"),
            f"detected_above_{threshold:g}": float(np.mean(detected)) if len(d) else float("nan"),
            f"within_{max_cells:g}_cells_of_detected": (float(np.mean(d[detected] <= max_cells))
                                                       if detected.any() else float("nan")),
        }


@torch.no_grad()
def peak_offsets(module, loader: DataLoader) -> PeakOffsets:
    """Run ``module`` (images (B, 3, H, W) -> heatmaps (B, L, h, w)) over ``loader`` (FullImageDataset batches)."""
    module.eval()
    stride = float(module.output_stride)
    ids = np.asarray(module.landmark_ids)
    out = {"distance_cells": [], "peak_value": [], "landmark_id": [], "frame": []}
    for batch in loader:
        heat = module(batch["image"]).float()
        B, L, h, w = heat.shape
        value, index = heat.flatten(2).max(dim=2)  # (B, L)
        peak_xy = torch.stack([index % w, index // w], dim=-1).float()  # (B, L, 2) cell coordinates
        true_xy = batch["landmark_uv"] / stride  # projection in cells, same convention as the targets
        dist = (peak_xy - true_xy).norm(dim=-1)
        visible = batch["visibility"] >= 1.0
        for b in range(B):
            m = visible[b].numpy()
            out["distance_cells"].append(dist[b].numpy()[m])
            out["peak_value"].append(value[b].numpy()[m])
            out["landmark_id"].append(ids[m])
            out["frame"].append(np.full(int(m.sum()), int(batch["frame"][b])))
    return PeakOffsets(**{k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()})


def check_checkpoint(checkpoint: str | Path, split: str = "train", max_images: int | None = 40,
                     cache_dir: str | None = None) -> tuple[PeakOffsets, dict]:
    """Peak offsets of a member checkpoint on ``max_images`` evenly spaced images of ``split``.

    Returns the offsets and a description (checkpoint, split, scene, landmarks) for printing.
    """
    checkpoint = Path(checkpoint)
    module = load_detector(checkpoint)
    config = checkpoint.parent.parent / "config.yaml"
    if not config.exists():
        raise FileNotFoundError(f"{config}: expected the ensemble's config.yaml next to the member folder "
                                f"{checkpoint.parent.name}/ (written by python src/train.py)")
    cfg = OmegaConf.load(config)
    prepared = prepare_from_config(cfg)
    visibility = prepared.visibility(cfg.visibility.source)[module.landmark_ids]
    cache = load_or_build_image_cache(prepared.scene, int(cfg.scene.image_downsample),
                                      cache_dir or cfg.paths.cache_dir)
    if tuple(cache.size) != tuple(module.hparams.image_size):
        raise ValueError(f"{checkpoint}: trained at {tuple(module.hparams.image_size)} but the scene's cache is "
                         f"{tuple(cache.size)}")
    frames = evenly_spaced(prepared.scene.split_indices(split), max_images)
    R, t = prepared.scene.poses()
    dataset = FullImageDataset(cache, frames, module.landmarks_xyz, visibility, R, t)
    offsets = peak_offsets(module, DataLoader(dataset, batch_size=1))
    about = {"checkpoint": str(checkpoint), "split": split, "scene": prepared.scene.name,
             "landmarks": len(module.landmark_ids), "stride": module.output_stride}
    return offsets, about


__all__ = ["PeakOffsets", "check_checkpoint", "peak_offsets"]
