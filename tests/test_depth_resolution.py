"""Depth maps at another resolution than their images are resampled to the image (or rejected naming the file and
both sizes), and images without a depth alignment never reach the labels."""

import json
import shutil

import cv2
import numpy as np
import pytest

from sldstar.visibility.depth_alignment import DepthDataError, depth_at_image_size


def _ramp(width, height, step):
    """Depth linear in the pixel-centre coordinates of a width x height grid whose pixels are ``step`` px of the
    full-resolution image: 1 m + 1 mm per full-resolution column + 2 mm per row."""
    x = (np.arange(width) + 0.5) * step
    y = (np.arange(height) + 0.5) * step
    return (1.0 + 0.001 * x[None, :] + 0.002 * y[:, None]).astype(np.float32)


def test_a_half_resolution_map_is_resampled_to_the_image():
    full = _ramp(160, 120, 1)
    resampled = depth_at_image_size(_ramp(80, 60, 2), 160, 120, "half.npy")
    assert resampled.shape == (120, 160)
    # bilinear interpolation is exact for a linear field away from the border (where cv2 repeats the edge)
    np.testing.assert_allclose(resampled[2:-2, 2:-2], full[2:-2, 2:-2], rtol=1e-6)
    same = _ramp(160, 120, 1)
    assert depth_at_image_size(same, 160, 120) is same  # the image's size: untouched


def test_holes_stay_holes_when_resampled():
    half = _ramp(80, 60, 2)
    half[30, 40] = 0.0  # no depth
    half[10, 10] = np.nan
    out = depth_at_image_size(half, 160, 120)
    assert np.isnan(out[60:62, 80:82]).all() and np.isnan(out[20:22, 20:22]).all()
    assert np.isfinite(out).mean() > 0.99  # only the neighbourhoods of the two holes
    assert np.nanmin(out) >= half[half > 0].min() - 1e-6  # nothing between a depth and "no depth" is invented


def test_another_aspect_ratio_is_rejected_naming_the_file_and_both_sizes():
    with pytest.raises(DepthDataError, match=r"depth/image-000001\.color\.npy: depth map is 100x100 .* image is "
                                             r"160x120"):
        depth_at_image_size(np.ones((100, 100), np.float32), 160, 120, "depth/image-000001.color.npy")


def _copy_scene(scene, dest, resize_depth):
    """The scene (and its SfM model) copied to ``dest`` with each depth map passed through ``resize_depth``."""
    from sldstar.scene.indoor6 import Indoor6Scene, read_depth, write_depth

    shutil.copytree(scene.scene_dir, dest / scene.name, ignore=shutil.ignore_patterns("depth", "mesh", "reports"))
    shutil.copytree(scene.root / "indoor6-colmap", dest / "indoor6-colmap")
    for path in sorted(scene.depth_dir.glob("*.npy")):
        write_depth(dest / scene.name / "depth" / path.name, resize_depth(read_depth(path)))
    return Indoor6Scene(dest, scene.name)


def test_prepare_aligns_and_fuses_half_resolution_depth_like_full_resolution(tiny_prepared, tiny_overrides,
                                                                             tmp_path):
    """A scene whose depth maps are at half resolution gives the alignment of the full-resolution maps: same
    images kept, same affine maps (before, the keypoints were sampled at the wrong pixels)."""
    from conftest import compose_config

    from sldstar.pipelines.artifacts import plain_config
    from sldstar.pipelines.prepare import mesh_stage

    scene_cfg = plain_config(compose_config("prepare", tiny_overrides[:2]).scene)
    full = tiny_prepared.scene
    half = _copy_scene(full, tmp_path, lambda d: cv2.resize(d, (d.shape[1] // 2, d.shape[0] // 2),
                                                            interpolation=cv2.INTER_AREA))
    assert np.load(next(half.depth_dir.glob("*.npy"))).shape == (full.frames[0].height // 2,
                                                                  full.frames[0].width // 2)
    mesh_full, source_full, _ = mesh_stage(full, scene_cfg, progress=False)
    mesh_half, source_half, _ = mesh_stage(half, scene_cfg, progress=False)
    kept_full = np.isfinite(source_full.scale) & (source_full.scale > 0)

    def alignment_report(mesh_path):  # mesh/mesh-<hash>.ply beside mesh/alignment-<hash>.json
        return json.loads(mesh_path.with_name(mesh_path.stem.replace("mesh-", "alignment-") + ".json").read_text())

    report, full_report = alignment_report(mesh_half), alignment_report(mesh_full)
    assert abs(report["images_kept"] - full_report["images_kept"]) <= 1 and report["images_kept"] > 0
    both = kept_full & np.isfinite(source_half.scale)
    assert both.sum() >= 0.9 * kept_full.sum()
    np.testing.assert_allclose(source_half.scale[both], source_full.scale[both], rtol=0.05)
    assert source_half.metric(int(np.flatnonzero(both)[0])).shape == (full.frames[0].height, full.frames[0].width)
    assert mesh_half.stat().st_size > 0


def test_a_frame_without_an_alignment_has_no_metric_depth(tiny_prepared, tmp_path):
    """metric() of an unaligned frame is None ("no depth file" for TSDF and sfm_depth), not an all-NaN map that
    the compat sfm_depth mode would turn into zeros and arbitrary normals."""
    from sldstar.pipelines.prepare import DepthSource, depth_files

    scene = tiny_prepared.scene
    files = depth_files(scene)
    j = next(i for i, f in enumerate(files) if f is not None)
    scale, shift = np.full(len(files), np.nan), np.full(len(files), np.nan)
    source = DepthSource(scene, files, scale, shift)
    assert source.metric(j) is None
    scale[j], shift[j] = 2.0, 0.5
    raw = source.raw(j)
    np.testing.assert_allclose(source.metric(j)[raw > 0], 2.0 * raw[raw > 0] + 0.5, rtol=1e-6)
    # a file at another aspect ratio is named with both sizes
    bad = tmp_path / files[j].name
    np.save(bad, np.ones((10, 10), np.float32))
    files = list(files)
    files[j] = bad
    with pytest.raises(DepthDataError, match=rf"{bad.name}: depth map is 10x10 .* image is "
                                             rf"{scene.frames[j].width}x{scene.frames[j].height}"):
        DepthSource(scene, files, scale, shift).raw(j)
