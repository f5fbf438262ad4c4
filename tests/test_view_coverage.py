"""View coverage: query cameras' distances to the training cameras, on hand-placed cameras, the prepare report of
the tiny scene and the per-image table of an evaluation."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sldstar.evaluation.view_coverage import (
    VIEW_COVERAGE_FILE,
    coverage_of_split,
    coverage_report,
    view_coverage,
)
from sldstar.geometry import look_at


def cameras(*eye_target):
    """Stacked cam_from_world R (n, 3, 3), t (n, 3) of cameras at eye looking at target."""
    poses = [look_at(np.array(eye, float), np.array(target, float)) for eye, target in eye_target]
    return np.stack([R for R, _ in poses]), np.stack([t for _, t in poses])


# three training cameras on the x axis: at 0 and 1 m looking along +y, at 3 m looking along -y
TRAIN = cameras(((0, 0, 0), (0, 5, 0)), ((1, 0, 0), (1, 5, 0)), ((3, 0, 0), (3, -5, 0)))


def test_distances_to_hand_placed_training_cameras():
    queries = cameras(((0.2, 0, 0), (0.2, 5, 0)),   # beside the first camera, looking its way
                      ((2.9, 0, 0), (2.9, 5, 0)),   # beside the third, looking against it: the second is the view
                      ((2.9, 0.4, 0), (20, 0.4, 0)),  # looking along +x: 90 deg from every training camera
                      ((1, 0, 0.5), (1, 5, 0.5 + 5 * np.tan(np.radians(29)))))  # tilted up 29 deg: within 30
    cov = view_coverage(*queries, *TRAIN)
    np.testing.assert_allclose(cov.nearest_camera_m, [0.2, 0.1, np.hypot(0.1, 0.4), 0.5], atol=1e-12)
    np.testing.assert_allclose(cov.nearest_view_m[[0, 1, 3]], [0.2, 1.9, 0.5], atol=1e-12)
    assert cov.nearest_view_m[2] == np.inf
    # the angle decides: at 28 deg the tilted query has no training camera looking its way; at 90 deg every
    # camera looking perpendicular or closer counts, so the third query's nearest camera is its view
    assert view_coverage(*queries, *TRAIN, max_angle_deg=28).nearest_view_m[3] == np.inf
    assert view_coverage(*queries, *TRAIN, max_angle_deg=90).nearest_view_m[2] == pytest.approx(np.hypot(0.1, 0.4))


def test_a_rigid_motion_of_the_world_changes_no_distance():
    rng = np.random.default_rng(0)
    R_q = Rotation.random(6, random_state=1).as_matrix()
    t_q = rng.normal(size=(6, 3))
    R_w, t_w = Rotation.random(random_state=2).as_matrix(), rng.normal(size=3)

    def moved(R, t):  # x_cam = R x + t with x = R_w^T (y - t_w) for world points y moved to R_w x + t_w
        return R @ R_w.T, t - np.einsum("nij,j->ni", R @ R_w.T, t_w)

    before = view_coverage(R_q, t_q, *TRAIN, max_angle_deg=60)
    after = view_coverage(*moved(R_q, t_q), *moved(*TRAIN), max_angle_deg=60)
    np.testing.assert_allclose(after.nearest_camera_m, before.nearest_camera_m, atol=1e-9)
    np.testing.assert_allclose(after.nearest_view_m, before.nearest_view_m, atol=1e-9)


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="max_angle_deg"):
        view_coverage(*TRAIN, *TRAIN, max_angle_deg=0)
    with pytest.raises(ValueError, match="at least one training camera"):
        view_coverage(*TRAIN, np.zeros((0, 3, 3)), np.zeros((0, 3)))


def test_prepare_writes_the_scene_report(tiny_prepared):
    scene = tiny_prepared.scene
    reports = scene.scene_dir / "reports"
    data = json.loads((reports / "view_coverage.json").read_text())
    assert data["max_angle_deg"] == 30
    text = (reports / "view_coverage.md").read_text()
    for split in ("val", "test"):
        ids = scene.split_indices(split)
        cov = coverage_of_split(scene, split)
        entry = data["splits"][split]
        assert entry["images"] == len(ids) and sorted(entry["per_image"]) == sorted(scene.image_names[j] for j in ids)
        got = np.array([[entry["per_image"][scene.image_names[j]][k] for k in ("nearest_camera_m", "nearest_view_m")]
                        for j in ids])
        np.testing.assert_allclose(got, np.stack([cov.nearest_camera_m, cov.nearest_view_m], 1))
        assert entry["nearest_camera"]["median_m"] == pytest.approx(np.median(cov.nearest_camera_m))
        assert f"| {split} | {len(ids)} |" in text
    # the same report as the function gives: the stage writes what it computes
    assert coverage_report(scene)[0] == text


def test_the_report_orders_the_farthest_views_and_counts_those_with_none(tiny_prepared, monkeypatch):
    from sldstar.evaluation import view_coverage as module

    scene = tiny_prepared.scene
    test_ids = scene.split_indices("test")
    far = np.linspace(0.1, 2.0, len(test_ids))[::-1].copy()
    far[1] = np.inf  # one image no training camera looks like
    fake = module.ViewCoverage(np.full(len(test_ids), 0.05), far, 30.0)
    monkeypatch.setattr(module, "coverage_of_split", lambda s, split, angle: fake)
    text, data = coverage_report(scene, splits=("test",), farthest=3)
    rows = [line for line in text.splitlines() if line.startswith("| test | ") and ".jpg" in line]
    assert [r.split(" | ")[1] for r in rows] == [scene.image_names[j] for j in test_ids[[1, 0, 2]]]
    assert rows[0].endswith("| none |")
    assert data["splits"]["test"]["nearest_view"]["none_within_angle"] == 1


def test_an_evaluation_writes_each_image_s_distances_beside_its_errors(tiny_ensemble):
    run_dir = tiny_ensemble.run_dir
    scene_split = json.loads((run_dir / "metrics.json").read_text())["split"]
    rows = [line.split() for line in (run_dir / VIEW_COVERAGE_FILE).read_text().splitlines()[1:]]
    poses = [line.split() for line in (run_dir / "poses.txt").read_text().splitlines()[1:]]
    assert [r[0] for r in rows] == [p[0] for p in poses]
    # the pose errors are those of poses.txt, to the last digit (both re-threshold to metrics.json's recalls); the
    # distances those of the scene's cameras
    assert [r[3:5] for r in rows] == [p[2:4] for p in poses]
    from sldstar.localization.ensemble import find_ensemble_dir
    from sldstar.pipelines.localize import ensemble_scene

    scene, _ = ensemble_scene(find_ensemble_dir(run_dir))
    cov = coverage_of_split(scene, scene_split)
    np.testing.assert_allclose([float(r[1]) for r in rows], cov.nearest_camera_m[:len(rows)], atol=1e-4)
    np.testing.assert_allclose([float(r[2]) for r in rows], cov.nearest_view_m[:len(rows)], atol=1e-4)


def test_the_configured_angle_reaches_the_report_and_null_writes_none(tiny_prepared, tmp_path):
    import shutil

    from conftest import compose_config

    from sldstar.pipelines.prepare import prepare_from_config

    src, name = tiny_prepared.scene.root, tiny_prepared.scene.name
    for rel in (name, f"indoor6-colmap/{name}-tr", f"ground_truth/{name}"):
        shutil.copytree(src / rel, tmp_path / rel)
    base = [f"paths.data_dir={tmp_path}", "scene=synthetic_tiny", "prepare.pictures=false"]
    prepared = prepare_from_config(compose_config("prepare", [*base, "prepare.view_coverage_angle_deg=45"]))
    report = prepared.scene.scene_dir / "reports" / "view_coverage.json"
    data = json.loads(report.read_text())
    cov = coverage_of_split(prepared.scene, "test", 45)
    assert data["max_angle_deg"] == 45
    np.testing.assert_allclose([v["nearest_view_m"] for v in data["splits"]["test"]["per_image"].values()],
                               cov.nearest_view_m)
    report.unlink()
    prepare_from_config(compose_config("prepare", [*base, "prepare.view_coverage_angle_deg=null"]))
    assert not report.exists()


def test_test_views_beyond_every_val_view_are_named(tiny_prepared, monkeypatch):
    from sldstar.evaluation import view_coverage as module
    from sldstar.evaluation.view_coverage import beyond_val_views

    assert list(beyond_val_views(np.array([0.2, 0.5]), np.array([0.6, 0.5, np.inf, 0.1]))) == [0, 2]
    assert len(beyond_val_views(np.array([0.2, np.inf]), np.array([0.6, np.inf]))) == 0
    scene = tiny_prepared.scene
    n_val, n_test = len(scene.split_indices("val")), len(scene.split_indices("test"))
    val = np.full(n_val, 0.3)
    test = np.full(n_test, 0.1)
    test[-1] = 0.9
    fake = {"val": module.ViewCoverage(val, val, 30.0), "test": module.ViewCoverage(test, test, 30.0)}
    monkeypatch.setattr(module, "coverage_of_split", lambda s, split, angle: fake[split])
    text, data = coverage_report(scene)
    last_test = scene.image_names[scene.split_indices("test")[-1]]
    assert data["test_beyond_val"] == {"val_farthest_view_m": 0.3, "images": [last_test]}
    assert f"1 of the {n_test} test images are farther from a training view than every val image" in text
    test[-1] = 0.2
    assert "No test image is farther" in coverage_report(scene)[0]
