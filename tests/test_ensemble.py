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


def test_detections_at_other_sizes_refine_positions_only():
    """detect_at_sizes: the native input alone gives detect()'s detections; with other sizes the detected flags and
    peaks stay the native ones, and each position moves only within the refinement radius."""
    from sldstar.localization.detections import REFINE_RADIUS_PX

    ens = Ensemble(_members(2))
    assert ens.input_sizes() == [(96, 64)] and ens.input_sizes([1.5]) == [(96, 64), (144, 96)]
    torch.manual_seed(1)
    x = torch.rand(1, 3, 64, 96)
    native, t_network, t_detection = ens.detect_at_sizes([x], threshold=-1.0)
    plain = ens.detect(x, threshold=-1.0)
    np.testing.assert_array_equal(native.uv, plain.uv)
    assert t_network > 0 and t_detection > 0
    big = torch.nn.functional.interpolate(x, size=(96, 144), mode="bilinear", align_corners=False)
    refined, _, _ = ens.detect_at_sizes([x, big], threshold=-1.0, refine_scales=[1.5])
    np.testing.assert_array_equal(refined.detected, plain.detected)
    np.testing.assert_array_equal(refined.peak, plain.peak)
    moved = np.linalg.norm(refined.uv - plain.uv, axis=-1)
    assert moved.max() <= REFINE_RADIUS_PX + 1e-4 and moved.max() > 0


def test_eager_members_run_channels_last_with_the_contiguous_heatmaps():
    """Eager PyTorch runs the members and their inputs channels-last (faster convolutions on the CPU); the heatmaps
    are the contiguous layout's to float rounding, and ``channels_last=False`` keeps NCHW."""
    members = _members(2)
    fast = Ensemble(members)
    conv_weights = [p for m in fast.members for p in m.parameters() if p.dim() == 4]
    # (a depthwise or 1 x 1 kernel is both layouts at once; the stem's 3 x 3 x 3 kernels are not)
    assert all(p.is_contiguous(memory_format=torch.channels_last) for p in conv_weights)
    assert any(not p.is_contiguous() for p in conv_weights)
    x = torch.rand(1, 3, 64, 96)
    seen = []
    hook = fast.members[0].register_forward_pre_hook(
        lambda _, args: seen.append(args[0].is_contiguous(memory_format=torch.channels_last)))
    fast_maps = [h.clone() for h in fast.heatmaps(x)]
    hook.remove()
    assert seen == [True]
    plain = Ensemble(members, channels_last=False)
    assert all(p.is_contiguous() for m in plain.members for p in m.parameters())
    for a, b in zip(fast_maps, plain.heatmaps(x), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
