"""Importing a user's COLMAP model + images as an Indoor-6 scene."""

import os
from dataclasses import replace

import numpy as np
import pytest

from sldstar.scene import colmap
from sldstar.scene.importer import ImportError_, import_colmap_scene


@pytest.fixture(scope="module")
def user_model(tiny_prepared, tmp_path_factory):
    """A COLMAP model and an image folder laid out as a user has them (images named as in the model)."""
    scene = tiny_prepared.scene
    model = colmap.read_model(scene.colmap_dir())
    images = tmp_path_factory.mktemp("user_images")
    by_colmap = {f.intrinsics.colmap_name: f for f in scene.frames}
    for name in model.image_names:
        os.symlink(scene.image_path(by_colmap[name].name), images / name)
    return model, scene.colmap_dir(), images, by_colmap


def test_import_every_k_round_trip(user_model, tmp_path):
    model, model_dir, images, by_colmap = user_model
    scene = import_colmap_scene(model_dir, images, tmp_path, "mine", split="every_k", every_k=4, progress=False)
    assert scene.num_images == model.num_images
    sizes = {s: len(scene.split_indices(s)) for s in ("train", "val", "test")}
    assert sizes["test"] == int(np.ceil(model.num_images / 4)) and sizes["train"] > sizes["test"]
    for f in scene.frames:  # poses and intrinsics survive exactly, names map back to the model
        src = by_colmap[f.intrinsics.colmap_name]
        np.testing.assert_allclose(f.R, src.R, atol=1e-8)
        np.testing.assert_allclose(f.K, src.K, atol=1e-5)
    tr = colmap.read_model(scene.colmap_dir())
    train_names = {scene.frames[i].intrinsics.colmap_name for i in scene.split_indices("train")}
    assert set(tr.image_names) <= train_names  # the -tr model never sees a test image
    assert tr.num_points > 0 and np.all(tr.track_lengths() >= 2)


def test_import_by_session_and_lists(user_model, tmp_path):
    model, model_dir, images, _ = user_model
    scene = import_colmap_scene(model_dir, images, tmp_path, "s", split="session", test_sessions=[1],
                                progress=False)
    assert {scene.frames[i].intrinsics.session for i in scene.split_indices("test")} == {1}
    test_list = tmp_path / "test.txt"
    test_list.write_text(model.image_names[0] + "\n")
    scene = import_colmap_scene(model_dir, images, tmp_path, "l", split="lists", lists={"test": test_list},
                                progress=False)
    assert len(scene.split_indices("test")) == 1
    test_list.write_text("nope.jpg\n")
    with pytest.raises(ImportError_, match=r"test.txt, line 1: image 'nope.jpg' is not in the COLMAP model"):
        import_colmap_scene(model_dir, images, tmp_path, "l2", split="lists", lists={"test": test_list},
                            progress=False)


def test_distorted_model_is_rejected_without_undistortion(user_model, tmp_path):
    model, _, images, _ = user_model
    distorted = replace(model, camera_models=["SIMPLE_RADIAL"] * model.num_images,
                        params=[np.r_[k[0, 0], k[0, 2], k[1, 2], 0.05] for k in model.K])
    colmap.write_model(distorted, tmp_path / "distorted")
    with pytest.raises(ImportError_, match="distorted camera models.*SIMPLE_RADIAL"):
        import_colmap_scene(tmp_path / "distorted", images, tmp_path, "d", split="every_k", undistort=False,
                            progress=False)


def test_missing_image_and_bad_split_are_clear(user_model, tmp_path):
    model, model_dir, images, _ = user_model
    with pytest.raises(ImportError_, match="image folder not found"):
        import_colmap_scene(model_dir, tmp_path / "none", tmp_path, "x", split="every_k", progress=False)
    with pytest.raises(ImportError_, match="needs --test-sessions"):
        import_colmap_scene(model_dir, images, tmp_path, "x", split="session", progress=False)
    with pytest.raises(ImportError_, match="already exists"):
        (tmp_path / "exists").mkdir()
        import_colmap_scene(model_dir, images, tmp_path, "exists", split="every_k", progress=False)


def test_distorted_model_is_undistorted_by_default(user_model, tmp_path):
    model, _, images, _ = user_model
    distorted = replace(model, camera_models=["SIMPLE_RADIAL"] * model.num_images,
                        params=[np.r_[k[0, 0], k[0, 2], k[1, 2], 0.02] for k in model.K])
    colmap.write_model(distorted, tmp_path / "distorted")
    scene = import_colmap_scene(tmp_path / "distorted", images, tmp_path, "u", split="every_k", progress=False)
    assert scene.num_images == model.num_images
    assert all(f.intrinsics.k == 0.0 for f in scene.frames)  # pinhole now
