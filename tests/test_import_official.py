"""The authors' released models: an official experiment folder becomes an ensemble folder that localize.py
evaluates unchanged, with the official network's heatmaps; our members round-trip through that layout."""

import json
import shutil

import numpy as np
import pytest
import torch
from conftest import compose_config, official_efficientnet_sld
from omegaconf import OmegaConf

from sldstar.localization.ensemble import Ensemble
from sldstar.localization.settings import EvaluationSettings, resolve_settings
from sldstar.models.backbones import ModelConfigError
from sldstar.models.import_official import (
    CHECKPOINT,
    export_official,
    import_official,
    main,
    official_3dv24_settings,
    read_experiment_file,
)
from sldstar.scene.indoor6 import SceneFormatError, write_landmarks

BLOCKS = ((0, 20), (20, 40))
EXPERIMENT = "40-20_v99"


def _write_release(tiny_prepared, checkpoint_dir):
    """An official experiment folder of two parts written by the official network's own state_dict (the official
    key layout), its experiment file, and the release-style landmark file in the scene: the networks, by part."""
    scene = tiny_prepared.scene
    write_landmarks(scene.landmarks_dir / "landmarks-40v99.txt", tiny_prepared.landmarks[:40])
    lines, networks = [], []
    for start, stop in BLOCKS:
        torch.manual_seed(start)
        official = official_efficientnet_sld(stop - start)
        name = f"{scene.name}-{start:03d}-{stop:03d}"
        (checkpoint_dir / EXPERIMENT / name).mkdir(parents=True)
        torch.save(official.state_dict(), checkpoint_dir / EXPERIMENT / name / CHECKPOINT)
        lines.append(f"{scene.name} {name} landmarks/landmarks-40v99 landmarks/visibility-40v99_depth_normal local")
        networks.append(official)
    (checkpoint_dir / f"{EXPERIMENT}.txt").write_text("\n".join(lines) + "\n")
    return networks


def _image(ensemble):
    width, height = ensemble.image_size
    return torch.rand(1, 3, height, width, generator=torch.Generator().manual_seed(0))


def test_official_settings_are_the_official_solver_group():
    official = compose_config("localize", ["run_dir=x", "solver=official"]).solver
    assert official_3dv24_settings().solver_group() == OmegaConf.to_container(official)


@pytest.mark.slow  # imports and evaluates a release
def test_a_released_experiment_imports_and_localizes(tiny_prepared, tmp_path, monkeypatch):
    from sldstar.pipelines.localize import run

    networks = _write_release(tiny_prepared, tmp_path / "checkpoints")
    out = main([str(tmp_path / "checkpoints" / EXPERIMENT), "--scene-root", str(tiny_prepared.scene.root),
                "--out", str(tmp_path / "imported"), "--image-downsample", "1"])
    manifest = json.loads((out / "ensemble.json").read_text())
    assert [m["landmark_ids"] for m in manifest["members"]] == [list(range(a, b)) for a, b in BLOCKS]
    assert resolve_settings(out) == official_3dv24_settings()
    ensemble = Ensemble.from_dir(out)
    image = _image(ensemble)  # [0, 1], as the official loader feeds it
    with torch.no_grad():
        for member, official in zip(ensemble.members, networks, strict=True):
            assert member.hparams.model["normalize_input"] == "none"
            torch.testing.assert_close(member(image), official(image), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(ensemble.landmarks_xyz, tiny_prepared.landmarks[:40], atol=1e-4)  # %4.4f file
    # localize.py evaluates the folder as it is, with the recorded official inference
    monkeypatch.chdir(tmp_path)
    run(compose_config("localize", [f"run_dir={out}"]))
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["num_landmarks"] == 40 and metrics["num_images"] > 0
    assert metrics["solver"] == official_3dv24_settings().solver_group()


def test_bad_releases_are_named(tiny_prepared, tmp_path):
    _write_release(tiny_prepared, tmp_path)
    experiment_file = tmp_path / f"{EXPERIMENT}.txt"
    lines = experiment_file.read_text().splitlines()
    root = tiny_prepared.scene.root
    gap = tmp_path / "gap.txt"
    gap.write_text(lines[1] + "\n")
    with pytest.raises(SceneFormatError, match=r"gap.txt, line 1: .* contiguous from 0"):
        read_experiment_file(gap)
    wrong = tmp_path / "wrong.txt"
    wrong.write_text(lines[0].replace("-020 ", "-030 ") + "\n")  # a part of 30 landmarks ...
    name = tiny_prepared.scene.name
    (tmp_path / EXPERIMENT / f"{name}-000-030").mkdir()
    shutil.copy(tmp_path / EXPERIMENT / f"{name}-000-020" / CHECKPOINT,  # ... whose network has 20 maps
                tmp_path / EXPERIMENT / f"{name}-000-030" / CHECKPOINT)
    with pytest.raises(ModelConfigError, match=r"model-best_median.ckpt: not an official SLD\* network for the 30"):
        import_official(tmp_path / EXPERIMENT, root, tmp_path / "out", experiment_file=wrong, image_downsample=1)
    (tmp_path / EXPERIMENT / f"{tiny_prepared.scene.name}-020-040" / CHECKPOINT).unlink()
    with pytest.raises(FileNotFoundError, match=r"020-040/model-best_median.ckpt: missing checkpoint"):
        import_official(tmp_path / EXPERIMENT, root, tmp_path / "out", image_downsample=1)


@pytest.fixture(scope="module")
def official_like_member(tiny_prepared, tiny_overrides, tmp_path_factory):
    """One of our ensembles (20 x 1) whose member has the network the official layout holds: the official stride
    surgery, [0, 1] input, raw output (the MSE loss)."""
    from sldstar.pipelines.localize import find_ensemble_dir
    from sldstar.pipelines.train import run

    run_dir = tmp_path_factory.mktemp("official_like")
    cfg = compose_config("train", [*tiny_overrides, f"paths.models_dir={run_dir / 'models'}", "experiment=cpu_ensemble",
                                   "ensemble=20x1",
                                   "loss=mse", "backbone.stride_mode=surgery", "model.normalize_input=none",
                                   "trainer=debug", "data.patch_size=32", "data.batch_size=2", "data.num_workers=0",
                                   "data.val_max_images=1", "scene.image_downsample=1", "evaluate=false"])
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(run_dir)
        run(cfg)
    return find_ensemble_dir(run_dir)


@pytest.mark.slow  # trains a member
def test_our_member_round_trips_through_the_official_layout(official_like_member, tmp_path):
    experiment_dir = export_official(official_like_member, tmp_path, "ours")
    parts = read_experiment_file(tmp_path / "ours.txt")
    assert [(p.start, p.stop) for p in parts] == [(0, 20)]
    back = import_official(experiment_dir, Ensemble.from_dir(official_like_member).members[0].hparams.scene["root"],
                           tmp_path / "imported", image_downsample=1, solver="prosac")
    ours, imported = Ensemble.from_dir(official_like_member), Ensemble.from_dir(back)
    image = _image(ours)
    assert imported.image_size == ours.image_size
    np.testing.assert_array_equal(imported.landmark_ids, ours.landmark_ids)
    with torch.no_grad():
        assert torch.equal(imported.members[0](image), ours.members[0](image))
    assert resolve_settings(back) == EvaluationSettings()  # --solver prosac


def test_a_member_the_official_layout_cannot_hold_is_refused(trained, tmp_path):
    from sldstar.pipelines.localize import find_ensemble_dir

    # the quickstart's member: sigmoid output, normalised input, the late surgery
    with pytest.raises(ModelConfigError, match=r"the official network has .*'normalize_input': 'none'"):
        export_official(find_ensemble_dir(trained[2]), tmp_path, "quickstart")
