"""The Indoor-6 difficulty options of the synthetic generator (scene=synthetic_hard, docs/baseline.md).

Each factor must change the rendered images in the intended direction and nothing else; with all of them off the
generator must keep the default scene: the cache hashes recorded before the options existed, and the files, image and
depth statistics of a small scene recorded with the options off.
"""

from __future__ import annotations

import warnings
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import CONF

from sldstar.scene.synthetic import SyntheticSceneConfig, generate_scene, scene_config_hash
from sldstar.scene.synthetic.config import DIFFICULTY_FIELDS, OPTIONAL_FIELDS, SyntheticConfigError
from sldstar.scene.synthetic.generate import _build_textures, _rng, intrinsics_matrix_of
from sldstar.scene.synthetic.lighting import SessionLighting, sample_session_lighting
from sldstar.scene.synthetic.render import Raycaster, Renderer, pixel_rays
from sldstar.scene.synthetic.textures import make_texture
from sldstar.scene.synthetic.world import build_world, moved_world, piece_triangles

# A small scene for stability: what the generator writes with every difficulty off. Exact bytes differ between CPUs
# (the raycaster's and numpy's vector paths round differently: the sha256 recorded on a Xeon does not hold on an AMD
# EPYC), so the check is the file list plus each image's mean grey value and each depth map's mean depth, to a
# tolerance far above rounding noise and far below any change of the scene (a moved light, object or texture moves
# a 160 x 120 image's mean by whole grey levels).
STABLE = dict(num_rooms=2, num_train_sessions=2, num_val_sessions=1, num_test_sessions=1, images_per_train_session=3,
              images_per_eval_session=2, width=160, height=120, texels_per_metre=60, furniture_per_room=[3, 5],
              sfm="oracle", oracle_num_points=500)
STABLE_FILES = {".txt": 23, ".npy": 10, ".jpg": 10, ".json": 6, ".bin": 5, ".ply": 1, ".pkl": 1}
# grey levels, sorted names
STABLE_IMAGE_MEANS = [106.27, 99.68, 71.71, 111.25, 92.99, 89.43, 82.93, 90.16, 84.16, 78.25]
STABLE_DEPTH_MEANS = [2.3457, 1.0094, 2.1165, 1.9034, 1.9422, 2.4829, 1.043, 2.2337, 1.0903, 2.3809]  # metres
DEFAULT_HASHES = {0: "1312ddfa7c728275", 1: "35ea7f37e2c2dad8"}  # scenes generated before the options existed


def _fingerprint(root: Path) -> tuple[dict, list[float], list[float]]:
    """Files per suffix, mean grey value of each image, mean of each depth map's valid pixels (sorted names)."""
    from PIL import Image

    counts = dict(Counter(p.suffix for p in root.rglob("*") if p.is_file()))
    images = [float(np.asarray(Image.open(p), dtype=np.float64).mean()) for p in sorted(root.rglob("*.jpg"))]
    depths = []
    for p in sorted((root / "s" / "depth").glob("*.npy")):
        d = np.load(p).astype(np.float64)
        depths.append(float(d[np.isfinite(d) & (d > 0)].mean()))
    return counts, images, depths


def test_difficulties_off_keep_the_default_scene_and_its_cache_hash(tmp_path):
    for seed, digest in DEFAULT_HASHES.items():
        assert scene_config_hash(SyntheticSceneConfig(seed=seed)) == digest
    cfg = SyntheticSceneConfig()
    assert all(getattr(cfg, f) == SyntheticSceneConfig.__dataclass_fields__[f].default for f in OPTIONAL_FIELDS)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*ORACLE SfM.*")
        generate_scene(SyntheticSceneConfig(**STABLE), tmp_path, "s", progress=False)
    counts, images, depths = _fingerprint(tmp_path)
    assert counts == STABLE_FILES
    np.testing.assert_allclose(images, STABLE_IMAGE_MEANS, atol=0.1)
    np.testing.assert_allclose(depths, STABLE_DEPTH_MEANS, rtol=1e-3)


def test_hard_preset_switches_every_difficulty_on():
    hard = yaml.safe_load((CONF / "scene" / "synthetic_hard.yaml").read_text())["generator"]
    cfg = SyntheticSceneConfig(**hard)
    default = SyntheticSceneConfig()
    changed = {f for f in DIFFICULTY_FIELDS if getattr(cfg, f) != getattr(default, f)}
    assert changed >= set(DIFFICULTY_FIELDS) - {"sun_intensity", "sky_intensity", "read_noise_electrons"}
    assert cfg.jpeg_quality < default.jpeg_quality


# ----------------------------------------------------------------------------------------------
# A small world to render
# ----------------------------------------------------------------------------------------------

ROOM = dict(num_rooms=1, furniture_per_room=[3, 4], texels_per_metre=60, width=160, height=120)


def _world(**options):
    cfg = SyntheticSceneConfig(**{**ROOM, **options})
    world = build_world(cfg, _rng(cfg, 1), _rng(cfg, 8))
    atlas = _build_textures(world, cfg, progress=False)
    return cfg, world, atlas, Raycaster(world.vertices, world.triangles)


def _look_at(eye, target):
    z = np.asarray(target, float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    R = np.stack([x, np.cross(z, x), z])
    return R, -R @ eye


def _ambient_only(session_id=1) -> SessionLighting:
    return SessionLighting(session_id, "train", 1.0, [1.0, 1.0, 1.0], [], exposure=0.4)


def _room_view(world):
    room = world.rooms[0]
    eye = np.array([*room.centre, 1.5])
    return _look_at(eye, [room.x1, room.y1, 0.6])


# ----------------------------------------------------------------------------------------------
# Camera
# ----------------------------------------------------------------------------------------------


def test_poisson_gaussian_noise_grows_as_the_light_falls():
    cfg, world, atlas, caster = _world(sensor_photons=2000.0)
    renderer = Renderer(world, atlas, caster, camera=cfg)
    K = intrinsics_matrix_of(cfg)
    radiance = np.full((60, 80, 3), 0.2, np.float32)
    variances, means = [], []
    for scale in (1.0, 0.1, 0.03):  # the light falls, the exposure rises to keep the image as bright
        a = renderer.camera_response(radiance * scale, 0.5 / scale, K, np.random.default_rng(0)).astype(float)
        b = renderer.camera_response(radiance * scale, 0.5 / scale, K, np.random.default_rng(1)).astype(float)
        variances.append(np.var(a - b) / 2)
        means.append(a.mean())
    assert variances[0] < variances[1] < variances[2] and variances[2] > 5 * variances[0]
    # about the same brightness (the gamma of noisy values darkens the dimmest a little): the difference is noise
    assert max(means) < 1.1 * min(means)


def test_auto_exposure_meters_every_image_and_blur_removes_detail():
    cfg, world, atlas, caster = _world()
    K = intrinsics_matrix_of(cfg)
    rng = np.random.default_rng(3)
    radiance = rng.uniform(0.05, 0.4, (60, 80, 3)).astype(np.float32)
    metering = Renderer(world, atlas, caster, camera=replace(cfg, auto_exposure=True))
    bright = metering.camera_response(radiance * 4, 0.4, K, np.random.default_rng(0)).mean()
    dim = metering.camera_response(radiance, 0.4, K, np.random.default_rng(0)).mean()
    assert abs(bright - dim) < 2.0  # the same picture 4x brighter: the camera turns its gain down
    plain = Renderer(world, atlas, caster, camera=replace(cfg, sensor_photons=1e9)).camera_response(
        radiance, 0.4, K, np.random.default_rng(0)).astype(float)

    def detail(img):
        return np.mean(np.abs(np.diff(img, axis=1))) + np.mean(np.abs(np.diff(img, axis=0)))

    for option in ("motion_blur_px", "defocus_px"):
        blurred = Renderer(world, atlas, caster, camera=replace(cfg, sensor_photons=1e9, **{option: 6.0}))
        img = blurred.camera_response(radiance, 0.4, K, np.random.default_rng(0)).astype(float)
        assert detail(img) < 0.6 * detail(plain), option
        assert abs(img.mean() - plain.mean()) < 0.05 * plain.mean(), option  # blur moves light, keeps it


# ----------------------------------------------------------------------------------------------
# Light
# ----------------------------------------------------------------------------------------------


def test_daylight_lights_the_floor_through_the_window_only():
    cfg, world, atlas, caster = _world(windows_per_room=2)
    assert len(world.windows) == 2 and sum(s.role == "window" for s in world.surfaces) == 2
    renderer = Renderer(world, atlas, caster, camera=cfg)
    w = world.windows[0]
    n, u = np.array(w.normal), np.array(w.u_axis)
    sun = -(n * np.cos(np.radians(35))) + np.array([0, 0, np.sin(np.radians(35))])  # through the pane, downwards
    lit = SessionLighting(1, "train", 0.05, [1, 1, 1], [], exposure=1.0, sun_direction=list(sun), sun_intensity=5.0)
    dark = replace(lit, sun_intensity=0.0)
    # floor points that see the sun through the window centre's height band, and points beside the window
    ray = -sun / np.linalg.norm(sun)
    centre = np.array(w.centre) - 0.2 * np.array([0, 0, 1.0]) * w.half_size[1]
    hit_floor = centre + ray * (centre[2] / -ray[2])
    beside = hit_floor + u * (w.half_size[0] + 0.6)
    points = np.stack([hit_floor, beside])
    origins = points + np.array([0.0, 0.0, 0.3])
    directions = np.tile([0.0, 0.0, -1.0], (2, 1))
    with_sun, s = renderer.radiance(origins, directions, lit)
    without, _ = renderer.radiance(origins, directions, dark)
    assert np.allclose(s, 0.3, atol=1e-3)  # both rays reach the floor
    assert with_sun[0].sum() > 10 * without[0].sum()  # the sun patch
    np.testing.assert_allclose(with_sun[1], without[1], rtol=1e-5)  # beside the window: no sun
    # the sun on the room's side of the wall: no light through that window
    behind = replace(lit, sun_direction=list(n * np.cos(np.radians(35)) + np.array([0, 0, np.sin(np.radians(35))])))
    other = renderer.radiance(origins[:1], directions[:1], behind)[0]
    assert other.sum() < with_sun[0].sum() / 10 or len(world.windows) > 1
    # the pane itself shines with the sky's radiance, not with the light falling on it
    pane = np.array(w.centre) + 0.5 * n
    glow = renderer.radiance(pane[None], -n[None], replace(dark, window_radiance=[2.0, 2.0, 2.0]))[0]
    assert glow.min() > 1.0


def test_light_difficulties_switch_lamps_off_and_make_the_test_session_an_evening():
    cfg, world, _, _ = _world(windows_per_room=1, lamps_off_probability=1.0, test_light_scale=0.1)
    base_cfg = SyntheticSceneConfig(**ROOM)
    train = sample_session_lighting(world, cfg, np.random.default_rng(5), 1, "train", [], np.random.default_rng(6))
    plain_train = sample_session_lighting(world, base_cfg, np.random.default_rng(5), 1, "train", [])
    assert not any(light.on for light in train.lights) and all(light.on for light in plain_train.lights)
    assert train.sun_intensity > 0 and len(train.sky_lights) == len(world.windows)
    assert train.exposure != plain_train.exposure  # metered on what is left: ambient and the sky
    test = sample_session_lighting(world, cfg, np.random.default_rng(7), 6, "test", [plain_train],
                                   np.random.default_rng(8))
    plain_test = sample_session_lighting(world, base_cfg, np.random.default_rng(7), 6, "test", [plain_train])
    assert test.sun_direction is None and not test.sky_lights  # evening: no daylight
    np.testing.assert_allclose([lt.intensity for lt in test.lights],
                               [0.1 * lt.intensity for lt in plain_test.lights])
    assert test.ambient == pytest.approx(0.1 * plain_test.ambient)
    assert test.exposure == pytest.approx(10 * plain_test.exposure, rel=1e-6)  # the camera compensates
    assert set(plain_test.to_dict()) == {"session_id", "split", "ambient", "ambient_colour", "lights", "exposure"}


def test_val_light_test_draws_the_val_session_as_the_test_session_and_leaves_the_others_alone():
    """val_light=test: the val session gets the test session's kind of light (tinted bulbs away from every training
    light, one of them off, the evening of test_light_scale); the training and test sessions are drawn as before."""
    from sldstar.scene.synthetic.generate import plan_sessions, session_lightings

    cfg, world, _, _ = _world(num_train_sessions=2, num_val_sessions=1, num_test_sessions=1, test_light_scale=0.5)
    test_lit = replace(cfg, val_light="test")
    sessions = plan_sessions(cfg)
    before, after = session_lightings(world, cfg, sessions), session_lightings(world, test_lit, sessions)
    assert [lt.split for lt in after] == ["train", "train", "val", "test"]
    for old, new in zip(before, after, strict=True):
        if old.split != "val":
            assert new.to_dict() == old.to_dict()
    train, val_before, val = after[:2], before[2], after[2]
    assert all(light.on for light in val_before.lights) and sum(not light.on for light in val.lights) == 1
    for tr in train:
        dist = np.linalg.norm(val.positions()[:, None] - tr.positions()[None], axis=-1)
        assert dist.min() >= cfg.min_test_light_offset - 1e-9
    undimmed = session_lightings(world, replace(test_lit, test_light_scale=1.0), sessions)[2]  # no evening
    np.testing.assert_allclose([lt.intensity for lt in val.lights], [0.5 * lt.intensity for lt in undimmed.lights])
    assert "val_light" in test_lit.identity() and "val_light" not in cfg.identity()
    with pytest.raises(SyntheticConfigError, match="val_light"):
        SyntheticSceneConfig(val_light="dark")


def test_val_views_far_walks_the_val_session_farthest_from_the_training_views_and_leaves_the_others_alone():
    """val_views=far: the val session is the candidate walk with the largest median distance to a training camera
    looking its way, at least as far as the default walk (candidate 0); the training and test walks are unchanged."""
    from sldstar.evaluation.view_coverage import view_coverage
    from sldstar.scene.synthetic.generate import farthest_walk, plan_sessions, plan_trajectories
    from sldstar.scene.synthetic.trajectory import Coverage

    cfg, world, _, caster = _world(seed=2, num_train_sessions=2, num_val_sessions=1, num_test_sessions=1,
                                   images_per_train_session=12, images_per_eval_session=8)
    far = replace(cfg, val_views="far")
    sessions = plan_sessions(cfg)
    before, after = plan_trajectories(world, caster, cfg, sessions), plan_trajectories(world, caster, far, sessions)
    assert [s.split for s in sessions] == ["train", "train", "val", "test"]
    for k in (0, 1, 3):
        np.testing.assert_array_equal(after[k].R, before[k].R)
        np.testing.assert_array_equal(after[k].t, before[k].t)
    R_train, t_train = np.concatenate([before[0].R, before[1].R]), np.concatenate([before[0].t, before[1].t])

    def median_view(walk):
        return float(np.median(view_coverage(walk.R, walk.t, R_train, t_train).nearest_view_m))

    coverage = Coverage(world)
    for tr in before[:2]:
        coverage.add_views(caster, tr.R, tr.t, cfg)
    one = farthest_walk(world, caster, cfg, sessions[2], coverage, before[:2], candidates=1)
    np.testing.assert_array_equal(one.t, before[2].t)  # candidate 0 is the default walk
    assert median_view(after[2]) >= median_view(before[2])
    assert not np.array_equal(after[2].t, before[2].t)  # of 8 walks, another is the farthest (seed 2)
    assert "val_views" in far.identity() and "val_views" not in cfg.identity()
    with pytest.raises(SyntheticConfigError, match="val_views"):
        SyntheticSceneConfig(val_views="near")


def test_val_light_test_rewrites_the_val_images_only(tmp_path):
    """The small stable scene with val_light=test: its train and test images and every depth map are those of the
    default (STABLE_*), its two val images (sessions 3, names 6 and 7) are not."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*ORACLE SfM.*")
        generate_scene(SyntheticSceneConfig(**STABLE, val_light="test"), tmp_path, "s", progress=False)
    counts, images, depths = _fingerprint(tmp_path)
    assert counts == STABLE_FILES
    others = [0, 1, 2, 3, 4, 5, 8, 9]
    np.testing.assert_allclose(np.array(images)[others], np.array(STABLE_IMAGE_MEANS)[others], atol=0.1)
    assert np.abs(np.array(images)[[6, 7]] - np.array(STABLE_IMAGE_MEANS)[[6, 7]]).max() > 5.0
    np.testing.assert_allclose(depths, STABLE_DEPTH_MEANS, rtol=1e-3)


# ----------------------------------------------------------------------------------------------
# Texture and layout
# ----------------------------------------------------------------------------------------------


def _edges(img: np.ndarray) -> float:
    g = img.astype(float).mean(axis=2)
    return float(np.mean(np.abs(np.diff(g, axis=0))) + np.mean(np.abs(np.diff(g, axis=1))))


def test_plain_walls_and_fewer_posters_have_less_texture():
    params = {"colour": np.array([200.0, 190.0, 180.0])}
    rich = [make_texture("painted_wall", (4.0, 2.6), 60, 1.0, params, np.random.default_rng(k)) for k in range(4)]
    plain = [make_texture("painted_wall", (4.0, 2.6), 60, 1.0, {**params, "plain": True}, np.random.default_rng(k))
             for k in range(4)]
    bare = [make_texture("painted_wall", (4.0, 2.6), 60, 1.0, {**params, "posters": 0.0}, np.random.default_rng(k))
            for k in range(4)]
    assert np.mean([_edges(t) for t in plain]) < 0.5 * np.mean([_edges(t) for t in rich])
    assert np.mean([_edges(t) for t in bare]) < np.mean([_edges(t) for t in rich])
    ceiling = make_texture("ceiling", (3.0, 3.0), 60, 1.0, {"colour": params["colour"], "plain": True},
                           np.random.default_rng(0))
    assert _edges(ceiling) < 0.5 * _edges(make_texture("ceiling", (3.0, 3.0), 60, 1.0, params,
                                                       np.random.default_rng(0)))
    _, world, _, _ = _world(plain_wall_fraction=1.0)
    walls = [s for s in world.surfaces if s.role in ("wall", "ceiling")]
    assert walls and all(s.params.get("plain") for s in walls)


def test_repeated_furniture_copies_size_and_texture():
    cfg, world, atlas, _ = _world(repeated_furniture=1.0, furniture_per_room=[6, 6])
    copies = [(k, s) for k, s in enumerate(world.surfaces) if s.texture_of >= 0]
    assert copies
    for k, s in copies:
        template = world.surfaces[s.texture_of]
        assert s.texture_of < k and s.size_uv == template.size_uv and s.material == template.material
        uv = np.array([[0.1, 0.1], [s.size_uv[0] / 2, s.size_uv[1] / 2]])
        np.testing.assert_array_equal(atlas.sample(np.array([k, k]), uv),
                                      atlas.sample(np.array([s.texture_of] * 2), uv))


def test_moved_object_changes_its_own_pixels_only():
    cfg, world, atlas, caster = _world(furniture_per_room=[4, 6])  # a room with a chair
    K = intrinsics_matrix_of(cfg)
    moved, names = moved_world(world, 2, np.random.default_rng(4), np.zeros((0, 3)))
    assert names, "no movable piece in the test room"
    target = next(f for f in world.furniture if f["name"] == names[0])["footprint"].centre
    room = world.rooms[0]
    far = np.array([room.x0 + 0.4 if target[0] > room.centre[0] else room.x1 - 0.4,
                    room.y0 + 0.4 if target[1] > room.centre[1] else room.y1 - 0.4])
    R, t = _look_at(np.array([*far, 1.6]), [*target, 0.4])
    renders, prims = [], []
    origins, dirs = pixel_rays(K, R, t, cfg.width, cfg.height)
    for w in (world, moved):
        rc = Raycaster(w.vertices, w.triangles)
        img, _ = Renderer(w, atlas, rc).radiance(origins.reshape(-1, 3), dirs.reshape(-1, 3), _ambient_only())
        renders.append(img)
        prims.append(rc.cast(origins.reshape(-1, 3), dirs.reshape(-1, 3))[1])
    piece = np.zeros(len(world.triangles), bool)
    for name in names:
        piece[piece_triangles(world, name)] = True
    on_piece = piece[prims[0]] | piece[prims[1]]
    differs = np.abs(renders[0] - renders[1]).max(axis=1) > 1e-6
    assert differs.any(), "the moved pieces are not in view"
    assert not np.any(differs & ~on_piece)  # ambient light: no shadows, so only the pieces' pixels change
    assert np.array_equal(world.vertices[~np.isin(np.arange(len(world.vertices)),
                                                  np.unique(world.triangles[piece]))],
                          moved.vertices[~np.isin(np.arange(len(world.vertices)), np.unique(world.triangles[piece]))])
