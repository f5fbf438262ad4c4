"""trainer.precision=auto and bfloat16 mixed-precision training of a detector."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
import torch

from sldstar.models import precision
from sldstar.models.heads import HeatmapOutput
from sldstar.models.lightning_module import LandmarkDetectorModule
from sldstar.models.precision import resolve_precision


def test_explicit_precisions_pass_through():
    for value in ("32-true", "bf16-mixed", "16-mixed", 32):
        assert resolve_precision(value, "cpu") == value


@pytest.mark.parametrize("cpu_bf16, cuda_bf16, accelerator, expected", [
    (True, False, "cpu", "bf16-mixed"),
    (False, False, "cpu", "32-true"),        # emulated bf16 is slower than float32: stay in float32
    (False, True, "gpu", "bf16-mixed"),
    (False, False, "cuda", "16-mixed"),      # a GPU without bf16 (pre-Ampere) gets float16 mixed precision
])
def test_auto_follows_the_device(monkeypatch, cpu_bf16, cuda_bf16, accelerator, expected):
    monkeypatch.setattr(precision, "bf16_supported", lambda device: cpu_bf16 if device == "cpu" else cuda_bf16)
    assert resolve_precision("auto", accelerator) == expected


def test_sigmoid_heatmaps_stay_float32_under_bf16_autocast():
    head = HeatmapOutput(8, 3, activation="sigmoid")
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = head(torch.randn(2, 8, 4, 4))
    assert out.dtype == torch.float32
    # bf16 would round a confident peak to 1.0 (and the focal loss's log(1 - p) to -inf after clamping)
    head.conv.bias.data.fill_(6.0)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = head(torch.zeros(1, 8, 1, 1))
    assert 0.997 < out.max().item() < 1.0


def test_bf16_mixed_training_step_lowers_the_focal_loss():
    """Lightning's bf16-mixed on the CPU: the same batch, a few steps; the loss is finite and falls."""
    torch.manual_seed(0)
    module = LandmarkDetectorModule(
        model={"architecture": "sldstar", "backbone": "tf_efficientnet_lite0", "branch_channels": 8,
               "output_activation": "sigmoid"},
        landmark_ids=[0, 1], landmarks_xyz=np.zeros((2, 3)), image_size=(32, 32), optim={"loss": "focal"})
    image = torch.rand(4, 3, 32, 32)
    heatmap = torch.zeros(4, 2, 4, 4)
    heatmap[:, 0, 1, 2] = 1.0
    batch = {"image": image, "heatmap": heatmap, "mask": torch.ones(4, 2, dtype=torch.bool)}
    losses = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
            losses.append(float(outputs["loss"]))

    trainer = L.Trainer(accelerator="cpu", precision="bf16-mixed", max_steps=4,
                        logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, callbacks=[Record()], limit_val_batches=0)
    trainer.fit(module, train_dataloaders=torch.utils.data.DataLoader([batch] * 4, batch_size=None))
    assert len(losses) == 4 and np.isfinite(losses).all()
    assert losses[-1] < losses[0]
