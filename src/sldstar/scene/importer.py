"""Import your own COLMAP model + images as a scene in the Indoor-6 layout.

    python -m sldstar.scene.importer --model path/to/sparse/0 --images path/to/images \
        --out data --name my_scene --split session --test-sessions 3 --val-sessions 2

What it writes (see sldstar.scene.indoor6): images/image-XXXXXX.color.jpg + .pose.txt + .intrinsics.txt,
train_test_val.pkl, <name>_{train,val,test}.txt, and the SfM model of the train images only at
indoor6-colmap/<name>-tr/sparse/0 (tracks restricted to train images, points seen by fewer than 2 train images
dropped), so landmark selection never sees the test images.

Camera models: SIMPLE_PINHOLE / PINHOLE are used as they are (fx != fy is made square by resampling the image
horizontally, because Indoor-6 stores a single focal length). Models with distortion (SIMPLE_RADIAL, RADIAL, OPENCV,
...) are undistorted with COLMAP's undistorter first (``--undistort``, the default) or rejected with a message
(``--no-undistort``); distortion is never silently ignored.

Image names: the Indoor-6 convention puts an integer capture-session id before the first '-' of the COLMAP name.
``--session-from prefix`` keeps such names; ``--session-from folder`` numbers the sub-folders of the image names
(``day1/img.jpg`` -> session 0); ``--session-from none`` puts every image in session 0.
"""

from __future__ import annotations

import argparse
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
from PIL import Image
from tqdm import tqdm

from sldstar.io_utils import atomic_write_text
from sldstar.scene import colmap
from sldstar.scene.indoor6 import (
    Indoor6Scene,
    Intrinsics,
    read_image,
    session_of,
    write_intrinsics,
    write_pose,
    write_split,
)

log = logging.getLogger(__name__)

UNDISTORTED_MODELS = ("SIMPLE_PINHOLE", "PINHOLE")
SPLIT_RULES = ("session", "lists", "every_k")


class ImportError_(ValueError):
    """The COLMAP model or the import options cannot make a valid scene."""


def session_ids(names: list[str], session_from: str) -> np.ndarray:
    if session_from == "prefix":
        try:
            return np.array([session_of(n) for n in names])
        except ValueError as err:
            raise ImportError_(f"{err}. Use --session-from folder or none for names without a session prefix") from err
    if session_from == "folder":
        folders = [str(Path(n).parent) for n in names]
        order = {f: i for i, f in enumerate(sorted(set(folders)))}
        return np.array([order[f] for f in folders])
    if session_from == "none":
        return np.zeros(len(names), dtype=int)
    raise ImportError_(f"unknown --session-from {session_from!r}; expected prefix, folder or none")


def split_images(names: list[str], sessions: np.ndarray, rule: str, *, test_sessions=(), val_sessions=(),
                 lists: dict[str, Path] | None = None, every_k: int = 10) -> np.ndarray:
    """Assign each image to 'train', 'val' or 'test'. Returns an array of split names (I,)."""
    split = np.full(len(names), "train", dtype=object)
    if rule == "session":
        if not test_sessions:
            raise ImportError_("--split session needs --test-sessions (integer session ids)")
        split[np.isin(sessions, list(val_sessions))] = "val"
        split[np.isin(sessions, list(test_sessions))] = "test"
    elif rule == "lists":
        lists = lists or {}
        if "test" not in lists:
            raise ImportError_("--split lists needs at least --test-list")
        index = {n: i for i, n in enumerate(names)}
        index.update({Path(n).name: i for i, n in enumerate(names)})
        for part in ("val", "test"):
            if part not in lists:
                continue
            path = Path(lists[part])
            if not path.is_file():
                raise ImportError_(f"{path}: split list file not found")
            for line_no, line in enumerate(path.read_text().splitlines(), 1):
                line = line.strip()
                if not line:
                    continue
                if line not in index:
                    raise ImportError_(f"{path}, line {line_no}: image {line!r} is not in the COLMAP model")
                split[index[line]] = part
    elif rule == "every_k":
        if every_k < 3:
            raise ImportError_("--every-k must be >= 3 (every k-th image is a test image, the next one a val image)")
        order = np.argsort(names)
        split[order[::every_k]] = "test"
        split[order[1::every_k]] = "val"
    else:
        raise ImportError_(f"unknown split rule {rule!r}; expected one of {SPLIT_RULES}")
    if not np.any(split == "train") or not np.any(split == "test"):
        raise ImportError_(f"split rule {rule!r} gives {np.sum(split == 'train')} train and "
                           f"{np.sum(split == 'test')} test images; both must be non-empty")
    return split


def _square_pixels(img: Image.Image, K: np.ndarray) -> tuple[Image.Image, np.ndarray]:
    """Resample horizontally so that fx == fy (Indoor-6 stores one focal length)."""
    fx, fy = K[0, 0], K[1, 1]
    if abs(fx - fy) <= 1e-6 * fy:
        return img, K
    sx = fy / fx
    new_w = max(1, round(img.width * sx))
    sx = new_w / img.width
    K = K.copy()
    K[0, 0] *= sx
    K[0, 2] *= sx
    return img.resize((new_w, img.height), Image.BICUBIC), K


def train_only_model(model: colmap.SfMModel, train_mask: np.ndarray, new_names: list[str]) -> colmap.SfMModel:
    """The model restricted to train images: tracks lose non-train observations; points need >= 2 left."""
    keep_img = np.flatnonzero(train_mask)
    new_index = -np.ones(model.num_images, dtype=np.int64)
    new_index[keep_img] = np.arange(len(keep_img))
    lengths = model.track_lengths()
    point_of_obs = np.repeat(np.arange(model.num_points), lengths)
    obs_keep = train_mask[model.track_images]
    kept_len = np.bincount(point_of_obs[obs_keep], minlength=model.num_points)
    point_keep = kept_len >= 2
    obs_keep &= point_keep[point_of_obs]
    offsets = np.concatenate([[0], np.cumsum(kept_len[point_keep])]).astype(np.int64)
    return replace(
        model,
        xyz=model.xyz[point_keep], point_ids=model.point_ids[point_keep], errors=model.errors[point_keep],
        track_offsets=offsets, track_images=new_index[model.track_images[obs_keep]],
        track_xy=model.track_xy[obs_keep],
        image_names=[new_names[i] for i in keep_img], image_ids=model.image_ids[keep_img],
        R=model.R[keep_img], t=model.t[keep_img], K=model.K[keep_img], width=model.width[keep_img],
        height=model.height[keep_img], camera_models=[model.camera_models[i] for i in keep_img],
        params=[model.params[i] for i in keep_img],
    )


def import_colmap_scene(model_dir, image_dir, out_root, name, *, split: str = "session", test_sessions=(),
                        val_sessions=(), lists=None, every_k: int = 10, session_from: str = "prefix",
                        undistort: bool = True, depth_dir=None, work_dir=None, overwrite: bool = False,
                        progress: bool = True) -> Indoor6Scene:
    """Write the Indoor-6 layout for a COLMAP model (see the module docstring). Returns the opened scene."""
    model_dir, image_dir, out_root = Path(model_dir), Path(image_dir), Path(out_root)
    scene_dir = out_root / name
    if scene_dir.exists() and not overwrite:
        raise ImportError_(f"{scene_dir} already exists; pass --overwrite to replace it")
    if not image_dir.is_dir():
        raise ImportError_(f"{image_dir}: image folder not found")
    model = colmap.read_model(model_dir)
    distorted = [i for i, m in enumerate(model.camera_models) if m not in UNDISTORTED_MODELS]
    if distorted:
        if not undistort:
            raise ImportError_(
                f"{model_dir}: {len(distorted)} images use distorted camera models "
                f"({sorted({model.camera_models[i] for i in distorted})}); Indoor-6 stores pinhole intrinsics only. "
                "Re-run with --undistort (the default) to undistort them with COLMAP first")
        work = Path(work_dir or out_root / f".{name}-undistort")
        model_dir, image_dir = colmap.undistort_model(model_dir, image_dir, work)
        model = colmap.read_model(model_dir)
    missing = [n for n in model.image_names if not (image_dir / n).is_file()]
    if missing:
        raise ImportError_(f"{image_dir / missing[0]}: image of the COLMAP model not found "
                           f"({len(missing)} of {model.num_images} missing)")

    sessions = session_ids(model.image_names, session_from)
    parts = split_images(model.image_names, sessions, split, test_sessions=test_sessions,
                         val_sessions=val_sessions, lists=lists, every_k=every_k)
    if session_from == "prefix":
        new_names = list(model.image_names)
    else:
        new_names = [f"{s}-{Path(n).name}" for s, n in zip(sessions, model.image_names, strict=True)]

    tmp_dir = out_root / f".{name}.importing"
    if tmp_dir.exists():
        shutil.rmtree(tmp_dir)
    images_out = tmp_dir / name / "images"
    images_out.mkdir(parents=True)
    order = np.argsort(model.image_names, kind="stable")
    file_names = {}
    for rank, i in enumerate(tqdm(order, desc="import images", disable=not progress)):
        file_name = f"image-{rank:06d}.color.jpg"
        file_names[i] = file_name
        src = image_dir / model.image_names[i]
        img = Image.fromarray(read_image(src))
        img, K = _square_pixels(img, model.K[i])
        img.save(images_out / file_name, quality=95)
        stem = images_out / file_name[: -len("color.jpg")]
        write_pose(f"{stem}pose.txt", model.R[i], model.t[i])
        write_intrinsics(f"{stem}intrinsics.txt",
                         Intrinsics(img.width, img.height, float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), 0.0,
                                    new_names[i]))
        if depth_dir is not None:
            depth_src = Path(depth_dir) / (Path(model.image_names[i]).stem + ".npy")
            if depth_src.is_file():
                (tmp_dir / name / "depth").mkdir(exist_ok=True)
                shutil.copyfile(depth_src, tmp_dir / name / "depth" / file_name.replace(".jpg", ".npy"))
    sorted_names = [file_names[i] for i in order]
    position = {n: k for k, n in enumerate(sorted_names)}
    split_dict = {}
    for part in ("train", "val", "test"):
        members = sorted(file_names[i] for i in range(model.num_images) if parts[i] == part)
        split_dict[part] = members
        split_dict[f"{part}_idx"] = [position[n] for n in members]
        atomic_write_text(tmp_dir / name / f"{name}_{part}.txt", "".join(f"{n}\n" for n in members))
    write_split(tmp_dir / name / "train_test_val.pkl", split_dict)
    tr_model = train_only_model(model, parts == "train", new_names)
    colmap.write_model(tr_model, tmp_dir / "indoor6-colmap" / f"{name}-tr" / "sparse" / "0")

    # Move into place: the scene folder and its COLMAP model.
    final_model = out_root / "indoor6-colmap" / f"{name}-tr"
    for src, dst in ((tmp_dir / name, scene_dir), (tmp_dir / "indoor6-colmap" / f"{name}-tr", final_model)):
        if dst.exists():
            shutil.rmtree(dst)
        dst.parent.mkdir(parents=True, exist_ok=True)
        src.rename(dst)
    shutil.rmtree(tmp_dir)
    scene = Indoor6Scene(out_root, name)
    scene.validate()
    log.info("imported %d images (%s) into %s", model.num_images,
             {p: int(np.sum(parts == p)) for p in ("train", "val", "test")}, scene_dir)
    return scene


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", required=True, help="COLMAP model folder (cameras/images/points3D .bin or .txt)")
    p.add_argument("--images", required=True, help="folder the model's image names are relative to")
    p.add_argument("--out", default="data", help="dataset root to write into (default: data)")
    p.add_argument("--name", required=True, help="scene name (folder under --out)")
    p.add_argument("--split", choices=SPLIT_RULES, default="session")
    p.add_argument("--test-sessions", type=int, nargs="*", default=[])
    p.add_argument("--val-sessions", type=int, nargs="*", default=[])
    p.add_argument("--train-list"), p.add_argument("--val-list"), p.add_argument("--test-list")
    p.add_argument("--every-k", type=int, default=10)
    p.add_argument("--session-from", choices=("prefix", "folder", "none"), default="prefix")
    p.add_argument("--undistort", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--depth-dir", help="optional monocular depth maps <image stem>.npy, for the mesh labels")
    p.add_argument("--overwrite", action="store_true")
    a = p.parse_args(argv)
    lists = {k: v for k, v in (("train", a.train_list), ("val", a.val_list), ("test", a.test_list)) if v}
    scene = import_colmap_scene(a.model, a.images, a.out, a.name, split=a.split, test_sessions=a.test_sessions,
                                val_sessions=a.val_sessions, lists=lists, every_k=a.every_k,
                                session_from=a.session_from, undistort=a.undistort, depth_dir=a.depth_dir,
                                overwrite=a.overwrite)
    print(f"wrote {scene.scene_dir} ({scene.num_images} images); train with:\n"
          f"  python src/train.py scene=colmap_import scene.root={a.out} scene.name={a.name}")


if __name__ == "__main__":
    main()
