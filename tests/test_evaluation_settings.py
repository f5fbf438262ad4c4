"""One run, one answer: a run carries the settings it was evaluated with, and localize.py / Localizer.from_run use
them unless told otherwise; the evaluation times decoding and writes its poses as a COLMAP model."""

import json
import time

import numpy as np
import pytest
from conftest import compose_config
from omegaconf import OmegaConf
from PIL import Image

from sldstar.localization.detections import DetectionConfig
from sldstar.localization.settings import (
    SETTINGS_FILE,
    EvaluationSettings,
    EvaluationSettingsError,
    resolve_settings,
    solver_group_keys,
)
from sldstar.localization.solver import SolverConfig
from sldstar.pipelines.localize import requested_settings
from sldstar.scene.indoor6 import Indoor6Scene

# what two evaluations of the same detections may differ in: how long they took and what the process held
UNREPEATABLE = ("time_decode_s", "time_network_s", "time_detection_s", "time_solver_s", "time_per_image_s",
                "timed_images", "peak_memory_mb", "peak_memory_from_earlier_work", "predictions_cached")


def _localize_cfg(run_dir, *overrides):
    return compose_config("localize", [f"run_dir={run_dir}", *overrides])


def _recorded(tmp_path) -> EvaluationSettings:
    """A folder that records non-default settings in every group of keys."""
    settings = EvaluationSettings(solver=SolverConfig(ransac_threshold_px=8.0, weight_exponent=1.0),
                                  detection=DetectionConfig(threshold=0.2, window=5), split="val",
                                  inference="batched")
    settings.write(tmp_path)
    return settings


def test_the_defaults_are_the_prosac_group_and_localize_yaml_lists_its_keys():
    """EvaluationSettings() is solver=prosac (what a folder without settings would have been evaluated with), and
    conf/localize.yaml leaves every key of the group to the run."""
    prosac = OmegaConf.to_container(compose_config("localize", ["run_dir=x", "solver=prosac"]).solver)
    assert EvaluationSettings().solver_group() == prosac
    assert set(prosac) == set(solver_group_keys())
    cfg = _localize_cfg("x")
    assert set(cfg.solver) == set(prosac)
    assert all(OmegaConf.is_missing(cfg.solver, k) for k in cfg.solver)
    assert all(OmegaConf.is_missing(cfg, k) for k in ("split", "inference", "max_images"))


def test_the_run_fills_what_the_command_line_leaves_unset(tmp_path):
    recorded = _recorded(tmp_path)
    assert resolve_settings(tmp_path, requested_settings(_localize_cfg(tmp_path))) == recorded

    one_key = resolve_settings(tmp_path, requested_settings(_localize_cfg(tmp_path, "solver.window=3")))
    assert one_key.detection.window == 3
    assert one_key.solver == recorded.solver and one_key.detection.threshold == recorded.detection.threshold

    top = resolve_settings(tmp_path, requested_settings(_localize_cfg(tmp_path, "split=test", "max_images=2")))
    assert (top.split, top.max_images, top.inference) == ("test", 2, "batched")

    # a group replaces the run's solver settings as a whole (here the run's 8 px and e = 1 too), keys after it
    # apply on top
    group = resolve_settings(tmp_path, requested_settings(
        _localize_cfg(tmp_path, "solver=official", "solver.official_iterations=10")))
    official = OmegaConf.to_container(compose_config("localize", ["run_dir=x", "solver=official"]).solver)
    assert group.solver_group() == {**official, "official_iterations": 10}
    assert group.split == "val"  # not a solver key: still the run's


def test_an_older_folder_is_read_through_its_training_config(tmp_path):
    cfg = compose_config("train", ["solver.window=7", "eval_split=val"])
    (tmp_path / "config.yaml").write_text(OmegaConf.to_yaml(cfg, resolve=True))  # an ensemble folder's
    settings = resolve_settings(tmp_path)
    assert settings.detection.window == 7 and settings.split == "val"
    assert settings.solver_group() == OmegaConf.to_container(cfg.solver)


def test_a_record_from_before_the_inlier_schedule_and_the_landmark_points_reads_as_it_ran(tmp_path):
    """evaluation.json written before solver.refine_threshold_factors, ransac_samplers and landmarks: its runs
    re-selected the inliers at the RANSAC threshold only, after one PROSAC, on the SfM points, so the record resolves
    to [], [prosac] and sfm (its figures come out again), while new runs get the schedule."""
    recorded = _recorded(tmp_path).to_dict()
    del recorded["solver"]["refine_threshold_factors"], recorded["landmarks"], recorded["solver"]["ransac_samplers"]
    (tmp_path / SETTINGS_FILE).write_text(json.dumps(recorded))
    assert resolve_settings(tmp_path).solver.refine_threshold_factors == []
    assert resolve_settings(tmp_path).solver.ransac_samplers == ["prosac"]  # one PROSAC, as every run before the key
    both = resolve_settings(tmp_path, requested_settings(
        _localize_cfg(tmp_path, "solver.ransac_samplers=[prosac,uniform]")))
    assert both.solver.ransac_samplers == ["prosac", "uniform"] and both.solver.refine_threshold_factors == []
    assert resolve_settings(tmp_path).landmarks == "sfm"
    assert resolve_settings(tmp_path, {"landmarks": "retriangulated"}).landmarks == "retriangulated"
    assert list(SolverConfig().refine_threshold_factors) == [4.0, 3.0, 2.0, 1.5]
    override = {"solver": {"refine_threshold_factors": [2.0]}}
    assert resolve_settings(tmp_path, override).solver.refine_threshold_factors == [2.0]


def test_a_folder_without_settings_needs_them_all(tmp_path):
    with pytest.raises(EvaluationSettingsError, match=r"records no evaluation settings .*solver=prosac"):
        resolve_settings(tmp_path, requested_settings(_localize_cfg(tmp_path, "solver.window=3")))
    full = requested_settings(_localize_cfg(tmp_path, "solver=prosac", "split=test", "inference=sequential",
                                            "max_images=null"))
    assert resolve_settings(tmp_path, full) == EvaluationSettings()


def test_unknown_or_bad_settings_name_the_file(tmp_path):
    (tmp_path / SETTINGS_FILE).write_text(json.dumps({"split": "test", "solver": {"windw": 5}}))
    with pytest.raises(EvaluationSettingsError, match=r"evaluation.json.*solver.windw"):
        resolve_settings(tmp_path)
    (tmp_path / SETTINGS_FILE).write_text(json.dumps({"split": "test", "solver": {"window": 4}}))
    with pytest.raises(EvaluationSettingsError, match=r"evaluation.json.*solver.window must be an odd"):
        resolve_settings(tmp_path)


def test_localize_on_a_trained_run_reproduces_its_metrics(trained, tmp_path, monkeypatch):
    """`python src/localize.py run_dir=<run>` with nothing else gives the metrics.json train.py wrote, key for key
    (the run's window 5 / 8 px / threshold 0 are not the solver group's 17 / 4 px / 0.3)."""
    from sldstar.pipelines.localize import run

    cfg, _, run_dir = trained
    written = json.loads((run_dir / "metrics.json").read_text())
    assert written["num_detections"] > 0 and written["num_images"] - written["num_failures"] > 0
    assert (written["solver"]["window"], written["solver"]["detection_threshold"]) != (17, 0.3)
    monkeypatch.chdir(tmp_path)  # the Hydra run folder, without Hydra
    recall = run(_localize_cfg(run_dir))
    again = json.loads((tmp_path / "metrics.json").read_text())
    assert again["predictions_cached"]  # the same detection settings: the run's cached detections
    assert recall == written["recall_5cm_5deg"]
    assert set(again) == set(written)
    for key in sorted(set(written) - set(UNREPEATABLE)):
        assert again[key] == pytest.approx(written[key], nan_ok=True), key
    # the same images, successes, detection and inlier counts; poses equal up to the float noise of the refinement
    # (its BLAS sums depend on the threads it runs with)
    ours, theirs = (np.genfromtxt(p / "poses.txt", dtype=None, encoding=None) for p in (tmp_path, run_dir))
    assert [tuple(r)[:2] + tuple(r)[4:6] for r in ours] == [tuple(r)[:2] + tuple(r)[4:6] for r in theirs]
    numbers = [f for f in ours.dtype.names if f not in ours.dtype.names[:2] + ours.dtype.names[4:6]]
    for f in numbers:
        np.testing.assert_allclose(ours[f], theirs[f], rtol=1e-5, atol=2e-4, err_msg=f)  # errors have 4 decimals
    # the localize output is a run folder of its own: evaluating it again gives the same settings
    assert resolve_settings(tmp_path) == resolve_settings(run_dir) == EvaluationSettings.from_train_config(cfg)


def test_localizer_from_run_uses_the_run_settings(trained):
    from sldstar.localization.localizer import Localizer

    cfg, _, run_dir = trained
    loc = Localizer.from_run(run_dir)
    assert loc.detection == {"threshold": 0.0, "window": cfg.solver.window, "method": cfg.solver.detection_method,
                             "refine_scales": tuple(cfg.solver.refine_scales),
                             "candidate_scales": tuple(cfg.solver.candidate_scales)}
    assert loc.solver == EvaluationSettings.from_train_config(cfg).solver
    assert loc.solver.ransac_threshold_px == cfg.solver.ransac_threshold_px != SolverConfig().ransac_threshold_px
    changed = Localizer.from_run(run_dir, window=3, solver={"weight_exponent": 1.0})
    assert changed.detection["window"] == 3 and changed.detection["threshold"] == 0.0
    assert changed.solver.weight_exponent == 1.0
    assert changed.solver.ransac_threshold_px == cfg.solver.ransac_threshold_px
    # without a run: the detection settings its members were validated with (their checkpoints), which validate at
    # the native input only
    assert Localizer(loc.ensemble).detection == {**loc.detection, "refine_scales": (), "candidate_scales": ()}


def test_refine_scales_move_positions_not_detections_and_key_their_own_cache(trained, tmp_path):
    """solver.refine_scales: the run's detections (the same landmarks in every image, the native input decides),
    other positions, a cache of their own, recorded in evaluation.json; the Localizer takes the key too."""
    from sldstar.localization.localizer import Localizer
    from sldstar.pipelines.localize import evaluate_ensemble

    cfg, _, run_dir = trained
    native = evaluate_ensemble(run_dir, {"solver": {"refine_scales": []}}, out_dir=tmp_path / "native", progress=False)
    m = evaluate_ensemble(run_dir, {"solver": {"refine_scales": [1.5]}}, out_dir=tmp_path, progress=False)
    assert not m["predictions_cached"]  # another key than any detections before
    assert json.loads((tmp_path / "evaluation.json").read_text())["solver"]["refine_scales"] == [1.5]
    assert resolve_settings(tmp_path).detection.refine_scales == (1.5,)
    assert m["num_detections"] == native["num_detections"]
    assert m["median_pixel_err_visible_px"] != native["median_pixel_err_visible_px"]
    again = evaluate_ensemble(tmp_path, out_dir=tmp_path / "again", progress=False)
    assert again["predictions_cached"] and again["recall_5cm_5deg"] == m["recall_5cm_5deg"]

    scene = Indoor6Scene(cfg.scene.root, cfg.scene.name)
    plain, refining = (Localizer.from_run(run_dir, refine_scales=f, candidate_scales=[]) for f in ([], [1.5]))
    moved = []
    for j in scene.split_indices("test"):
        frame = scene.frames[j]
        image = np.asarray(Image.open(scene.image_path(frame.name)).convert("RGB"))
        native, refined = plain.localize(image, frame.K), refining.localize(image, frame.K)
        np.testing.assert_array_equal(refined.landmark_ids, native.landmark_ids)
        moved.append(not np.array_equal(refined.uv, native.uv))
    assert any(moved)


def test_candidate_scales_add_matches_not_detections_and_key_their_own_cache(trained, tmp_path):
    """solver.candidate_scales: the run's detections and their metrics unchanged, more matches given to the solver
    (poses.txt counts them), a cache of their own, recorded in evaluation.json; the Localizer takes the key too."""
    from sldstar.localization.localizer import Localizer
    from sldstar.pipelines.localize import evaluate_ensemble

    cfg, _, run_dir = trained
    plain = {"refine_scales": [], "candidate_scales": []}
    native = evaluate_ensemble(run_dir, {"solver": plain}, out_dir=tmp_path / "native", progress=False)
    m = evaluate_ensemble(run_dir, {"solver": {**plain, "candidate_scales": [1.5]}}, out_dir=tmp_path,
                          progress=False)
    assert not m["predictions_cached"]
    assert json.loads((tmp_path / "evaluation.json").read_text())["solver"]["candidate_scales"] == [1.5]
    assert resolve_settings(tmp_path).detection.candidate_scales == (1.5,)
    assert m["num_detections"] == native["num_detections"]
    assert m["median_pixel_err_visible_px"] == native["median_pixel_err_visible_px"]
    assert native["candidates_per_image"] == 0 < m["candidates_per_image"]
    matches = np.loadtxt(tmp_path / "poses.txt", usecols=4)  # the correspondences given to the solver
    detections = np.loadtxt(tmp_path / "native" / "poses.txt", usecols=4)
    assert matches.mean() == pytest.approx(detections.mean() + m["candidates_per_image"])
    again = evaluate_ensemble(tmp_path, out_dir=tmp_path / "again", progress=False)
    assert again["predictions_cached"] and again["candidates_per_image"] == m["candidates_per_image"]
    assert (tmp_path / "again" / "poses.txt").read_text() == (tmp_path / "poses.txt").read_text()

    scene = Indoor6Scene(cfg.scene.root, cfg.scene.name)
    base, more = (Localizer.from_run(run_dir, refine_scales=[], candidate_scales=f) for f in ([], [1.5]))
    added = []
    for j in scene.split_indices("test"):
        frame = scene.frames[j]
        image = np.asarray(Image.open(scene.image_path(frame.name)).convert("RGB"))
        a, b = base.localize(image, frame.K), more.localize(image, frame.K)
        # the detections first, as without candidates, then the candidates: landmarks detected elsewhere
        np.testing.assert_array_equal(b.landmark_ids[:len(a.landmark_ids)], a.landmark_ids)
        np.testing.assert_array_equal(b.uv[:len(a.uv)], a.uv)
        added.append(len(b.landmark_ids) - len(a.landmark_ids))
    assert min(added) >= 0 and max(added) > 0


def test_time_per_image_includes_decoding(trained, tmp_path, monkeypatch):
    """A slow decoder shows in time_decode_s and in time_per_image_s (the official images/s includes it)."""
    from sldstar.data import image_cache
    from sldstar.pipelines.localize import evaluate_ensemble

    decode = image_cache.load_resized_image

    def slow_decode(*args, **kwargs):
        time.sleep(0.05)
        return decode(*args, **kwargs)

    monkeypatch.setattr(image_cache, "load_resized_image", slow_decode)
    m = evaluate_ensemble(trained[2], out_dir=tmp_path, progress=False)
    assert m["time_decode_s"] >= 0.05
    assert m["time_per_image_s"] >= 0.05 + m["time_network_s"]


def test_estimated_poses_open_as_a_colmap_model(trained):
    """poses_colmap/ is a COLMAP text model that pycolmap reads back with the poses of poses.txt."""
    import pycolmap
    from scipy.spatial.transform import Rotation

    from sldstar.scene.indoor6 import Indoor6Scene

    cfg, _, run_dir = trained
    folder = run_dir / "poses_colmap"
    assert {"cameras.txt", "images.txt", "points3D.txt"} <= {p.name for p in folder.iterdir()}
    rows = [line.split() for line in (run_dir / "poses.txt").read_text().splitlines()[1:]]
    solved = {r[0]: np.array(r[6:], float) for r in rows if r[1] == "1"}
    assert solved, "no pose solved: nothing to compare"
    rec = pycolmap.Reconstruction(str(folder))
    assert rec.num_points3D() == 0 and {im.name for im in rec.images.values()} == set(solved)
    scene = Indoor6Scene(cfg.paths.data_dir, cfg.scene.name)
    for image in rec.images.values():
        q, t = solved[image.name][:4], solved[image.name][4:]
        pose = image.cam_from_world().matrix()
        R = Rotation.from_quat([*q[1:], q[0]]).as_matrix()
        np.testing.assert_allclose(pose[:, :3], R, atol=1e-7)
        np.testing.assert_allclose(pose[:, 3], t, atol=1e-7)
        frame = scene.frames[scene.image_names.index(image.name)]
        np.testing.assert_allclose(image.camera.calibration_matrix(), frame.K)
        assert (image.camera.width, image.camera.height) == (frame.width, frame.height)


def test_overrides_from_dotlist_nests_keys_and_parses_values():
    from sldstar.localization.settings import overrides_from_dotlist

    assert overrides_from_dotlist(["solver.window=5", "solver.detection_method=quadratic", "split=val",
                                   "max_images=null"]) == \
        {"solver": {"window": 5, "detection_method": "quadratic"}, "split": "val", "max_images": None}
