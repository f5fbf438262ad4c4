"""Every fault of issue #19 and of the probes before it, one case each: the message names the file or config key,
an edited input re-runs exactly the stages that read it, a damaged artifact is rebuilt or recovered.

Scenes are copies of the tiny synthetic scene (``tiny_prepared``); trainings are two steps of the tiny trainer.
See docs/reliability.md for what is fingerprinted, verified and locked.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import pickle
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import CONF, compose_config

from sldstar.io_utils import ArtifactError
from sldstar.models.lightning_module import LandmarkDetectorModule
from sldstar.scene.indoor6 import SceneFormatError

SFM_STAGES = {"landmarks", "mesh", "visibility:mesh", "visibility:sfm_depth", "label_quality"}  # read the SfM model
STAGES = SFM_STAGES | {"view_coverage"}
DOWNSTREAM_OF_CAMERAS = {"mesh", "visibility:mesh", "visibility:sfm_depth", "label_quality", "view_coverage"}


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


def _copy_scene(prepared, root: Path) -> Path:
    """A copy of the prepared tiny scene (scene folder, SfM model, ground truth) under ``root``."""
    src, name = prepared.scene.root, prepared.scene.name
    for rel in (name, f"indoor6-colmap/{name}-tr", f"ground_truth/{name}"):
        shutil.copytree(src / rel, root / rel)
    return root


def _prepare(root: Path, caplog, *overrides, pictures=False, scene="synthetic_tiny"):
    """prepare on the scene under ``root``; returns (PreparedScene, names of the stages that ran)."""
    from sldstar.pipelines.prepare import prepare_from_config

    caplog.clear()
    caplog.set_level("INFO", logger="sldstar")
    cfg = compose_config("prepare", [f"paths.data_dir={root}", f"scene={scene}",
                                     f"prepare.pictures={str(pictures).lower()}", *overrides])
    prepared = prepare_from_config(cfg)
    ran = {r.getMessage().split("]")[0][1:] for r in caplog.records if "] running ->" in r.getMessage()}
    return prepared, ran


def _warnings(caplog) -> str:
    return "\n".join(r.getMessage() for r in caplog.records if r.levelno >= logging.WARNING)


def _scene_of(root: Path):
    from sldstar.scene.indoor6 import Indoor6Scene

    return Indoor6Scene(root, "synthetic_tiny")


# ----------------------------------------------------------------------------------------------
# 1. Edited inputs re-run exactly the stages that read them
# ----------------------------------------------------------------------------------------------


def _rotate_pose(scene):
    from scipy.spatial.transform import Rotation

    from sldstar.scene.indoor6 import read_pose, write_pose

    name = scene.image_names[int(scene.split_indices("train")[0])]
    path = scene.images_dir / name.replace("color.jpg", "pose.txt")
    R, t = read_pose(path)
    write_pose(path, Rotation.from_euler("z", 90, degrees=True).as_matrix() @ R, t)


def _change_focal(scene):
    from dataclasses import replace

    from sldstar.scene.indoor6 import read_intrinsics, write_intrinsics

    path = scene.images_dir / scene.image_names[0].replace("color.jpg", "intrinsics.txt")
    intr = read_intrinsics(path)
    write_intrinsics(path, replace(intr, f=intr.f * 1.1))


def _edit_depth(scene):
    from sldstar.scene.indoor6 import read_depth, write_depth

    path = scene.mono_depth_path(scene.image_names[int(scene.split_indices("train")[0])])
    depth = read_depth(path)
    depth[: depth.shape[0] // 2] *= 1.3  # not an affine change: the aligned depth (and the mesh) differ
    write_depth(path, depth)


def _move_sfm_point(scene):
    from sldstar.scene.colmap import read_model, write_model

    model = read_model(scene.colmap_dir())
    model.xyz[0] += 0.05
    write_model(model, scene.colmap_dir())


def _touch_every_input(scene):
    for path in [*scene.images_dir.iterdir(), *scene.depth_dir.iterdir(), *scene.colmap_dir().iterdir()]:
        os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))


EDITS = {
    # edit: (must run, must be skipped)
    "pose rotated 90 deg": (_rotate_pose, DOWNSTREAM_OF_CAMERAS, {"landmarks"}),
    "focal length +10 %": (_change_focal, DOWNSTREAM_OF_CAMERAS, {"landmarks"}),
    "depth map edited": (_edit_depth, {"mesh", "visibility:mesh", "visibility:sfm_depth"},
                         {"landmarks", "view_coverage"}),
    "SfM point moved": (_move_sfm_point, SFM_STAGES, {"view_coverage"}),
    "every input touched, none changed": (_touch_every_input, set(), STAGES),
    "nothing (a copy of the prepared scene)": (lambda scene: None, set(), STAGES),
}


@pytest.mark.parametrize("edit", sorted(EDITS))
def test_an_edited_input_reruns_exactly_the_stages_that_read_it(edit, tiny_prepared, tmp_path, caplog):
    change, must_run, must_skip = EDITS[edit]
    root = _copy_scene(tiny_prepared, tmp_path)
    before, ran = _prepare(root, caplog)
    assert ran == set(), f"a copy of a prepared scene must be all skipped, ran {ran}"
    change(before.scene)
    after, ran = _prepare(root, caplog)
    assert must_run <= ran and not (must_skip & ran), f"{edit}: ran {sorted(ran)}"
    if "mesh" in must_run:  # recomputed, not overwritten: the mesh and labels of other inputs stay beside them
        assert after.mesh_path != before.mesh_path and before.mesh_path.exists()
        assert after.visibility_paths["mesh"] != before.visibility_paths["mesh"]


def test_an_edited_landmark_file_is_rewritten_and_nothing_after_it_reruns(tiny_prepared, tmp_path, caplog):
    root = _copy_scene(tiny_prepared, tmp_path)
    before, _ = _prepare(root, caplog)
    lines = before.landmarks_path.read_text().splitlines()
    before.landmarks_path.write_text("\n".join(["70", *lines[1:]]) + "\n")  # the count line, rows unchanged
    after, ran = _prepare(root, caplog)
    assert ran == {"landmarks"}  # rewritten identically: the labels keyed on its content are still fresh
    assert before.landmarks_path.name in _warnings(caplog) and "changed after" in _warnings(caplog)
    assert after.landmarks_path.read_text().splitlines()[0] == "80"


@pytest.mark.parametrize("damage", ["truncated", "meta garbage"])
def test_a_damaged_mesh_is_made_again_and_named(damage, tiny_prepared, tmp_path, caplog):
    from sldstar.pipelines.artifacts import meta_path

    root = _copy_scene(tiny_prepared, tmp_path)
    before, _ = _prepare(root, caplog)
    mesh = before.mesh_path
    if damage == "truncated":
        mesh.write_bytes(mesh.read_bytes()[: mesh.stat().st_size // 2])
    else:
        meta_path(mesh).write_text("{not json")
    after, ran = _prepare(root, caplog)
    assert "mesh" in ran and after.mesh_path == mesh
    assert (mesh.name if damage == "truncated" else meta_path(mesh).name) in _warnings(caplog)


def test_the_ensemble_key_fingerprints_the_label_file_content(tiny_prepared, tiny_overrides, tmp_path):
    """Released labels keep their file name when edited: the ensemble (and its members) must change anyway."""
    from sldstar.pipelines.members import ensemble_dir, member_key
    from sldstar.pipelines.prepare import prepare_from_config
    from sldstar.scene.indoor6 import write_landmarks, write_visibility

    root = _copy_scene(tiny_prepared, tmp_path)
    scene = _scene_of(root)
    vis = tiny_prepared.visibility("mesh")[:40]
    write_landmarks(scene.landmarks_dir / "landmarks-40v1.txt", tiny_prepared.landmarks[:40])
    write_visibility(scene.landmarks_dir / "visibility-40v1_depth_normal.txt", vis)
    overrides = [f"paths.data_dir={root}", "scene=synthetic_tiny", "logger=csv", "visibility=release",
                 "visibility.landmark_file=landmarks-40v1.txt",
                 "visibility.visibility_file=visibility-40v1_depth_normal.txt", "experiment=cpu_ensemble",
                 "ensemble=20x2"]
    cfg = compose_config("train", overrides)
    first = prepare_from_config(cfg)
    dir_before, key_before = ensemble_dir(cfg, first), member_key(cfg, first, np.arange(20), 0)
    vis[0, ~vis[0]] = True
    write_visibility(scene.landmarks_dir / "visibility-40v1_depth_normal.txt", vis)
    second = prepare_from_config(cfg)
    assert ensemble_dir(cfg, second) != dir_before and member_key(cfg, second, np.arange(20), 0) != key_before


# ----------------------------------------------------------------------------------------------
# 2. Damaged training artifacts: named, then recovered by a rerun
# ----------------------------------------------------------------------------------------------


def _training(root: Path, models: Path, *extra, epochs: int = 1):
    """A tiny training config: two steps of 2 patches of 32 px per epoch, no evaluation."""
    return compose_config("train", [f"paths.data_dir={root}", "scene=synthetic_tiny", "logger=csv",
                                    f"paths.models_dir={models}", "experiment=cpu_ensemble", "ensemble=20x1",
                                    "trainer=cpu",
                                    f"trainer.max_epochs={epochs}", "trainer.limit_train_batches=2",
                                    "trainer.enable_progress_bar=false", "data.patch_size=32", "data.batch_size=2",
                                    "data.num_workers=0", "data.val_max_images=1", "scene.image_downsample=1",
                                    "evaluate=false", *extra])


@pytest.fixture(scope="module")
def tiny_member(tiny_prepared, tmp_path_factory):
    """One trained tiny member (one epoch, so last.ckpt holds the best epoch) on its own scene copy."""
    from sldstar.pipelines.members import ensemble_dir
    from sldstar.pipelines.train import run

    root = _copy_scene(tiny_prepared, tmp_path_factory.mktemp("scene"))
    models = tmp_path_factory.mktemp("models")
    old = os.getcwd()
    os.chdir(tmp_path_factory.mktemp("run"))
    try:
        cfg = _training(root, models)
        run(cfg)
    finally:
        os.chdir(old)
    from sldstar.pipelines.prepare import prepare_from_config

    return root, models, ensemble_dir(cfg, prepare_from_config(cfg))


@pytest.fixture
def member_copy(tiny_member, tmp_path, monkeypatch):
    """A copy of the trained member's models folder (damaged by the test), and a rerun of its training."""
    from sldstar.pipelines.train import run

    root, models, ens = tiny_member
    copy = tmp_path / "models"
    shutil.copytree(models, copy)
    monkeypatch.chdir(tmp_path)
    member = copy / ens.relative_to(models) / "member_0"
    return member, lambda: run(_training(root, copy))


def _truncate(path: Path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])


def _state(checkpoint: Path) -> dict:
    import torch

    return torch.load(checkpoint, map_location="cpu", weights_only=False)["state_dict"]


def test_a_truncated_best_checkpoint_is_named_and_restored_from_last(member_copy, caplog):
    from sldstar.localization.ensemble import Ensemble

    member, rerun = member_copy
    original = _state(member / "best.ckpt")
    _truncate(member / "best.ckpt")
    with pytest.raises(ArtifactError, match=r"member_0/best\.ckpt: cannot load this checkpoint: not a complete zip"):
        Ensemble.from_dir(member.parent)
    caplog.set_level("INFO", logger="sldstar")
    rerun()
    assert "best.ckpt" in _warnings(caplog) and "restored from last.ckpt" in _warnings(caplog)
    restored = _state(member / "best.ckpt")
    assert restored.keys() == original.keys() and all((restored[k] == original[k]).all() for k in original)
    record = json.loads((member / "done.json").read_text())
    assert record["checkpoint"]["size"] == (member / "best.ckpt").stat().st_size
    Ensemble.from_dir(member.parent)  # loads again


def test_both_checkpoints_truncated_retrains_the_member(member_copy, caplog):
    member, rerun = member_copy
    _truncate(member / "best.ckpt")
    _truncate(member / "last.ckpt")
    caplog.set_level("INFO", logger="sldstar")
    rerun()
    assert "last.ckpt" in _warnings(caplog) and "trained again" in _warnings(caplog)
    assert "already trained" not in caplog.text
    from sldstar.io_utils import zip_problem

    assert zip_problem(member / "best.ckpt") is None and zip_problem(member / "last.ckpt") is None


def test_a_truncated_last_checkpoint_resumes_from_best(member_copy, caplog):
    member, rerun = member_copy
    (member / "done.json").unlink()  # killed after the last epoch, before the member was recorded
    _truncate(member / "last.ckpt")
    caplog.set_level("INFO", logger="sldstar")
    rerun()
    assert "last.ckpt" in _warnings(caplog) and "resuming from best.ckpt" in _warnings(caplog)
    assert json.loads((member / "done.json").read_text())["epochs"] == 1


def test_an_unreadable_done_record_is_named_and_the_member_recovered(member_copy, caplog):
    member, rerun = member_copy
    (member / "done.json").write_text('{"best": ')
    caplog.set_level("INFO", logger="sldstar")
    rerun()
    assert "done.json: unreadable record" in _warnings(caplog)
    assert json.loads((member / "done.json").read_text())["checkpoint"]["sha256"]


def test_a_checkpoint_changed_after_done_json_is_not_reused(member_copy, caplog):
    """done.json vouches for one file: the same size with other bytes is caught by the SHA-256."""
    member, rerun = member_copy
    data = bytearray((member / "best.ckpt").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (member / "best.ckpt").write_bytes(bytes(data))
    caplog.set_level("INFO", logger="sldstar")
    rerun()
    assert "not the checkpoint done.json vouches for" in _warnings(caplog)


@pytest.mark.slow  # trains two members of two epochs
def test_resuming_from_best_gives_the_uninterrupted_weights(tiny_prepared, tmp_path, monkeypatch):
    """The recovery of a bad last.ckpt resumes from best.ckpt (saved at validation end): the weights must be those
    of a run never interrupted."""
    from sldstar.pipelines.members import ensemble_dir
    from sldstar.pipelines.prepare import prepare_from_config
    from sldstar.pipelines.train import run

    root = _copy_scene(tiny_prepared, tmp_path / "scene")
    monkeypatch.chdir(tmp_path)
    whole = _training(root, tmp_path / "whole", epochs=2)
    run(whole)
    cut = _training(root, tmp_path / "cut", "trainer.max_time=00:00:00:01", epochs=2)
    # Each of the two steps of an epoch takes 0.6 s, so the 1 s guard stops the run after epoch 1 on any machine
    # (on a fast one the two tiny epochs would otherwise end inside the guard).
    step = LandmarkDetectorModule.training_step

    def slow_step(self, batch, batch_idx):
        time.sleep(0.6)
        return step(self, batch, batch_idx)

    with monkeypatch.context() as slowed:
        slowed.setattr(LandmarkDetectorModule, "training_step", slow_step)
        run(cut)
    member = ensemble_dir(cut, prepare_from_config(cut)) / "member_0"
    assert json.loads((member / "done.json").read_text())["epochs"] == 1
    _truncate(member / "last.ckpt")
    run(_training(root, tmp_path / "cut", epochs=2))  # guard lifted: resumes from best.ckpt (epoch 1)
    expected = _state(ensemble_dir(whole, prepare_from_config(whole)) / "member_0" / "last.ckpt")
    resumed = _state(member / "last.ckpt")
    assert all((resumed[k] == expected[k]).all() for k in expected)


def test_a_truncated_predictions_cache_is_named_and_rebuilt(tiny_member, tmp_path, caplog):
    from sldstar.pipelines.localize import evaluate_ensemble

    _, models, ens = tiny_member
    copy = tmp_path / "ens"
    shutil.copytree(ens, copy)
    # changes to the settings the tiny member was evaluated with; on the SfM points, so that the split's detections
    # are the one cache
    solver = {"solver": {"detection_threshold": 0.0}, "landmarks": "sfm"}
    first = evaluate_ensemble(copy, solver, out_dir=tmp_path / "a", progress=False)
    assert first["predictions_cached"] is False
    (cache,) = (copy / "predictions").glob("*.npz")
    _truncate(cache)
    caplog.set_level("INFO", logger="sldstar")
    again = evaluate_ensemble(copy, solver, out_dir=tmp_path / "b", progress=False)
    assert again["predictions_cached"] is False and f"{cache}: cached detections" in _warnings(caplog)
    third = evaluate_ensemble(copy, solver, out_dir=tmp_path / "c", progress=False)
    assert third["predictions_cached"] is True and third["recall_5cm_5deg"] == first["recall_5cm_5deg"]


def test_an_unreadable_image_cache_is_rebuilt(tiny_prepared, tmp_path, caplog):
    from sldstar.data.image_cache import IMAGES_FILE, load_or_build_image_cache

    cache = load_or_build_image_cache(tiny_prepared.scene, 1, tmp_path, progress=False)
    pixels = np.array(cache.images)
    _truncate(cache.folder / IMAGES_FILE)
    caplog.set_level("INFO", logger="sldstar")
    again = load_or_build_image_cache(tiny_prepared.scene, 1, tmp_path, progress=False)
    assert IMAGES_FILE in _warnings(caplog)
    np.testing.assert_array_equal(again.images, pixels)


# ----------------------------------------------------------------------------------------------
# 3. Configuration: every bad value named within seconds, before any work
# ----------------------------------------------------------------------------------------------


CONFIG_FAULTS = {
    "solver.weight_exponent=abc": "solver.weight_exponent='abc'",
    "solver.weight_exponent=-1": "weight_exponent must be >= 0",
    "solver.window=4": "solver.window=4",
    "trainer.max_time=5": "trainer.max_time=5",
    "+trainer.max_epoch=3": "trainer.max_epoch: unknown key; did you mean max_epochs",
    "trainer.precision=17": "trainer.precision=17",
    "data.patch_size=60": "data.patch_size=60: expected a multiple of the heatmap stride 8",
    "data.batch_size=0": "data.batch_size=0",
    "optim.lr=-1": "optim.lr=-1",
    "optim.ema_decay=1.5": "optim.ema_decay=1.5",
    "data.colour_stops=-0.5": "data.colour_stops=-0.5",
    "optim.loss=focal": "model.output_activation='none'",  # with loss=mse's output: the combination
    "model.dilations=[0]": "model.dilations=[0]",
    "backbone.name=efficientnet_lite9": "backbone.name='efficientnet_lite9'",
    "ensemble.member=7": "ensemble.member=7",
    "ensemble.landmarks=colmap": "ensemble.landmarks='colmap'",
    "solver.refine_threshold_factors=[1.5,3]": "refine_threshold_factors must be factors >= 1",
    "scene.num_landmarks=30": "ensemble=20x2: needs 40 landmarks (20 x 2) but scene.num_landmarks=30",
    "scene.selection.radius_decay=2": "scene.selection: radius_decay must lie in (0, 1)",
    "++scene.selection.coverage_target=0": "scene.selection: coverage_target must be null or a positive number",
    "scene.tsdf.sdf_trunc=0.01": "scene.tsdf.sdf_trunc=0.01",
    "visibility.params.depth_tolerance_m=abc": "visibility.params.depth_tolerance_m='abc'",
    "partition.criterion=spectral": "partition.criterion='spectral'",
    "seed=-3": "seed=-3",
}


@pytest.mark.parametrize("override", sorted(CONFIG_FAULTS))
def test_a_bad_config_value_is_named_before_any_work(override, tiny_overrides, tmp_path, monkeypatch):
    from sldstar.pipelines import train
    from sldstar.pipelines.validate import ConfigError

    def no_work(*_):
        raise AssertionError("preparation started before the configuration was checked")

    monkeypatch.setattr(train, "prepare_from_config", no_work)
    monkeypatch.chdir(tmp_path)
    extra = ["loss=mse"] if override.startswith("optim.loss") else []
    if override.startswith("solver.window"):  # the window methods read it; the experiments' quadratic peaks do not
        extra.append("solver.detection_method=window")
    cfg = compose_config("train", [*tiny_overrides, "experiment=cpu_ensemble", "ensemble=20x2", *extra, override])
    with pytest.raises(ConfigError) as err:
        train.run(cfg)
    assert CONFIG_FAULTS[override] in str(err.value)


def test_prepare_and_localize_check_their_config_first(tiny_overrides, tmp_path, monkeypatch):
    from sldstar.pipelines import localize, prepare
    from sldstar.pipelines.validate import ConfigError

    monkeypatch.setattr(prepare, "prepare_from_config", lambda *_: pytest.fail("prepared with a bad config"))
    with pytest.raises(ConfigError, match=r"scene\.image_downsample=0"):
        prepare.run(compose_config("prepare", [*tiny_overrides[:2], "scene.image_downsample=0"]))
    with pytest.raises(ConfigError, match=r"solver\.weight_exponent='abc'(.|\n)*run_dir='/no/such/run'"):
        localize.run(compose_config("localize", ["run_dir=/no/such/run", "solver.weight_exponent=abc"]))


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


@pytest.mark.parametrize("group", ["scene", "visibility", "backbone", "model", "partition", "ensemble", "data",
                                   "optim", "loss", "trainer", "logger", "solver", "experiment", "architecture",
                                   "ablation"])
def test_every_shipped_option_passes_validation(group):
    """The checks reject no configuration the project ships (the paper's largest ensemble needs 1500 landmarks)."""
    from sldstar.pipelines.validate import validate_config

    for option in _options(group):
        validate_config(compose_config("train", [f"{group}={option}", "scene.num_landmarks=1500"]))
    validate_config(compose_config("prepare", []))
    validate_config(compose_config("localize", [f"run_dir={CONF}"]))


# ----------------------------------------------------------------------------------------------
# 4. The Python API validates its inputs
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def localizer():
    """A Localizer of one untrained network (the input checks do not depend on the weights)."""
    from sldstar.localization.ensemble import Ensemble
    from sldstar.localization.localizer import Localizer
    from sldstar.models.lightning_module import LandmarkDetectorModule

    rng = np.random.default_rng(0)
    module = LandmarkDetectorModule(
        model={"architecture": "sldstar", "backbone": "tf_efficientnet_lite0", "pretrained": "none",
               "branch_channels": 8}, landmark_ids=np.arange(6), landmarks_xyz=rng.normal(size=(6, 3)) + [0, 0, 3],
        image_size=(64, 32))
    return Localizer(Ensemble([module]), detection_threshold=0.0)


K_GOOD = np.array([[50.0, 0, 40], [0, 50, 24], [0, 0, 1]])
IMAGE = np.random.default_rng(1).integers(0, 256, (48, 80, 3), dtype=np.uint8)

API_FAULTS = {
    "float in 0-255": (IMAGE.astype(np.float32), K_GOOD, r"float image must hold values in \[0, 1\], got range"),
    "int64": (IMAGE.astype(np.int64), K_GOOD, "must be uint8 or float in \\[0, 1\\], got dtype int64"),
    "RGBA": (np.dstack([IMAGE, IMAGE[..., :1]]), K_GOOD, r"got shape \(48, 80, 4\) \(RGBA: pass image\[..., :3\]\)"),
    "1x1": (IMAGE[:1, :1], K_GOOD, "image is 1x1 pixels, smaller than the network input 64x32"),
    "0x0": (IMAGE[:0, :0], K_GOOD, r"image is empty: shape \(0, 0, 3\)"),
    "list": (IMAGE.tolist(), K_GOOD, "must be a numpy array"),
    "K 4x4": (IMAGE, np.eye(4), r"K must be 3x3 .* got shape \(4, 4\): \[\[1.0, 0.0, 0.0, 0.0\]"),
    "K negative focal": (IMAGE, np.diag([-50.0, 50, 1]), r"positive focal lengths .* got \[\[-50.0"),
    "K bottom row": (IMAGE, np.array([[50.0, 0, 40], [0, 50, 24], [1, 0, 1]]), r"got \[\[50.0, 0.0, 40.0\]"),
    "K NaN": (IMAGE, np.full((3, 3), np.nan), "K contains NaN"),
}


@pytest.mark.parametrize("fault", sorted(API_FAULTS))
def test_localize_rejects_what_it_cannot_use(fault, localizer):
    image, K, message = API_FAULTS[fault]
    with pytest.raises(ValueError, match=message):
        localizer.localize(image, K)


@pytest.mark.parametrize("variant", ["float32 in [0, 1]", "float64 in [0, 1]", "grayscale HxW", "grayscale HxWx1"])
def test_localize_converts_what_is_unambiguous(variant, localizer):
    gray = IMAGE[..., 0]
    reference, image = {
        "float32 in [0, 1]": (IMAGE, IMAGE.astype(np.float32) / 255),
        "float64 in [0, 1]": (IMAGE, IMAGE / 255.0),
        "grayscale HxW": (np.dstack([gray] * 3), gray),
        "grayscale HxWx1": (np.dstack([gray] * 3), gray[..., None]),
    }[variant]
    expected, got = localizer.localize(reference, K_GOOD), localizer.localize(image, K_GOOD)
    assert got.success == expected.success
    np.testing.assert_array_equal(got.uv, expected.uv)
    np.testing.assert_array_equal(got.weights, expected.weights)


# ----------------------------------------------------------------------------------------------
# 5. Messages that name the file and the expected value
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("visibility", ["mesh", "sfm"])
def test_an_empty_train_split_names_the_split_file(visibility, tiny_prepared, tmp_path, caplog):
    from sldstar.scene.indoor6 import read_split, write_split

    root = _copy_scene(tiny_prepared, tmp_path)
    scene = _scene_of(root)
    split = read_split(scene.split_path)
    split["train"], split["train_idx"] = [], []
    write_split(scene.split_path, split)
    with pytest.raises(SceneFormatError, match=r"train_test_val\.pkl: the train split is empty"):
        _prepare(root, caplog, f"visibility={visibility}")


def test_half_size_depth_maps_are_resampled_and_a_rotated_one_is_named(tiny_prepared, tmp_path, caplog):
    """Half-resolution depth maps (a depth network's output) are resampled to their images for both label
    sources; a map at another aspect ratio (rotated) stops prepare naming the file and both sizes."""
    from sldstar.scene.indoor6 import read_depth, write_depth

    root = _copy_scene(tiny_prepared, tmp_path)
    scene = _scene_of(root)
    depth_files = sorted(scene.depth_dir.glob("*.npy"))
    for path in depth_files:
        write_depth(path, read_depth(path)[::2, ::2])
    prepared, _ = _prepare(root, caplog)
    assert prepared.mesh_path.exists() and prepared.visibility("mesh").any()
    assert prepared.visibility("sfm_depth").any()
    rotated = depth_files[0]
    write_depth(rotated, read_depth(rotated).T.copy())
    with pytest.raises((SceneFormatError, ValueError)) as err:
        _prepare(root, caplog)
    message = str(err.value)
    assert rotated.name in message and "60x80" in message and "160x120" in message, message


def test_a_landmark_count_line_smaller_than_its_rows_names_the_landmark_file(tiny_prepared, tmp_path, caplog):
    from sldstar.scene.indoor6 import write_landmarks, write_visibility

    root = _copy_scene(tiny_prepared, tmp_path)
    scene = _scene_of(root)
    path = scene.landmarks_dir / "landmarks-30v10.txt"
    write_landmarks(path, tiny_prepared.landmarks[:30])
    write_visibility(scene.landmarks_dir / "visibility-30v10_depth_normal.txt", tiny_prepared.visibility("mesh")[:30])
    path.write_text("25\n" + "".join(path.read_text().splitlines(keepends=True)[1:]))
    with pytest.raises(SceneFormatError, match=r"landmarks-30v10\.txt, line 1: the count line says 25 landmarks "
                                               r"but 30 landmark lines follow"):
        _prepare(root, caplog, "visibility=release", "visibility.landmark_file=landmarks-30v10.txt",
                 "visibility.visibility_file=visibility-30v10_depth_normal.txt")


@pytest.mark.parametrize("reader", ["pictures stage", "image cache"])
def test_a_truncated_jpeg_names_the_file(reader, tiny_prepared, tmp_path, caplog):
    from sldstar.data.image_cache import load_or_build_image_cache

    root = _copy_scene(tiny_prepared, tmp_path / "data")
    scene = _scene_of(root)
    for name in scene.image_names:
        _truncate(scene.image_path(name))
    with pytest.raises(SceneFormatError, match=r"image-\d{6}\.color\.jpg: cannot decode image \(OSError: image "
                                               r"file is truncated"):
        if reader == "pictures stage":
            _prepare(root, caplog, pictures=True)
        else:
            load_or_build_image_cache(scene, 1, tmp_path / "cache", progress=False)


# ----------------------------------------------------------------------------------------------
# 6. Concurrent runs: a second process waits for the first and reuses its result
# ----------------------------------------------------------------------------------------------


class _Holder:
    """Another process running ``code`` with ``arg``: it prints 'ready' when it holds its lock, then finishes
    when its stdin is closed."""

    def __init__(self, code: str, *args):
        env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
        self.proc = subprocess.Popen([sys.executable, "-c", code, *map(str, args)], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True, env=env)
        assert self.proc.stdout.readline().strip() == "ready"

    def finish(self):
        if self.proc.poll() is None:
            self.proc.stdin.close()
            assert self.proc.wait(timeout=60) == 0


@contextlib.contextmanager
def _watch_log(logger: str, fragment: str):
    """An Event set when ``logger`` logs a message containing ``fragment``."""
    seen = threading.Event()

    class _Handler(logging.Handler):
        def emit(self, record):
            if fragment in record.getMessage():
                seen.set()

    handler, log = _Handler(), logging.getLogger(logger)
    level = log.level
    log.addHandler(handler)
    log.setLevel("INFO")
    try:
        yield seen
    finally:
        log.removeHandler(handler)
        log.setLevel(level)


def test_a_second_prepare_waits_for_the_generation_and_reuses_the_scene(tiny_prepared, tmp_path):
    """While another process generates the scene (it holds the scene lock), ensure_scene waits; it then finds
    the scene made and reuses it, and removes a temporary folder a killed generation left behind."""
    from omegaconf import OmegaConf

    from sldstar.pipelines.artifacts import scene_lock_file
    from sldstar.pipelines.prepare import ensure_scene

    stale = tmp_path / ".synthetic_tiny.generating-killed"
    (stale / "synthetic_tiny").mkdir(parents=True)
    code = ("import sys; from filelock import FileLock; lock = FileLock(sys.argv[1]); lock.acquire(); "
            "print('ready', flush=True); sys.stdin.read()")
    holder = _Holder(code, scene_lock_file(tmp_path, "synthetic_tiny"))
    scene_cfg = OmegaConf.to_container(compose_config("prepare", [f"paths.data_dir={tmp_path}",
                                                                  "scene=synthetic_tiny"]).scene, resolve=True)
    with _watch_log("sldstar.pipelines.artifacts", "waiting for it") as waiting:

        def the_other_generation():
            if waiting.wait(timeout=120):
                _copy_scene(tiny_prepared, tmp_path)  # what the holder generates
            holder.finish()

        thread = threading.Thread(target=the_other_generation)
        thread.start()
        try:
            scene = ensure_scene(scene_cfg, progress=False)
        finally:
            thread.join()
    assert waiting.is_set() and not stale.exists()
    marker = tmp_path / "synthetic_tiny" / "synthetic_config.json"
    assert scene.num_images == tiny_prepared.scene.num_images
    assert marker.stat().st_mtime_ns == (tiny_prepared.scene.scene_dir / marker.name).stat().st_mtime_ns


def test_a_second_process_waits_for_a_stage_and_reuses_its_outputs(tmp_path, caplog):
    from sldstar.pipelines.artifacts import run_stage

    caplog.set_level("INFO", logger="sldstar")
    out = tmp_path / "labels.txt"
    code = ("import sys; from pathlib import Path; from sldstar.pipelines.artifacts import run_stage\n"
            "def compute():\n    print('ready', flush=True); sys.stdin.read(); Path(sys.argv[1]).write_text('made')\n"
            "run_stage('labels', [Path(sys.argv[1])], {'k': 1}, compute)")
    holder = _Holder(code, out)
    computed = []
    with _watch_log("sldstar.pipelines.artifacts", "waiting for it") as waiting:
        thread = threading.Thread(target=lambda: computed.append(
            run_stage("labels", [out], {"k": 1}, lambda: out.write_text("made twice"))))
        thread.start()
        assert waiting.wait(timeout=60)
        holder.finish()
        thread.join(timeout=60)
    assert computed == [False] and out.read_text() == "made"
    assert "made by another process meanwhile" in caplog.text


@pytest.mark.slow
def test_two_prepares_on_an_empty_data_folder_both_succeed(tmp_path):
    """The issue's probe as it is: two ``prepare`` processes on an empty data folder at once."""
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1] / "src")}
    cmd = [sys.executable, str(Path(__file__).resolve().parents[1] / "src" / "prepare.py"),
           f"paths.data_dir={tmp_path}", "scene=synthetic_tiny", "prepare.pictures=false",
           f"hydra.run.dir={tmp_path}/run-${{now:%H-%M-%S-%f}}"]
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for _ in range(2)]
    outputs = [p.communicate(timeout=900)[0] for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outputs[0][-2000:] + outputs[1][-2000:]
    assert any("waiting for it" in o for o in outputs)
    assert not list(tmp_path.glob(".synthetic_tiny.generating-*"))


# ----------------------------------------------------------------------------------------------
# 7. Probes that already held: each message names the file
# ----------------------------------------------------------------------------------------------


def _first_frame_file(scene, suffix: str) -> Path:
    return scene.images_dir / scene.image_names[0].replace("color.jpg", suffix)


def _shift_train_indices(scene):
    split = pickle.loads(scene.split_path.read_bytes())
    split["train_idx"] = [i + 1 for i in split["train_idx"]]
    scene.split_path.write_bytes(pickle.dumps(split))


def _three_dimensional_depth(scene):
    for path in scene.depth_dir.glob("*.npy"):
        np.save(path, np.zeros((2, 2, 2)))


PROBES = {
    "pose with 3 numbers": (lambda s: _first_frame_file(s, "pose.txt").write_text("1 0 0\n0 1 0\n0 0 1\n"),
                            r"image-000000\.pose\.txt, line 1: expected 4 numbers"),
    "pose not a rotation": (lambda s: _first_frame_file(s, "pose.txt").write_text("2 0 0 0\n0 1 0 0\n0 0 1 0\n"),
                            r"image-000000\.pose\.txt: rotation part is not a rigid rotation"),
    "intrinsics negative focal": (
        lambda s: _first_frame_file(s, "intrinsics.txt").write_text("160 120 -5 80 60 0 0-x.jpg\n"),
        r"image-000000\.intrinsics\.txt, line 1: focal length must be positive"),
    "missing pose": (lambda s: _first_frame_file(s, "pose.txt").unlink(), r"image-000000\.pose\.txt: missing pose"),
    "split not a pickle": (lambda s: s.split_path.write_bytes(b"no pickle"), r"train_test_val\.pkl: not a readable"),
    "split index off": (_shift_train_indices, r"train_test_val\.pkl: train_idx gives"),
    "depth map 3-D": (_three_dimensional_depth, r"image-\d{6}\.color\.npy: expected a 2-D depth map"),
}


@pytest.mark.parametrize("probe", sorted(PROBES))
def test_a_malformed_scene_file_is_named(probe, tiny_prepared, tmp_path, caplog):
    change, message = PROBES[probe]
    root = _copy_scene(tiny_prepared, tmp_path)
    change(_scene_of(root))
    with pytest.raises(SceneFormatError, match=message):
        _prepare(root, caplog)


def test_released_labels_of_the_wrong_shape_name_the_visibility_file(tiny_prepared, tmp_path, caplog):
    from sldstar.scene.indoor6 import write_landmarks, write_visibility

    root = _copy_scene(tiny_prepared, tmp_path)
    scene = _scene_of(root)
    write_landmarks(scene.landmarks_dir / "landmarks-30v10.txt", tiny_prepared.landmarks[:30])
    write_visibility(scene.landmarks_dir / "visibility-30v10_depth_normal.txt", np.zeros((30, 3), bool))
    with pytest.raises(SceneFormatError, match=r"visibility-30v10_depth_normal\.txt: expected 30 rows"):
        _prepare(root, caplog, "visibility=release", "visibility.landmark_file=landmarks-30v10.txt",
                 "visibility.visibility_file=visibility-30v10_depth_normal.txt")


def test_a_missing_data_folder_is_named(tmp_path, caplog):
    with pytest.raises(SceneFormatError, match=r"nowhere/scene1: scene folder does not exist"):
        _prepare(tmp_path, caplog, f"scene.root={tmp_path}/nowhere", "scene.name=scene1", scene="indoor6")


def test_an_unknown_option_names_the_group():
    from hydra.errors import ConfigCompositionException

    with pytest.raises(ConfigCompositionException, match="visibility"):
        compose_config("train", ["visibility=depth"])
