"""Tests of the structure-based SIFT baseline (sldstar.pipelines.baseline, python src/baseline.py).

The end-to-end test localizes the test images of a small generated scene and compares the poses with the
generator's (the oracle); the map, retrieval and matching pieces are checked on constructed data.
"""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from conftest import CONF
from omegaconf import OmegaConf

import sldstar.pipelines.baseline as baseline
from sldstar.evaluation.metrics import LOCALIZATION_METRIC_KEYS
from sldstar.geometry import pose_error
from sldstar.pipelines.localize import POSES_HEADER
from sldstar.scene.colmap import FeatureMap
from sldstar.scene.synthetic import SyntheticSceneConfig, generate_scene


def small_scene_config() -> SyntheticSceneConfig:
    """One furnished room at 320x240 (SIFT needs pixels); 2 training sessions of 10 images, 4 test images."""
    return SyntheticSceneConfig(num_rooms=1, furniture_per_room=[3, 4], texels_per_metre=100, width=320, height=240,
                                num_train_sessions=2, num_val_sessions=0, num_test_sessions=1,
                                images_per_train_session=10, images_per_eval_session=4, sfm="oracle",
                                oracle_num_points=500)


def baseline_settings(**overrides) -> dict:
    cfg = OmegaConf.to_container(OmegaConf.load(CONF / "baseline" / "sift.yaml"))
    cfg["num_threads"] = 1
    cfg["retrieval"].update(vocabulary_size=64, sample_descriptors=5000, top_k=6)
    for key, value in overrides.items():
        section, name = key.split(".")
        cfg[section][name] = value
    return cfg


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    root = tmp_path_factory.mktemp("baseline")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*ORACLE SfM.*")  # the baseline never reads the scene's SfM
        return generate_scene(small_scene_config(), root, "small", progress=False)


@pytest.fixture(scope="module")
def small_models(small_scene, tmp_path_factory):
    """The models folder with the small scene's three baseline stages built once."""
    models = tmp_path_factory.mktemp("models")
    baseline.build_stages(small_scene, baseline_settings(), models, progress=False)
    return models


@pytest.mark.slow  # SIFT mapping and localization of a scene
def test_baseline_recovers_the_generator_poses(small_scene, small_models, tmp_path, monkeypatch):
    models = small_models
    metrics = baseline.evaluate_baseline(small_scene, baseline_settings(), models, tmp_path / "run", progress=False)
    assert set(LOCALIZATION_METRIC_KEYS) <= set(metrics)
    assert metrics["num_images"] == 4 and metrics["method"] == baseline.METHOD
    assert metrics["recall_5cm_5deg"] >= 0.75
    assert metrics["median_trans_err_cm"] < 2.0 and metrics["median_rot_err_deg"] < 1.0
    for step in ("extraction", "retrieval", "matching", "pnp"):
        assert metrics[f"time_{step}_s"] > 0
    assert metrics["time_per_image_s"] >= metrics["time_matching_s"]
    files = [baseline.baseline_dir(models, small_scene).glob(f"{stage}-*") for stage in ("features", "map",
                                                                                       "retrieval")]
    map_bytes = sum(p.stat().st_size for group in files for p in group if p.suffix == ".npz")
    assert metrics["map_size_mb"] == pytest.approx(map_bytes / 2**20)

    # poses.txt: the localize columns, and the poses it holds are the generator's within the errors it states
    lines = (tmp_path / "run" / "poses.txt").read_text().splitlines()
    assert lines[0] == POSES_HEADER and len(lines) == 5
    from scipy.spatial.transform import Rotation

    for line, j in zip(lines[1:], small_scene.split_indices("test"), strict=True):
        name, ok, rot, trans, _, inliers, qw, qx, qy, qz, *t = line.split()
        assert name == small_scene.image_names[j]
        if ok == "1":
            R = Rotation.from_quat([float(qx), float(qy), float(qz), float(qw)]).as_matrix()
            frame = small_scene.frames[j]
            dR, dt = pose_error(R, np.array(t, float), frame.R, frame.t)
            assert dR == pytest.approx(float(rot), abs=1e-3) and dt == pytest.approx(float(trans), abs=1e-3)
            assert int(inliers) >= 12
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["num_images"] == 4
    coverage = [line.split() for line in (tmp_path / "run" / "view_coverage.txt").read_text().splitlines()[1:]]
    assert [c[0] for c in coverage] == [line.split()[0] for line in lines[1:]]
    assert all(float(c[1]) >= 0 for c in coverage)

    # A second run reuses the three stages (nothing is extracted, matched or clustered again).
    def fail(*args, **kwargs):
        raise AssertionError("a cached stage ran again")

    monkeypatch.setattr(baseline, "extract_sift_database", fail)
    monkeypatch.setattr(baseline, "triangulate_feature_map", fail)
    monkeypatch.setattr(baseline.BagOfWords, "fit", fail)
    again = baseline.evaluate_baseline(small_scene, baseline_settings(), models, tmp_path / "run2", progress=False)
    assert again["recall_5cm_5deg"] == metrics["recall_5cm_5deg"]
    # ... and a retrieval setting the index depends on rebuilds the index only.
    monkeypatch.undo()
    monkeypatch.setattr(baseline, "extract_sift_database", fail)
    monkeypatch.setattr(baseline, "triangulate_feature_map", fail)
    baseline.build_stages(small_scene, baseline_settings(**{"retrieval.vocabulary_size": 32}), models,
                          progress=False)


@pytest.mark.slow  # SIFT mapping of a scene
def test_baseline_map_points_lie_where_the_generator_put_the_scene(small_scene, small_models):
    """Every triangulated map point reprojects onto its keypoints in the true train poses."""
    files, _ = baseline.build_stages(small_scene, baseline_settings(), small_models, progress=False)
    fmap = baseline.load_feature_map(files["map"])
    ids = small_scene.split_indices("train")
    assert fmap.image_names == [small_scene.image_names[i] for i in ids]
    assert len(fmap.xyz) > 200
    errors = []
    for k, i in enumerate(ids):
        frame = small_scene.frames[i]
        rows = fmap.rows(k)
        has = fmap.point_index[rows] >= 0
        X = fmap.xyz[fmap.point_index[rows][has]]
        x_cam = X @ frame.R.T + frame.t
        uv = x_cam[:, :2] / x_cam[:, 2:] * frame.K[0, 0] + frame.K[:2, 2]
        errors.append(np.linalg.norm(uv - fmap.keypoints[rows][has], axis=1))
    assert np.median(np.concatenate(errors)) < 1.0


def test_mutual_ratio_matches_keeps_distinct_mutual_neighbours():
    rng = np.random.default_rng(0)
    train = rng.normal(size=(50, 16)).astype(np.float32)
    train /= np.linalg.norm(train, axis=1, keepdims=True)
    query = train[[3, 7, 11]] + 0.01 * rng.normal(size=(3, 16)).astype(np.float32)
    query /= np.linalg.norm(query, axis=1, keepdims=True)
    np.testing.assert_array_equal(baseline.mutual_ratio_matches(query, train, 0.8), [[0, 3], [1, 7], [2, 11]])
    # Ratio test: a second train copy of descriptor 7 makes the match ambiguous.
    ambiguous = np.vstack([train, train[7:8]])
    assert baseline.mutual_ratio_matches(query, ambiguous, 0.8)[:, 0].tolist() == [0, 2]
    # Mutual check: two query descriptors near the same train descriptor, only the closer one is kept.
    twins = np.vstack([query[:1], (query[0] + 0.02 * rng.normal(size=16)).astype(np.float32)])
    twins /= np.linalg.norm(twins, axis=1, keepdims=True)
    mutual = baseline.mutual_ratio_matches(twins, train, 0.8)
    assert len(mutual) == 1 and mutual[0, 1] == 3
    assert len(baseline.mutual_ratio_matches(twins, train, 0.8, mutual=False)) == 2


def test_bag_of_words_retrieves_the_image_that_shares_the_descriptors():
    rng = np.random.default_rng(1)
    centres = rng.integers(0, 256, size=(40, 128))
    images = [np.clip(centres[rng.choice(40, 30)] + rng.integers(-3, 4, (30, 128)), 0, 255).astype(np.uint8)
              for _ in range(6)]
    fmap = FeatureMap([f"{k}.jpg" for k in range(6)], np.arange(7) * 30, np.zeros((180, 2), np.float32),
                      np.concatenate(images), np.full(180, -1), np.zeros((0, 3)))
    index = baseline.BagOfWords.fit(fmap, vocabulary_size=40, sample_descriptors=180, kmeans_iterations=20, seed=0)
    for k in range(6):
        assert index.query(images[k][:20], top_k=3)[0] == k
    assert len(index.query(images[0], top_k=10)) == 6


def test_report_puts_baseline_rows_beside_ensemble_rows(tmp_path):
    from sldstar.pipelines.report import collect, methods_table

    runs = {"sld": {"recall_5cm_5deg": 0.5, "median_trans_err_cm": 4.0, "median_rot_err_deg": 1.0,
                    "time_per_image_s": 0.3, "model_size_mb": 15.0},
            "sift": {"method": baseline.METHOD, "recall_5cm_5deg": 1.0, "median_trans_err_cm": 0.1,
                     "median_rot_err_deg": 0.02, "time_per_image_s": 2.0, "map_size_mb": 120.0},
            "public": {"recall_5cm_5deg": 0.6, "median_trans_err_cm": 3.0, "median_rot_err_deg": 0.8,
                       "time_per_image_s": 1.2, "model_size_mb": 15.0}}
    architectures = {"sld": "sldstar", "sift": "sldstar", "public": "sld_public"}
    for name, metrics in runs.items():
        run = tmp_path / name
        (run / ".hydra").mkdir(parents=True)
        (run / ".hydra" / "overrides.yaml").write_text("[]\n")
        (run / ".hydra" / "config.yaml").write_text(
            f"scene:\n  name: synthetic\nmodel:\n  architecture: {architectures[name]}\n")
        (run / "metrics.json").write_text(json.dumps(metrics))
    md, csv_text = methods_table(collect([tmp_path / "sld", tmp_path / "sift", tmp_path / "public"]))
    rows = [line.split(" | ") for line in md.splitlines()[2:]]
    # SLD* first within a scene; a trained public SLD is named by its architecture, not as SLD*
    assert [r[0].strip("| ") for r in rows] == ["SLD*", "SLD (public)", baseline.METHOD]
    assert rows[0][-1].strip(" |") == "15" and rows[2][-1].strip(" |") == "120"  # size: weights vs map
    assert rows[2][3] == "100.0" and rows[0][-2].strip() == "–"  # no CPU time measured for the ensemble
    assert csv_text.splitlines()[0].startswith("method,scene,job,recall_5cm_5deg")


def test_every_detector_architecture_has_a_method_name_in_the_report():
    from sldstar.models.detectors import DETECTORS
    from sldstar.pipelines.report import ARCHITECTURE_METHODS

    assert set(ARCHITECTURE_METHODS) == set(DETECTORS)
