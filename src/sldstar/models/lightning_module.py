"""The LightningModule that trains one ensemble member (one detector for one part of the landmarks).

Loss and optimiser follow the official recipe (``train.py`` ``train_patches``) by default: the SUM of squared
heatmap errors over every map that is not masked (maps of landmarks inside the patch but labelled not visible are
excluded), AdamW (lr 1e-3, eps 1e-4, weight decay 0.01), StepLR 40 epochs x 0.5 down to 5e-5. Validation runs
the detector on full val images and reports the official selection metric, the median bearing angular error of
the detections (``val/median_angular_error_deg``), plus detection rates; the best checkpoint is chosen on the former.

A checkpoint holds everything needed to use it alone (``LandmarkDetectorModule.load_from_checkpoint(path)``):
the network hyper-parameters, the global landmark ids of its channels and their 3D coordinates, the input size,
the output stride and the detection settings.
"""

from __future__ import annotations

import dataclasses
import logging
import pickle

import lightning as L
import numpy as np
import torch

from sldstar.evaluation.metrics import detection_errors
from sldstar.io_utils import ArtifactError, zip_problem
from sldstar.localization.detections import DetectionConfig, extract_detections
from sldstar.models import build_detector
from sldstar.models.backbones import pretrained_mode

log = logging.getLogger(__name__)


class LandmarkDetectorModule(L.LightningModule):
    """One SLD / SLD* detector for ``landmark_ids`` (global ids; channel j detects ``landmark_ids[j]``).

    Args:
        model: keyword arguments of :func:`sldstar.models.build_detector` except ``num_landmarks``
            (architecture, backbone, output_stride, branch_channels, dilations, ...).
        landmark_ids: (L,) global landmark ids, in channel order.
        landmarks_xyz: (L, 3) world coordinates of those landmarks in metres.
        image_size: (width, height) of the network input in pixels (e.g. 640 x 352).
        optim: loss ('mse' | 'focal' | 'quality_focal'), lr, betas, eps, weight_decay, lr_step_epochs, lr_gamma, min_lr,
            loss_reduction ('sum' | 'mean', for mse),
            grad_spike_threshold (skip a step whose largest |gradient| exceeds it, after the first epoch),
            ema_decay (the training job's moving average of the weights, sldstar.pipelines.train; None: off).
        detection: threshold (on the raw peak v), window (cells), method ('window' | 'global_centroid').
        scene: free-form description of the scene it was trained on (name, landmark file), for provenance.
    """

    def __init__(self, model: dict, landmark_ids, landmarks_xyz, image_size, optim: dict | None = None,
                 detection: dict | None = None, scene: dict | None = None):
        super().__init__()
        landmark_ids = [int(i) for i in landmark_ids]
        landmarks_xyz = np.asarray(landmarks_xyz, dtype=np.float64).reshape(-1, 3).tolist()
        if len(landmark_ids) != len(landmarks_xyz):
            raise ValueError(f"{len(landmark_ids)} landmark ids but {len(landmarks_xyz)} landmark coordinates")
        optim = {**DEFAULT_OPTIM, **(optim or {})}
        detection = {**DEFAULT_DETECTION, **(detection or {})}
        if optim["loss"] not in LOSSES:
            raise ValueError(f"optim.loss must be one of {LOSSES}, got {optim['loss']!r}")
        if optim["loss"] in SIGMOID_LOSSES and model.get("output_activation", "none") != "sigmoid":
            raise ValueError(f"optim.loss={optim['loss']} needs heatmaps in (0, 1): set "
                             f"model.output_activation=sigmoid (or use the loss={optim['loss']} config group, which "
                             "sets both)")
        # Pretrained weights are only an initialisation: a checkpoint carries the trained weights, so restoring it
        # must not try to fetch them again (offline machines).
        # a restored checkpoint passes its saved hparams back: keep where its weights first came from
        initialized_from = model.get("initialized_from_pretrained") or pretrained_mode(
            model.get("pretrained", "none"), model.get("pretrained_file"))
        saved_model = {**dict(model), "pretrained": "none", "pretrained_file": None,
                       "initialized_from_pretrained": initialized_from}
        self.save_hyperparameters({"model": saved_model, "landmark_ids": landmark_ids, "landmarks_xyz": landmarks_xyz,
                                   "image_size": [int(s) for s in image_size], "optim": optim,
                                   "detection": detection, "scene": dict(scene or {})})
        net_kwargs = {k: v for k, v in model.items() if k != "initialized_from_pretrained"}
        self.net = build_detector(num_landmarks=len(landmark_ids), **net_kwargs)
        self.output_stride = int(self.net.output_stride)
        self._val_errors: list[torch.Tensor] = []
        self._val_counts = torch.zeros(4, dtype=torch.long)
        self.skipped_steps = 0
        self._warned_no_visible_labels = False

    # --- inference ---------------------------------------------------------------------------
    def forward(self, images_B3HW: torch.Tensor) -> torch.Tensor:
        """Images (B, 3, H, W) float in [0, 1] -> heatmaps (B, L, H/ds, W/ds)."""
        return self.net(images_B3HW)

    @property
    def landmark_ids(self) -> np.ndarray:
        return np.asarray(self.hparams.landmark_ids, dtype=np.int64)

    @property
    def landmarks_xyz(self) -> np.ndarray:
        return np.asarray(self.hparams.landmarks_xyz, dtype=np.float64)

    # --- training ----------------------------------------------------------------------------
    def heatmap_loss(self, pred_PLhw, target_PLhw, mask_PL) -> torch.Tensor:
        """The configured loss (``optim.loss``) over the unmasked maps of a batch of P patches.

        ``mse`` (official): squared error over all cells, summed (``loss_reduction: sum``) or averaged.
        ``focal``: CenterNet's penalty-reduced focal loss on heatmaps in (0, 1) (a sigmoid output): positives are
        the target peak cells (value exactly 1), negatives every other cell, down-weighted by (1 - target)^4 near
        a peak; normalised by the number of positives. Not official; it trains from scratch much faster because
        the few positive cells are not drowned by the thousands of empty maps (see docs/cpu_training.md).
        ``quality_focal``: the quality focal loss of Generalized Focal Loss (Li et al., NeurIPS 2020) with the
        Gaussian target as a soft label, ``|y - p|^beta * BCE(p, y)`` over every cell, normalised by the number of
        peaks. Its optimum is p = y at every cell, so the output keeps the Gaussian's shape and the weighted mean
        around the peak finds the sub-pixel position; focal's optimum is a blob centred on the peak CELL.
        """
        mask = mask_PL[..., None, None].float()
        pred, target = pred_PLhw.float(), target_PLhw.float()
        if self.hparams.optim["loss"] == "quality_focal":
            p = pred.clamp(FOCAL_EPS, 1.0 - FOCAL_EPS)
            bce = -(target * p.log() + (1.0 - target) * (1.0 - p).log())
            weight = (target - p).abs().pow(QUALITY_FOCAL_BETA)
            peaks = ((target >= 1.0).float() * mask).sum()
            return (weight * bce * mask).sum() / peaks.clamp(min=1.0)
        if self.hparams.optim["loss"] == "focal":
            p = pred.clamp(FOCAL_EPS, 1.0 - FOCAL_EPS)
            positive = (target >= 1.0).float() * mask
            negative = (1.0 - positive) * mask
            pos_term = (1.0 - p).square() * p.log() * positive
            neg_term = (1.0 - target).pow(4) * p.square() * (1.0 - p).log() * negative
            return -(pos_term.sum() + neg_term.sum()) / positive.sum().clamp(min=1.0)
        sq = (pred - target).square() * mask
        if self.hparams.optim["loss_reduction"] == "sum":
            return sq.sum()
        denom = mask_PL.float().sum() * pred_PLhw.shape[-1] * pred_PLhw.shape[-2]
        return sq.sum() / denom.clamp(min=1.0)

    def training_step(self, batch, batch_idx):
        pred = self(batch["image"])
        loss = self.heatmap_loss(pred, batch["heatmap"], batch["mask"])
        self.log("train/loss", loss, prog_bar=True, batch_size=batch["image"].shape[0])
        return loss

    def on_before_optimizer_step(self, optimizer):
        # The official code reloads the best weights on a gradient spike but keeps the optimiser state; we skip
        # the step instead (same protection, no stale optimiser moments).
        threshold = self.hparams.optim.get("grad_spike_threshold")
        if threshold is None or self.current_epoch == 0:
            return
        grads = [p.grad.detach().abs().max() for p in self.parameters() if p.grad is not None]
        if grads and torch.stack(grads).max() > threshold:
            optimizer.zero_grad(set_to_none=True)
            self.skipped_steps += 1
            self.log("train/skipped_steps", float(self.skipped_steps))

    def configure_optimizers(self):
        o = self.hparams.optim
        opt = torch.optim.AdamW(self.parameters(), lr=o["lr"], betas=tuple(o["betas"]), eps=o["eps"],
                                weight_decay=o["weight_decay"])
        floor = o["min_lr"] / o["lr"]

        def factor(epoch: int) -> float:
            return max(o["lr_gamma"] ** (epoch // o["lr_step_epochs"]), min(1.0, floor))

        sched = torch.optim.lr_scheduler.LambdaLR(opt, factor)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}

    # --- validation --------------------------------------------------------------------------
    def on_validation_epoch_start(self):
        self._val_errors = []
        self._val_counts = torch.zeros(4, dtype=torch.long)

    def validation_step(self, batch, batch_idx):
        heat = self(batch["image"])
        d = self.hparams.detection
        det = extract_detections(heat, self.output_stride, threshold=d["threshold"], window=d["window"],
                                 method=d["method"])
        detected = det.detected.cpu().numpy()
        value = batch["visibility"].cpu().numpy()
        uv, uv_gt = det.uv.cpu().numpy(), batch["landmark_uv"].cpu().numpy()
        cam, K = batch["landmarks_cam"].cpu().numpy(), batch["K"].cpu().numpy()
        for b in range(len(detected)):
            # every detection counts, as in the official validation: one of a landmark that is out of view or
            # behind the camera has a large bearing error, so a checkpoint that fires on them is not chosen
            use = detected[b]
            _, angular = detection_errors(uv[b][use], uv_gt[b][use], cam[b][use], K[b])
            self._val_errors.append(torch.from_numpy(angular))
        self._val_counts += torch.tensor([(value >= 1).sum(), (detected & (value >= 1)).sum(), (value == 0).sum(),
                                          (detected & (value == 0)).sum()])

    def on_validation_epoch_end(self):
        errors = torch.cat(self._val_errors) if self._val_errors else torch.zeros(0)
        median = float(errors.median()) if errors.numel() else 180.0
        visible, detected_visible, outside, detected_outside = (int(c) for c in self._val_counts)
        if visible == 0 and not self._warned_no_visible_labels:
            # visibility=sfm / sfm_depth label the training images only (SfM tracks): the val images have none
            log.warning("no val image has a landmark labelled visible (labels that exist for training images only, "
                        "as visibility=sfm or sfm_depth?): val/detection_rate is logged as NaN")
            self._warned_no_visible_labels = True
        self.log_dict({
            "val/median_angular_error_deg": median,
            "val/detection_rate": detected_visible / visible if visible else float("nan"),
            "val/false_detection_rate": detected_outside / max(outside, 1),
            "val/num_detections": float(errors.numel()),
        }, prog_bar=True)


LOSSES = ("mse", "focal", "quality_focal")
SIGMOID_LOSSES = ("focal", "quality_focal")  # losses on probabilities: they need the sigmoid output
QUALITY_FOCAL_BETA = 2.0  # the modulating exponent of Generalized Focal Loss (its paper's default)
FOCAL_EPS = 1e-4  # probabilities are clamped to [eps, 1 - eps] before the logs (as CenterNet)
DEFAULT_OPTIM = {"loss": "mse", "lr": 1e-3, "betas": [0.9, 0.999], "eps": 1e-4, "weight_decay": 0.01,
                 "lr_step_epochs": 40, "lr_gamma": 0.5, "min_lr": 5e-5, "loss_reduction": "sum",
                 "grad_spike_threshold": 1e4, "ema_decay": None}
DEFAULT_DETECTION = dataclasses.asdict(DetectionConfig())

__all__ = ["LandmarkDetectorModule"]


def load_detector(checkpoint, map_location="cpu") -> LandmarkDetectorModule:
    """``LandmarkDetectorModule.load_from_checkpoint`` that names the file when it cannot be read.

    A damaged file (truncated, overwritten: see :func:`sldstar.io_utils.zip_problem`) raises ArtifactError saying
    so; so does any other failure to restore it (another version's hyper-parameters, a foreign checkpoint)."""
    try:
        return LandmarkDetectorModule.load_from_checkpoint(checkpoint, map_location=map_location)
    except (RuntimeError, EOFError, OSError, ValueError, KeyError, pickle.UnpicklingError) as err:
        problem = zip_problem(checkpoint)
        raise ArtifactError(checkpoint, f"cannot load this checkpoint: {problem or err}. Rerunning the training "
                                        "that made it (same config) recovers it from its other checkpoint or "
                                        "trains it again") from err
