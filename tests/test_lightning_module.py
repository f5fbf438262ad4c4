"""LandmarkDetectorModule: the heatmap losses (official summed MSE, focal) and the optimiser recipe."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from sldstar.data.heatmaps import gaussian_heatmaps
from sldstar.models.heads import SIGMOID_PRIOR, HeatmapOutput
from sldstar.models.lightning_module import LandmarkDetectorModule

MODEL = {"architecture": "sldstar", "backbone": "tf_efficientnet_lite0", "branch_channels": 8}


def _module(loss="mse", activation="none", **optim):
    return LandmarkDetectorModule(model={**MODEL, "output_activation": activation}, landmark_ids=[3, 4],
                                  landmarks_xyz=np.zeros((2, 3)), image_size=(64, 64), optim={"loss": loss, **optim})


def _targets():
    """Two patches x 2 maps of 8 x 8 cells: one peak per patch, the second patch's map 1 masked."""
    uv = torch.tensor([[[20.0, 28.0], [-100.0, -100.0]], [[40.0, 12.0], [30.0, 30.0]]])
    value = torch.tensor([[1.0, 0.0], [1.0, 0.5]])
    mask = torch.tensor([[True, True], [True, False]])
    return gaussian_heatmaps(uv, value, 64, 64, output_stride=8), mask


def test_official_mse_is_the_sum_over_unmasked_maps():
    target, mask = _targets()
    pred = torch.full_like(target, 0.2)
    expected = sum(float(((0.2 - target[p, m]) ** 2).sum()) for p in range(2) for m in range(2) if mask[p, m])
    assert _module().heatmap_loss(pred, target, mask).item() == pytest.approx(expected, rel=1e-5)
    mean = _module(loss_reduction="mean").heatmap_loss(pred, target, mask).item()
    assert mean == pytest.approx(expected / (3 * 64), rel=1e-5)


def test_focal_loss_rewards_peaks_at_the_targets_and_ignores_masked_maps():
    target, mask = _targets()
    focal = _module("focal", "sigmoid")
    near_perfect = target.clamp(0.0, 0.999)
    empty = torch.full_like(target, SIGMOID_PRIOR)
    shifted = torch.roll(near_perfect, shifts=3, dims=-1)
    losses = [focal.heatmap_loss(p, target, mask).item() for p in (near_perfect, empty, shifted)]
    assert losses[0] < 0.2 and losses[1] > 4.0 and losses[2] > 1.0  # a peak 3 cells off is not a hit
    # whatever the masked map (patch 1, landmark 1) predicts, the loss is the same
    other = near_perfect.clone()
    other[1, 1] = 0.9
    assert focal.heatmap_loss(other, target, mask).item() == pytest.approx(losses[0])


def test_quality_focal_loss_is_smallest_at_the_gaussian_target_itself():
    """Its optimum is p = y at every cell (the focal loss's is not): the gradient vanishes at the target, and any
    other heatmap, e.g. the target's peak cell alone, costs more. Masked maps do not count."""
    target, mask = _targets()
    loss = _module("quality_focal", "sigmoid")
    at_target = target.clamp(1e-3, 1 - 1e-3).requires_grad_(True)
    value = loss.heatmap_loss(at_target, target, mask)
    (grad,) = torch.autograd.grad(value, at_target)
    assert grad[mask].abs().max() < 1e-3
    peak_cell_only = (target >= 1.0).float().clamp(1e-3, 1 - 1e-3)
    blurred = torch.nn.functional.avg_pool2d(target, 3, 1, 1).clamp(1e-3, 1 - 1e-3)
    for other in (peak_cell_only, blurred, torch.roll(at_target.detach(), shifts=1, dims=-1)):
        assert loss.heatmap_loss(other, target, mask).item() > value.item() + 0.01
    changed = at_target.detach().clone()
    changed[1, 1] = 0.9  # the masked map
    assert loss.heatmap_loss(changed, target, mask).item() == pytest.approx(value.item())


def test_focal_loss_needs_the_sigmoid_output_and_unknown_losses_fail():
    with pytest.raises(ValueError, match="output_activation=sigmoid"):
        _module("focal", "none")
    with pytest.raises(ValueError, match="output_activation=sigmoid"):
        _module("quality_focal", "none")
    with pytest.raises(ValueError, match="optim.loss must be one of"):
        _module("l1")


def test_sigmoid_output_starts_at_the_prior():
    head = HeatmapOutput(16, 5, activation="sigmoid")
    out = head(torch.randn(2, 16, 4, 4) * 0.01)
    assert out.shape == (2, 5, 4, 4) and torch.all((out > 0) & (out < 1))
    assert out.mean().item() == pytest.approx(SIGMOID_PRIOR, rel=0.1)


def test_official_optimiser_settings():
    opt = _module().configure_optimizers()
    group = opt["optimizer"].param_groups[0]
    assert isinstance(opt["optimizer"], torch.optim.AdamW)
    assert (group["lr"], group["eps"], group["weight_decay"]) == (1e-3, 1e-4, 0.01)
    sched = opt["lr_scheduler"]["scheduler"]
    assert [sched.lr_lambdas[0](e) for e in (0, 39, 40, 80, 400)] == [1.0, 1.0, 0.5, 0.25, 0.05]


@pytest.mark.parametrize("architecture", ["sldstar", "sld"])
def test_focal_loss_group_gives_a_sigmoid_detector_for_either_architecture(architecture):
    from conftest import compose_config

    from sldstar.models import build_detector
    from sldstar.pipelines.train import model_kwargs

    cfg = compose_config("train", ["loss=focal", f"architecture={architecture}", "model.branch_channels=8"])
    assert cfg.optim.loss == "focal" and cfg.model.output_activation == "sigmoid"
    net = build_detector(num_landmarks=3, **model_kwargs(cfg)).eval()
    with torch.no_grad():
        heat = net(torch.rand(1, 3, 64, 64))
    assert torch.all((heat > 0) & (heat < 1)) and heat.mean().item() < 0.1  # starts near the 1 % prior
    official = compose_config("train", ["loss=mse", f"architecture={architecture}"])
    assert official.optim.loss == "mse" and official.model.output_activation == "none"


def test_validation_counts_every_detection_like_the_official_code(monkeypatch):
    """A detection of a landmark that is out of view costs the checkpoint: its bearing error enters the median."""
    module = _module("focal", "sigmoid")
    module.hparams.detection.update(threshold=0.3, window=3, method="window")
    K = torch.tensor([[50.0, 0.0, 32.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]]).expand(2, 3, 3)
    cam = torch.tensor([[0.0, 0.0, 2.0], [3.0, 0.0, 1.0]]).expand(2, 2, 3)  # landmark 1 is out of view
    uv = torch.tensor([[32.0, 32.0], [182.0, 32.0]]).expand(2, 2, 2)
    heat = torch.zeros(2, 2, 8, 8)
    heat[0, 0, 4, 4] = 0.9  # image 0: at landmark 0's projection (cell 4 = pixel 32) ...
    heat[:, 1, 2, 6] = 0.9  # ... and in both images a false detection of landmark 1 inside the image
    monkeypatch.setattr(module, "forward", lambda images: heat)
    logged = {}
    monkeypatch.setattr(module, "log_dict", lambda values, **_: logged.update(values))
    batch = {"image": torch.zeros(2, 3, 64, 64), "visibility": torch.tensor([[1.0, 0.0], [1.0, 0.0]]),
             "landmark_uv": uv, "landmarks_cam": cam, "K": K}
    module.on_validation_epoch_start()
    module.validation_step(batch, 0)
    module.on_validation_epoch_end()
    assert logged["val/num_detections"] == 3.0  # every detection counts
    assert logged["val/median_angular_error_deg"] > 10.0  # the false ones' errors are in the median
    assert logged["val/false_detection_rate"] == 1.0 and logged["val/detection_rate"] == 0.5


def test_validation_detection_rate_is_nan_when_no_val_image_has_a_visible_label(monkeypatch, caplog):
    """visibility=sfm labels the training images only: a rate over zero visible labels is undefined, not 0."""
    module = _module("focal", "sigmoid")
    module.hparams.detection.update(threshold=0.3, window=3, method="window")
    K = torch.tensor([[50.0, 0.0, 32.0], [0.0, 50.0, 32.0], [0.0, 0.0, 1.0]]).expand(1, 3, 3)
    heat = torch.zeros(1, 1, 8, 8)
    heat[0, 0, 4, 4] = 0.9
    monkeypatch.setattr(module, "forward", lambda images: heat)
    logged = {}
    monkeypatch.setattr(module, "log_dict", lambda values, **_: logged.update(values))
    batch = {"image": torch.zeros(1, 3, 64, 64), "visibility": torch.tensor([[0.5]]),  # inside, not labelled visible
             "landmark_uv": torch.tensor([[[32.0, 32.0]]]), "landmarks_cam": torch.tensor([[[0.0, 0.0, 2.0]]]), "K": K}
    with caplog.at_level("WARNING", logger="sldstar.models.lightning_module"):
        for _ in range(2):
            module.on_validation_epoch_start()
            module.validation_step(batch, 0)
            module.on_validation_epoch_end()
    assert np.isnan(logged["val/detection_rate"]) and logged["val/num_detections"] == 1.0
    assert sum("val/detection_rate is logged as NaN" in r.getMessage() for r in caplog.records) == 1  # once a run
