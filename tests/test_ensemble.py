"""Ensemble inference: batched (stacked parameters under torch.vmap) equals sequential."""

import numpy as np
import pytest
import torch

from sldstar.localization.ensemble import Ensemble
from sldstar.models.lightning_module import LandmarkDetectorModule


def _members(n, per=6, size=(96, 64)):
    torch.manual_seed(0)
    members = []
    for k in range(n):
        m = LandmarkDetectorModule(model={"architecture": "sldstar", "backbone": "tf_efficientnet_lite0"},
                                   landmark_ids=range(k * per, (k + 1) * per),
                                   landmarks_xyz=np.random.default_rng(k).normal(size=(per, 3)), image_size=size)
        for p in m.parameters():  # non-trivial BN statistics so eval-mode batch norm matters
            p.data.add_(0.01 * torch.randn_like(p))
        for b in m.buffers():
            if b.dtype.is_floating_point:
                b.data.uniform_(0.5, 1.5)
        members.append(m)
    return members


def test_batched_equals_sequential():
    ens = Ensemble(_members(3))
    x = torch.rand(2, 3, 64, 96)
    seq, bat = ens.heatmaps(x, "sequential"), ens.heatmaps(x, "batched")
    assert len(seq) == len(bat) == 3
    for a, b in zip(seq, bat, strict=True):
        assert a.shape == b.shape == (2, 6, 8, 12)
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4 * float(a.abs().max()))
    da, db = ens.detect(x, "sequential", threshold=-1.0), ens.detect(x, "batched", threshold=-1.0)
    np.testing.assert_array_equal(da.landmark_ids, np.arange(18))
    np.testing.assert_allclose(da.uv, db.uv, atol=1e-2)


def test_members_must_be_disjoint_and_compatible():
    a, b = _members(2)
    b.hparams.landmark_ids = a.hparams.landmark_ids
    with pytest.raises(ValueError, match="share landmark ids"):
        Ensemble([a, b])
    with pytest.raises(ValueError, match="unknown inference mode"):
        Ensemble([a]).heatmaps(torch.rand(1, 3, 64, 96), "parallel")
