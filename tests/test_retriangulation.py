"""Landmarks re-triangulated from the ensemble's detections: the geometry, the gate, and the evaluation's cache."""

import json

import numpy as np
import pytest

from sldstar.geometry import intrinsics_matrix, look_at, project
from sldstar.landmarks import retriangulation
from sldstar.landmarks.retriangulation import retriangulate

K = intrinsics_matrix(450.0, 440.0, 320.0, 176.0)


def _views(rng, num_views: int, centre: np.ndarray):
    """Cameras 2-3 m from ``centre`` on an arc, looking at it: (R (n, 3, 3), t (n, 3), K (n, 3, 3))."""
    poses = []
    for angle in np.linspace(-0.6, 0.6, num_views):
        eye = centre + 2.5 * np.array([np.sin(angle), -np.cos(angle), 0.2]) + rng.normal(0, 0.05, 3)
        poses.append(look_at(eye, centre, up=(0.0, 0.0, 1.0)))
    R, t = (np.stack(x) for x in zip(*poses, strict=True))
    return R, t, np.repeat(K[None], num_views, 0)


def _detections(true_xyz, R, t, Ks, rng, noise_px=0.3):
    uv = np.stack([project(true_xyz, R[i], t[i], Ks[i])[0] for i in range(len(R))])
    return uv + rng.normal(0.0, noise_px, uv.shape)


def test_the_point_moves_to_where_the_detections_agree_and_the_gate_keeps_other_landmarks_out():
    """Detections of the true points (0.3 px noise) and an SfM point 8 mm off: the re-triangulated point is within
    2 mm of the truth. One detection of a neighbouring landmark (30 px away) and one of a repeated texture are
    gated out; a landmark seen twice keeps its point."""
    rng = np.random.default_rng(3)
    true_xyz = rng.uniform(-0.4, 0.4, (4, 3))
    R, t, Ks = _views(rng, 10, np.zeros(3))
    uv = _detections(true_xyz, R, t, Ks, rng)
    detected = np.ones(uv.shape[:2], bool)
    uv[2, 0] += [30.0, 0.0]  # another landmark's blob
    uv[5, 1] += [-60.0, 40.0]  # a repeated texture
    detected[2:, 3] = False  # landmark 3: two views only
    sfm = true_xyz + rng.normal(0.0, 1.0, true_xyz.shape) * 0.008 / np.sqrt(3)
    before = np.linalg.norm(sfm - true_xyz, axis=1)
    result = retriangulate(sfm, uv, detected, R, t, Ks)
    after = np.linalg.norm(result.xyz - true_xyz, axis=1)
    assert np.all(after[:3] < 0.002) and np.all(before[:3] > 0.003)
    assert list(result.num_views) == [9, 9, 10, 0]
    np.testing.assert_array_equal(result.xyz[3], sfm[3])


def test_detections_far_from_the_sfm_point_leave_it_where_it_is():
    rng = np.random.default_rng(4)
    true_xyz = rng.uniform(-0.4, 0.4, (2, 3))
    R, t, Ks = _views(rng, 8, np.zeros(3))
    uv = _detections(true_xyz, R, t, Ks, rng)
    sfm = true_xyz.copy()
    sfm[1] += [0.0, 0.0, 0.05]  # 5 cm: ~9 px, beyond the 5 px gate in every view
    result = retriangulate(sfm, uv, np.ones(uv.shape[:2], bool), R, t, Ks)
    assert result.num_views[1] == 0 and np.array_equal(result.xyz[1], sfm[1])
    assert result.num_views[0] == 8


def test_shapes_that_do_not_agree_are_named():
    with pytest.raises(ValueError, match=r"retriangulate: .*do not agree"):
        retriangulate(np.zeros((3, 3)), np.zeros((4, 2, 2)), np.ones((4, 2), bool), np.zeros((4, 3, 3)),
                      np.zeros((4, 3)), np.zeros((4, 3, 3)))


def test_an_evaluation_on_retriangulated_landmarks_keeps_them_and_the_localizer_uses_them(tiny_ensemble, tmp_path,
                                                                                         monkeypatch, caplog):
    """landmarks=retriangulated: the first evaluation writes <ensemble>/landmarks/retriangulated-<hash>.npz and
    records the setting; a second one and Localizer.from_run read that file instead of triangulating again; a cut
    file is named and rebuilt."""
    from sldstar.localization.localizer import Localizer
    from sldstar.localization.settings import resolve_settings
    from sldstar.pipelines.localize import evaluate_ensemble

    ensemble_dir = tiny_ensemble.copy_to(tmp_path / "models")
    first = evaluate_ensemble(ensemble_dir, {"landmarks": "retriangulated"}, out_dir=tmp_path / "first",
                              progress=False)
    files = list((ensemble_dir / "landmarks").glob("retriangulated-*.npz"))
    assert len(files) == 1 and first["landmarks"] == "retriangulated"
    assert resolve_settings(tmp_path / "first").landmarks == "retriangulated"
    with np.load(files[0]) as z:
        xyz, num_views, sfm = z["xyz"], z["num_views"], z["sfm_xyz"]
    assert xyz.shape == sfm.shape == (40, 3)
    np.testing.assert_array_equal(xyz[num_views == 0], sfm[num_views == 0])

    # what a later evaluation must read back: the kept points, here moved by 1 cm so that they show
    kept = sfm + 0.01
    np.savez(files[0], xyz=kept, num_views=num_views, landmark_ids=z_ids(files[0]), sfm_xyz=sfm)

    def no_second_triangulation(*args, **kwargs):
        raise AssertionError("re-triangulated again instead of reading the kept points")

    monkeypatch.setattr(retriangulation, "retriangulate", no_second_triangulation)
    evaluate_ensemble(tmp_path / "first", out_dir=tmp_path / "again", progress=False)
    assert json.loads((tmp_path / "again" / "evaluation.json").read_text())["landmarks"] == "retriangulated"
    np.testing.assert_array_equal(Localizer.from_run(tmp_path / "again").ensemble.landmarks_xyz, kept)
    monkeypatch.undo()
    files[0].write_bytes(files[0].read_bytes()[:100])  # an interrupted write: named and rebuilt
    caplog.set_level("WARNING", logger="sldstar")
    evaluate_ensemble(tmp_path / "first", out_dir=tmp_path / "rebuilt", progress=False)
    assert f"{files[0]}: re-triangulated landmarks" in caplog.text
    with np.load(files[0]) as z:
        np.testing.assert_array_equal(z["xyz"], xyz)
    on_sfm = evaluate_ensemble(ensemble_dir, {"landmarks": "sfm"}, out_dir=tmp_path / "sfm", progress=False)
    assert on_sfm["landmarks"] == "sfm"
    np.testing.assert_array_equal(Localizer.from_run(tmp_path / "sfm").ensemble.landmarks_xyz, sfm)


def z_ids(path):
    with np.load(path) as z:
        return z["landmark_ids"]
