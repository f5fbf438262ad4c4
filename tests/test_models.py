"""Tests of sldstar.models: strides and shapes, parameter counts (docs/official_code.md §6), stride surgery against
the official layer grouping (``models/blocks.py``), pretrained-weight handling without network, config round trips."""

from __future__ import annotations

import copy
import json
import math
import time

import pytest
import timm
import torch
import torch.nn.functional as F
from conftest import official_efficientnet_sld
from torch import nn

from sldstar.models import (
    DilatedHead,
    HeatmapOutput,
    InputNormalization,
    ModelConfigError,
    PretrainedWeightsUnavailableError,
    SLDStar,
    UnknownBackboneError,
    UpsamplingHead,
    build_backbone,
    build_detector,
    convert_official_state_dict,
    count_parameters,
)
from sldstar.models import backbones as backbones_module


@pytest.fixture(scope="module", autouse=True)
def single_thread():
    """One intra-op thread: on a shared 2-core machine, OpenMP barriers of many tiny ops wait for descheduled
    threads and made this file 2-5x slower than single-threaded."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture(scope="module")
def detector():
    """Memoized ``build_detector`` (eval mode): model builds dominate this file's run time."""
    cache = {}

    def make(architecture: str, **kwargs):
        key = (architecture, tuple(sorted(kwargs.items())))
        if key not in cache:
            torch.manual_seed(0)
            cache[key] = build_detector(architecture, **kwargs).eval()
        return cache[key]

    return make


@pytest.fixture(scope="module")
def sldstar125(detector):
    return detector("sldstar", num_landmarks=125)


def _ceil_div(n: int, d: int) -> int:
    return -(-n // d)


# ----------------------------------------------------------------------------------------------------------------
# parameter counts (docs/official_code.md §6)


def test_sldstar_parameter_counts_match_the_official_network(sldstar125):
    assert count_parameters(sldstar125.backbone) == 2_958_848
    assert count_parameters(sldstar125.head) == 922_560
    assert count_parameters(sldstar125) == 3_921_533
    assert count_parameters(SLDStar(num_landmarks=100)) == 3_913_508
    assert count_parameters(SLDStar(num_landmarks=1000)) == 4_202_408


def test_count_parameters_trainable_only():
    head = HeatmapOutput(4, 3)
    head.conv.bias.requires_grad_(False)
    assert count_parameters(head) == 4 * 3 + 3
    assert count_parameters(head, trainable_only=True) == 4 * 3


# ----------------------------------------------------------------------------------------------------------------
# output shapes and strides


@pytest.mark.parametrize(
    "architecture, kwargs, stride, steps",
    [
        ("sldstar", {}, 8, ("blocks.2.0", "blocks.3.0")),
        ("sldstar", {"stride_mode": "surgery_late"}, 8, ("blocks.3.0", "blocks.5.0")),
        ("sldstar", {"stride_mode": "dilation"}, 8, ()),
        ("sldstar", {"backbone": "efficientnet_lite0"}, 8, ("blocks.2.0", "blocks.3.0")),
        ("sldstar", {"output_stride": 4}, 4, ("blocks.2.0", "blocks.3.0", "blocks.5.0")),
        ("sld", {}, 2, ("layer2.0", "layer3.0", "layer4.0")),
        ("sld", {"backbone": "tf_efficientnet_lite0"}, 2, ("blocks.2.0", "blocks.3.0", "blocks.5.0")),
        ("sld", {"upsample": False}, 4, ("layer2.0", "layer3.0", "layer4.0")),
    ],
)
def test_heatmap_shapes_and_strides(detector, architecture, kwargs, stride, steps):
    """Heatmaps have ceil(H / s) x ceil(W / s) pixels for even and odd inputs (SLD: 2 * ceil(H / 4))."""
    model = detector(architecture, num_landmarks=125, **kwargs)
    assert model.output_stride == stride
    assert model.backbone.surgery_steps == steps
    for height, width in [(64, 64), (65, 47)]:
        with torch.no_grad():
            heatmaps = model(torch.rand(1, 3, height, width))
        if architecture == "sld" and model.upsampling is not None:
            expected = (2 * _ceil_div(height, 4), 2 * _ceil_div(width, 4))
        else:
            expected = (_ceil_div(height, stride), _ceil_div(width, stride))
        assert tuple(heatmaps.shape) == (1, 125, *expected)


@pytest.mark.slow
def test_sldstar_indoor6_resolution(sldstar125):
    """A 640 x 352 Indoor-6 image gives the official 80 x 44 grid (``inference.py``)."""
    with torch.no_grad():
        heatmaps = sldstar125(torch.rand(1, 3, 352, 640))
    assert tuple(heatmaps.shape) == (1, 125, 44, 80)


def test_sld_resnet18_features_and_multiscale(detector):
    model = detector("sld", num_landmarks=125)
    assert model.backbone.out_channels == 512 and isinstance(model.adapter, nn.Identity)
    assert (model.feature_stride, model.output_stride) == (4, 2)
    with torch.no_grad():
        out = model.forward_multiscale(torch.rand(1, 3, 64, 96))
        final = model(torch.rand(1, 3, 64, 96))
    assert sorted(out) == [2, 4]
    assert tuple(out[4].shape) == (1, 125, 16, 24) and tuple(out[2].shape) == (1, 125, 32, 48)
    assert tuple(final.shape) == (1, 125, 32, 48)


def test_sld_efficientnet_has_512_channel_adapter(detector):
    model = detector("sld", num_landmarks=125, backbone="tf_efficientnet_lite0")
    conv = model.adapter[0]
    assert (conv.in_channels, conv.out_channels, conv.kernel_size) == (320, 512, (1, 1))
    assert model.head.out_channels == 512


@pytest.mark.parametrize("name", ["tf_efficientnet_lite0", "resnet18"])
def test_surgery_and_dilation_give_the_same_size(name):
    surgery = build_backbone(name, output_stride=8, stride_mode="surgery").eval()
    dilated = build_backbone(name, output_stride=8, stride_mode="dilation").eval()
    assert surgery.output_stride == dilated.output_stride == 8
    assert dilated.stride_mode == "dilation" and surgery.stride_mode == "surgery"
    x = torch.rand(1, 3, 67, 41)
    with torch.no_grad():
        assert surgery(x).shape == dilated(x).shape == (1, surgery.out_channels, 9, 6)


def test_surgery_stride1_same_conv_pads_symmetrically(sldstar125):
    """A TF-"SAME" depthwise conv whose stride surgery set to 1 pads k // 2 on every side, odd or even input."""
    backbone = sldstar125.backbone
    conv = backbone.body.get_submodule("blocks.2.0.conv_dw")  # 5x5, native stride 2
    assert isinstance(conv, timm.layers.Conv2dSame) and conv.stride == (1, 1)
    for size in [(20, 20), (21, 19)]:
        x = torch.rand(1, conv.in_channels, *size)
        expected = F.conv2d(x, conv.weight, None, 1, 2, 1, conv.groups)
        torch.testing.assert_close(conv(x), expected)
    # Blocks that keep their stride still use the asymmetric TF padding (extra row/column at bottom/right).
    kept = backbone.body.get_submodule("blocks.5.0.conv_dw")
    assert kept.stride == (2, 2)
    x = torch.rand(1, kept.in_channels, 20, 20)
    expected = F.conv2d(F.pad(x, (1, 2, 1, 2)), kept.weight, None, 2, 0, 1, kept.groups)
    torch.testing.assert_close(kept(x), expected)


def test_resnet_surgery_sets_main_and_shortcut_strides(detector):
    backbone = detector("sld", num_landmarks=125).backbone
    for layer in ("layer2", "layer3", "layer4"):
        block = backbone.body.get_submodule(f"{layer}.0")
        assert block.conv1.stride == (1, 1) and block.downsample[0].stride == (1, 1)
    assert backbone.body.get_submodule("maxpool").stride == 2  # the stem is never touched


def _official_surgery_receptive_field() -> int:
    """Receptive field (input px) of tf_efficientnet_lite0 after the official ds = 8 surgery, from the block
    layer table of ``_make_efficientnet_backbone``: 1 + sum (k - 1) * jump over the 3x3/5x5 convs, jump = product
    of strides before."""
    kernels_strides = (
        [(3, 2), (3, 1)]  # conv_stem, blocks[0] DS
        + [(3, 2), (3, 1)]  # blocks[1]
        + [(5, 1), (5, 1)]  # blocks[2], stride removed
        + [(3, 1)] * 3  # blocks[3], stride removed
        + [(5, 1)] * 3  # blocks[4]
        + [(5, 2)]
        + [(5, 1)] * 3  # blocks[5], keeps its stride
        + [(3, 1)]  # blocks[6]
    )
    field, jump = 1, 1
    for kernel, stride in kernels_strides:
        field += (kernel - 1) * jump
        jump *= stride
    return field


@pytest.mark.slow
def test_official_surgery_receptive_field():
    """A feature pixel depends on exactly the input window the official ds = 8 network sees (251 px)."""
    torch.manual_seed(0)
    backbone = build_backbone("tf_efficientnet_lite0", output_stride=8).eval()
    image = torch.rand(1, 3, 288, 288, requires_grad=True)
    features = backbone(image)
    features[0, :, 18, 18].sum().backward()
    rows = torch.nonzero(image.grad.abs().sum(dim=(0, 1, 3)))
    cols = torch.nonzero(image.grad.abs().sum(dim=(0, 1, 2)))
    expected = _official_surgery_receptive_field()
    assert expected == 251
    assert int(rows.max() - rows.min()) + 1 == expected
    assert int(cols.max() - cols.min()) + 1 == expected


def test_official_checkpoint_loads_and_matches_the_official_network():
    torch.manual_seed(0)
    official = official_efficientnet_sld(num_landmarks=6)
    state = official.state_dict()
    assert "aspp.0.aspp_d3.1.running_var" in state and "pretrained.layer1.4.1.conv_pwl.weight" in state
    model = SLDStar(num_landmarks=6).eval()
    model.load_state_dict(convert_official_state_dict(state), strict=True)
    images = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        torch.testing.assert_close(model(images), official(images), rtol=1e-4, atol=1e-5)
    prefixed = {f"module.{k}": v for k, v in state.items()}
    assert convert_official_state_dict(prefixed).keys() == convert_official_state_dict(state).keys()
    with pytest.raises(ModelConfigError, match="heatmap_outputs_res2"):
        convert_official_state_dict({**state, "heatmap_outputs_res2.weight": torch.zeros(1)})


# ----------------------------------------------------------------------------------------------------------------
# heads


def test_dilated_head_matches_manual_branches():
    torch.manual_seed(0)
    head = DilatedHead(in_ch=6, branch_ch=2, dilations=(1, 3)).eval()
    with torch.no_grad():
        for module in head.modules():
            if isinstance(module, nn.BatchNorm2d):
                module.running_mean.uniform_(-1, 1)
                module.running_var.uniform_(0.5, 2)
    x = torch.randn(1, 6, 9, 11)
    expected = []
    for (conv, bn, _), d in zip(head.branches, (1, 3), strict=True):
        y = F.conv2d(x, conv.weight, conv.bias, padding=d, dilation=d)
        y = (y - bn.running_mean[:, None, None]) / torch.sqrt(bn.running_var[:, None, None] + 1e-5)
        expected.append(torch.relu(y * bn.weight[:, None, None] + bn.bias[:, None, None]))
    with torch.no_grad():
        torch.testing.assert_close(head(x), torch.cat(expected, dim=1))
    assert head.out_channels == 4 and head.branches[0][1].eps == 1e-5
    assert count_parameters(DilatedHead()) == 4 * (320 * 80 * 9 + 80 + 2 * 80)


def test_upsampling_head_doubles_resolution():
    head = UpsamplingHead(feature_ch=8, num_landmarks=3, hidden_ch=5)
    out = head(torch.rand(2, 8, 7, 10), torch.rand(2, 3, 7, 10))
    assert tuple(out.shape) == (2, 3, 14, 20)
    assert count_parameters(head) == (8 + 3) * 5 * 16 + 2 * 5 + 5 * 3


def test_heads_reject_bad_sizes():
    with pytest.raises(ModelConfigError, match="dilation"):
        DilatedHead(8, 2, dilations=(1, 0))
    with pytest.raises(ModelConfigError, match="dilations"):
        DilatedHead(8, 2, dilations=())
    with pytest.raises(ModelConfigError, match="num_landmarks"):
        HeatmapOutput(8, 0)


# ----------------------------------------------------------------------------------------------------------------
# inputs, determinism, memory format


def test_eval_forward_is_deterministic_and_channels_last_friendly(sldstar125):
    images = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        first = sldstar125(images)
        second = sldstar125(images)
        assert torch.equal(first, second)
        cl_model = copy.deepcopy(sldstar125).to(memory_format=torch.channels_last)
        channels_last = cl_model(images.contiguous(memory_format=torch.channels_last))
    torch.testing.assert_close(channels_last, first, rtol=1e-4, atol=1e-4)


def test_input_normalization_modes(sldstar125):
    images = torch.rand(1, 3, 32, 32)
    imagenet = copy.deepcopy(sldstar125)
    imagenet.normalize = InputNormalization("imagenet")
    assert set(imagenet.state_dict()) == set(sldstar125.state_dict())  # the constants are not in the state_dict
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    with torch.no_grad():
        torch.testing.assert_close(imagenet(images), sldstar125((images - mean) / std))
    backbone_norm = InputNormalization("backbone", sldstar125.backbone.pretrained_cfg)
    assert backbone_norm.mean.flatten().tolist() == [0.5, 0.5, 0.5]  # tf_* weights expect [-1, 1]
    with pytest.raises(ModelConfigError, match="normalize_input"):
        InputNormalization("zscore")


def test_bad_images_raise(sldstar125):
    with pytest.raises(ModelConfigError, match=r"\(B, 3, H, W\)"):
        sldstar125(torch.rand(1, 1, 32, 32))
    with pytest.raises(ModelConfigError, match="float"):
        sldstar125(torch.zeros(1, 3, 32, 32, dtype=torch.uint8))


# ----------------------------------------------------------------------------------------------------------------
# configuration


def test_build_detector_round_trip_from_plain_hparams():
    torch.manual_seed(0)
    model = build_detector(
        "sld", num_landmarks=4, backbone="tf_efficientnet_lite0", feature_channels=32, branch_channels=16,
        dilations=[1, 2], upsample_channels=16,
    )  # fmt: skip
    hparams = json.loads(json.dumps(model.config))  # plain values only
    assert hparams["architecture"] == "sld" and hparams["dilations"] == [1, 2]
    rebuilt = build_detector(**hparams)
    rebuilt.load_state_dict(model.state_dict(), strict=True)
    assert rebuilt.config == model.config
    images = torch.rand(1, 3, 48, 64)
    with torch.no_grad():
        torch.testing.assert_close(rebuilt.eval()(images), model.eval()(images))


def test_build_detector_rejects_bad_arguments():
    with pytest.raises(ModelConfigError, match="sldstar"):
        build_detector("unet", num_landmarks=3)
    with pytest.raises(ModelConfigError, match="branch_chanels"):
        build_detector("sldstar", num_landmarks=3, branch_chanels=80)
    with pytest.raises(ModelConfigError, match="num_landmarks"):
        build_detector("sld")


def test_backbone_argument_errors():
    with pytest.raises(UnknownBackboneError, match="resnet18"):
        build_backbone("resnt18")
    with pytest.raises(ModelConfigError, match="stride_mode"):
        build_backbone(stride_mode="dilated")
    with pytest.raises(ModelConfigError, match="power of two"):
        build_backbone(output_stride=6)
    with pytest.raises(ModelConfigError, match="native stride"):
        build_backbone(output_stride=64)
    with pytest.raises(ModelConfigError, match=">= 4"):
        build_backbone("resnet18", output_stride=2)  # the ResNet stem alone reaches 1/4
    with pytest.raises(ModelConfigError, match="surgery"):
        build_backbone("resnet18", output_stride=4, stride_mode="dilation")  # timm: 8, 16 or 32 only


def test_unsupported_family_falls_back_to_dilation():
    with pytest.warns(UserWarning, match="falling back"):
        backbone = build_backbone("convnext_atto", output_stride=8)
    assert backbone.stride_mode == "dilation" and backbone.output_stride == 8
    with torch.no_grad():
        assert backbone.eval()(torch.rand(1, 3, 64, 64)).shape[-2:] == (8, 8)


def test_surgery_refuses_strides_it_cannot_read():
    """A non-square stride is not a halving step: surgery declines instead of guessing."""
    body = nn.Module()
    body.conv_stem = nn.Conv2d(3, 4, 3, stride=2, padding=1)
    body.blocks = nn.Sequential(nn.Sequential(nn.Conv2d(4, 4, 3, stride=(2, 1), padding=1)))
    assert backbones_module._downsampling_steps(body) is None
    body.blocks = nn.Sequential(nn.Sequential(nn.Conv2d(4, 4, 3, stride=2, padding=1)))
    (step,) = backbones_module._downsampling_steps(body)
    assert (step.name, step.ops, step.stride, step.in_reduction) == ("blocks.0.0", ("blocks.0.0",), 2, 2)


# ----------------------------------------------------------------------------------------------------------------
# pretrained weights without network


@pytest.fixture
def empty_weight_caches(tmp_path, monkeypatch):
    """Empty HF and torch hub caches, no proxy, so nothing local can satisfy a pretrained request."""
    from huggingface_hub import constants

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hf"))
    old_hub_dir = torch.hub.get_dir()
    torch.hub.set_dir(str(tmp_path / "torch_hub"))
    for key in ("HTTPS_PROXY", "https_proxy", "ALL_PROXY", "all_proxy"):
        monkeypatch.delenv(key, raising=False)
    yield tmp_path
    torch.hub.set_dir(old_hub_dir)


def test_pretrained_offline_raises_fast(empty_weight_caches, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    start = time.perf_counter()
    with pytest.raises(PretrainedWeightsUnavailableError, match="tf_efficientnet_lite0") as info:
        SLDStar(num_landmarks=3, pretrained=True)
    assert time.perf_counter() - start < 2.0
    assert "pretrained_file" in str(info.value) and "HF_HUB_OFFLINE" in str(info.value)


def test_pretrained_unreachable_host_raises_fast(empty_weight_caches, monkeypatch):
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    probed = []
    monkeypatch.setattr(backbones_module, "_host_reachable", lambda host, port, timeout: probed.append(host))
    with pytest.raises(PretrainedWeightsUnavailableError, match="not reachable"):
        build_backbone("resnet18", pretrained=True, output_stride=4)
    assert probed == ["huggingface.co"]


def test_pretrained_from_file_and_from_hf_cache(empty_weight_caches, monkeypatch):
    """A full timm state_dict (with classifier) loads from pretrained_file and from the HF cache layout."""
    torch.manual_seed(1)
    reference = timm.create_model("tf_efficientnet_lite0")
    with torch.no_grad():
        reference.bn1.running_var.uniform_(0.5, 1.5)
    weights = empty_weight_caches / "lite0.pth"
    torch.save(reference.state_dict(), weights)
    from_file = build_backbone(pretrained_file=weights)
    assert torch.equal(from_file.body.blocks[5][0].conv_dw.weight, reference.blocks[5][0].conv_dw.weight)
    assert torch.equal(from_file.body.bn1.running_var, reference.bn1.running_var)
    with pytest.raises(PretrainedWeightsUnavailableError, match="not found"):
        build_backbone(pretrained_file=empty_weight_caches / "missing.pth")

    # The Hugging Face cache layout: models--<org>--<name>/refs/main -> snapshots/<commit>/<file>.
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")  # a cached file must not need the network
    repo = empty_weight_caches / "hf" / "models--timm--tf_efficientnet_lite0.in1k"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text("0" * 40)
    (repo / "snapshots" / ("0" * 40)).mkdir(parents=True)
    torch.save(reference.state_dict(), repo / "snapshots" / ("0" * 40) / "pytorch_model.bin")
    from_cache = build_backbone(pretrained=True)
    assert torch.equal(from_cache.body.conv_stem.weight, reference.conv_stem.weight)


def test_pretrained_flag_is_kept_in_config():
    model = SLDStar(num_landmarks=2, pretrained=False)
    assert model.config["pretrained"] == "none" and model.config["stride_mode"] == "surgery"
    assert math.isclose(count_parameters(model) * 4 / 2**20, (2_958_848 + 922_560 + 321 * 2) * 4 / 2**20)


@pytest.mark.parametrize(("architecture", "kwargs", "stride"), [
    ("sldstar", {}, 8), ("sldstar", {"output_stride": 4}, 4), ("sld_public", {}, 4), ("sld", {}, 2),
    ("sld", {"upsample": False}, 4)])
def test_heatmap_stride_without_building_matches_the_network(architecture, kwargs, stride):
    from sldstar.models.detectors import heatmap_stride

    net = build_detector(architecture, num_landmarks=2, **kwargs)
    assert heatmap_stride(architecture, num_landmarks=2, **kwargs) == net.output_stride == stride
    with torch.no_grad():
        assert net(torch.rand(1, 3, 64, 64)).shape[-1] == 64 // stride


def test_public_sld_is_sldstar_at_4x_stride():
    """architecture=sld_public (branch main's EfficientNetSLD) is SLD*'s network with every stage after layer1 at
    1/4: the same parameters, so SLD*'s weights load strictly, and the same maps on a 1/4 grid."""
    from sldstar.models import SLDPublic

    torch.manual_seed(0)
    public = build_detector("sld_public", num_landmarks=5).eval()
    assert isinstance(public, SLDPublic) and public.config["architecture"] == "sld_public"
    reference = SLDStar(num_landmarks=5, output_stride=4).eval()
    reference.load_state_dict(public.state_dict(), strict=True)
    images = torch.rand(1, 3, 96, 160)
    with torch.no_grad():
        out = public(images)
        torch.testing.assert_close(out, reference(images))
    assert out.shape == (1, 5, 24, 40) and count_parameters(public) == count_parameters(SLDStar(num_landmarks=5))
    rebuilt = build_detector(**public.config)
    assert isinstance(rebuilt, SLDPublic) and rebuilt.output_stride == 4
