"""Ground-truth landmark heatmaps and the loss mask (official ``utils/heatmap.py``).

A heatmap cell (i, j) stands for input pixel (ds * j, ds * i): landmark coordinates are divided by the
output stride ds with no half-pixel offset, exactly as the official ``generate_heat_maps_gpu``.
"""

from __future__ import annotations

import torch

#: Visibility value of a landmark inside the patch/image but labelled not visible (``Indoor6``, ``Indoor6Patches``).
INSIDE_NOT_VISIBLE = 0.5
#: Gaussian values below this are set to 0 (``generate_heat_maps_gpu``).
HEATMAP_FLOOR = 0.1
#: A map whose maximum exceeds this is divided by it, so visible maps peak at exactly 1 (``generate_heat_maps_gpu``).
NORMALISE_ABOVE = 0.5
#: The official sigma is 20 input pixels, i.e. 20 / ds heatmap cells (``train.py`` ``train_patches``).
SIGMA_INPUT_PIXELS = 20.0


def default_sigma(output_stride: int) -> float:
    """The official Gaussian sigma in heatmap cells: 20 / ds (2.5 at ds 8, 5 at ds 4)."""
    return SIGMA_INPUT_PIXELS / output_stride


def gaussian_heatmaps(uv_BL2: torch.Tensor, value_BL: torch.Tensor, height: int, width: int,
                      output_stride: int = 8, sigma: float | None = None) -> torch.Tensor:
    """Target heatmaps (B, L, height // ds, width // ds), float32, on the device of ``uv_BL2``.

    Args:
        uv_BL2: landmark pixel coordinates (B, L, 2) in the input image/patch, (x right, y down).
        value_BL: visibility value (B, L): 1 visible, 0.5 inside but not visible, 0 outside or behind.
        height, width: input size in pixels (both divisible by ``output_stride``).
        output_stride: ds, input pixels per heatmap cell.
        sigma: Gaussian sigma in heatmap cells; default 20 / ds.

    G = exp(-d^2 / (2 sigma^2)) * value on the integer cell grid; values < 0.1 are zeroed; each map whose
    maximum is > 0.5 is divided by that maximum.
    """
    if uv_BL2.ndim != 3 or uv_BL2.shape[-1] != 2:
        raise ValueError(f"uv_BL2 must have shape (B, L, 2), got {tuple(uv_BL2.shape)}")
    if value_BL.shape != uv_BL2.shape[:2]:
        raise ValueError(f"value_BL must have shape {tuple(uv_BL2.shape[:2])}, got {tuple(value_BL.shape)}")
    if height % output_stride or width % output_stride:
        raise ValueError(f"input size {width}x{height} is not divisible by the output stride {output_stride}")
    sigma = default_sigma(output_stride) if sigma is None else float(sigma)
    if sigma <= 0:
        raise ValueError(f"sigma must be positive (heatmap cells), got {sigma}")
    # float32 like the official targets; callers' float64 coordinates give the same maps.
    uv = uv_BL2.float() / output_stride
    h, w = height // output_stride, width // output_stride
    cols = torch.arange(w, device=uv.device, dtype=torch.float32)
    rows = torch.arange(h, device=uv.device, dtype=torch.float32)
    # The 2-D Gaussian is separable: two small exps and an outer product instead of B*L*h*w exps.
    gx = torch.exp(-((cols - uv[..., 0:1]) ** 2) / (2 * sigma**2))  # (B, L, w)
    gy = torch.exp(-((rows - uv[..., 1:2]) ** 2) / (2 * sigma**2))  # (B, L, h)
    maps = gy[..., :, None] * gx[..., None, :] * value_BL.float()[..., None, None]
    maps.masked_fill_(maps < HEATMAP_FLOOR, 0.0)
    peak = maps.amax(dim=(-2, -1), keepdim=True)
    # Division (not multiplication by 1 / peak) so the peak cell becomes exactly 1.
    return maps / torch.where(peak > NORMALISE_ABOVE, peak, torch.ones_like(peak))


def loss_mask(value_BL: torch.Tensor) -> torch.Tensor:
    """Which maps enter the loss (B, L) bool: all except those inside but not visible (value 0.5, ``train_patches``)."""
    return value_BL != INSIDE_NOT_VISIBLE
