"""Training data: heatmap targets, image cache, patch sampling (fast vs reference), DataModule."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

import sldstar.data.image_cache as image_cache_module
from sldstar.data import (
    EpochShuffleSampler,
    LandmarkDataError,
    LandmarkDataModule,
    PatchSampler,
    collate_patch_items,
    epoch_permutation,
    gaussian_heatmaps,
    item_parameters,
    load_or_build_image_cache,
    load_resized_image,
    loss_mask,
)
from sldstar.data.datamodule import evenly_spaced
from sldstar.data.reference import reference_item
from sldstar.geometry import intrinsics_matrix, look_at, project
from sldstar.scene import indoor6 as io6
from sldstar.scene.indoor6 import Indoor6Scene, Intrinsics, SceneFormatError

SRC_W, SRC_H, FOCAL = 288, 200, 200.0  # resize rule at s=2: 128x96, sx = 0.444, sy = 0.48 (non-uniform)
DOWNSAMPLE, PATCH, STRIDE = 2, 48, 8
DOT_RADIUS = 0.12  # metres: a red disc on the ground plane around every landmark
NUM_IMAGES = 7


def _render(R, t, K, landmarks_xy):
    """Ray-cast the textured plane z = 0: green/blue waves and a red disc at every landmark. (H, W, 3) uint8."""
    v, u = np.mgrid[0:SRC_H, 0:SRC_W].astype(np.float64)
    rays_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    rays = rays_cam @ R  # R^T applied to each ray: world directions
    centre = -R.T @ t
    lam = -centre[2] / rays[..., 2]
    xy = centre[:2] + lam[..., None] * rays[..., :2]
    img = np.empty((SRC_H, SRC_W, 3))
    img[..., 0] = 40
    img[..., 1] = 120 + 60 * np.sin(5 * xy[..., 0]) * np.cos(4 * xy[..., 1])
    img[..., 2] = 120 + 60 * np.cos(3 * xy[..., 0] + 1)
    dist = np.linalg.norm(xy[:, :, None, :] - landmarks_xy[None, None], axis=-1).min(-1)
    img[dist < DOT_RADIUS] = (250, 20, 20)
    return img.clip(0, 255).astype(np.uint8)


def _write_scene(root, name="scene", seed=0):
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.linspace(-1.5, 1.5, 5), np.linspace(-1.0, 1.0, 4))
    xyz = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1) + rng.uniform(-0.1, 0.1, (gx.size, 3)) * [1, 1, 0]
    images = root / name / "images"
    images.mkdir(parents=True)
    K = intrinsics_matrix(FOCAL, FOCAL, SRC_W / 2, SRC_H / 2)
    poses = []
    for i in range(NUM_IMAGES):
        eye = [rng.uniform(-0.6, 0.6), rng.uniform(-0.5, 0.5), rng.uniform(2.6, 3.2)]
        R, t = look_at(eye, [rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3), 0.0], up=(0.0, -1.0, 0.0))
        stem = images / f"image-{i:06d}."
        Image.fromarray(_render(R, t, K, xyz[:, :2])).save(f"{stem}color.jpg", quality=95)
        io6.write_pose(f"{stem}pose.txt", R, t)
        io6.write_intrinsics(f"{stem}intrinsics.txt",
                             Intrinsics(SRC_W, SRC_H, FOCAL, SRC_W / 2, SRC_H / 2, 0.0, f"{i % 2}-f{i}.jpg"))
        poses.append((R, t))
    names = sorted(p.name for p in images.glob("*.color.jpg"))
    io6.write_split(root / name / "train_test_val.pkl",
                    {"train": names[:5], "val": names[5:6], "test": names[6:],
                     "train_idx": [0, 1, 2, 3, 4], "val_idx": [5], "test_idx": [6]})
    # Visible = in front and inside the image, with 15 % of the views dropped (labelled 0.5 when inside).
    vis = np.zeros((len(xyz), NUM_IMAGES), bool)
    for j, (R, t) in enumerate(poses):
        uv, z = project(xyz, R, t, K)
        vis[:, j] = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < SRC_W) & (uv[:, 1] >= 0) & (uv[:, 1] < SRC_H)
    vis &= rng.random(vis.shape) > 0.15
    io6.write_landmarks(root / name / "landmarks" / f"landmarks-{len(xyz)}.txt", xyz)
    io6.write_visibility(root / name / "landmarks" / f"visibility-{len(xyz)}.txt", vis)
    return Indoor6Scene(root, name), io6.read_landmarks(root / name / "landmarks" / f"landmarks-{len(xyz)}.txt"), vis


@pytest.fixture(scope="module")
def scene_data(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    scene, xyz, vis = _write_scene(root)
    cache = load_or_build_image_cache(scene, DOWNSAMPLE, root / "cache", progress=False)
    return scene, xyz, vis, cache


def _sampler(scene, xyz, vis, cache, **kw):
    R, t = scene.poses()
    args = dict(patch_size=PATCH, output_stride=STRIDE)
    args.update(kw)
    return PatchSampler(xyz, vis, scene.split_indices("train"), cache.K, R, t, cache.size, **args)


def _fast(sampler, dataset, keys):
    return sampler.build_batch(collate_patch_items([dataset[k] for k in keys]), "cpu")


# ---------------------------------------------------------------------------------------------------------
# heatmaps
# ---------------------------------------------------------------------------------------------------------


def _numpy_heatmap(u, v, value, h, w, sigma):
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    g = np.exp(-((jj - u) ** 2 + (ii - v) ** 2) / (2 * sigma**2)) * value
    g[g < 0.1] = 0
    return g / g.max() if g.max() > 0.5 else g


def test_heatmap_peak_is_exactly_one_at_integer_position():
    uv = torch.tensor([[[8.0 * 3, 8.0 * 2]]])  # input pixel (24, 16) -> cell (row 2, col 3)
    hm = gaussian_heatmaps(uv, torch.ones(1, 1), 96, 96, output_stride=8)
    assert hm.shape == (1, 1, 12, 12) and hm.dtype == torch.float32
    assert hm[0, 0, 2, 3] == 1.0 and hm[0, 0].argmax() == 2 * 12 + 3
    sigma = 20 / 8
    np.testing.assert_allclose(hm[0, 0, 2, 4], np.exp(-1 / (2 * sigma**2)), rtol=1e-6)  # no half-pixel offset
    np.testing.assert_allclose(hm[0, 0].numpy(), _numpy_heatmap(3, 2, 1.0, 12, 12, sigma), atol=1e-6)
    # far cells are below the 0.1 floor: exactly 0, and the smallest non-zero value is >= 0.1
    assert hm[0, 0, 11, 11] == 0 and hm[hm > 0].min() >= 0.1


def test_heatmap_floor_normalisation_and_values():
    uv = torch.tensor([[[13.0, 21.0], [13.0, 21.0], [13.0, 21.0], [-12.0, 40.0], [40.0, 40.0]]])
    value = torch.tensor([[1.0, 0.5, 0.0, 1.0, 1.0]])
    hm = gaussian_heatmaps(uv, value, 64, 96, output_stride=4, sigma=1.5)
    assert hm.shape == (1, 5, 16, 24)
    for k in range(5):
        u, v = uv[0, k].numpy() / 4
        np.testing.assert_allclose(hm[0, k].numpy(), _numpy_heatmap(u, v, value[0, k].item(), 16, 24, 1.5),
                                   atol=1e-6)
    assert hm[0, 0].max() == 1.0  # off-grid peak (3.25, 5.25) renormalised to exactly 1
    assert 0.4 < hm[0, 1].max() < 0.5  # value 0.5: never renormalised
    assert hm[0, 2].abs().sum() == 0  # outside: all zero
    assert 0.1 <= hm[0, 3].max() < 0.5  # a landmark 3 cells outside the map keeps its small tail, unscaled


def test_loss_mask_excludes_only_inside_not_visible():
    assert loss_mask(torch.tensor([[1.0, 0.5, 0.0]])).tolist() == [[True, False, True]]


def test_heatmap_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(B, L, 2\)"):
        gaussian_heatmaps(torch.zeros(3, 2), torch.zeros(3), 96, 96)
    with pytest.raises(ValueError, match="divisible"):
        gaussian_heatmaps(torch.zeros(1, 1, 2), torch.zeros(1, 1), 90, 96)


# ---------------------------------------------------------------------------------------------------------
# image cache
# ---------------------------------------------------------------------------------------------------------


def test_cache_content_and_intrinsics(scene_data):
    scene, _, _, cache = scene_data
    assert cache.images.shape == (NUM_IMAGES, 96, 128, 3) and cache.images.dtype == np.uint8
    assert isinstance(cache.images, np.memmap)
    with Image.open(scene.image_path(scene.image_names[3])) as img:
        expected = np.asarray(img.convert("RGB").resize((128, 96), Image.BILINEAR))
    np.testing.assert_array_equal(cache.images[3], expected)
    sx, sy = 128 / SRC_W, 96 / SRC_H
    np.testing.assert_allclose(cache.K[0], [[FOCAL * sx, 0, SRC_W / 2 * sx], [0, FOCAL * sy, SRC_H / 2 * sy],
                                            [0, 0, 1]])


def test_cache_is_reused_without_decoding_and_rebuilt_when_images_change(tmp_path, monkeypatch):
    scene, _, _ = _write_scene(tmp_path / "s", seed=1)
    decoded = []
    real = image_cache_module.load_resized_image
    monkeypatch.setattr(image_cache_module, "load_resized_image", lambda *a: decoded.append(a) or real(*a))
    first = load_or_build_image_cache(scene, DOWNSAMPLE, tmp_path / "cache", progress=False)
    assert len(decoded) == NUM_IMAGES

    def no_decode(*a):
        raise AssertionError("the cache should have been reused")

    monkeypatch.setattr(image_cache_module, "load_resized_image", no_decode)
    second = load_or_build_image_cache(Indoor6Scene(scene.root, scene.name), DOWNSAMPLE, tmp_path / "cache",
                                       progress=False)
    assert second.folder == first.folder
    np.testing.assert_array_equal(second.images, first.images)

    # A changed image file gives another key: rebuilt, never stale.
    monkeypatch.setattr(image_cache_module, "load_resized_image", real)
    path = scene.image_path(scene.image_names[0])
    Image.fromarray(np.zeros((SRC_H, SRC_W, 3), np.uint8)).save(path, quality=95)
    third = load_or_build_image_cache(Indoor6Scene(scene.root, scene.name), DOWNSAMPLE, tmp_path / "cache",
                                      progress=False)
    assert third.folder != first.folder and third.images[0].max() < 5


def test_image_size_mismatch_names_file(tmp_path):
    path = tmp_path / "x.color.jpg"
    Image.fromarray(np.zeros((10, 20, 3), np.uint8)).save(path)
    with pytest.raises(SceneFormatError, match="x.color.jpg.*20x10"):
        load_resized_image(path, (40, 20), (32, 32))


# ---------------------------------------------------------------------------------------------------------
# patch sampling
# ---------------------------------------------------------------------------------------------------------


def test_positive_landmark_lands_on_its_target_peak_and_on_its_dot(scene_data):
    scene, xyz, vis, cache = scene_data
    # A wider rotation than the default makes a wrong homography (R_g instead of R_g^T) miss the dot.
    sampler = _sampler(scene, xyz, vis, cache, rotation_range=0.25, photometric=False)
    dataset = sampler.dataset(cache, seed=3)
    batch = _fast(sampler, dataset, [(e, i) for e in range(4) for i in range(5)])
    Q, P = sampler.positives, sampler.patches_per_item
    positive = (torch.arange(len(batch["frame"])) % P) < Q
    assert batch["warped"][positive].sum() >= 20 and (~batch["warped"][positive]).sum() >= 1
    R, t = scene.poses()
    checked = 0
    for k in np.flatnonzero(positive.numpy()):
        lm, frame = int(batch["patch_landmark"][k]), int(batch["frame"][k])
        if not vis[lm, frame]:
            continue  # this landmark's positive came from an image that does not see it
        u, v = batch["landmark_uv"][k, lm].numpy()
        if max(u, v) >= PATCH:
            # Official quirk: left = int(int(x) - U * ps) puts x just past the right edge when U > 1 - 1/ps.
            assert max(u, v) < PATCH + 1 and batch["visibility"][k, lm] == 0
            continue
        assert 0 <= u < PATCH and 0 <= v < PATCH
        assert batch["visibility"][k, lm] == 1.0 and batch["mask"][k, lm]
        hm = batch["heatmap"][k, lm]
        row, col = divmod(int(hm.argmax()), hm.shape[1])
        assert hm.max() == 1.0 and abs(col - u / STRIDE) <= 1 and abs(row - v / STRIDE) <= 1
        red = batch["image"][k, :, int(round(v)), int(round(u))].numpy()
        assert red[0] > 0.6 and red[1] < 0.35, f"patch {k}: no red dot at the landmark, colour {red}"
        # ... and the source image, at the landmark's independently computed projection, shows the same dot.
        uv_source, _ = project(xyz[lm][None], R[frame], t[frame], cache.K[frame])
        su, sv = uv_source[0]
        src = cache.images[frame, int(round(sv)), int(round(su))] / 255.0
        assert src[0] > 0.6 and src[1] < 0.35
        np.testing.assert_allclose(red, src, atol=0.25)
        checked += 1
    assert checked >= 40


def test_fast_path_matches_reference(scene_data):
    scene, xyz, vis, cache = scene_data
    sampler = _sampler(scene, xyz, vis, cache)
    dataset = sampler.dataset(cache, seed=11)
    keys = [(e, i) for e in range(2) for i in range(5)]
    fast = _fast(sampler, dataset, keys)
    refs = [reference_item(sampler, scene, DOWNSAMPLE, item_parameters(sampler, 11, k)) for k in keys]
    ref = {key: torch.cat([r[key] for r in refs]) for key in refs[0]}
    assert fast["warped"].any() and (~fast["warped"]).any()
    assert torch.equal(fast["warped"], ref["warped"]) and torch.equal(fast["frame"], ref["frame"])
    assert torch.equal(fast["visibility"], ref["visibility"]) and torch.equal(fast["mask"], ref["mask"])
    assert (fast["visibility"] == 0.5).any() and (fast["visibility"] == 1.0).sum() > len(keys) * 4
    torch.testing.assert_close(fast["landmark_uv"], ref["landmark_uv"], atol=1e-4, rtol=0)
    torch.testing.assert_close(fast["heatmap"], ref["heatmap"], atol=1e-6, rtol=0)
    torch.testing.assert_close(fast["image"], ref["image"], atol=2e-4, rtol=0)
    assert fast["image"].shape == (len(keys) * 8, 3, PATCH, PATCH)
    assert fast["heatmap"].shape == (len(keys) * 8, len(xyz), PATCH // STRIDE, PATCH // STRIDE)


def test_unaugmented_sampling_matches_reference_and_keeps_pixels(scene_data):
    scene, xyz, vis, cache = scene_data
    sampler = _sampler(scene, xyz, vis, cache, augment=False, photometric=False)
    dataset = sampler.dataset(cache, seed=5)
    fast = _fast(sampler, dataset, [0, 1, 2])
    ref = [reference_item(sampler, scene, DOWNSAMPLE, item_parameters(sampler, 5, k)) for k in [0, 1, 2]]
    assert not fast["warped"].any()
    torch.testing.assert_close(fast["image"], torch.cat([r["image"] for r in ref]), atol=0, rtol=0)
    torch.testing.assert_close(fast["heatmap"], torch.cat([r["heatmap"] for r in ref]), atol=1e-6, rtol=0)


def test_determinism_per_seed_and_epoch(scene_data):
    scene, xyz, vis, cache = scene_data
    sampler = _sampler(scene, xyz, vis, cache)
    a = _fast(sampler, sampler.dataset(cache, seed=7), [(0, 1), (0, 2)])
    b = _fast(sampler, sampler.dataset(cache, seed=7), [(0, 1), (0, 2)])
    c = _fast(sampler, sampler.dataset(cache, seed=8), [(0, 1), (0, 2)])
    d = _fast(sampler, sampler.dataset(cache, seed=7), [(1, 1), (1, 2)])
    for key in a:
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["image"], c["image"]) and not torch.equal(a["image"], d["image"])
    s = EpochShuffleSampler(10, seed=7)
    first = list(s)
    s.set_epoch(1)
    second = list(s)
    assert sorted(i for _, i in first) == list(range(10)) and {e for e, _ in second} == {1}
    assert [i for _, i in first] != [i for _, i in second]
    assert first == list(EpochShuffleSampler(10, seed=7))


def test_photometric_jitter_range(scene_data):
    scene, xyz, vis, cache = scene_data
    sampler = _sampler(scene, xyz, vis, cache)
    offsets = np.stack([item_parameters(sampler, 0, (0, i % 5)).photometric_offset for i in range(5)] +
                       [item_parameters(sampler, 0, (e, 0)).photometric_offset for e in range(1, 40)])
    per_channel = np.ptp(offsets, axis=2).max(axis=1) > 0
    assert per_channel.any() and (~per_channel).any()
    assert np.abs(offsets[per_channel]).max() <= 0.01 and np.abs(offsets[~per_channel]).max() <= 0.1
    assert np.abs(offsets[~per_channel]).max() > 0.02


def test_sensor_jitter_keeps_the_official_draws_and_batches_when_off(scene_data):
    scene, xyz, vis, cache = scene_data
    off, on = _sampler(scene, xyz, vis, cache), _sampler(scene, xyz, vis, cache, exposure_stops=1.0, noise_std=0.1)
    assert not off.sensor_jitter and on.sensor_jitter
    for key in [(0, 0), (1, 3), (2, 4)]:
        a, b = item_parameters(off, 3, key), item_parameters(on, 3, key)
        for field in ("landmarks", "frames", "quaternions", "focal_scales", "shift", "fallback_shift",
                      "random_corner", "photometric_offset"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        assert np.all(a.gain == 1.0) and np.all(a.noise_std == 0.0)
        assert np.all((b.gain >= 0.5) & (b.gain <= 2.0)) and np.ptp(b.gain) > 0
        assert np.all((b.noise_std >= 0) & (b.noise_std <= 0.1)) and np.ptp(b.noise_std) > 0
    keys = [(0, 1), (0, 2)]
    plain, jittered = _fast(off, off.dataset(cache, seed=3), keys), _fast(on, on.dataset(cache, seed=3), keys)
    again = _fast(on, on.dataset(cache, seed=3), keys)
    for key in plain:  # only the pixels change, the same way for the same batch
        assert torch.equal(jittered[key], again[key]), key
        if key != "image":
            assert torch.equal(plain[key], jittered[key]), key
    assert not torch.equal(plain["image"], jittered["image"])
    assert jittered["image"].min() >= 0 and jittered["image"].max() <= 1


def _assert_linear_gain(plain, jittered, gain):
    """jittered's linear light is plain's times ``gain`` (P, 3) per patch and channel, away from clipping."""
    expected = gain[:, :, None, None].expand_as(plain)
    kept = (plain.pow(2.2) * expected < 0.99) & (plain > 0.1)
    ratio = jittered.pow(2.2)[kept] / plain.pow(2.2)[kept]
    torch.testing.assert_close(ratio, expected[kept], atol=1e-3, rtol=1e-3)


def test_colour_cast_keeps_the_other_draws(scene_data):
    scene, xyz, vis, cache = scene_data
    sensor = _sampler(scene, xyz, vis, cache, exposure_stops=1.0, noise_std=0.1)
    cast = _sampler(scene, xyz, vis, cache, exposure_stops=1.0, noise_std=0.1, colour_stops=0.5)
    assert cast.sensor_jitter and _sampler(scene, xyz, vis, cache, colour_stops=0.5).sensor_jitter
    for key in [(0, 0), (1, 3)]:
        a, b = item_parameters(sensor, 3, key), item_parameters(cast, 3, key)
        for field in ("landmarks", "frames", "quaternions", "photometric_offset", "noise_std", "noise_seed"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        ratio = b.gain / a.gain  # the cast on top of the same exposure
        assert np.all((ratio >= 2**-0.5) & (ratio <= 2**0.5)) and np.ptp(ratio, axis=1).min() > 0
    with pytest.raises(ValueError, match="colour_stops must be >= 0"):
        _sampler(scene, xyz, vis, cache, colour_stops=-1.0)


def test_sensor_jitter_gain_and_noise_act_as_documented(scene_data):
    scene, xyz, vis, cache = scene_data
    keys = [(0, 1), (0, 2), (0, 3)]
    plain_sampler = _sampler(scene, xyz, vis, cache, photometric=False)
    plain = _fast(plain_sampler, plain_sampler.dataset(cache, seed=4), keys)["image"]
    # exposure only: each patch's linear light scaled by its gain (away from the clipping at 1)
    exposed_sampler = _sampler(scene, xyz, vis, cache, photometric=False, exposure_stops=1.0)
    dataset = exposed_sampler.dataset(cache, seed=4)
    gain = torch.from_numpy(np.concatenate([dataset[k]["gain"] for k in keys]))
    assert torch.equal(gain, gain[:, :1].expand_as(gain))  # one gain for the three channels
    exposed = _fast(exposed_sampler, dataset, keys)["image"]
    _assert_linear_gain(plain, exposed, gain)
    # colour cast only: each channel's linear light scaled by its own gain
    cast_sampler = _sampler(scene, xyz, vis, cache, photometric=False, colour_stops=0.5)
    dataset = cast_sampler.dataset(cache, seed=4)
    gain = torch.from_numpy(np.concatenate([dataset[k]["gain"] for k in keys]))
    assert np.ptp(gain.numpy(), axis=1).min() > 0 and gain.min() >= 2**-0.5 and gain.max() <= 2**0.5
    _assert_linear_gain(plain, _fast(cast_sampler, dataset, keys)["image"], gain)
    # noise only: per patch, the pixel differences have the patch's standard deviation (before the clamp)
    noisy_sampler = _sampler(scene, xyz, vis, cache, photometric=False, noise_std=0.2)
    dataset = noisy_sampler.dataset(cache, seed=4)
    std = np.concatenate([dataset[k]["noise_std"] for k in keys])
    noisy = _fast(noisy_sampler, dataset, keys)["image"]
    inside = (plain > 0.25) & (plain < 0.75)
    for k in np.flatnonzero(std > 0.02):
        diff = (noisy[k] - plain[k])[inside[k]]
        assert abs(float(diff.std()) / std[k] - 1) < 0.15, (k, float(diff.std()), std[k])


def test_patch_sampler_validates_inputs(scene_data):
    scene, xyz, vis, cache = scene_data
    with pytest.raises(ValueError, match="multiple of the output stride"):
        _sampler(scene, xyz, vis, cache, patch_size=44)
    with pytest.raises(ValueError, match="exceeds the training image size"):
        _sampler(scene, xyz, vis, cache, patch_size=128)
    with pytest.raises(ValueError, match=r"visibility must have shape \(L, M\)"):
        _sampler(scene, xyz, vis[:3], cache)


# ---------------------------------------------------------------------------------------------------------
# DataModule
# ---------------------------------------------------------------------------------------------------------


def _datamodule(scene, cache_dir, ids=(0, 3, 5, 7, 8, 12), xyz=None, visibility=None, **kw):
    lm_dir = scene.landmarks_dir
    args = dict(image_downsample=DOWNSAMPLE, batch_size=2, num_workers=0, patch_size=PATCH, output_stride=STRIDE,
                cache_dir=cache_dir, seed=0, pin_memory=False)
    args.update(kw)
    xyz = io6.read_landmarks(lm_dir / "landmarks-20.txt") if xyz is None else xyz
    visibility = lm_dir / "visibility-20.txt" if visibility is None else visibility
    return LandmarkDataModule(scene.root, scene.name, list(ids), xyz, visibility, **args)


def test_datamodule_batches_have_documented_shapes(scene_data, tmp_path):
    scene, xyz, vis, cache = scene_data
    ids = [0, 3, 5, 7, 8, 12]
    dm = _datamodule(scene, cache.folder.parent, ids=ids, val_max_images=1, channels_last=True)
    dm.prepare_data()
    dm.setup("fit")
    assert dm.cache.folder == cache.folder  # the shared cache is reused
    assert dm.image_size == (128, 96) and dm.num_landmarks == len(ids)
    train = dm.train_dataloader()
    assert len(train.dataset) == 5
    batch = dm.on_after_batch_transfer(next(iter(train)), 0)
    assert batch["image"].shape == (16, 3, PATCH, PATCH) and batch["image"].is_contiguous(
        memory_format=torch.channels_last)
    assert batch["heatmap"].shape == (16, len(ids), 6, 6) and batch["mask"].shape == (16, len(ids))
    assert batch["image"].dtype == torch.float32 and 0 <= batch["image"].min() and batch["image"].max() <= 1
    val = next(iter(dm.val_dataloader()))
    assert val["image"].shape == (1, 3, 96, 128) and val["K"].shape == (1, 3, 3)
    assert val["landmarks_cam"].shape == (1, len(ids), 3) and val["landmark_uv"].shape == (1, len(ids), 2)
    assert val["frame"].tolist() == [5]
    val_on_device = dm.on_after_batch_transfer(val, 0)  # the network's channels-last layout, the same pixels
    assert val_on_device["image"].is_contiguous(memory_format=torch.channels_last) and not val["image"].is_contiguous(
        memory_format=torch.channels_last)
    assert torch.equal(val_on_device["image"], val["image"]) and val_on_device["K"] is val["K"]
    R, t = scene.poses()
    uv, z = project(xyz[ids], R[5], t[5], cache.K[5])
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < 128) & (uv[:, 1] >= 0) & (uv[:, 1] < 96) & (z > 0)
    expected = np.where(inside, np.where(vis[ids, 5], 1.0, 0.5), 0.0)
    np.testing.assert_array_equal(val["visibility"][0].numpy(), expected)
    np.testing.assert_allclose(val["landmark_uv"][0].numpy(), uv, atol=1e-4)
    np.testing.assert_allclose(val["landmarks_cam"][0].numpy(), xyz[ids] @ R[5].T + t[5], atol=1e-5)
    assert next(iter(dm.test_dataloader()))["frame"].tolist() == [6]
    # The member subset (len(ids) rows) is accepted as well and gives the same targets.
    sub = _datamodule(scene, cache.folder.parent, ids=ids, xyz=xyz[ids], visibility=vis)
    np.testing.assert_array_equal(sub.landmarks_xyz, dm.landmarks_xyz)
    np.testing.assert_array_equal(sub.visibility, dm.visibility)


def test_datamodule_in_a_lightning_trainer(scene_data):
    import lightning as L

    scene, _, _, cache = scene_data
    dm = _datamodule(scene, cache.folder.parent, val_max_images=1)
    seen = []

    class Probe(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.conv = torch.nn.Conv2d(3, 6, 1)

        def training_step(self, batch, _):
            seen.append((self.current_epoch, tuple(batch["image"].shape), tuple(batch["heatmap"].shape),
                         batch["frame"][[4, 12]].tolist()))  # random patches: frame of the item itself
            pooled = torch.nn.functional.avg_pool2d(self.conv(batch["image"]), STRIDE)
            return ((pooled - batch["heatmap"]) ** 2)[batch["mask"]].sum()

        def validation_step(self, batch, _):
            assert batch["image"].shape == (1, 3, 96, 128)

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=1e-3)

    trainer = L.Trainer(max_epochs=2, limit_train_batches=1, limit_val_batches=1, accelerator="cpu",
                        logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0)
    trainer.fit(Probe(), datamodule=dm)
    # Lightning's set_epoch reaches the sampler: each epoch starts with its own (seed, epoch) permutation.
    train = scene.split_indices("train")
    expected = [train[epoch_permutation(5, 0, e)[:2]].tolist() for e in (0, 1)]
    assert expected[0] != expected[1]
    assert seen == [(e, (16, 3, PATCH, PATCH), (16, 6, 6, 6), expected[e]) for e in (0, 1)]


def test_worker_processes_give_the_same_batches(scene_data):
    scene, _, _, cache = scene_data
    batches = []
    for workers in (0, 2):
        dm = _datamodule(scene, cache.folder.parent, num_workers=workers)
        dm.setup("fit")
        loader = dm.train_dataloader()
        loader.sampler.set_epoch(3)
        batches.append(dm.on_after_batch_transfer(next(iter(loader)), 0))
    for key in batches[0]:
        assert torch.equal(batches[0][key], batches[1][key]), key


def test_datamodule_validation_errors(scene_data, tmp_path):
    scene, xyz, vis, cache = scene_data
    cache_dir = cache.folder.parent
    bad = tmp_path / "visibility-bad.txt"
    io6.write_visibility(bad, vis[:, :5])
    with pytest.raises(SceneFormatError, match="visibility-bad.txt.*7 columns"):
        _datamodule(scene, cache_dir, visibility=bad)
    with pytest.raises(LandmarkDataError, match="no train image"):
        _datamodule(scene, cache_dir, visibility=np.zeros_like(vis))
    with pytest.raises(LandmarkDataError, match=r"landmark_ids must lie in \[0, 20\)"):
        _datamodule(scene, cache_dir, ids=(0, 20))
    with pytest.raises(LandmarkDataError, match="duplicates"):
        _datamodule(scene, cache_dir, ids=(1, 1))
    nan_xyz = xyz.copy()
    nan_xyz[4, 1] = np.nan
    with pytest.raises(LandmarkDataError, match=r"NaN or inf in rows \[4\]"):
        _datamodule(scene, cache_dir, xyz=nan_xyz)
    with pytest.raises(LandmarkDataError, match=r"visibility must have shape \(20, 7\)"):
        _datamodule(scene, cache_dir, visibility=vis[:, :6])


def test_val_cap_is_evenly_spaced():
    np.testing.assert_array_equal(evenly_spaced(np.arange(10, 20), 3), [10, 14, 19])
    np.testing.assert_array_equal(evenly_spaced(np.arange(4), None), np.arange(4))
    with pytest.raises(LandmarkDataError, match="val_max_images"):
        evenly_spaced(np.arange(4), 0)
