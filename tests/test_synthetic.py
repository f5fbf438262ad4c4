"""Tests of the synthetic scene generator (sldstar.scene.synthetic).

Most tests share one tiny scene (1 room, 2 train + 1 val + 1 test session x 4 images at 160x120, oracle SfM)
generated once per module. The real-SfM test renders a slightly larger scene (SIFT needs pixels).
Ground-truth quantities are recomputed independently from the files on disk (ray casting the GT mesh with
the poses and intrinsics read back), not taken from the generator's internals.
"""

from __future__ import annotations

import json
import pickle
import re
import warnings
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest

from sldstar.geometry import camera_center, project
from sldstar.scene.colmap import read_model
from sldstar.scene.indoor6 import Indoor6Scene, read_depth
from sldstar.scene.synthetic import (
    CONFIG_FILE,
    SyntheticConfigError,
    SyntheticSceneConfig,
    generate_scene,
    ground_truth_dir,
    ground_truth_mesh_path,
    load_generation_report,
    load_lighting,
    scene_config_hash,
)
from sldstar.scene.synthetic.__main__ import main as cli_main
from sldstar.scene.synthetic.depth import simulate_monocular_depth
from sldstar.scene.synthetic.render import pixel_rays
from sldstar.scene.synthetic.textures import MATERIALS, make_texture

TINY = dict(num_rooms=1, num_train_sessions=2, num_val_sessions=1, num_test_sessions=1,
            images_per_train_session=4, images_per_eval_session=4, width=160, height=120,
            texels_per_metre=60, furniture_per_room=[3, 4], sfm="oracle", oracle_num_points=1500)


def tiny_config(**overrides) -> SyntheticSceneConfig:
    return SyntheticSceneConfig(**{**TINY, **overrides})


def generate_quietly(cfg, root, name, **kw):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*ORACLE SfM.*")
        return generate_scene(cfg, root, name, progress=False, **kw)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic")
    cfg = tiny_config()
    return cfg, generate_quietly(cfg, root, "tiny")


def mesh_depth(mesh_path: Path, scene: Indoor6Scene, index: int) -> np.ndarray:
    """True z-depth (H, W) at the pixel centres of image ``index``, ray cast from the files on disk."""
    frame = scene.frames[index]
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(mesh_path))))
    W, H = frame.width, frame.height
    xx, yy = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d_cam = np.stack([xx, yy, np.ones_like(xx)], -1) @ np.linalg.inv(frame.K).T  # z = 1
    d_world = d_cam @ frame.R
    rays = np.concatenate([np.broadcast_to(camera_center(frame.R, frame.t), d_world.shape), d_world], -1)
    return rc.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()


# ----------------------------------------------------------------------------------------------
# Layout
# ----------------------------------------------------------------------------------------------


def test_indoor6_layout_files_exist_and_read_back(tiny):
    cfg, scene = tiny
    scene.validate()
    n = cfg.num_sessions * 4
    assert scene.num_images == n
    assert scene.image_names == [f"image-{k:06d}.color.jpg" for k in range(n)]
    for name in scene.image_names:
        stem = scene.images_dir / name[: -len("color.jpg")]
        assert Path(f"{stem}pose.txt").is_file() and Path(f"{stem}intrinsics.txt").is_file()
        img = cv2.imread(str(scene.image_path(name)))
        assert img.shape == (cfg.height, cfg.width, 3)
        depth = read_depth(scene.mono_depth_path(name))
        assert depth.shape == (cfg.height, cfg.width) and depth.dtype == np.float32
    f_expected = 0.5 * cfg.width / np.tan(np.radians(cfg.hfov_deg) / 2)
    sessions = []
    for frame in scene.frames:
        intr = frame.intrinsics
        assert (intr.width, intr.height) == (cfg.width, cfg.height)
        assert intr.f == pytest.approx(f_expected, abs=1e-5)
        assert (intr.cx, intr.cy) == (cfg.width / 2, cfg.height / 2)
        assert re.fullmatch(r"\d+-frame\d{6}\.jpg", intr.colmap_name), intr.colmap_name
        sessions.append(intr.session)
    assert sessions == sorted(sessions) and len(set(sessions)) == cfg.num_sessions
    # Splits: train = training sessions, then val, then test; *_idx = position in the sorted image list.
    with open(scene.split_path, "rb") as fh:
        split = pickle.load(fh)
    assert split["train_idx"] == list(range(8)) and split["val_idx"] == [8, 9, 10, 11]
    assert split["test_idx"] == [12, 13, 14, 15]
    for s in ("train", "val", "test"):
        assert split[s] == [scene.image_names[i] for i in split[f"{s}_idx"]]
        listed = (scene.scene_dir / f"{scene.name}_{s}.txt").read_text().split()
        assert listed == split[s]
    # COLMAP model of the train images: session-prefixed names, same intrinsics and poses as the files.
    model = read_model(scene.colmap_dir(train_only=True))
    train_names = {scene.frames[i].intrinsics.colmap_name: scene.frames[i] for i in split["train_idx"]}
    assert set(model.image_names) == set(train_names)
    for k, name in enumerate(model.image_names):
        frame = train_names[name]
        np.testing.assert_allclose(model.K[k], frame.K, atol=1e-6)
        np.testing.assert_allclose(model.R[k], frame.R, atol=1e-7)
        np.testing.assert_allclose(model.t[k], frame.t, atol=1e-7)
    # Ground truth is kept apart from the scene folder.
    assert ground_truth_mesh_path(scene.root, scene.name).is_file()
    assert not any(p.suffix == ".ply" for p in scene.scene_dir.rglob("*"))
    marker = json.loads((scene.scene_dir / CONFIG_FILE).read_text())
    assert marker["hash"] == scene_config_hash(cfg) and marker["config"] == cfg.to_dict()
    assert not list(scene.root.glob(".*generating*"))  # no temporary folder left behind


def test_pixel_rays_pass_through_colmap_pixel_centres():
    K = np.array([[100.0, 0, 40.0], [0, 100.0, 30.0], [0, 0, 1]])
    ang = 0.3
    R = np.array([[np.cos(ang), 0, np.sin(ang)], [0, 1, 0], [-np.sin(ang), 0, np.cos(ang)]])
    t = np.array([0.2, -0.1, 0.5])
    origins, dirs = pixel_rays(K, R, t, 80, 60, supersample=1)
    points = (origins + 2.5 * dirs).reshape(-1, 3)  # depth 2.5 m, since the camera-frame z of dirs is 1
    uv, z = project(points, R, t, K)
    xx, yy = np.meshgrid(np.arange(80) + 0.5, np.arange(60) + 0.5)
    np.testing.assert_allclose(uv, np.stack([xx.ravel(), yy.ravel()], 1), atol=1e-9)
    np.testing.assert_allclose(z, 2.5, atol=1e-12)
    _, dirs2 = pixel_rays(K, R, t, 80, 60, supersample=2)
    uv2, _ = project((origins[0, 0] + dirs2[:2, :2].reshape(-1, 3)), R, t, K)
    np.testing.assert_allclose(uv2, [[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]], atol=1e-9)


# ----------------------------------------------------------------------------------------------
# Determinism and caching
# ----------------------------------------------------------------------------------------------

SMALL = dict(num_train_sessions=1, num_val_sessions=0, images_per_train_session=3, images_per_eval_session=2,
             width=128, height=96, texels_per_metre=40)


def scene_bytes(scene: Indoor6Scene) -> dict[str, bytes]:
    files = sorted(scene.images_dir.iterdir()) + sorted(scene.depth_dir.iterdir())
    return {p.name: p.read_bytes() for p in files}


def test_same_seed_gives_identical_files_and_another_seed_differs(tmp_path):
    a = generate_quietly(tiny_config(**SMALL), tmp_path / "a", "s")
    b = generate_quietly(tiny_config(**SMALL), tmp_path / "b", "s", workers=1)  # threads change nothing
    c = generate_quietly(tiny_config(**SMALL, seed=1), tmp_path / "c", "s")
    files_a, files_b, files_c = scene_bytes(a), scene_bytes(b), scene_bytes(c)
    assert files_a.keys() == files_b.keys() == files_c.keys()
    assert files_a == files_b
    for name in files_a:
        if name.endswith((".jpg", ".pose.txt", ".npy")):
            assert files_a[name] != files_c[name], name
    assert ground_truth_mesh_path(a.root, "s").read_bytes() == ground_truth_mesh_path(b.root, "s").read_bytes()


def test_cache_hit_does_no_work_and_config_change_regenerates(tiny, tmp_path, monkeypatch):
    cfg = tiny_config(**SMALL)
    scene = generate_quietly(cfg, tmp_path, "s")
    marker = scene.scene_dir / CONFIG_FILE
    image = scene.image_path(scene.image_names[0])
    stamps = (marker.stat().st_mtime_ns, image.stat().st_mtime_ns)

    import sldstar.scene.synthetic.generate as gen

    def fail(*args, **kwargs):
        raise AssertionError("a cache hit must not generate anything")

    monkeypatch.setattr(gen, "_generate_into", fail)
    again = generate_quietly(cfg, tmp_path, "s")
    assert again.scene_dir == scene.scene_dir
    assert (marker.stat().st_mtime_ns, image.stat().st_mtime_ns) == stamps

    # A regeneration that dies half-way leaves the old, complete scene as it was and no temporary folder.
    def crash(cfg, tmp_root, name, progress, **kwargs):
        (tmp_root / name / "images").mkdir(parents=True)
        (tmp_root / name / "images" / "image-000000.color.jpg").write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(gen, "_generate_into", crash)
    with pytest.raises(KeyboardInterrupt):
        generate_quietly(tiny_config(**SMALL, jpeg_quality=80), tmp_path, "s")
    assert (marker.stat().st_mtime_ns, image.stat().st_mtime_ns) == stamps
    assert gen.is_generated(cfg, tmp_path, "s")
    assert not list(tmp_path.glob(".*generating*"))

    monkeypatch.undo()
    changed = tiny_config(**SMALL, jpeg_quality=80)
    regenerated = generate_quietly(changed, tmp_path, "s")
    stored = json.loads((regenerated.scene_dir / CONFIG_FILE).read_text())
    assert stored["hash"] == scene_config_hash(changed) != scene_config_hash(cfg)
    assert image.stat().st_mtime_ns != stamps[1]
    assert gen.is_generated(changed, tmp_path, "s") and not gen.is_generated(cfg, tmp_path, "s")
    assert not list(tmp_path.glob(".*generating*")) and not list(tmp_path.glob("*/.old-*"))


# ----------------------------------------------------------------------------------------------
# Depth, lighting, trajectories
# ----------------------------------------------------------------------------------------------


def test_monocular_depth_is_an_affine_distortion_of_the_true_depth(tiny):
    cfg, scene = tiny
    mesh = ground_truth_mesh_path(scene.root, scene.name)
    truth = json.loads((ground_truth_dir(scene.root, scene.name) / "depth_affine.json").read_text())
    expected_rel = np.hypot(cfg.depth_noise_rel, cfg.depth_lowfreq_rel)
    fitted = []
    for k in (0, 5, 13):
        d_true = mesh_depth(mesh, scene, k)
        d_mono = read_depth(scene.mono_depth_path(scene.image_names[k])).astype(np.float64)
        assert np.all(np.isfinite(d_true))
        A = np.stack([d_mono.ravel(), np.ones(d_mono.size)], 1)
        (a, b), *_ = np.linalg.lstsq(A, d_true.ravel(), rcond=None)
        rel = (a * d_mono.ravel() + b - d_true.ravel()) / d_true.ravel()
        # At the noise level: not exact (noise is there), not worse than the configured noise.
        assert 0.25 * expected_rel < rel.std() < 1.3 * expected_rel, (k, rel.std())
        gt = truth[scene.image_names[k]]
        assert a == pytest.approx(gt["a"], rel=0.08) and b == pytest.approx(gt["b"], abs=0.08)
        assert cfg.depth_scale_range[0] <= gt["a"] <= cfg.depth_scale_range[1]
        fitted.append((a, b))
    fitted = np.array(fitted)
    assert np.ptp(fitted[:, 0]) > 0.02 and np.ptp(fitted[:, 1]) > 0.01  # a, b differ between images


def test_simulated_depth_without_noise_is_exactly_affine():
    cfg = SyntheticSceneConfig(depth_noise_rel=0.0, depth_lowfreq_rel=0.0)
    d = np.random.default_rng(0).uniform(0.5, 4.0, (30, 40)).astype(np.float32)
    mono, a, b = simulate_monocular_depth(d, cfg, np.random.default_rng(1))
    np.testing.assert_allclose(a * mono.astype(np.float64) + b, d, rtol=1e-5)
    with pytest.raises(ValueError, match="finite"):
        simulate_monocular_depth(np.full((4, 4), np.inf), cfg, np.random.default_rng(1))


def test_test_session_lighting_differs_from_every_training_session(tiny):
    cfg, scene = tiny
    lightings = load_lighting(scene.root, scene.name)
    assert [lt.split for lt in lightings] == ["train", "train", "val", "test"]
    assert [lt.session_id for lt in lightings] == sorted({f.intrinsics.session for f in scene.frames})
    test = lightings[-1]
    train = [lt for lt in lightings if lt.split == "train"]
    assert any(not light.on for light in test.lights)  # one light switched off
    for tr in train:
        assert all(light.on for light in tr.lights)
        assert 2 <= len(tr.lights) <= 3 * cfg.num_rooms
        dist = np.linalg.norm(test.positions()[:, None] - tr.positions()[None], axis=-1)
        assert dist.min() >= cfg.min_test_light_offset - 1e-9
        test_colours = np.array([light.colour for light in test.lights])
        train_colours = np.array([light.colour for light in tr.lights])
        assert np.abs(test_colours[:, None] - train_colours[None]).max(axis=-1).min() > 0.02
        assert tr.exposure != test.exposure and tr.ambient_colour != test.ambient_colour
    for a in range(len(train)):
        for b in range(a + 1, len(train)):
            assert not np.allclose(train[a].positions(), train[b].positions())


def test_trajectories_stay_in_free_space_and_look_at_the_scene(tiny):
    cfg, scene = tiny
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(
        o3d.io.read_triangle_mesh(str(ground_truth_mesh_path(scene.root, scene.name))))
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    R, t = scene.poses()
    centres = np.stack([camera_center(r, tt) for r, tt in zip(R, t, strict=True)])
    clearance = rc.compute_distance(o3d.core.Tensor(centres.astype(np.float32))).numpy()
    assert clearance.min() >= cfg.camera_clearance - 0.06
    lo, hi = cfg.eye_height_range
    assert np.all((centres[:, 2] >= lo - 1e-6) & (centres[:, 2] <= hi + 1e-6))
    # In free space, not inside a closed piece of furniture: every surface seen from the camera shows its
    # front side (mesh normals point out of solids), in all directions.
    dirs = np.random.default_rng(0).normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    for c in centres:
        rays = np.concatenate([np.broadcast_to(c, dirs.shape), dirs], 1).astype(np.float32)
        hit = rc.cast_rays(o3d.core.Tensor(rays))
        assert np.all(np.isfinite(hit["t_hit"].numpy()))  # closed world
        facing = np.sum(hit["primitive_normals"].numpy() * dirs, axis=1) < 0
        assert facing.mean() > 0.99
    pitch = np.degrees(np.arcsin(R[:, 2, 2]))  # optical axis (third row of R) elevation
    assert np.all((pitch >= cfg.max_pitch_deg[0] - 8) & (pitch <= cfg.max_pitch_deg[1] + 8))
    for k in range(scene.num_images):
        depth = mesh_depth(ground_truth_mesh_path(scene.root, scene.name), scene, k)
        frame = scene.frames[k]
        rows = np.arange(frame.height)[:, None] + 0.5
        cols = np.arange(frame.width)[None, :] + 0.5
        rays_z = (np.stack(np.broadcast_arrays(cols, rows, np.ones_like(cols * rows)), -1)
                  @ np.linalg.inv(frame.K).T @ frame.R)[..., 2]
        hit_z = camera_center(frame.R, frame.t)[2] + depth * rays_z
        assert np.mean(hit_z < 0.01) < 0.6, k  # never staring at a blank floor
        assert 0.5 < np.median(depth) < 6.0, k
    # Smooth hand-held motion within a session: small steps between consecutive frames.
    for s in sorted({f.intrinsics.session for f in scene.frames}):
        idx = [f.index for f in scene.frames if f.intrinsics.session == s]
        steps = np.linalg.norm(np.diff(centres[idx], axis=0), axis=1)
        assert steps.max() < 2.0


def test_images_are_textured_enough_for_sift(tiny):
    _, scene = tiny
    sift = cv2.SIFT_create()
    counts = [len(sift.detect(cv2.imread(str(scene.image_path(n)), cv2.IMREAD_GRAYSCALE), None))
              for n in scene.image_names]
    assert min(counts) >= 30, counts  # 160 x 120 pixels


def test_every_material_is_deterministic_and_sized():
    for material in MATERIALS:
        params = {"colour": (150.0, 120.0, 90.0), "tile_m": 0.4, "plank_m": 0.15, "panels": True}
        a = make_texture(material, (0.9, 0.6), 100, 1.0, params, np.random.default_rng(3))
        b = make_texture(material, (0.9, 0.6), 100, 1.0, params, np.random.default_rng(3))
        c = make_texture(material, (0.9, 0.6), 100, 1.0, params, np.random.default_rng(4))
        assert a.shape == (60, 90, 3) and a.dtype == np.uint8
        assert np.array_equal(a, b) and not np.array_equal(a, c)
        assert a.std() > 3.0, material  # not flat
    with pytest.raises(ValueError, match="unknown material"):
        make_texture("marble", (1, 1), 50, 1.0, {}, np.random.default_rng(0))


# ----------------------------------------------------------------------------------------------
# Config and CLI
# ----------------------------------------------------------------------------------------------


@pytest.mark.parametrize("field, value", [("num_rooms", 0), ("supersample", 3), ("sfm", "magic"),
                                          ("room_size_range", [5.0, 4.0]), ("seed", -1),
                                          ("camera_clearance", 0.9)])
def test_bad_config_values_raise_a_clear_error(field, value):
    with pytest.raises(SyntheticConfigError, match=field):
        SyntheticSceneConfig(**{field: value})


def test_config_from_dict_rejects_unknown_keys():
    assert SyntheticSceneConfig.from_dict({"num_rooms": 2}).num_rooms == 2
    with pytest.raises(SyntheticConfigError, match="num_room"):
        SyntheticSceneConfig.from_dict({"num_room": 2})


def test_cli_reports_statistics_and_cache_hit(tiny, capsys):
    cfg, scene = tiny
    args = ["--root", str(scene.root), "--name", scene.name, "--quiet"]
    for key, value in TINY.items():
        args += ["--set", f"{key}={json.dumps(value)}"]
    assert cli_main(args) == 0
    out = capsys.readouterr().out
    assert "cache hit" in out and "GT-visible SfM points per test image" in out
    report = load_generation_report(scene.root, scene.name)
    assert f"{report['statistics']['num_points']} points" in out
    assert report["statistics"]["point_to_mesh_m"]["median"] < 1e-3  # oracle points lie on the mesh


# ----------------------------------------------------------------------------------------------
# Real SfM
# ----------------------------------------------------------------------------------------------


@pytest.mark.slow  # generates a scene with real SIFT matching and triangulation
def test_real_sfm_points_lie_on_the_mesh_and_poses_match(tmp_path):
    cfg = tiny_config(sfm="colmap", num_train_sessions=2, num_val_sessions=0, images_per_train_session=6,
                      images_per_eval_session=2, width=320, height=180, texels_per_metre=120,
                      sfm_max_num_features=2048, sfm_num_neighbors=6)
    scene = generate_scene(cfg, tmp_path, "real", progress=False)
    model = read_model(scene.colmap_dir())
    assert model.num_points > 200
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(
        o3d.io.read_triangle_mesh(str(ground_truth_mesh_path(tmp_path, "real")))))
    dist = rc.compute_distance(o3d.core.Tensor(model.xyz.astype(np.float32))).numpy()
    assert np.median(dist) < 0.02
    by_name = {f.intrinsics.colmap_name: f for f in scene.frames}
    for k, name in enumerate(model.image_names):
        np.testing.assert_allclose(model.R[k], by_name[name].R, atol=1e-7)
        np.testing.assert_allclose(model.t[k], by_name[name].t, atol=1e-7)
        np.testing.assert_allclose(model.K[k], by_name[name].K, atol=1e-6)
    assert not (tmp_path / ".real.generating").exists() and not list(tmp_path.glob(".*generating*"))


def test_refuses_to_replace_a_folder_it_did_not_generate(tmp_path):
    (tmp_path / "mine" / "images").mkdir(parents=True)
    (tmp_path / "mine" / "images" / "photo.jpg").write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="not a generated synthetic scene"):
        generate_quietly(tiny_config(**SMALL), tmp_path, "mine")
    assert (tmp_path / "mine" / "images" / "photo.jpg").read_bytes() == b"precious"


def test_supersampling_antialiases_images_but_keeps_the_pixel_centre_depth(tmp_path):
    plain = generate_quietly(tiny_config(**SMALL), tmp_path / "plain", "s")
    smooth = generate_quietly(tiny_config(**SMALL, supersample=2), tmp_path / "smooth", "s")
    for name in plain.image_names:
        # Same poses, same pixel-centre depth (hence the same simulated monocular depth, bit for bit).
        assert (plain.mono_depth_path(name).read_bytes() == smooth.mono_depth_path(name).read_bytes())
        a = cv2.imread(str(plain.image_path(name))).astype(np.float64)
        b = cv2.imread(str(smooth.image_path(name))).astype(np.float64)
        assert 0.5 < np.abs(a - b).mean() < 25  # anti-aliased, not a different picture
        # Averaging 2x2 samples removes high-frequency energy (aliasing): the Laplacian gets weaker.
        assert cv2.Laplacian(b, cv2.CV_64F).std() < cv2.Laplacian(a, cv2.CV_64F).std()


def test_statistics_select_landmarks_with_the_synthetic_scene_config():
    """The generator's landmark statistics use the selection of ``conf/scene/synthetic.yaml`` (the generator runs
    without Hydra, so it keeps a copy of those constants; this keeps the copy equal)."""
    from conftest import CONF
    from omegaconf import OmegaConf

    from sldstar.landmarks.selection import SelectionConfig
    from sldstar.scene.synthetic.statistics import SCENE_SCALE_SELECTION

    selection = OmegaConf.to_container(OmegaConf.load(CONF / "scene" / "synthetic.yaml").selection)
    assert SelectionConfig(**SCENE_SCALE_SELECTION) == SelectionConfig(**selection)  # the defaults count too
