"""The shared-backbone ensemble (model=sldstar_shared): one backbone, one SLD* head per part, trained together."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from conftest import compose_config, train_tiny_ensemble

from sldstar.localization.settings import EvaluationSettings
from sldstar.models import ModelConfigError, SLDStarShared, build_detector, count_parameters

TINY = {"backbone": "tf_efficientnet_lite0", "stride_mode": "surgery_late", "output_activation": "sigmoid"}


def test_each_head_detects_its_own_block_of_channels():
    torch.manual_seed(0)
    net = build_detector("sldstar_shared", num_landmarks=12, num_heads=3, **TINY).eval()
    assert isinstance(net, SLDStarShared) and net.head_sizes == [4, 4, 4]
    x = torch.rand(2, 3, 64, 96)
    with torch.no_grad():
        before = net(x)
        assert before.shape == (2, 12, 8, 12)
        net.outputs[1].conv.bias += 1.0  # head 1 changed: only channels 4..7 move
        after = net(x)
    torch.testing.assert_close(after[:, :4], before[:, :4])
    torch.testing.assert_close(after[:, 8:], before[:, 8:])
    assert float((after[:, 4:8] - before[:, 4:8]).abs().min()) > 0


def test_one_backbone_for_all_heads_and_the_config_rebuilds_it():
    shared = build_detector("sldstar_shared", num_landmarks=60, num_heads=3, **TINY)
    single = build_detector("sldstar", num_landmarks=20, **TINY)
    # one backbone + 3 heads, against 3 networks of one backbone + 1 head each
    head = count_parameters(single) - count_parameters(single.backbone)
    assert count_parameters(shared) == count_parameters(single.backbone) + 3 * head
    rebuilt = build_detector(**shared.config)
    assert rebuilt.config == shared.config and rebuilt.head_sizes == shared.head_sizes
    assert shared.config["num_heads"] == 3 and shared.config["architecture"] == "sldstar_shared"


def test_heads_must_split_the_landmarks_evenly():
    with pytest.raises(ModelConfigError, match="num_landmarks=10 is not a multiple of num_heads=3"):
        build_detector("sldstar_shared", num_landmarks=10, num_heads=3, **TINY)


def test_the_model_group_gives_one_head_per_part():
    cfg = compose_config("train", ["model=sldstar_shared", "ensemble=20x4"])
    assert cfg.model.architecture == "sldstar_shared" and cfg.model.num_heads == 4
    assert compose_config("train", ["architecture=sldstar_shared", "ensemble=20x3"]).model.num_heads == 3


def test_cpu_reference_trains_all_its_landmarks_as_one_head_of_the_shared_backbone():
    """experiment=cpu_reference: 1000 x 1 as one head for 34 epochs (the scene's ordered set as large), validated every
    other epoch, the colour cast and the wider view jitter, detections refined across input scales, a 1 px Huber
    corner; the recipes before
    (one head of 300, two heads of 150) are overrides away, and `architecture=` still picks any network (sldstar:
    the two independent networks of the recipe before those; sld_public: the ablation's other row)."""
    ref = compose_config("train", ["experiment=cpu_reference"])
    assert (ref.model.architecture, ref.model.num_heads, ref.ensemble.name) == ("sldstar_shared", 1, "1000x1")
    assert ref.scene.num_landmarks == ref.ensemble.landmarks_per_member == 1000
    # the quickstart keeps the solver group's corner
    assert (ref.solver.refine_scale_px, compose_config("train", []).solver.refine_scale_px) == (1.0, 2.0)
    assert (ref.trainer.max_epochs, ref.optim.lr_step_epochs, ref.backbone.pretrained) == (34, 22, "imagenet")
    assert ref.trainer.check_val_every_n_epoch == 2
    # augmentation=colour_views (the cast and the wider view jitter), as the quickstart's
    assert (ref.data.colour_stops, ref.data.rotation_range, list(ref.data.focal_range)) == (1.0, 0.3, [0.75, 1.33])
    # its queries (and the quickstart's) are refined on the image stretched by 1.25 and 1.5, the evaluation records
    # it; the solver group leaves it off, as the paper
    assert list(ref.solver.refine_scales) == [1.25, 1.5]
    assert EvaluationSettings.from_train_config(ref).detection.refine_scales == (1.25, 1.5)
    assert list(compose_config("train", []).solver.refine_scales) == [1.25, 1.5]
    assert list(compose_config("train", ["experiment=indoor6_sldstar"]).solver.refine_scales) == []
    # and both take the candidates across input scales (the quickstart's); cpu_ensemble and the paper's recipe do not
    assert EvaluationSettings.from_train_config(ref).detection.candidate_scales == (0.75, 1.25, 1.5)
    assert list(compose_config("train", []).solver.candidate_scales) == [0.75, 1.25, 1.5]
    for other in ("experiment=indoor6_sldstar", "experiment=cpu_ensemble"):
        assert list(compose_config("train", [other]).solver.candidate_scales) == []
    one_head_300 = compose_config("train", ["experiment=cpu_reference", "ensemble=300x1"])
    assert (one_head_300.ensemble.landmarks_per_member, one_head_300.model.num_heads) == (300, 1)
    two_heads = compose_config("train", ["experiment=cpu_reference", "ensemble=150x2"])
    assert (two_heads.model.architecture, two_heads.model.num_heads) == ("sldstar_shared", 2)
    for architecture in ("sldstar", "sld_public"):
        cfg = compose_config("train", ["experiment=cpu_reference", f"architecture={architecture}", "ensemble=150x2"])
        assert cfg.model.architecture == architecture and "num_heads" not in cfg.model


def test_the_quickstart_trains_one_head_of_1000_for_20_epochs_with_the_cast_and_the_wider_jitter():
    """`python src/train.py`: all 1000 landmarks of the synthetic scene's ordered set as one head on the shared
    backbone, 20 epochs with the lr halved after 13, validated every other epoch, augmentation=colour_views; the
    quickstart before (two independent networks of 500, 8 epochs) is experiment=cpu_ensemble, and cpu_reference is
    the quickstart trained longer."""
    quick = compose_config("train", [])
    assert (quick.ensemble.name, quick.model.architecture, quick.model.num_heads) == ("1000x1", "sldstar_shared", 1)
    assert quick.scene.num_landmarks == quick.ensemble.landmarks_per_member == 1000
    jitter = (quick.data.colour_stops, quick.data.rotation_range, list(quick.data.focal_range))
    assert jitter == (1.0, 0.3, [0.75, 1.33])
    assert (quick.trainer.max_epochs, quick.optim.lr_step_epochs, quick.trainer.check_val_every_n_epoch) == (20, 13, 2)
    assert quick.backbone.pretrained == "imagenet"
    ref = compose_config("train", ["experiment=cpu_reference"])
    for key in ("model", "ensemble", "data", "backbone", "scene"):  # cpu_reference changes the schedule and solver only
        assert ref[key] == quick[key], key
    assert ref.optim.loss == quick.optim.loss == "focal"
    assert ref.solver.ransac_samplers == quick.solver.ransac_samplers == ["prosac", "uniform"]


def test_cpu_ensemble_trains_two_independent_networks_of_500_for_8_epochs():
    """experiment=cpu_ensemble: the paper's a x b ensemble (independent networks, not heads of one backbone) with
    the quickstart's CPU settings; the quickstart before it (150 x 2, the official jitter) is two overrides away."""
    ens = compose_config("train", ["experiment=cpu_ensemble"])
    assert (ens.ensemble.name, ens.model.architecture, "num_heads" in ens.model) == ("500x2", "sldstar", False)
    assert (ens.trainer.max_epochs, ens.optim.lr_step_epochs, ens.trainer.check_val_every_n_epoch) == (8, 40, 1)
    quick = compose_config("train", [])
    assert (ens.data, ens.backbone) == (quick.data, quick.backbone)
    # the solver too, but for the quickstart's second, uniform RANSAC and its candidates across input scales
    # (cpu_ensemble keeps the paper's one PROSAC and the detections alone)
    assert ens.solver.ransac_samplers == ["prosac"] and quick.solver.ransac_samplers == ["prosac", "uniform"]
    assert list(ens.solver.candidate_scales) == [] and list(quick.solver.candidate_scales) == [0.75, 1.25, 1.5]
    own = {"ransac_samplers": None, "candidate_scales": None}
    assert {**ens.solver, **own} == {**quick.solver, **own}
    before = compose_config("train", ["experiment=cpu_ensemble", "ensemble=150x2", "augmentation=official"])
    assert (before.ensemble.landmarks_per_member, before.data.colour_stops, before.data.rotation_range) == (150, 0, 0.1)
    # the tiny test scene keeps its own ordered set
    assert compose_config("train", ["scene=synthetic_tiny"]).scene.num_landmarks == 80


@pytest.fixture(scope="module")
def shared_trained(tiny_prepared, tiny_overrides, tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("shared-run")
    cfg, recall, ens = train_tiny_ensemble(tiny_overrides, tmp_path_factory.mktemp("shared-models"), run_dir,
                                           "model=sldstar_shared", "ensemble=20x2", "solver.detection_threshold=0.0")
    return cfg, recall, run_dir, ens


@pytest.mark.slow  # trains a shared ensemble
def test_a_shared_ensemble_is_one_network_over_all_parts(shared_trained):
    from sldstar.landmarks.partition import partition_landmarks
    from sldstar.localization.ensemble import Ensemble

    cfg, recall, run_dir, ens = shared_trained
    assert ens.name.startswith("sldstar_shared-20x2-default-mesh")
    manifest = json.loads((ens / "ensemble.json").read_text())
    assert len(manifest["members"]) == 1
    ids = np.asarray(manifest["members"][0]["landmark_ids"])
    landmarks = np.zeros((40, 3))  # the default partition depends only on the order: blocks 0..19, 20..39
    np.testing.assert_array_equal(ids, np.concatenate(partition_landmarks(landmarks, 2, "default")))
    ensemble = Ensemble.from_dir(ens)
    (net,) = [m.net for m in ensemble.members]
    assert isinstance(net, SLDStarShared) and net.head_sizes == [20, 20]
    np.testing.assert_array_equal(ensemble.landmark_ids, ids)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["num_landmarks"] == 40 and metrics["recall_5cm_5deg"] == recall


def test_one_training_step_trains_every_head(tiny_prepared, tiny_overrides, tmp_path):
    """Trained together: a batch's loss reaches every head (each part's maps are in every patch's targets)."""
    from sldstar.data.datamodule import LandmarkDataModule
    from sldstar.models.lightning_module import LandmarkDetectorModule
    from sldstar.pipelines.train import member_parts, model_kwargs

    cfg = compose_config("train", [*tiny_overrides, "model=sldstar_shared", "ensemble=20x2", "loss=focal",
                                   "data.patch_size=32", "data.batch_size=2", "data.num_workers=0",
                                   "scene.image_downsample=1", f"paths.cache_dir={tmp_path}"])
    (ids,) = member_parts(cfg, [np.arange(20), np.arange(20, 40)])
    landmarks = tiny_prepared.landmarks
    dm = LandmarkDataModule(str(tiny_prepared.scene.root), tiny_prepared.scene.name, ids, landmarks,
                            tiny_prepared.visibility(cfg.visibility.source), image_downsample=1, patch_size=32,
                            batch_size=2, num_workers=0, cache_dir=tmp_path)
    dm.setup("fit")
    module = LandmarkDetectorModule(model=model_kwargs(cfg), landmark_ids=ids, landmarks_xyz=landmarks[ids],
                                    image_size=dm.image_size, optim={"loss": "focal"})
    batch = dm.on_after_batch_transfer(next(iter(dm.train_dataloader())), 0)
    loss = module.training_step(batch, 0)
    loss.backward()
    for k, (head, output) in enumerate(zip(module.net.heads, module.net.outputs, strict=True)):
        grads = [p.grad for p in (*head.parameters(), *output.parameters())]
        assert all(g is not None and float(g.abs().sum()) > 0 for g in grads), f"head {k} got no gradient"


@pytest.mark.slow  # exports a network to ONNX
def test_a_shared_network_exports_like_a_member(shared_trained):
    pytest.importorskip("onnxruntime", reason="the exported runtimes need the deploy extra")
    pytest.importorskip("onnxscript", reason="torch.onnx.export needs onnxscript (deploy extra)")
    from sldstar.localization.ensemble import Ensemble

    ens = shared_trained[3]
    torch_ens, exported = Ensemble.from_dir(ens), Ensemble.from_dir(ens, runtime="onnxruntime")
    w, h = torch_ens.image_size
    x = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        ref = torch_ens.heatmaps(x)[0]
    assert float((ref - exported.heatmaps(x)[0]).abs().max()) < 1e-4
