"""The packaged ImageNet EfficientNet-Lite0 (backbone.pretrained=imagenet): the key table, the logits against the
reference package's own model, and that the stride surgeries keep every pretrained weight."""

from __future__ import annotations

import pytest
import timm
import torch

from sldstar.models import ModelConfigError, SLDStar, build_backbone
from sldstar.models import pretrained as pretrained_module
from sldstar.models.pretrained import (
    PACKAGED_WEIGHTS,
    efficientnet_lite_key_table,
    load_packaged_weights,
    map_state_dict,
    packaged_weights,
)

LITE0 = PACKAGED_WEIGHTS["tf_efficientnet_lite0"]


@pytest.fixture(scope="module")
def package_state():
    return torch.load(LITE0.path(), map_location="cpu", weights_only=True)


@pytest.fixture(scope="module")
def imagenet_classifier():
    model = timm.create_model("tf_efficientnet_lite0", pretrained=False)
    load_packaged_weights(model, "tf_efficientnet_lite0")
    return model.eval()


def test_key_table_covers_every_tensor_of_the_file_and_of_timm(package_state):
    table = efficientnet_lite_key_table()
    timm_keys = set(timm.create_model("tf_efficientnet_lite0").state_dict())
    assert len(package_state) == len(table) == len(timm_keys) == 296
    assert set(table) == set(package_state) and set(table.values()) == timm_keys
    assert table["_blocks.15._project_conv.weight"] == "blocks.6.0.conv_pwl.weight"  # the last block
    assert table["_blocks.0._project_conv.weight"] == "blocks.0.0.conv_pw.weight"  # separable, not residual


def test_mapped_logits_equal_the_reference_package(imagenet_classifier):
    """timm's model with the mapped weights computes exactly what efficientnet-lite-pytorch computes with them."""
    reference_package = pytest.importorskip("efficientnet_lite_pytorch")
    reference = reference_package.EfficientNet.from_pretrained("efficientnet-lite0", weights_path=str(LITE0.path()))
    reference.eval()
    images = torch.rand(2, 3, 224, 224, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        expected = reference(images)
        ours = imagenet_classifier(images)
    assert ours.shape == (2, 1000)
    assert torch.allclose(ours, expected, atol=1e-4, rtol=1e-4), (ours - expected).abs().max()
    assert (ours.argmax(1) == expected.argmax(1)).all()


@pytest.mark.parametrize("drop", ["_blocks.7._bn1.running_var", "_fc.bias", "_conv_stem.weight"])
def test_a_dropped_tensor_fails_the_mapping(package_state, monkeypatch, drop):
    shapes = {k: v.shape for k, v in timm.create_model("tf_efficientnet_lite0").state_dict().items()}
    table = efficientnet_lite_key_table()
    del table[drop]
    with pytest.raises(ModelConfigError, match="without an entry"):
        map_state_dict(package_state, table, shapes, "lite0.pth")
    # ... and so does a file that lacks the tensor, or a tensor of the wrong shape
    partial = {k: v for k, v in package_state.items() if k != drop}
    with pytest.raises(ModelConfigError, match="not in the file"):
        map_state_dict(partial, efficientnet_lite_key_table(), shapes, "lite0.pth")
    wrong = {**package_state, drop: torch.zeros(7)}
    with pytest.raises(ModelConfigError, match="shape"):
        map_state_dict(wrong, efficientnet_lite_key_table(), shapes, "lite0.pth")
    # the loader itself goes through the table: dropping an entry there breaks backbone.pretrained=imagenet
    monkeypatch.setattr(pretrained_module, "efficientnet_lite_key_table", lambda depths: table)
    with pytest.raises(ModelConfigError, match=drop.replace(".", r"\.")):
        build_backbone("tf_efficientnet_lite0", pretrained="imagenet")


@pytest.mark.parametrize("stride_mode", ["surgery", "surgery_late", "dilation"])
def test_stride_modes_keep_every_pretrained_weight(imagenet_classifier, stride_mode):
    backbone = build_backbone("tf_efficientnet_lite0", pretrained="imagenet", output_stride=8, stride_mode=stride_mode)
    reference = imagenet_classifier.state_dict()
    state = backbone.body.state_dict()
    assert len(state) == 288  # everything but conv_head, bn2 and the classifier
    for key, value in state.items():
        assert torch.equal(value, reference[key]), key
    assert backbone.pretrained_cfg["mean"] == LITE0.mean and backbone.pretrained_cfg["std"] == LITE0.std


def test_packaged_normalisation_equals_timms_so_a_restored_checkpoint_normalises_alike():
    """A checkpoint is rebuilt with pretrained='none' and normalize_input='backbone' reads timm's cfg then."""
    for name, weights in PACKAGED_WEIGHTS.items():
        cfg = timm.models.get_pretrained_cfg(name)
        assert tuple(cfg.mean) == weights.mean and tuple(cfg.std) == weights.std


def test_imagenet_for_other_backbones_names_the_packaged_ones():
    with pytest.raises(ModelConfigError, match="tf_efficientnet_lite0") as info:
        build_backbone("resnet18", pretrained="imagenet", output_stride=8)
    assert "resnet18" in str(info.value) and "hub" in str(info.value)
    with pytest.raises(ModelConfigError, match="pretrained must be one of"):
        build_backbone("tf_efficientnet_lite0", pretrained="imagnet")
    assert packaged_weights("tf_efficientnet_lite0.in1k") is LITE0


def test_detector_records_where_its_weights_came_from():
    model = SLDStar(num_landmarks=3, pretrained="imagenet", normalize_input="backbone")
    assert model.config["pretrained"] == "imagenet"
    assert torch.equal(model.normalize.mean.flatten(), torch.tensor(LITE0.mean))


def test_a_checkpoint_remembers_its_imagenet_start_and_restores_without_the_weights(tmp_path, monkeypatch):
    import lightning
    import numpy as np

    from sldstar.models.lightning_module import LandmarkDetectorModule

    model = {"architecture": "sldstar", "backbone": "tf_efficientnet_lite0", "pretrained": "imagenet",
             "branch_channels": 8, "normalize_input": "backbone"}
    module = LandmarkDetectorModule(model=model, landmark_ids=[0, 1], landmarks_xyz=np.zeros((2, 3)),
                                    image_size=(64, 64))
    path = tmp_path / "member.ckpt"
    torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                "pytorch-lightning_version": lightning.__version__}, path)
    # restoring must not read the packaged weights again (they are only an initialisation)
    monkeypatch.setattr(pretrained_module.PackagedWeights, "path", lambda self: pytest.fail("weights read"))
    restored = LandmarkDetectorModule.load_from_checkpoint(path, map_location="cpu")
    assert restored.hparams.model["pretrained"] == "none"
    assert restored.hparams.model["initialized_from_pretrained"] == "imagenet"
    for key, value in module.state_dict().items():
        assert torch.equal(value, restored.state_dict()[key]), key
