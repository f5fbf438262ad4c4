"""Detector heads: the dilated-convolution block, the 1x1 heatmap output and SLD's upsampling head
(official ``models/efficientlitesld.py``)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

from sldstar.models.backbones import ModelConfigError


def _positive_int(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ModelConfigError(f"{what} must be a positive int, got {value!r}")
    return value


def as_dilations(dilations: Sequence[int]) -> tuple[int, ...]:
    """Validate a dilation list (any sequence, e.g. a Hydra ListConfig) -> tuple of positive ints."""
    if isinstance(dilations, (str, bytes)) or not isinstance(dilations, Sequence) or len(dilations) == 0:
        raise ModelConfigError(f"dilations must be a non-empty sequence of positive ints, got {dilations!r}")
    return tuple(_positive_int(d, "each dilation") for d in dilations)


class DilatedHead(nn.Module):
    """Parallel dilated 3x3 convolutions, concatenated (the official ``ASPP``).

    Each branch is ``Conv2d(in_ch -> branch_ch, 3x3, dilation d, padding d, bias) -> BN(eps 1e-5) -> ReLU``;
    there is no image-pooling branch and no projection conv, so the output has ``branch_ch * len(dilations)``
    channels. forward(features (B, in_ch, h, w)) -> (B, out_channels, h, w), same spatial size.
    Defaults are SLD*'s 4 x 80 on 320 channels (922,560 parameters).
    """

    def __init__(self, in_ch: int = 320, branch_ch: int = 80, dilations: Sequence[int] = (1, 2, 3, 4)):
        super().__init__()
        in_ch = _positive_int(in_ch, "in_ch")
        branch_ch = _positive_int(branch_ch, "branch_ch")
        self.dilations = as_dilations(dilations)
        self.branches = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(in_ch, branch_ch, kernel_size=3, padding=d, dilation=d, bias=True),
                nn.BatchNorm2d(branch_ch, eps=1e-5),
                nn.ReLU(inplace=True),
            )
            for d in self.dilations
        )
        self.in_channels = in_ch
        self.out_channels = branch_ch * len(self.dilations)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return torch.cat([branch(features) for branch in self.branches], dim=1)


#: Heatmap output activations: "none" (official: the raw linear output is the heatmap, trained with MSE) or
#: "sigmoid" (heatmaps in (0, 1), for the focal loss; the bias starts at logit(SIGMOID_PRIOR) as in CenterNet/
#: RetinaNet, so an untrained detector predicts "no landmark here" everywhere).
OUTPUT_ACTIVATIONS = ("none", "sigmoid")
SIGMOID_PRIOR = 0.01
SIGMOID_PRIOR_LOGIT = math.log(SIGMOID_PRIOR / (1 - SIGMOID_PRIOR))


def sigmoid_heatmaps(logits: torch.Tensor) -> torch.Tensor:
    """Heatmaps in (0, 1) from logits, in float32 even under bf16 autocast: bf16 resolves a sigmoid near 1 only
    to ~0.004, too coarse for the focal loss's positive term."""
    return torch.sigmoid(logits.float())


def check_output_activation(activation: str) -> str:
    if activation not in OUTPUT_ACTIVATIONS:
        raise ModelConfigError(f"output_activation must be one of {OUTPUT_ACTIVATIONS}, got {activation!r}")
    return activation


class HeatmapOutput(nn.Module):
    """``Conv2d(in_ch -> num_landmarks, 1x1, bias)``, optionally followed by a sigmoid (``activation``).

    forward(features (B, in_ch, h, w)) -> heatmaps (B, num_landmarks, h, w). ``in_ch * L + L`` parameters.
    With ``activation="none"`` (official) the raw linear output is the heatmap.
    """

    def __init__(self, in_ch: int, num_landmarks: int, activation: str = "none"):
        super().__init__()
        check_output_activation(activation)
        self.conv = nn.Conv2d(
            _positive_int(in_ch, "in_ch"), _positive_int(num_landmarks, "num_landmarks"), kernel_size=1, bias=True
        )
        self.num_landmarks = num_landmarks
        self.activation = activation
        if activation == "sigmoid":
            nn.init.constant_(self.conv.bias, SIGMOID_PRIOR_LOGIT)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        out = self.conv(features)
        return sigmoid_heatmaps(out) if self.activation == "sigmoid" else out


class UpsamplingHead(nn.Module):
    """SLD's learned x2 upsampling of the low-resolution heatmaps (paper sec. 3; ``EfficientNetSLD``'s ``out['2']``).

    The official code's resolution-2 head: the head features and the low-res heatmaps are concatenated,
    ``ConvTranspose2d(feature_ch + L -> hidden_ch, k4, s2, p1, no bias) -> BN -> ReLU -> Conv1x1(hidden_ch -> L,
    no bias)``. ``k4, s2, p1`` maps ``h`` to exactly ``2h`` (``(h - 1) * 2 - 2 + 4``).

    forward(features (B, feature_ch, h, w), low_res_heatmaps (B, L, h, w)) -> heatmaps (B, L, 2h, 2w).
    """

    def __init__(self, feature_ch: int, num_landmarks: int, hidden_ch: int | None = None):
        super().__init__()
        feature_ch = _positive_int(feature_ch, "feature_ch")
        num_landmarks = _positive_int(num_landmarks, "num_landmarks")
        hidden_ch = feature_ch if hidden_ch is None else _positive_int(hidden_ch, "hidden_ch")
        self.upsample = nn.Sequential(
            nn.ConvTranspose2d(feature_ch + num_landmarks, hidden_ch, kernel_size=4, stride=2, padding=1, bias=False),
            nn.BatchNorm2d(hidden_ch),
            nn.ReLU(inplace=True),
        )
        self.output = nn.Conv2d(hidden_ch, num_landmarks, kernel_size=1, bias=False)
        self.feature_channels = feature_ch
        self.hidden_channels = hidden_ch
        self.num_landmarks = num_landmarks
        self.scale_factor = 2

    def forward(self, features: torch.Tensor, low_res_heatmaps: torch.Tensor) -> torch.Tensor:
        return self.output(self.upsample(torch.cat([features, low_res_heatmaps], dim=1)))
