"""Tests of sldstar.scene.colmap: model I/O, the oracle model, pair selection, undistortion and real SfM with
known poses on a small ray-cast room."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest

from sldstar.geometry import intrinsics_matrix, look_at, project
from sldstar.scene import colmap
from sldstar.scene.colmap import (
    ColmapModelError,
    SfMModel,
    oracle_model,
    read_model,
    reconstruct_with_known_poses,
    select_image_pairs,
    undistort_model,
    write_model,
)
from sldstar.scene.indoor6 import SceneFormatError

ROOM = np.array([4.0, 3.0, 2.5])  # box room [0, 4] x [0, 3] x [0, 2.5] metres


# ----------------------------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------------------------


def _ring_cameras(n: int, radius: float, step_deg: float, seed: int = 0):
    """n cameras on an arc around the room centre, each looking outwards at a wall (cam_from_world)."""
    rng = np.random.default_rng(seed)
    R, t = [], []
    for k in range(n):
        a = np.radians(step_deg) * k
        eye = ROOM / 2 + np.array([radius * np.cos(a), radius * np.sin(a), rng.uniform(-0.1, 0.1)])
        Rk, tk = look_at(eye, eye + np.array([np.cos(a + 0.3), np.sin(a + 0.3), rng.uniform(-0.2, 0.2)]))
        R.append(Rk)
        t.append(tk)
    return np.stack(R), np.stack(t)


def _oracle(rng, num_points=60, num_images=5, noise_px=0.5, K=None):
    R, t = _ring_cameras(num_images, 0.3, 8.0)
    K = intrinsics_matrix(200.0, 200.0, 160.0, 120.0) if K is None else K
    Ks = np.stack([K] * num_images)
    # Points in front of camera 0, then visible where they project inside an image.
    C0 = -R[0].T @ t[0]
    xyz = C0 + (R[0].T @ np.stack([rng.uniform(-0.8, 0.8, num_points), rng.uniform(-0.6, 0.6, num_points),
                                   rng.uniform(1.5, 3.0, num_points)])).T
    uv = np.stack([project(xyz, R[i], t[i], Ks[i])[0] for i in range(num_images)], axis=1)
    inside = (uv[..., 0] > 2) & (uv[..., 0] < 318) & (uv[..., 1] > 2) & (uv[..., 1] < 238)
    visible = inside & (rng.random(inside.shape) < 0.8)
    names = [f"{k % 2}-frame{k:06d}.jpg" for k in range(num_images)]
    W, H = np.full(num_images, 320), np.full(num_images, 240)
    return oracle_model(xyz, visible, names, Ks, R, t, W, H, noise_px, rng), visible


def _assert_models_equal(a: SfMModel, b: SfMModel) -> None:
    for name in ("xyz", "point_ids", "errors", "track_offsets", "track_images", "track_xy", "image_ids", "t", "K",
                 "width", "height"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    # Rotations go through COLMAP's quaternions: equal to rounding, not bit for bit.
    np.testing.assert_allclose(a.R, b.R, rtol=0, atol=1e-12)
    assert a.image_names == b.image_names and a.camera_models == b.camera_models
    for pa, pb in zip(a.params, b.params, strict=True):
        np.testing.assert_array_equal(pa, pb)


def _value_noise(uv: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Bilinear interpolation of a random grid at continuous grid coordinates uv (N, 2)."""
    i0 = np.floor(uv).astype(np.int64)
    f = uv - i0
    g = lambda di, dj: grid[i0[:, 0] + di, i0[:, 1] + dj]  # noqa: E731
    return (g(0, 0) * (1 - f[:, 0]) * (1 - f[:, 1]) + g(1, 0) * f[:, 0] * (1 - f[:, 1])
            + g(0, 1) * (1 - f[:, 0]) * f[:, 1] + g(1, 1) * f[:, 0] * f[:, 1])


_TEXTURE_CELLS_M = (0.01, 0.03, 0.09)  # blob sizes of the wall texture octaves
_TEXTURE_WEIGHTS = (0.5, 1.0, 0.7)


def _texture_grids(seed: int = 0) -> list[list[np.ndarray]]:
    """Fixed-seed random grids, one per texture octave and box face."""
    rng = np.random.default_rng(seed)
    sizes = [int(np.ceil(ROOM.max() / cell)) + 2 for cell in _TEXTURE_CELLS_M]
    return [[rng.random((size, size)) for _face in range(6)] for size in sizes]


def _wall_texture(points: np.ndarray, grids: list[list[np.ndarray]]) -> np.ndarray:
    """Grey value in [0, 1] of points on the box faces: multi-scale value noise (1-9 cm blobs, rich in SIFT
    features), indexed by the two in-plane coordinates of the face the point lies on."""
    face = np.argmin(np.concatenate([points, ROOM - points], axis=1), axis=1)  # 0..5: x=0, y=0, z=0, x=4, ...
    value = np.zeros(len(points))
    for cell, weight, face_grids in zip(_TEXTURE_CELLS_M, _TEXTURE_WEIGHTS, grids, strict=True):
        for f in range(6):
            on_face = face == f
            in_plane = [axis for axis in range(3) if axis != f % 3]
            value[on_face] += weight * _value_noise(points[on_face][:, in_plane] / cell, face_grids[f])
    return np.clip((value / 2.2 - 0.5) * 1.6 + 0.5, 0.0, 1.0)


def _render_room(R: np.ndarray, t: np.ndarray, K: np.ndarray, width: int, height: int, supersample: int = 2):
    """Grey uint8 images (I, H, W) of the textured box room by ray casting (open3d), box-filtered supersampling."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh.create_box(*ROOM)))
    s = supersample
    grids = _texture_grids()
    # Sub-pixel sample centres in COLMAP's convention: pixel (c, r) covers [c, c+1) x [r, r+1).
    xs, ys = np.meshgrid((np.arange(width * s) + 0.5) / s, (np.arange(height * s) + 0.5) / s)
    rays_cam = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1).reshape(-1, 3)
    images = []
    for Ri, ti in zip(R, t, strict=True):
        dirs = rays_cam @ Ri  # = (R^T d_cam) per row: world directions
        center = -Ri.T @ ti
        rays = np.concatenate([np.broadcast_to(center, dirs.shape), dirs], axis=1).astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
        grey = _wall_texture(center + dirs * hit[:, None], grids).reshape(height, s, width, s).mean(axis=(1, 3))
        images.append((grey * 255).round().astype(np.uint8))
    return np.stack(images)


def _distance_to_walls(xyz: np.ndarray) -> np.ndarray:
    return np.minimum(np.abs(xyz), np.abs(ROOM - xyz)).min(axis=1)


# ----------------------------------------------------------------------------------------------
# Model I/O
# ----------------------------------------------------------------------------------------------


def test_write_read_round_trip_is_exact(tmp_path):
    rng = np.random.default_rng(1)
    model, _ = _oracle(rng)
    # Exercise what real models have: a distorted camera, fx != fy, duplicate observations in one image.
    model.camera_models[1], model.params[1] = "SIMPLE_RADIAL", np.array([200.0, 160.0, 120.0, -0.02])
    model.camera_models[2], model.params[2] = "PINHOLE", np.array([200.0, 210.0, 160.0, 120.0])
    model.K[2] = intrinsics_matrix(200.0, 210.0, 160.0, 120.0)
    p = int(np.argmax(model.track_lengths()))
    lo = model.track_offsets[p]
    dup_image = int(model.track_images[lo])
    offsets = model.track_offsets.copy()
    offsets[p + 1:] += 1
    model = SfMModel(**{**dataclasses.asdict(model), "track_offsets": offsets,
                        "track_images": np.insert(model.track_images, lo + 1, dup_image),
                        "track_xy": np.insert(model.track_xy, lo + 1, model.track_xy[lo] + 3.0, axis=0)})
    model.point_ids[:] = rng.permutation(10_000)[: model.num_points] + 1  # non-contiguous ids must survive
    order = np.argsort(model.point_ids)
    model = model.select_points(order)  # read_model lists points by id
    write_model(model, tmp_path / "sparse")
    back = read_model(tmp_path / "sparse")
    _assert_models_equal(model, back)
    assert back.track_of(int(np.flatnonzero(order == p)[0])).tolist().count(dup_image) == 2
    assert not back.is_undistorted(1) and back.is_undistorted(0) and back.is_undistorted(2)
    # Writing again replaces the model in place.
    write_model(back.select_points(np.arange(10)), tmp_path / "sparse")
    assert read_model(tmp_path / "sparse").num_points == 10


def test_read_text_and_legacy_models(tmp_path):
    """Text models and the three-file layout of Indoor-6 (no rigs/frames) read the same as binary."""
    model, _ = _oracle(np.random.default_rng(2))
    rec = colmap._reconstruction_from_model(model)
    (tmp_path / "txt").mkdir()
    rec.write_text(str(tmp_path / "txt"))
    _assert_models_equal(model, read_model(tmp_path / "txt"))
    write_model(model, tmp_path / "legacy")
    for name in ("rigs.bin", "frames.bin"):
        (tmp_path / "legacy" / name).unlink()
    _assert_models_equal(model, read_model(tmp_path / "legacy"))


def test_read_model_errors(tmp_path):
    with pytest.raises(ColmapModelError, match="missing COLMAP model folder"):
        read_model(tmp_path / "nope")
    (tmp_path / "partial").mkdir()
    (tmp_path / "partial" / "cameras.bin").write_bytes(b"")
    with pytest.raises(ColmapModelError, match=r"incomplete COLMAP model.*cameras.bin"):
        read_model(tmp_path / "partial")
    model, _ = _oracle(np.random.default_rng(3))
    write_model(model.select_points(np.zeros(model.num_points, bool)), tmp_path / "empty")
    with pytest.raises(ColmapModelError, match="no 3D points"):
        read_model(tmp_path / "empty")
    (tmp_path / "garbage").mkdir()
    for stem in ("cameras", "images", "points3D"):
        (tmp_path / "garbage" / f"{stem}.txt").write_text("1 NOT_A_MODEL x y\n")
    with pytest.raises(ColmapModelError):
        read_model(tmp_path / "garbage")
    assert issubclass(ColmapModelError, ValueError)


def test_write_model_refuses_folder_with_other_files(tmp_path):
    model, _ = _oracle(np.random.default_rng(4))
    (tmp_path / "scene").mkdir()
    (tmp_path / "scene" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="non-model files"):
        write_model(model, tmp_path / "scene")
    assert (tmp_path / "scene" / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene"]  # no temporary folder left behind


def test_write_model_checks_K_against_params(tmp_path):
    model, _ = _oracle(np.random.default_rng(5))
    model.K[0, 0, 0] += 1.0
    with pytest.raises(ValueError, match="disagrees"):
        write_model(model, tmp_path / "m")


def test_sfm_model_validation_and_select_points():
    model, visible = _oracle(np.random.default_rng(6))
    with pytest.raises(ValueError, match="track_offsets"):
        dataclasses.replace(model, track_offsets=model.track_offsets[:-1] + 0)
    with pytest.raises(ValueError, match="track_images"):
        dataclasses.replace(model, track_images=model.track_images + model.num_images)
    keep = np.array([5, 0, 17, 3])
    sub = model.select_points(keep)
    for q, p in enumerate(keep):
        np.testing.assert_array_equal(sub.track_of(q), np.flatnonzero(visible[p]))
        np.testing.assert_array_equal(sub.track_xy_of(q), model.track_xy_of(p))
    np.testing.assert_array_equal(sub.observation_points(), np.repeat(np.arange(4), visible[keep].sum(1)))
    assert model.image_index(model.image_names[3]) == 3
    with pytest.raises(ValueError, match="not in this model"):
        model.image_index("absent.jpg")


# ----------------------------------------------------------------------------------------------
# Oracle model
# ----------------------------------------------------------------------------------------------


def test_oracle_model_reprojects_within_noise():
    noise = 0.7
    model, visible = _oracle(np.random.default_rng(7), num_points=400, noise_px=noise)
    np.testing.assert_array_equal(model.track_lengths(), visible.sum(axis=1))
    residuals = []
    for p in range(model.num_points):
        images = model.track_of(p)
        np.testing.assert_array_equal(images, np.flatnonzero(visible[p]))
        if len(images) == 0:
            continue
        uv = np.stack([project(model.xyz[p:p + 1], model.R[i], model.t[i], model.K[i])[0][0] for i in images])
        res = model.track_xy_of(p) - uv
        residuals.append(res)
        assert model.errors[p] == pytest.approx(np.linalg.norm(res, axis=1).mean(), rel=1e-12)
    residuals = np.concatenate(residuals)
    assert np.abs(residuals.mean(axis=0)).max() < 0.1
    np.testing.assert_allclose(residuals.std(axis=0), noise, rtol=0.1)
    assert model.camera_models == ["SIMPLE_PINHOLE"] * model.num_images


def test_oracle_model_rejects_invisible_points():
    model, visible = _oracle(np.random.default_rng(8))
    behind = model.xyz.copy()
    C0 = -model.R[0].T @ model.t[0]
    behind[0] = C0 - 2.0 * model.R[0][2]  # 2 m behind camera 0
    vis = visible.copy()
    vis[0, 0] = True
    with pytest.raises(ValueError, match="behind it or project outside"):
        oracle_model(behind, vis, model.image_names, model.K, model.R, model.t, model.width, model.height, 0.0,
                     np.random.default_rng(0))
    with pytest.raises(ValueError, match="visible_PI"):
        oracle_model(model.xyz, visible[:, :2], model.image_names, model.K, model.R, model.t, model.width,
                     model.height, 0.0, np.random.default_rng(0))


# ----------------------------------------------------------------------------------------------
# Pair selection
# ----------------------------------------------------------------------------------------------


def test_select_image_pairs_matches_brute_force():
    rng = np.random.default_rng(9)
    n = 40
    R, t = [], []
    for _ in range(n):
        eye = rng.uniform(0, 3, 3)
        Rk, tk = look_at(eye, eye + rng.normal(size=3))
        R.append(Rk)
        t.append(tk)
    R, t = np.stack(R), np.stack(t)
    k, max_angle = 5, 70.0
    centers = np.stack([-R[i].T @ t[i] for i in range(n)])
    expected = set()
    for i in range(n):
        candidates = [j for j in range(n) if j != i and
                      np.degrees(np.arccos(np.clip(R[i][2] @ R[j][2], -1, 1))) <= max_angle]
        candidates.sort(key=lambda j: np.linalg.norm(centers[i] - centers[j]))
        expected |= {(min(i, j), max(i, j)) for j in candidates[:k]}
    pairs = select_image_pairs(R, t, k, max_angle, block_size=7)  # small blocks: exercise the blocking
    assert set(map(tuple, pairs.tolist())) == expected
    assert np.all(pairs[:, 0] < pairs[:, 1]) and len(pairs) == len(expected)


# ----------------------------------------------------------------------------------------------
# SfM with known poses and undistortion
# ----------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def room_images(tmp_path_factory):
    """12 ray-cast 320x240 images of the textured room from known poses, written as PNG. Image 5 has a
    longer focal length than the others, so the cameras cannot all be shared."""
    R, t = _ring_cameras(12, 0.6, 15.0)
    K = np.stack([intrinsics_matrix(220.0, 220.0, 160.0, 120.0)] * 12)
    K[5] = intrinsics_matrix(240.0, 240.0, 161.0, 119.0)
    image_dir = tmp_path_factory.mktemp("room") / "images"
    image_dir.mkdir()
    names = [f"0-frame{k:06d}.png" for k in range(12)]
    for k, name in enumerate(names):
        cv2.imwrite(str(image_dir / name), _render_room(R[k:k + 1], t[k:k + 1], K[k], 320, 240)[0])
    return image_dir, names, K, R, t


@pytest.mark.slow  # SIFT, matching and triangulation of 12 rendered images
def test_reconstruct_with_known_poses_on_rendered_room(room_images, tmp_path):
    image_dir, names, K, R, t = room_images
    order = np.arange(len(names))[::-1]  # not sorted: the output must follow the input order
    names_in = [names[i] for i in order]
    model = reconstruct_with_known_poses(image_dir, names_in, K[order], R[order], t[order], 320, 240,
                                         tmp_path / "work", tmp_path / "sparse", num_threads=2, progress=False)
    assert model.image_names == names_in
    np.testing.assert_allclose(model.R, R[order], atol=1e-12)  # poses held fixed
    np.testing.assert_allclose(model.t, t[order], atol=1e-12)
    np.testing.assert_array_equal(model.K, K[order])  # intrinsics held fixed, per image
    assert model.camera_models == ["SIMPLE_PINHOLE"] * 12
    assert model.num_points > 500
    assert np.median(_distance_to_walls(model.xyz)) < 0.02
    assert np.mean(_distance_to_walls(model.xyz) < 0.05) > 0.95
    images_with_points = np.unique(model.track_images)
    assert len(images_with_points) >= 11
    assert model.track_lengths().min() >= 2 and model.track_lengths().max() >= 3
    # Independent reprojection check of every observation with the known poses.
    obs_point = model.observation_points()
    reproj = np.empty(len(obs_point))
    for i in range(model.num_images):
        sel = model.track_images == i
        uv, z = project(model.xyz[obs_point[sel]], model.R[i], model.t[i], model.K[i])
        assert np.all(z > 0)
        reproj[sel] = np.linalg.norm(uv - model.track_xy[sel], axis=1)
    assert reproj.mean() < 1.5
    assert model.errors.mean() < 1.5
    back = read_model(tmp_path / "sparse")
    _assert_models_equal(model, back)
    assert (tmp_path / "work" / "timings.json").is_file()


@pytest.mark.slow  # SIFT, matching and triangulation
def test_reconstruct_with_one_shared_camera(room_images, tmp_path):
    """All images with the same K share one COLMAP camera (the other import path); a shorter run."""
    image_dir, names, K, R, t = room_images
    keep = [0, 1, 2, 3, 4]
    model = reconstruct_with_known_poses(image_dir, [names[i] for i in keep], K[0], R[keep], t[keep], 320, 240,
                                         tmp_path / "work", tmp_path / "sparse", num_threads=2, progress=False,
                                         min_track_length=3)
    assert model.track_lengths().min() >= 3 and model.num_points > 100
    assert np.median(_distance_to_walls(model.xyz)) < 0.02
    np.testing.assert_array_equal(model.K, np.broadcast_to(K[0], (5, 3, 3)))


def test_reconstruct_errors(tmp_path):
    """Bad input is refused before any feature is extracted (blank 320x240 images are enough)."""
    R, t = _ring_cameras(4, 0.6, 15.0)
    K = np.stack([intrinsics_matrix(220.0, 220.0, 160.0, 120.0)] * 4)
    image_dir = tmp_path / "images"
    image_dir.mkdir()
    names = [f"0-frame{k:06d}.png" for k in range(4)]
    for name in names:
        cv2.imwrite(str(image_dir / name), np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(SceneFormatError, match="missing image file"):
        reconstruct_with_known_poses(image_dir, names[:3] + ["0-frame999999.png"], K[0], R[:4], t[:4], 320, 240,
                                     tmp_path / "w", tmp_path / "m", progress=False)
    with pytest.raises(SceneFormatError, match="expected 640x480"):
        reconstruct_with_known_poses(image_dir, names[:4], K[0], R[:4], t[:4], 640, 480, tmp_path / "w",
                                     tmp_path / "m", progress=False)
    with pytest.raises(ValueError, match="R: expected shape"):
        reconstruct_with_known_poses(image_dir, names[:4], K[0], R[:3], t[:4], 320, 240, tmp_path / "w",
                                     tmp_path / "m", progress=False)
    assert not (tmp_path / "m").exists()


def test_undistort_model_makes_pinhole_cameras(tmp_path):
    rng = np.random.default_rng(10)
    model, _ = _oracle(rng, noise_px=0.0)
    k1 = 0.08
    model.camera_models = ["SIMPLE_RADIAL"] * model.num_images
    model.params = [np.array([200.0, 160.0, 120.0, k1])] * model.num_images
    write_model(model, tmp_path / "distorted")
    image_dir = tmp_path / "images"
    image_dir.mkdir()
    for name in model.image_names:
        cv2.imwrite(str(image_dir / name), rng.integers(0, 255, (240, 320), dtype=np.uint8))
    model_dir, out_images = undistort_model(tmp_path / "distorted", image_dir, tmp_path / "undistorted")
    und = read_model(model_dir)
    assert und.camera_models == ["PINHOLE"] * model.num_images and und.all_undistorted()
    np.testing.assert_array_equal(und.xyz, model.xyz)
    for i, name in enumerate(und.image_names):
        assert cv2.imread(str(out_images / name)).shape[:2] == (und.height[i], und.width[i])
    # Independent check: re-distorting the undistorted keypoints with SIMPLE_RADIAL gives the originals.
    src = model.track_images
    assert np.array_equal(und.track_images, src)
    Ku = und.K[src]
    x = (und.track_xy[:, 0] - Ku[:, 0, 2]) / Ku[:, 0, 0]
    y = (und.track_xy[:, 1] - Ku[:, 1, 2]) / Ku[:, 1, 1]
    radial = 1 + k1 * (x * x + y * y)
    np.testing.assert_allclose(np.stack([200 * x * radial + 160, 200 * y * radial + 120], 1), model.track_xy,
                               atol=1e-3)
    # A second run replaces the first output; a foreign folder is refused.
    undistort_model(tmp_path / "distorted", image_dir, tmp_path / "undistorted")
    with pytest.raises(ValueError, match="not an undistortion output"):
        undistort_model(tmp_path / "distorted", image_dir, image_dir)

