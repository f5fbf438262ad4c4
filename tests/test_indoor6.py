"""Round trips and validation errors of every Indoor-6 file format (official ``dataloader/indoor6.py``)."""

import pickle

import numpy as np
import pytest

from sldstar.geometry import look_at
from sldstar.scene import indoor6 as io6
from sldstar.scene.indoor6 import Indoor6Scene, Intrinsics, SceneFormatError


def _write_tiny_scene(root, name="scene", n=5):
    images = root / name / "images"
    images.mkdir(parents=True)
    for i in range(n):
        stem = images / f"image-{i:06d}."
        (images / f"image-{i:06d}.color.jpg").write_bytes(b"jpg")
        R, t = look_at([0.1 * i, 0, 1.5], [2, 1, 1.2])
        io6.write_pose(f"{stem}pose.txt", R, t)
        io6.write_intrinsics(f"{stem}intrinsics.txt", Intrinsics(640, 360, 500.0, 320, 180, 0.0, f"{i % 2}-f{i}.jpg"))
    names = sorted(p.name for p in images.glob("*.color.jpg"))
    split = {"train": names[:3], "val": names[3:4], "test": names[4:],
             "train_idx": [0, 1, 2], "val_idx": [3], "test_idx": [4]}
    io6.write_split(root / name / "train_test_val.pkl", split)
    return Indoor6Scene(root, name)


def test_pose_round_trip(tmp_path):
    R, t = look_at([1, 2, 1.5], [0, 0, 1])
    io6.write_pose(tmp_path / "a.pose.txt", R, t)
    R2, t2 = io6.read_pose(tmp_path / "a.pose.txt")
    np.testing.assert_allclose(R2, R, atol=1e-9)
    np.testing.assert_allclose(t2, t, atol=1e-9)


def test_pose_with_homogeneous_row_is_accepted(tmp_path):
    R, t = look_at([1, 2, 1.5], [0, 0, 1])
    M = np.vstack([np.hstack([R, t[:, None]]), [0, 0, 0, 1]])
    np.savetxt(tmp_path / "b.pose.txt", M)
    np.testing.assert_allclose(io6.read_pose(tmp_path / "b.pose.txt")[0], R, atol=1e-9)


@pytest.mark.parametrize(
    "content, message",
    [
        ("1 0 0 0\n0 1 0 0\n", "expected 3 lines"),
        ("1 0 0 0\n0 1 0 0\n0 0 1\n", "line 3"),
        ("1 0 0 0\n0 1 0 0\n0 0 x 0\n", "expected numbers"),
        ("2 0 0 0\n0 1 0 0\n0 0 1 0\n", "not a rigid rotation"),
        ("1 0 0 0\n0 1 0 0\n0 0 nan 0\n", "non-finite"),
    ],
)
def test_malformed_pose_names_file_and_problem(tmp_path, content, message):
    path = tmp_path / "image-000001.pose.txt"
    path.write_text(content)
    with pytest.raises(SceneFormatError, match=message) as err:
        io6.read_pose(path)
    assert "image-000001.pose.txt" in str(err.value)


def test_missing_pose_file(tmp_path):
    with pytest.raises(SceneFormatError, match="missing pose file"):
        io6.read_pose(tmp_path / "nope.pose.txt")


def test_intrinsics_round_trip_and_double_space(tmp_path):
    intr = Intrinsics(1280, 720, 1050.5, 640.25, 360.75, 0.0123, "7-frame000001.jpg")
    io6.write_intrinsics(tmp_path / "a.intrinsics.txt", intr)
    back = io6.read_intrinsics(tmp_path / "a.intrinsics.txt")
    assert back.width == 1280 and back.height == 720 and back.colmap_name == "7-frame000001.jpg"
    np.testing.assert_allclose([back.f, back.cx, back.cy, back.k], [1050.5, 640.25, 360.75, 0.0123])
    assert back.session == 7
    # The release has a double space somewhere: split(' ') gives 8 fields ([main] ``Indoor6``).
    (tmp_path / "b.intrinsics.txt").write_text("1280 720 1050.5 640 360  0.01 3-x.jpg\n")
    assert io6.read_intrinsics(tmp_path / "b.intrinsics.txt").colmap_name == "3-x.jpg"


@pytest.mark.parametrize(
    "content, message",
    [
        ("1280 720 1000 640\n", "expected 7 fields"),
        ("1280 720 abc 640 360 0 1-a.jpg\n", "expected numbers"),
        ("1280.5 720 1000 640 360 0 1-a.jpg\n", "positive integers"),
        ("1280 720 -5 640 360 0 1-a.jpg\n", "focal length must be positive"),
        ("1280 720 1000 640 360 0 1-a.jpg\n1 2 3\n", "expected one line"),
    ],
)
def test_malformed_intrinsics(tmp_path, content, message):
    path = tmp_path / "image-000002.intrinsics.txt"
    path.write_text(content)
    with pytest.raises(SceneFormatError, match=message) as err:
        io6.read_intrinsics(path)
    assert "image-000002.intrinsics.txt" in str(err.value)


def test_session_id_must_be_an_integer_prefix():
    with pytest.raises(ValueError, match="integer session id"):
        io6.session_of("frame-0001.jpg")
    assert io6.session_of("12-frame-0001.jpg") == 12


def test_landmarks_round_trip_4_decimals(tmp_path):
    xyz = np.random.default_rng(0).normal(size=(7, 3)) * 3
    io6.write_landmarks(tmp_path / "landmarks-7v1.txt", xyz)
    lines = (tmp_path / "landmarks-7v1.txt").read_text().splitlines()
    assert lines[0] == "7" and lines[1].split()[0] == "0" and len(lines) == 8
    np.testing.assert_allclose(io6.read_landmarks(tmp_path / "landmarks-7v1.txt"), xyz, atol=5e-5)


def test_landmarks_errors(tmp_path):
    p = tmp_path / "landmarks-3.txt"
    p.write_text("3\n0 1 2 3\n1 1 2 3\n")
    with pytest.raises(SceneFormatError, match="count line says 3 landmarks but 2 landmark lines follow"):
        io6.read_landmarks(p)
    p.write_text("three\n")
    with pytest.raises(SceneFormatError, match="landmark count"):
        io6.read_landmarks(p)
    with pytest.raises(ValueError, match="NaN"):
        io6.write_landmarks(p, np.array([[np.nan, 0, 0]]))


def test_visibility_round_trip_and_shape_check(tmp_path):
    vis = np.random.default_rng(1).random((4, 9)) > 0.5
    p = tmp_path / "visibility-4.txt"
    io6.write_visibility(p, vis)
    assert (p.read_text().splitlines()[0].split() == [str(int(v)) for v in vis[0]])
    np.testing.assert_array_equal(io6.read_visibility(p, shape=(4, 9)), vis)
    with pytest.raises(SceneFormatError, match=r"expected 4 rows \(landmarks\) x 10 columns"):
        io6.read_visibility(p, shape=(4, 10))
    p.write_text("0 1 2\n")
    with pytest.raises(SceneFormatError, match="0 or 1"):
        io6.read_visibility(p)


def test_split_round_trip_and_index_check(tmp_path):
    scene = _write_tiny_scene(tmp_path)
    assert scene.split["train_idx"] == [0, 1, 2]
    np.testing.assert_array_equal(scene.split_indices("test"), [4])
    with open(scene.split_path, "rb") as fh:
        raw = pickle.load(fh)
    assert isinstance(raw["train_idx"], list)  # the official code concatenates with +
    raw["val_idx"] = [2]
    with open(scene.split_path, "wb") as fh:
        pickle.dump(raw, fh)
    with pytest.raises(SceneFormatError, match="position in the sorted image list is 3"):
        io6.read_split(scene.split_path, scene.image_names)


def test_split_missing_key(tmp_path):
    p = tmp_path / "train_test_val.pkl"
    p.write_bytes(pickle.dumps({"train": [], "val": [], "test": []}))
    with pytest.raises(SceneFormatError, match="missing key 'train_idx'"):
        io6.read_split(p)


def test_scene_frames_and_paths(tmp_path):
    scene = _write_tiny_scene(tmp_path)
    scene.validate()
    assert scene.num_images == 5
    R, t = scene.poses()
    assert R.shape == (5, 3, 3) and t.shape == (5, 3)
    assert scene.frames[1].intrinsics.session == 1
    assert scene.colmap_dir().as_posix().endswith("indoor6-colmap/scene-tr/sparse/0")
    assert scene.depth_path("image-000001.color.jpg").name == "image-000001.color.scaled_depth.npy"
    assert scene.visibility_path(300, "v1", "_mesh").name == "visibility-300v1_mesh.txt"


def test_scene_missing_image_and_folder(tmp_path):
    scene = _write_tiny_scene(tmp_path)
    with pytest.raises(SceneFormatError, match="scene folder does not exist"):
        Indoor6Scene(tmp_path, "other")
    (scene.images_dir / "image-000003.pose.txt").unlink()
    with pytest.raises(SceneFormatError, match="image-000003.pose.txt: missing pose file"):
        _ = Indoor6Scene(tmp_path, "scene").frames


def test_scene_visibility_wrong_shape_names_file(tmp_path):
    scene = _write_tiny_scene(tmp_path)
    io6.write_visibility(scene.visibility_path(3, "x", "_mesh"), np.zeros((3, 4), bool))
    with pytest.raises(SceneFormatError, match="visibility-3x_mesh.txt: expected 3 rows"):
        scene.read_visibility(3, "x", "_mesh")


def test_depth_round_trip_and_errors(tmp_path):
    d = np.random.default_rng(2).random((6, 8)).astype(np.float32)
    io6.write_depth(tmp_path / "a.npy", d)
    np.testing.assert_array_equal(io6.read_depth(tmp_path / "a.npy"), d)
    np.save(tmp_path / "b.npy", np.zeros((2, 3, 4)))
    with pytest.raises(SceneFormatError, match="2-D depth map"):
        io6.read_depth(tmp_path / "b.npy")


def test_atomic_write_leaves_no_partial_file(tmp_path):
    from sldstar.io_utils import atomic_path

    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]
