"""The landmark detectors: SLD* (Do & Sinha, 3DV 2024) and the SLD baseline (Do et al., CVPR 2022).

Both are plain ``nn.Module``s built from plain hyper-parameters, so that ``build_detector(**model.config)``
rebuilds the same network (a LightningModule saves ``config`` as its hparams). Input: images (B, 3, H, W), float
RGB in [0, 1]. Output: raw heatmaps (B, L, ceil(H / s), ceil(W / s)) with ``s = model.output_stride``; heatmap
pixel (i, j) is the input pixel (s * j, s * i) as the official code maps it (``inference.py``
``inference``).

- ``SLDStar`` (official ``EfficientNetSLD``): EfficientNet-Lite0, stride surgery to 1/8 (320 ch), 4 x 80 dilated
  branches, a 1x1 conv to L maps, no upsampling. 2,958,848 + 922,560 + 321 L parameters (3,921,533 for L = 125).
  ``SLDPublic`` (architecture ``sld_public``) is that network at 4x output stride: the public EfficientNet "SLD"
  of the official repository's branch main (the paper's Table 4 row "SLD (public, 300)").
- ``SLD`` (paper sec. 3): ResNet-18 features at 1/4 with 512 channels, 4 x 128 dilated branches, a 1x1 conv to
  low-resolution heatmaps at 1/4, then a learned transposed-conv upsampling to 1/2; ``output_stride`` = 2.
"""

from __future__ import annotations

import inspect
import os
import re
from collections.abc import Mapping, Sequence

import torch
from torch import nn

from sldstar.models.backbones import FeatureBackbone, ModelConfigError, build_backbone, pretrained_mode
from sldstar.models.heads import (
    SIGMOID_PRIOR_LOGIT,
    DilatedHead,
    HeatmapOutput,
    UpsamplingHead,
    _positive_int,
    as_dilations,
    check_output_activation,
    sigmoid_heatmaps,
)

NORMALIZE_MODES = ("none", "imagenet", "backbone")

# timm.data.IMAGENET_DEFAULT_MEAN / _STD, restated so that the choice is visible here.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class InputNormalization(nn.Module):
    """Per-channel ``(x - mean) / std`` of images in [0, 1], or the identity.

    Modes: ``"none"`` (the official code feeds [0, 1] images as they are), ``"imagenet"`` (torchvision's ImageNet
    mean/std) or ``"backbone"`` (the mean/std the timm weights were trained with: 0.5/0.5 for the ``tf_*`` models).
    The constants are non-persistent buffers: they follow ``.to(device)`` but stay out of the state_dict.
    """

    def __init__(self, mode: str = "none", backbone_cfg: Mapping | None = None):
        super().__init__()
        if mode not in NORMALIZE_MODES:
            raise ModelConfigError(f"normalize_input must be one of {NORMALIZE_MODES}, got {mode!r}")
        self.mode = mode
        if mode == "none":
            return
        if mode == "imagenet":
            mean, std = IMAGENET_MEAN, IMAGENET_STD
        else:
            cfg = backbone_cfg or {}
            if "mean" not in cfg or "std" not in cfg:
                raise ModelConfigError("normalize_input='backbone' needs the backbone's pretrained_cfg mean/std")
            mean, std = tuple(cfg["mean"]), tuple(cfg["std"])
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, -1, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        if self.mode == "none":
            return images
        return (images - self.mean.to(images.dtype)) / self.std.to(images.dtype)

    def extra_repr(self) -> str:
        return f"mode={self.mode!r}"


def _check_images(images: torch.Tensor) -> None:
    if not isinstance(images, torch.Tensor) or images.ndim != 4 or images.shape[1] != 3:
        shape = tuple(images.shape) if isinstance(images, torch.Tensor) else type(images).__name__
        raise ModelConfigError(f"expected images of shape (B, 3, H, W), got {shape}")
    if not images.is_floating_point():
        raise ModelConfigError(f"expected float images in [0, 1], got dtype {images.dtype}")


class _Detector(nn.Module):
    """What both detectors share: the common constructor arguments checked, every argument remembered as a plain,
    YAML-friendly ``config`` dict, the backbone and the input normalisation built.

    A subclass's ``__init__`` names all its arguments (``build_detector`` reads that signature), passes them here
    (its own ones in ``own``, already validated) and then builds its head on ``self.backbone``.
    """

    architecture: str = ""

    def __init__(self, *, num_landmarks: int, backbone: str, output_stride: int, dilations: Sequence[int],
                 pretrained: str | bool, stride_mode: str, normalize_input: str, pretrained_file: str | None,
                 output_activation: str, own: Mapping):
        super().__init__()
        self.num_landmarks = _positive_int(num_landmarks, "num_landmarks")
        self.dilations = as_dilations(dilations)
        self.output_activation = check_output_activation(output_activation)
        arguments = dict(
            num_landmarks=num_landmarks, backbone=backbone, output_stride=output_stride, dilations=self.dilations,
            pretrained=pretrained_mode(pretrained, pretrained_file), stride_mode=stride_mode,
            normalize_input=normalize_input, pretrained_file=pretrained_file, output_activation=output_activation,
        )  # fmt: skip
        self._config = _plain_config(self.architecture, {**arguments, **own})
        self.backbone: FeatureBackbone = build_backbone(
            backbone, pretrained=pretrained, output_stride=output_stride, stride_mode=stride_mode,
            pretrained_file=pretrained_file,
        )  # fmt: skip
        self.normalize = InputNormalization(normalize_input, self.backbone.pretrained_cfg)

    @property
    def config(self) -> dict:
        """The constructor arguments (plus ``architecture``): ``build_detector(**model.config)`` rebuilds it."""
        return dict(self._config)


def _plain_config(architecture: str, arguments: Mapping) -> dict:
    config = {"architecture": architecture}
    for key, value in arguments.items():
        if isinstance(value, tuple):
            value = list(value)  # lists survive YAML hparams files, tuples become !!python/tuple
        elif isinstance(value, os.PathLike):
            value = os.fspath(value)
        config[key] = value
    return config


class SLDStar(_Detector):
    """SLD* (official ``EfficientNetSLD``): backbone features at 1/8 -> DilatedHead -> 1x1 conv -> L raw heatmaps,
    no upsampling.

    ``output_activation="sigmoid"`` puts a sigmoid after the 1x1 conv (for ``optim.loss=focal``; not official).

    forward(images (B, 3, H, W) float in [0, 1]) -> heatmaps (B, L, ceil(H / 8), ceil(W / 8)), e.g. 44 x 80 for
    a 352 x 640 image. Attributes: ``num_landmarks``, ``output_stride`` (stride of the heatmaps, = the backbone's),
    ``backbone`` (FeatureBackbone), ``head`` (DilatedHead), ``output`` (HeatmapOutput).
    """

    architecture = "sldstar"
    default_output_stride = 8  # what output_stride=None means (SLDPublic: 4)

    def __init__(
        self,
        num_landmarks: int,
        backbone: str = "tf_efficientnet_lite0",
        output_stride: int | None = None,
        branch_channels: int = 80,
        dilations: Sequence[int] = (1, 2, 3, 4),
        pretrained: str | bool = "none",
        stride_mode: str = "surgery",
        normalize_input: str = "none",
        pretrained_file: str | None = None,
        output_activation: str = "none",
    ):
        super().__init__(
            num_landmarks=num_landmarks, backbone=backbone, output_stride=self.heatmap_stride(output_stride),
            dilations=dilations, pretrained=pretrained, stride_mode=stride_mode, normalize_input=normalize_input,
            pretrained_file=pretrained_file, output_activation=output_activation,
            own={"branch_channels": branch_channels},
        )  # fmt: skip
        self.head = DilatedHead(self.backbone.out_channels, branch_channels, self.dilations)
        self.output = HeatmapOutput(self.head.out_channels, self.num_landmarks, output_activation)
        self.output_stride = self.heatmap_stride(self.backbone.output_stride)

    @classmethod
    def heatmap_stride(cls, output_stride: int | None = None, **_) -> int:
        """Stride of the returned heatmaps for these constructor arguments: the backbone's (no upsampling)."""
        return int(cls.default_output_stride if output_stride is None else output_stride)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        _check_images(images)
        return self.output(self.head(self.backbone(self.normalize(images))))


class SLDPublic(SLDStar):
    """The public SLD of the official repository's branch main (``EfficientNetSLD`` with its default
    ``output_downsample=4``): SLD*'s network with the stride surgery on layer4 too (every stage after layer1 at
    1/4), so heatmaps at 1/4 (88 x 160 for a 640 x 352 image; the same parameters as SLD*). Its training and
    inference recipe (8 + 8 patches, sigma 20/4, raw peak > 0.1, the square 17-cell window, weights v, 10 RANSAC
    iterations) is the ``architecture=sld_public`` config group."""

    architecture = "sld_public"
    default_output_stride = 4


class SLDStarShared(SLDStar):
    """A shared-backbone ensemble: one SLD* backbone, ``num_heads`` SLD* heads (DilatedHead + 1x1 output) of
    ``num_landmarks / num_heads`` landmarks each, trained together as one network (``model=sldstar_shared``).

    The alternative to ``num_heads`` independent SLD* networks: head k detects the k-th contiguous block of the
    channels, which the training pipeline fills with part k of the partition (sldstar.pipelines.train), so the
    heads' parts are the independent members' parts. Every training patch is labelled for all parts, so every head
    learns from every batch; the backbone runs once per image instead of once per part.

    forward(images (B, 3, H, W) float in [0, 1]) -> heatmaps (B, num_landmarks, ceil(H / 8), ceil(W / 8)), the
    heads' maps concatenated in head order. Attributes as SLDStar, plus ``heads`` (ModuleList of DilatedHead),
    ``outputs`` (ModuleList of HeatmapOutput) and ``head_sizes``.
    """

    architecture = "sldstar_shared"

    def __init__(self, num_landmarks: int, num_heads: int = 1, backbone: str = "tf_efficientnet_lite0",
                 output_stride: int | None = None, branch_channels: int = 80, dilations: Sequence[int] = (1, 2, 3, 4),
                 pretrained: str | bool = "none", stride_mode: str = "surgery", normalize_input: str = "none",
                 pretrained_file: str | None = None, output_activation: str = "none"):
        num_heads = _positive_int(num_heads, "num_heads")
        if _positive_int(num_landmarks, "num_landmarks") % num_heads:
            raise ModelConfigError(f"sldstar_shared: num_landmarks={num_landmarks} is not a multiple of "
                                   f"num_heads={num_heads} (each head detects one part of equal size)")
        super().__init__(num_landmarks, backbone=backbone, output_stride=output_stride,
                         branch_channels=branch_channels, dilations=dilations, pretrained=pretrained,
                         stride_mode=stride_mode, normalize_input=normalize_input, pretrained_file=pretrained_file,
                         output_activation=output_activation)
        self._config["num_heads"] = num_heads
        self.head_sizes = [num_landmarks // num_heads] * num_heads
        dilations = as_dilations(dilations)
        # SLDStar's single head and output are replaced by one per part (each built as SLDStar builds its own).
        del self.head, self.output
        self.heads = nn.ModuleList(DilatedHead(self.backbone.out_channels, branch_channels, dilations)
                                   for _ in range(num_heads))
        self.outputs = nn.ModuleList(HeatmapOutput(head.out_channels, size, output_activation)
                                     for head, size in zip(self.heads, self.head_sizes, strict=True))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        _check_images(images)
        features = self.backbone(self.normalize(images))
        return torch.cat([output(head(features)) for head, output in zip(self.heads, self.outputs, strict=True)],
                         dim=1)


class SLD(_Detector):
    """The SLD baseline (paper sec. 3, docs/official_code.md §6): features at 1/4 -> dilated head -> 1x1 conv -> low-res
    heatmaps at 1/4 -> learned x2 upsampling (UpsamplingHead) -> heatmaps at 1/2.

    ``output_stride`` (the constructor argument) is the stride of the BACKBONE features (4); the attribute
    ``output_stride`` is the stride of the returned heatmaps: ``output_stride / 2`` with ``upsample`` (the
    default, 2), else the feature stride. ``feature_stride`` keeps the backbone's. If the backbone's channel
    count differs from ``feature_channels`` (e.g. 320 for EfficientNet-Lite0), a ``Conv1x1 (no bias) -> BN ->
    ReLU`` adapter maps it to ``feature_channels`` (512); ResNet-18's layer4 has 512 and needs none.
    ``upsample_channels`` is the transposed conv's width (default: the head's output channels, as in the
    official resolution-2 head). ``upsample=False`` gives the "no upsampling layer" ablation.

    forward(images (B, 3, H, W)) -> heatmaps (B, L, 2 * ceil(H / 4), 2 * ceil(W / 4)), 176 x 320 for 352 x 640.
    ``forward_multiscale`` also returns the low-resolution heatmaps.
    """

    architecture = "sld"

    def __init__(
        self,
        num_landmarks: int,
        backbone: str = "resnet18",
        output_stride: int = 4,
        feature_channels: int = 512,
        branch_channels: int = 128,
        dilations: Sequence[int] = (1, 2, 3, 4),
        upsample: bool = True,
        upsample_channels: int | None = None,
        pretrained: str | bool = "none",
        stride_mode: str = "surgery",
        normalize_input: str = "none",
        pretrained_file: str | None = None,
        output_activation: str = "none",
    ):
        feature_channels = _positive_int(feature_channels, "feature_channels")
        super().__init__(
            num_landmarks=num_landmarks, backbone=backbone, output_stride=output_stride, dilations=dilations,
            pretrained=pretrained, stride_mode=stride_mode, normalize_input=normalize_input,
            pretrained_file=pretrained_file, output_activation=output_activation,
            own={"feature_channels": feature_channels, "branch_channels": branch_channels,
                 "upsample": bool(upsample), "upsample_channels": upsample_channels},
        )  # fmt: skip
        if self.backbone.out_channels == feature_channels:
            self.adapter = nn.Identity()
        else:
            self.adapter = nn.Sequential(
                nn.Conv2d(self.backbone.out_channels, feature_channels, kernel_size=1, bias=False),
                nn.BatchNorm2d(feature_channels),
                nn.ReLU(inplace=True),
            )
        self.head = DilatedHead(feature_channels, branch_channels, self.dilations)
        self.low_res_output = HeatmapOutput(self.head.out_channels, self.num_landmarks)
        self.upsampling = (
            UpsamplingHead(self.head.out_channels, self.num_landmarks, upsample_channels) if upsample else None
        )
        self.feature_stride = self.backbone.output_stride
        if upsample and self.feature_stride % 2:
            raise ModelConfigError(f"SLD upsampling needs an even feature stride, got {self.feature_stride}")
        self.output_stride = self.heatmap_stride(self.feature_stride, upsample)
        # With a sigmoid output each returned map gets a per-landmark bias starting at the prior (the official
        # upsampling conv has no bias of its own); the upsampler still reads the raw low-resolution maps.
        if output_activation == "sigmoid":
            self.output_bias = nn.Parameter(torch.full((self.num_landmarks, 1, 1), SIGMOID_PRIOR_LOGIT))

    def _activate(self, heatmaps: torch.Tensor) -> torch.Tensor:
        if self.output_activation == "sigmoid":
            return sigmoid_heatmaps(heatmaps + self.output_bias)
        return heatmaps

    @staticmethod
    def heatmap_stride(output_stride: int = 4, upsample: bool = True, **_) -> int:
        """Stride of the returned heatmaps for these constructor arguments: half the backbone's with upsampling."""
        return int(output_stride) // 2 if upsample else int(output_stride)

    def forward_multiscale(self, images: torch.Tensor) -> dict[int, torch.Tensor]:
        """{stride: heatmaps}: the low-res maps at ``feature_stride`` and, with upsampling, the final ones."""
        _check_images(images)
        features = self.head(self.adapter(self.backbone(self.normalize(images))))
        low_res = self.low_res_output(features)
        out = {self.feature_stride: self._activate(low_res)}
        if self.upsampling is not None:
            out[self.output_stride] = self._activate(self.upsampling(features, low_res))
        return out

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.forward_multiscale(images)[self.output_stride]


DETECTORS: dict[str, type[_Detector]] = {"sldstar": SLDStar, "sld_public": SLDPublic,
                                           "sldstar_shared": SLDStarShared, "sld": SLD}


def build_detector(architecture: str = "sldstar", **kwargs) -> SLDStar | SLDPublic | SLDStarShared | SLD:
    """Build a detector from plain hyper-parameters: ``build_detector("sldstar", num_landmarks=125, ...)``.

    ``build_detector(**model.config)`` rebuilds the same network. Unknown architectures or arguments raise
    ModelConfigError naming the accepted ones.
    """
    cls = _detector_class(architecture)
    parameters = inspect.signature(cls.__init__).parameters
    accepted = [name for name in parameters if name != "self"]
    unknown = sorted(set(kwargs) - set(accepted))
    if unknown:
        raise ModelConfigError(f"{architecture}: unknown argument(s) {unknown}; accepted: {accepted}")
    missing = [
        n for n, p in parameters.items() if n != "self" and p.default is inspect.Parameter.empty and n not in kwargs
    ]
    if missing:
        raise ModelConfigError(f"{architecture}: missing required argument(s) {missing}")
    return cls(**kwargs)


def heatmap_stride(architecture: str = "sldstar", **kwargs) -> int:
    """Stride (input pixels per heatmap cell) of the heatmaps ``build_detector(architecture, **kwargs)`` returns,
    without building it: the stride the training targets must have (SLD* 8; SLD 2, its 1/4 maps upsampled)."""
    return _detector_class(architecture).heatmap_stride(**kwargs)


def _detector_class(architecture: str) -> type[_Detector]:
    if architecture not in DETECTORS:
        raise ModelConfigError(f"unknown detector architecture {architecture!r}; expected one of {sorted(DETECTORS)}")
    return DETECTORS[architecture]


def count_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameter scalars (BN running statistics are buffers and not counted)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


# ----------------------------------------------------------------------------------------------------------------
# released checkpoints of the official code

# Official EfficientNetSLD key prefix -> SLDStar key prefix. The official backbone is geffnet tf_efficientnet_lite0
# cut into layer1..4 (``models/blocks.py`` ``_make_efficientnet_backbone``); ``layer1.2`` is its parameter-free
# ReLU6.
_OFFICIAL_PREFIXES = (
    ("pretrained.layer1.0.", "backbone.body.conv_stem."),
    ("pretrained.layer1.1.", "backbone.body.bn1."),
    ("pretrained.layer1.3.", "backbone.body.blocks.0."),
    ("pretrained.layer1.4.", "backbone.body.blocks.1."),
    ("pretrained.layer2.0.", "backbone.body.blocks.2."),
    ("pretrained.layer3.0.", "backbone.body.blocks.3."),
    ("pretrained.layer3.1.", "backbone.body.blocks.4."),
    ("pretrained.layer4.0.", "backbone.body.blocks.5."),
    ("pretrained.layer4.1.", "backbone.body.blocks.6."),
    ("heatmap_outputs_res1.0.", "output.conv."),
)
_OFFICIAL_ASPP = re.compile(r"^aspp\.0\.aspp_d(\d+)\.(.*)$")


def convert_official_state_dict(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Rename the keys of an official ``EfficientNetSLD`` state_dict (e.g. a released ``model-best_median.ckpt``)
    to those of ``SLDStar(backbone="tf_efficientnet_lite0", dilations=(1, 2, 3, 4))``.

    The official head's ``aspp_d<k>`` is the branch of the k-th dilation. A ``module.`` prefix (DataParallel) is
    dropped. Keys of the unused resolution-2 head (``heatmap_*_res2``, only saved when ds = 2) or any other
    unknown key raise ModelConfigError. Load the result with ``model.load_state_dict(..., strict=True)`` into a
    model built with the same ``output_stride`` as the checkpoint's training (8 for the 3DV'24 release).
    """
    converted = {}
    unknown = []
    for key, value in state_dict.items():
        name = key[len("module.") :] if key.startswith("module.") else key
        new = None
        for old_prefix, new_prefix in _OFFICIAL_PREFIXES:
            if name.startswith(old_prefix):
                new = new_prefix + name[len(old_prefix) :]
                break
        if new is None and (match := _OFFICIAL_ASPP.match(name)):
            new = f"head.branches.{int(match.group(1)) - 1}.{match.group(2)}"
        if new is None:
            unknown.append(key)
        else:
            converted[new] = value
    if unknown:
        raise ModelConfigError(f"not an official EfficientNetSLD (ds 4 or 8) state_dict; unknown keys: {unknown[:8]}")
    return converted


_OUR_BRANCH = re.compile(r"^head\.branches\.(\d+)\.(.*)$")


def to_official_state_dict(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The inverse of :func:`convert_official_state_dict`: an ``SLDStar(backbone="tf_efficientnet_lite0",
    dilations=(1, 2, 3, 4))`` state_dict under the official ``EfficientNetSLD`` keys (what the official code's
    ``cnn.load_state_dict(torch.load(...))`` reads). Any other key raises ModelConfigError."""
    converted = {}
    unknown = []
    for key, value in state_dict.items():
        new = None
        for old_prefix, new_prefix in _OFFICIAL_PREFIXES:
            if key.startswith(new_prefix):
                new = old_prefix + key[len(new_prefix) :]
                break
        if new is None and (match := _OUR_BRANCH.match(key)):
            new = f"aspp.0.aspp_d{int(match.group(1)) + 1}.{match.group(2)}"
        if new is None:
            unknown.append(key)
        else:
            converted[new] = value
    if unknown:
        raise ModelConfigError(f"not an SLDStar (tf_efficientnet_lite0) state_dict the official layout can hold; "
                               f"keys without an official name: {unknown[:8]}")
    return converted
