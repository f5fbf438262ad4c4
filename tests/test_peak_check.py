"""The training-fit check (sldstar.evaluation.peak_check): distances of heatmap peaks from true projections."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sldstar.data.heatmaps import gaussian_heatmaps
from sldstar.evaluation.peak_check import peak_offsets


class FixedHeatmaps(torch.nn.Module):
    """Returns heatmaps with a Gaussian at given cell positions, whatever the image."""

    output_stride = 8

    def __init__(self, uv_cells_L2, ids):
        super().__init__()
        self.uv, self.landmark_ids = torch.as_tensor(uv_cells_L2, dtype=torch.float32), np.asarray(ids)

    def forward(self, images):
        value = torch.ones(1, len(self.uv))
        uv_pixels = self.uv[None] * self.output_stride
        heat = gaussian_heatmaps(uv_pixels, value, 96, 128, output_stride=self.output_stride)
        return heat.expand(images.shape[0], -1, -1, -1)


def _batch(uv_cells, visibility):
    uv_pixels = torch.as_tensor(uv_cells, dtype=torch.float32)[None] * 8
    return [{"image": torch.zeros(1, 3, 96, 128), "landmark_uv": uv_pixels,
             "visibility": torch.tensor([visibility], dtype=torch.float32), "frame": torch.tensor([7])}]


@pytest.mark.parametrize("shift, within", [(0.0, 1.0), (1.0, 1.0), (3.0, 0.0)])
def test_peaks_at_or_off_the_projections(shift, within):
    true = np.array([[3.0, 4.0], [10.0, 6.0], [14.0, 2.0]])
    module = FixedHeatmaps(true + [shift, 0.0], ids=[5, 9, 11])
    offsets = peak_offsets(module, _batch(true, [1.0, 1.0, 0.5]))  # the third is inside but not visible
    assert offsets.landmark_id.tolist() == [5, 9] and offsets.frame.tolist() == [7, 7]
    np.testing.assert_allclose(offsets.distance_cells, [shift, shift], atol=1e-6)
    summary = offsets.summary(max_cells=2.0, threshold=0.3)
    assert summary["within_2_cells"] == within and summary["visible_landmarks"] == 2
    assert summary["detected_above_0.3"] == 1.0
