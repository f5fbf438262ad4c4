"""Simulated monocular depth: the true depth through an unknown per-image affine map, plus realistic errors.

A monocular depth network (DPT and the like) predicts depth only up to an unknown scale and shift per image,
with a few percent of per-pixel noise and a smooth, low-frequency distortion. We write exactly that::

    d_noisy = d_true * (1 + depth_lowfreq_rel * F) * (1 + depth_noise_rel * n)
    d_mono  = (d_noisy - b) / a          a ~ U(depth_scale_range), b ~ U(depth_shift_range)

with F a smooth unit-std noise field (features of a third of the image) and n white unit-std noise. The
dense-mesh stage has to recover ``d_true ~ a * d_mono + b`` from the SfM points (docs/official_code.md §3, paper
section 3.3); the true (a, b) are kept in the ground-truth folder for tests.
"""

from __future__ import annotations

import numpy as np

from sldstar.scene.synthetic.config import SyntheticSceneConfig
from sldstar.scene.synthetic.textures import fractal_noise


def simulate_monocular_depth(depth_true_HW: np.ndarray, cfg: SyntheticSceneConfig,
                             rng: np.random.Generator) -> tuple[np.ndarray, float, float]:
    """Returns (d_mono (H, W) float32, a, b) such that d_true ~ a * d_mono + b (metres)."""
    d = np.asarray(depth_true_HW, np.float64)
    if d.ndim != 2 or not np.all(np.isfinite(d)):
        raise ValueError(f"true depth must be a finite (H, W) array, got shape {d.shape} "
                         f"with {int(np.sum(~np.isfinite(d)))} non-finite values")
    a = float(rng.uniform(*cfg.depth_scale_range))
    b = float(rng.uniform(*cfg.depth_shift_range))
    H, W = d.shape
    smooth = fractal_noise(rng, H, W, max(H, W) / 3.0, octaves=2, min_cell_px=1.0).astype(np.float64)
    white = rng.standard_normal((H, W))
    noisy = d * (1.0 + cfg.depth_lowfreq_rel * smooth) * (1.0 + cfg.depth_noise_rel * white)
    return ((noisy - b) / a).astype(np.float32), a, b
