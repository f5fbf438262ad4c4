"""timm feature backbones with a chosen output stride (official ``models/blocks.py`` ``_make_encoder``).

``build_backbone`` wraps ``timm.create_model(name, features_only=True, out_indices=(-1,))`` and returns a
``FeatureBackbone`` whose forward gives only the LAST feature map, (B, C, ceil(H/ds), ceil(W/ds)).

Two ways to reach an output stride ``ds`` smaller than the network's native one (32 for CNNs):

- ``"surgery"`` (the official SLD* way, ``_make_encoder``): set the stride of the downsampling blocks to 1 and add NO
  dilation (the receptive field, counted in input pixels, shrinks). Like the official code it keeps the native
  strides up to 1/4 and removes the EARLIEST downsamplings after that point, keeping the later ones: for
  EfficientNet-Lite0 at ds = 8 the stride-8 stage (official ``layer2``) and the stride-16 stage (``layer3``) lose
  their stride, the stride-32 stage (``layer4``) keeps it, so ``layer2``/``layer3`` run at 1/4 and ``layer4`` at 1/8.
- ``"surgery_late"``: the same surgery on the LAST downsamplings (``layer3``/``layer4`` at ds = 8), so every stage
  before them keeps its native stride; cheaper, but not the official network.
- ``"dilation"``: timm's own ``output_stride=`` (the removed strides become dilations, DeepLab style).

Surgery is implemented for timm's EfficientNet / MobileNet family (``conv_stem`` + ``blocks``; the stride sits on
each block's ``conv_dw`` / ``conv_exp`` / ``conv``) and the ResNet family (``layer1..4``; the stride sits on
``conv1`` (BasicBlock) / ``conv2`` (Bottleneck) and on the ``downsample`` shortcut). Other networks fall back to
``"dilation"`` with a warning; ``FeatureBackbone.stride_mode`` says which mode was really used.

Output size rounding: TF-"SAME" convs (the ``tf_*`` models, timm ``Conv2dSame``, padding computed per input) and
PyTorch convs with symmetric ``k // 2`` padding both give ``ceil(n / 2)`` per stride-2 step, so the features have
``ceil(H / ds) x ceil(W / ds)`` pixels for every input size. A stride-1 ``Conv2dSame`` pads ``(k - 1) // 2`` on
both sides, i.e. exactly like the symmetric padding of a native stride-1 conv, so surgery keeps "SAME" padding
correct for odd and even inputs. (The official geffnet ``Conv2dSameExport`` caches its padding on the first
forward; timm's ``Conv2dSame`` recomputes it for every input, which is what the cache intends.)
"""

from __future__ import annotations

import difflib
import logging
import math
import os
import socket
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlparse

import timm
import torch
from huggingface_hub import constants as hf_constants  # timm's own hub client (a timm dependency)
from huggingface_hub import try_to_load_from_cache
from torch import nn

from sldstar.models.errors import ModelConfigError, PretrainedWeightsUnavailableError, UnknownBackboneError
from sldstar.models.pretrained import PACKAGED_WEIGHTS, load_packaged_weights, packaged_weights

log = logging.getLogger(__name__)

STRIDE_MODES = ("surgery", "surgery_late", "dilation")

# Where a backbone's initial weights come from (``backbone.pretrained``): ``imagenet`` the ImageNet weights that an
# installed package ships (sldstar.models.pretrained; no network), ``hub`` timm's own download (or the local
# Hugging Face / torch hub cache), ``none`` a random initialisation.
PRETRAINED_MODES = ("imagenet", "hub", "none")

# The official SLD* code (``models/blocks.py`` ``_make_encoder``) keeps the native strides of the network up to this
# reduction (its ``layer1``) and removes strides only after it.
_OFFICIAL_PROTECTED_REDUCTION = 4

# How long the reachability probe of the weights host may take before we call the host unreachable (seconds).
# huggingface_hub itself retries a dead connection five times with back-off (~50 s), too long to wait for.
_HUB_PROBE_TIMEOUT_S = 3.0

# What _stride_of says about a stride it cannot read as one square 2-D factor (then surgery is not attempted).
_UNKNOWN_STRIDE = -1


@dataclass(frozen=True)
class _DownsamplingStep:
    """One place where a backbone halves (or more) the resolution.

    ``ops`` are the strided modules of that place, named relative to the timm feature model; they run in
    parallel (e.g. a ResNet block's ``conv1`` and its ``downsample`` shortcut), so together they divide the
    resolution by ``stride`` once. ``in_reduction`` is the native reduction of the step's input.
    """

    name: str
    ops: tuple[str, ...]
    stride: int
    in_reduction: int


class FeatureBackbone(nn.Module):
    """A timm feature extractor that returns its last feature map.

    forward(images (B, in_chans, H, W)) -> features (B, out_channels, ceil(H / output_stride), ceil(W / ...)).

    Attributes: ``name`` (timm model name), ``out_channels``, ``output_stride`` (input pixels per feature pixel),
    ``stride_mode`` (the mode really used, see the module docstring), ``surgery_steps`` (names of the blocks whose
    stride was set to 1), ``pretrained_cfg`` (timm's config of the weights: mean/std, ...), ``in_chans``.
    """

    def __init__(
        self,
        body: nn.Module,
        name: str,
        out_channels: int,
        output_stride: int,
        stride_mode: str,
        surgery_steps: tuple[str, ...],
        in_chans: int,
    ):
        super().__init__()
        self.body = body
        self.name = name
        self.out_channels = int(out_channels)
        self.output_stride = int(output_stride)
        self.stride_mode = stride_mode
        self.surgery_steps = tuple(surgery_steps)
        self.in_chans = int(in_chans)
        self.pretrained_cfg = dict(getattr(body, "pretrained_cfg", None) or {})

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.body(images)[-1]

    def extra_repr(self) -> str:
        return (
            f"name={self.name!r}, out_channels={self.out_channels}, output_stride={self.output_stride}, "
            f"stride_mode={self.stride_mode!r}, surgery_steps={list(self.surgery_steps)}"
        )


def build_backbone(
    name: str = "tf_efficientnet_lite0",
    pretrained: bool = False,
    output_stride: int = 8,
    stride_mode: str = "surgery",
    in_chans: int = 3,
    pretrained_file: str | os.PathLike | None = None,
) -> FeatureBackbone:
    """Build a timm feature backbone whose last feature map has stride ``output_stride``.

    Args:
        name: any timm model name (optionally with a weight tag, ``"resnet18.a1_in1k"``) that supports
            ``features_only``.
        pretrained: ``"imagenet"`` (the packaged ImageNet weights, sldstar.models.pretrained: no network;
            ``tf_efficientnet_lite0`` only), ``"hub"`` (timm's weights: ``pretrained_file`` if given, else the
            local Hugging Face / torch hub cache, else a download if the host answers within a few seconds) or
            ``"none"``. ``True`` / ``False`` mean ``"hub"`` / ``"none"`` (older configs and checkpoints).
        output_stride: stride of the returned features, a power of two not above the native stride.
        stride_mode: ``"surgery"`` (official SLD*), ``"surgery_late"`` or ``"dilation"`` (module docstring).
        in_chans: input channels (timm adapts pretrained first-layer weights when it is not 3).
        pretrained_file: a local weights file (.pth / .safetensors / .bin with timm's key names), used as
            timm's ``pretrained_cfg_overlay=dict(file=...)``; implies ``pretrained="hub"``.

    Raises:
        UnknownBackboneError: ``name`` is not a timm model (the message lists close matches).
        PretrainedWeightsUnavailableError: weights asked for but neither local nor reachable.
        ModelConfigError: bad stride / mode, or the network cannot give that stride.
    """
    _check_model_name(name)
    if stride_mode not in STRIDE_MODES:
        raise ModelConfigError(f"stride_mode must be one of {STRIDE_MODES}, got {stride_mode!r}")
    if not isinstance(output_stride, int) or output_stride < 1 or output_stride & (output_stride - 1):
        raise ModelConfigError(f"output_stride must be a power of two >= 1, got {output_stride!r}")
    if not isinstance(in_chans, int) or in_chans < 1:
        raise ModelConfigError(f"in_chans must be a positive int, got {in_chans!r}")
    mode = pretrained_mode(pretrained, pretrained_file)
    if mode == "imagenet":
        packaged_weights(name)  # fails now, naming the backbones that have packaged weights
        if in_chans != 3:
            raise ModelConfigError(f"{name}: the packaged ImageNet weights take 3 input channels, not {in_chans}")
    overlay = _pretrained_overlay(name, pretrained_file) if mode == "hub" else None

    if stride_mode == "dilation":
        return _build_dilated(name, mode, overlay, output_stride, in_chans)

    body = _create_features_model(name, mode, overlay, in_chans)
    native_stride = int(body.feature_info.reduction()[-1])
    out_channels = int(body.feature_info.channels()[-1])
    if output_stride > native_stride:
        raise ModelConfigError(
            f"{name}: output_stride={output_stride} is above the native stride {native_stride} of its last features"
        )
    if output_stride == native_stride:
        return FeatureBackbone(body, name, out_channels, native_stride, stride_mode, (), in_chans)

    steps = _downsampling_steps(body)
    if steps is None:
        warnings.warn(
            f"{name}: stride surgery is implemented for timm EfficientNet/MobileNet- and ResNet-style networks "
            f"only; falling back to stride_mode='dilation'",
            stacklevel=2,
        )
        return _build_dilated(name, mode, overlay, output_stride, in_chans)
    chosen = _steps_to_remove(name, steps, native_stride, output_stride, late=(stride_mode == "surgery_late"))
    for step in chosen:
        for op_name in step.ops:
            _remove_stride(body, op_name)
    _check_reduction(body, name, in_chans, native_stride, output_stride)
    log.info("%s: stride surgery to 1/%d on %s", name, output_stride, [s.name for s in chosen])
    return FeatureBackbone(
        body, name, out_channels, output_stride, stride_mode, tuple(s.name for s in chosen), in_chans
    )


# ----------------------------------------------------------------------------------------------------------------
# model creation and pretrained weights


def _check_model_name(name: str) -> None:
    if not isinstance(name, str) or not timm.is_model(name):
        base = str(name).split(".")[0]
        fragments = [f for f in base.replace("-", "_").split("_") if len(f) >= 3]
        wildcard = sorted({m for f in fragments for m in timm.list_models(f"*{f}*")})
        close = difflib.get_close_matches(base, wildcard or timm.list_models(), n=8, cutoff=0.6)
        hint = ", ".join(close) if close else "none; see timm.list_models('*pattern*')"
        raise UnknownBackboneError(f"unknown timm backbone {name!r}; close matches: {hint}")


def pretrained_mode(pretrained, pretrained_file=None) -> str:
    """The ``PRETRAINED_MODES`` value of a ``pretrained`` argument (booleans of older configs: True = hub)."""
    if pretrained_file is not None:
        if pretrained not in (True, False, None, "hub"):
            raise ModelConfigError(f"pretrained_file is a file of timm weights (pretrained='hub'), got "
                                   f"pretrained={pretrained!r}")
        return "hub"
    if isinstance(pretrained, bool) or pretrained is None:
        return "hub" if pretrained else "none"
    if pretrained not in PRETRAINED_MODES:
        raise ModelConfigError(f"backbone.pretrained must be one of {PRETRAINED_MODES}, got {pretrained!r}")
    return pretrained


def _create_features_model(name: str, mode: str, overlay: dict | None, in_chans: int, **kwargs) -> nn.Module:
    """timm.create_model(features_only, last level) with the weights of ``mode`` (before any stride surgery),
    turning download failures into one clear error."""
    pretrained = mode == "hub"
    try:
        body = timm.create_model(
            name,
            pretrained=pretrained,
            pretrained_cfg_overlay=overlay,
            features_only=True,
            out_indices=(-1,),
            in_chans=in_chans,
            **kwargs,
        )
    except (OSError, ConnectionError, TimeoutError, RuntimeError) as err:
        # OSError covers huggingface_hub's LocalEntryNotFoundError/HTTP errors and urllib's URLError.
        if pretrained and _looks_like_fetch_error(err):
            raise PretrainedWeightsUnavailableError(_weights_help(name, f"loading failed: {err}")) from err
        raise
    if mode == "imagenet":
        weights = load_packaged_weights(body, name)
        body.pretrained_cfg = {**dict(getattr(body, "pretrained_cfg", None) or {}), "mean": weights.mean,
                               "std": weights.std, "source": weights.distribution}
        log.info("%s: ImageNet weights of the package %s", name, weights.distribution)
    return body


def _build_dilated(name: str, mode: str, overlay: dict | None, output_stride: int, in_chans: int) -> FeatureBackbone:
    # timm's default output_stride is 32; passing it to a model without the argument (ViTs) would fail.
    kwargs = {} if output_stride == 32 else {"output_stride": output_stride}
    try:
        body = _create_features_model(name, mode, overlay, in_chans, **kwargs)
    except (TypeError, AssertionError, ValueError) as err:
        if isinstance(err, ModelConfigError):
            raise
        raise ModelConfigError(
            f"{name}: timm cannot build it with output_stride={output_stride} (dilation mode): {err}; "
            f"try stride_mode='surgery'"
        ) from err
    reduction = int(body.feature_info.reduction()[-1])
    if reduction != output_stride:
        raise ModelConfigError(
            f"{name}: dilation mode gives stride {reduction}, not the requested output_stride={output_stride}"
        )
    return FeatureBackbone(body, name, body.feature_info.channels()[-1], reduction, "dilation", (), in_chans)


def _pretrained_overlay(name: str, pretrained_file: str | os.PathLike | None) -> dict | None:
    """Where timm should read the pretrained weights from, checked up front so that we never hang.

    Returns a ``pretrained_cfg_overlay`` pointing at a local file (given, or found in the HF / torch hub cache),
    or None when timm may download (the host answered). Raises PretrainedWeightsUnavailableError otherwise.
    """
    if pretrained_file is not None:
        path = Path(pretrained_file).expanduser()
        if not path.is_file():
            raise PretrainedWeightsUnavailableError(_weights_help(name, f"pretrained_file {str(path)!r} not found"))
        return {"file": str(path)}
    cfg = timm.models.get_pretrained_cfg(name)
    if cfg is None or not (cfg.hf_hub_id or cfg.url or cfg.file):
        raise PretrainedWeightsUnavailableError(f"timm has no pretrained weights for {name!r}")
    if cfg.file:
        return None
    cached = _cached_weights(cfg)
    if cached is not None:
        log.info("%s: pretrained weights from the local cache %s", name, cached)
        return {"file": cached}
    if _hub_offline():
        raise PretrainedWeightsUnavailableError(
            _weights_help(name, "HF_HUB_OFFLINE is set and the weights are not in the local cache")
        )
    host = urlparse(_hub_endpoint() if cfg.hf_hub_id else cfg.url).hostname
    if host and not _proxy_configured() and not _host_reachable(host, 443, _HUB_PROBE_TIMEOUT_S):
        raise PretrainedWeightsUnavailableError(
            _weights_help(name, f"{host} is not reachable and the weights are not in the local cache")
        )
    return None


def _cached_weights(cfg) -> str | None:
    """A local copy of the weights of a timm pretrained cfg, or None: the HF hub cache, then torch hub's."""
    if cfg.hf_hub_id:
        repo_id, _, revision = cfg.hf_hub_id.partition("@")
        # timm prefers safetensors, then the torch pickle (timm.models._hub.load_state_dict_from_hf).
        names = [cfg.hf_hub_filename] if cfg.hf_hub_filename else ["model.safetensors", "pytorch_model.bin"]
        for filename in names:
            found = try_to_load_from_cache(repo_id, filename, revision=revision or None)
            if isinstance(found, str) and os.path.isfile(found):
                return found
    if cfg.url:
        candidate = Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(urlparse(cfg.url).path)
        if candidate.is_file():
            return str(candidate)
    return None


def _hub_offline() -> bool:
    flag = os.environ.get("HF_HUB_OFFLINE", "") or os.environ.get("TRANSFORMERS_OFFLINE", "")
    if flag.strip().upper() in {"1", "ON", "YES", "TRUE"}:
        return True
    return bool(hf_constants.HF_HUB_OFFLINE)


def _hub_endpoint() -> str:
    return hf_constants.ENDPOINT


def _proxy_configured() -> bool:
    # Behind a proxy a direct TCP probe says nothing; then we trust the hub's own timeouts.
    return any(os.environ.get(k) for k in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy"))


def _host_reachable(host: str, port: int, timeout_s: float) -> bool:
    """TCP connect within ``timeout_s``; run in a thread because name resolution ignores socket timeouts."""
    result = []

    def probe():
        try:
            with socket.create_connection((host, port), timeout=timeout_s):
                result.append(True)
        except OSError:
            result.append(False)

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join(timeout_s + 0.5)
    return bool(result and result[0])


def _looks_like_fetch_error(err: BaseException) -> bool:
    if isinstance(err, (OSError, ConnectionError, TimeoutError)):
        return True
    text = f"{type(err).__name__} {err}".lower()
    return any(k in text for k in ("connect", "download", "offline", "http", "resolve", "timed out"))


def _weights_help(name: str, reason: str) -> str:
    cfg = timm.models.get_pretrained_cfg(name)
    hub_id = getattr(cfg, "hf_hub_id", None)
    url = getattr(cfg, "url", None)
    where = []
    if hub_id:
        where.append(
            f"pre-download into the Hugging Face cache on a machine with network "
            f"(`python -c \"import timm; timm.create_model('{name}', pretrained=True)\"` or "
            f"`hf download {hub_id.partition('@')[0]}`) and copy ~/.cache/huggingface (or $HF_HOME) here"
        )
    if url:
        where.append(f"download {url}")
    where.append("then pass pretrained_file=<path> (timm's pretrained_cfg_overlay=dict(file=...))")
    if name.split(".")[0] in PACKAGED_WEIGHTS:
        where.append("or use backbone.pretrained=imagenet (the packaged ImageNet weights, no network)")
    where.append("or backbone.pretrained=none")
    return f"could not get pretrained weights for timm model {name!r}: {reason}. To fix: " + "; ".join(where)


# ----------------------------------------------------------------------------------------------------------------
# stride surgery


def _downsampling_steps(body: nn.Module) -> list[_DownsamplingStep] | None:
    """Every strided place of an EfficientNet/MobileNet- or ResNet-style timm feature model, in forward order.

    Returns None for network families whose strides we do not know how to remove safely.
    """
    if hasattr(body, "conv_stem") and isinstance(getattr(body, "blocks", None), nn.Sequential):
        stem = ["conv_stem"]
        stages = [(f"blocks.{i}", stage) for i, stage in enumerate(body.blocks)]
    elif all(isinstance(getattr(body, f"layer{i}", None), nn.Sequential) for i in (1, 2, 3, 4)) and hasattr(
        body, "conv1"
    ):
        stem = [n for n in ("conv1", "maxpool") if hasattr(body, n)]
        stages = [(f"layer{i}", getattr(body, f"layer{i}")) for i in (1, 2, 3, 4)]
    else:
        return None

    reduction = 1
    for stem_name in stem:
        for _, module in body.get_submodule(stem_name).named_modules():
            stride = _stride_of(module)
            if stride == _UNKNOWN_STRIDE:
                return None
            reduction *= stride or 1
    steps = []
    for stage_name, stage in stages:
        if not isinstance(stage, nn.Sequential):
            return None
        for block_index, block in enumerate(stage):
            block_name = f"{stage_name}.{block_index}"
            # A container's own ``stride`` is bookkeeping (timm's BasicBlock keeps one); only leaves stride.
            strided = [
                (n, m)
                for n, m in block.named_modules()
                if _stride_of(m) not in (None, 1) and (n or next(m.children(), None) is None)
            ]
            if not strided:
                continue
            strides = {_stride_of(m) for _, m in strided}
            if len(strides) != 1 or _UNKNOWN_STRIDE in strides or not all(_stride_removable(m) for _, m in strided):
                return None
            stride = strides.pop()
            steps.append(
                _DownsamplingStep(
                    block_name, tuple(f"{block_name}.{n}" if n else block_name for n, _ in strided), stride, reduction
                )
            )
            reduction *= stride
    return steps


def _stride_of(module: nn.Module) -> int | None:
    """The square 2-D stride of a module that has one, None if it has none, else ``_UNKNOWN_STRIDE``."""
    stride = getattr(module, "stride", None)
    if stride is None:
        return None
    if isinstance(stride, int):
        return stride
    if isinstance(stride, (tuple, list)) and len(stride) == 2 and all(isinstance(v, int) for v in stride):
        return stride[0] if stride[0] == stride[1] else _UNKNOWN_STRIDE
    return _UNKNOWN_STRIDE


def _stride_removable(module: nn.Module) -> bool:
    if isinstance(module, nn.Conv2d):
        if module.padding_mode != "zeros" or isinstance(module.padding, str):
            return False
        if _is_dynamic_same(module):
            return True
        native = timm.layers.get_padding(module.kernel_size, module.stride, module.dilation)
        return tuple(module.padding) == tuple(native)
    if isinstance(module, (nn.AvgPool2d, nn.MaxPool2d)):
        # A pure downsampling pool (kernel == stride, no padding) becomes the identity at stride 1.
        kernel = module.kernel_size if isinstance(module.kernel_size, int) else module.kernel_size[0]
        padding = module.padding if isinstance(module.padding, int) else max(module.padding)
        return kernel == _stride_of(module) and padding == 0
    return False


def _is_dynamic_same(conv: nn.Conv2d) -> bool:
    # timm's TF-"SAME" conv computes its (possibly asymmetric) padding from the input at every forward.
    return isinstance(conv, timm.layers.Conv2dSame)


def _steps_to_remove(
    name: str, steps: list[_DownsamplingStep], native_stride: int, output_stride: int, late: bool
) -> list[_DownsamplingStep]:
    factor = native_stride // output_stride
    if any(step.stride != 2 for step in steps):
        raise ModelConfigError(f"{name}: stride surgery expects stride-2 blocks, got {[s.stride for s in steps]}")
    count = int(math.log2(factor))
    if late:
        candidates = steps
    else:
        protected = min(_OFFICIAL_PROTECTED_REDUCTION, output_stride)
        candidates = [s for s in steps if s.in_reduction >= protected]
    if count > len(candidates):
        lowest = native_stride // 2 ** len(candidates)
        raise ModelConfigError(f"{name}: stride surgery can reach output_stride >= {lowest}, not {output_stride}")
    return candidates[len(candidates) - count :] if late else candidates[:count]


def _remove_stride(body: nn.Module, op_name: str) -> None:
    module = body.get_submodule(op_name)
    if isinstance(module, nn.Conv2d):
        module.stride = (1, 1)
        if not _is_dynamic_same(module):
            # Symmetric "same" padding for stride 1 (equal to the stride-2 one for odd kernels).
            module.padding = tuple(timm.layers.get_padding(module.kernel_size, 1, module.dilation))
        return
    parent_name, _, child_name = op_name.rpartition(".")
    setattr(body.get_submodule(parent_name) if parent_name else body, child_name, nn.Identity())


def _check_reduction(body: nn.Module, name: str, in_chans: int, native_stride: int, output_stride: int) -> None:
    """Run a tiny probe to make sure the surgery gave the stride we claim (no silent off-by-two)."""
    size = native_stride  # the smallest input whose features are exact (native_stride / output_stride px)
    was_training = body.training
    body.eval()
    try:
        with torch.no_grad():
            out = body(torch.zeros(1, in_chans, size, size))[-1]
    finally:
        body.train(was_training)
    if tuple(out.shape[-2:]) != (size // output_stride, size // output_stride):
        raise ModelConfigError(
            f"{name}: stride surgery gave features of {tuple(out.shape[-2:])} for a {size}x{size} input, "
            f"expected stride {output_stride}; use stride_mode='dilation'"
        )
