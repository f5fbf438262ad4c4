"""COLMAP sparse models and SfM with known poses: the one home of every pycolmap call in sldstar.

Tested with pycolmap 4.2.1 (bundles COLMAP 4.2.1, CPU build; its object model has rigs and frames besides
cameras, images and points3D). pycolmap's API changes between releases; every call to it lives in this
module, so an upgrade is fixed here.

- :class:`SfMModel`: a sparse model as flat NumPy arrays (points, CSR tracks, per-image pose and camera).
- :func:`read_model` / :func:`write_model`: COLMAP model folders (``.bin`` or ``.txt`` in, ``.bin`` out; also
  the legacy three-file layout of Indoor-6's ``indoor6-colmap/<scene>-tr/sparse/0``, docs/official_code.md §1).
- :func:`reconstruct_with_known_poses`: SIFT features, pose-guided pair selection, matching, geometric
  verification and triangulation with the given poses held fixed.
- :class:`FeatureMap`, :func:`extract_sift_database`, :func:`triangulate_feature_map`, :class:`SiftExtractor`,
  :func:`estimate_absolute_pose`: the pieces of a structure-based localizer (sldstar.pipelines.baseline).
- :func:`undistort_model`: COLMAP image undistortion, so a distorted model becomes PINHOLE.
- :func:`oracle_model`: a model made by projecting known points (unit tests only).

Pixel convention (COLMAP's): the centre of the top-left pixel is (0.5, 0.5); pixel (col, row) covers
[col, col+1) x [row, row+1). Poses are cam_from_world, ``x_cam = R @ x_world + t`` (see sldstar.geometry).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import os
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
from tqdm.auto import tqdm

from sldstar.geometry import inside_image, project
from sldstar.io_utils import atomic_write_text
from sldstar.scene.indoor6 import SceneFormatError

log = logging.getLogger(__name__)

TESTED_PYCOLMAP_VERSION = "4.2.1"

#: Camera models without lens distortion.
PINHOLE_MODELS = frozenset({"SIMPLE_PINHOLE", "PINHOLE"})
#: Perspective models that reduce to a pinhole when all their distortion coefficients are zero. Fisheye
#: models are absent on purpose: with zero coefficients they are still equidistant, not pinhole.
PERSPECTIVE_DISTORTION_MODELS = frozenset({"SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV"})

_MODEL_STEMS = ("cameras", "images", "points3D")
_OPTIONAL_STEMS = ("rigs", "frames")  # COLMAP >= 3.12 writes these; older models (Indoor-6) lack them


class ColmapModelError(SceneFormatError):
    """A COLMAP model folder is missing, incomplete, empty or unreadable."""


# ----------------------------------------------------------------------------------------------
# The model as arrays
# ----------------------------------------------------------------------------------------------


@dataclass
class SfMModel:
    """A sparse SfM model as flat arrays (COLMAP pixel convention: centre of the top-left pixel is (0.5, 0.5)).

    Points are indexed 0..P-1 and images 0..I-1 (array positions); ``point_ids`` / ``image_ids`` keep the
    COLMAP ids. The track of point p is ``track_images[track_offsets[p]:track_offsets[p+1]]`` with keypoints
    ``track_xy`` in the same slice. :func:`read_model` orders each track by image index, then by COLMAP
    keypoint index (COLMAP's own track order carries no meaning).
    """

    xyz: np.ndarray  # (P, 3) float64 world points, metres
    point_ids: np.ndarray  # (P,) int64 COLMAP point3D ids
    errors: np.ndarray  # (P,) float64 mean reprojection error in pixels
    track_offsets: np.ndarray  # (P+1,) int64 CSR offsets into the two arrays below
    track_images: np.ndarray  # (T,) int64 index into the image arrays below (duplicates kept)
    track_xy: np.ndarray  # (T, 2) float64 keypoint position of that observation in pixels
    image_names: list[str]  # (I,) COLMAP image names, e.g. "3-frame000120.jpg"
    image_ids: np.ndarray  # (I,) int64 COLMAP image ids
    R: np.ndarray  # (I, 3, 3) cam_from_world rotations
    t: np.ndarray  # (I, 3) cam_from_world translations, metres
    K: np.ndarray  # (I, 3, 3) pinhole part of the camera (fx, fy, cx, cy); distortion stays in ``params``
    width: np.ndarray  # (I,) int64 image width in pixels
    height: np.ndarray  # (I,) int64 image height in pixels
    camera_models: list[str]  # (I,) COLMAP camera model name per image
    params: list[np.ndarray]  # (I,) raw COLMAP camera params, float64

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64)
        self.point_ids = np.asarray(self.point_ids, dtype=np.int64)
        self.errors = np.asarray(self.errors, dtype=np.float64)
        self.track_offsets = np.asarray(self.track_offsets, dtype=np.int64)
        self.track_images = np.asarray(self.track_images, dtype=np.int64)
        self.track_xy = np.asarray(self.track_xy, dtype=np.float64).reshape(-1, 2)
        self.image_names = [str(n) for n in self.image_names]
        self.image_ids = np.asarray(self.image_ids, dtype=np.int64)
        self.R = np.asarray(self.R, dtype=np.float64)
        self.t = np.asarray(self.t, dtype=np.float64)
        self.K = np.asarray(self.K, dtype=np.float64)
        self.width = np.asarray(self.width, dtype=np.int64)
        self.height = np.asarray(self.height, dtype=np.int64)
        self.camera_models = [str(m) for m in self.camera_models]
        self.params = [np.asarray(p, dtype=np.float64).ravel() for p in self.params]
        self._validate()

    def _validate(self) -> None:
        P, I = len(self.xyz), len(self.image_names)
        expect = {
            "xyz": (self.xyz.shape, (P, 3)),
            "point_ids": (self.point_ids.shape, (P,)),
            "errors": (self.errors.shape, (P,)),
            "track_offsets": (self.track_offsets.shape, (P + 1,)),
            "image_ids": (self.image_ids.shape, (I,)),
            "R": (self.R.shape, (I, 3, 3)),
            "t": (self.t.shape, (I, 3)),
            "K": (self.K.shape, (I, 3, 3)),
            "width": (self.width.shape, (I,)),
            "height": (self.height.shape, (I,)),
        }
        for name, (got, want) in expect.items():
            if got != want:
                raise ValueError(f"SfMModel.{name}: expected shape {want} (P={P} points, I={I} images), got {got}")
        if len(self.camera_models) != I or len(self.params) != I:
            raise ValueError(f"SfMModel: camera_models and params need one entry per image ({I}), got "
                             f"{len(self.camera_models)} and {len(self.params)}")
        T = len(self.track_images)
        offsets = self.track_offsets
        if offsets[0] != 0 or offsets[-1] != T or np.any(np.diff(offsets) < 0):
            raise ValueError(f"SfMModel.track_offsets must rise from 0 to len(track_images)={T}, "
                             f"got {offsets[0]}..{offsets[-1]} (non-decreasing: {bool(np.all(np.diff(offsets) >= 0))})")
        if self.track_xy.shape != (T, 2):
            raise ValueError(f"SfMModel.track_xy: expected shape ({T}, 2), got {self.track_xy.shape}")
        if T and (self.track_images.min() < 0 or self.track_images.max() >= I):
            raise ValueError(f"SfMModel.track_images must index the {I} images, got values in "
                             f"[{self.track_images.min()}, {self.track_images.max()}]")
        if len(np.unique(self.point_ids)) != P or len(np.unique(self.image_ids)) != I:
            raise ValueError("SfMModel: point_ids and image_ids must be unique")
        if len(set(self.image_names)) != I:
            raise ValueError("SfMModel: image_names must be unique (COLMAP identifies images by name)")

    # -- sizes ---------------------------------------------------------------------------------

    @property
    def num_points(self) -> int:
        return len(self.xyz)

    @property
    def num_images(self) -> int:
        return len(self.image_names)

    def track_lengths(self) -> np.ndarray:
        """(P,) int64 number of observations of each point (duplicates in one image counted)."""
        return np.diff(self.track_offsets)

    # -- tracks --------------------------------------------------------------------------------

    def track_of(self, p: int) -> np.ndarray:
        """Image indices (into the image arrays) observing point p, with duplicates, shape (n_p,)."""
        return self.track_images[self.track_offsets[p] : self.track_offsets[p + 1]]

    def track_xy_of(self, p: int) -> np.ndarray:
        """Keypoints (n_p, 2) in pixels of point p, aligned with :meth:`track_of`."""
        return self.track_xy[self.track_offsets[p] : self.track_offsets[p + 1]]

    def observation_points(self) -> np.ndarray:
        """(T,) point index of every observation: the CSR row of each entry of ``track_images``."""
        return np.repeat(np.arange(self.num_points), self.track_lengths())

    def select_points(self, keep: np.ndarray) -> SfMModel:
        """A model with only the points selected by ``keep`` (bool mask (P,) or indices), in that order."""
        keep = np.asarray(keep)
        index = np.flatnonzero(keep) if keep.dtype == bool else keep.astype(np.int64)
        if keep.dtype == bool and keep.shape != (self.num_points,):
            raise ValueError(f"select_points: bool mask must have shape ({self.num_points},), got {keep.shape}")
        lengths = self.track_lengths()[index]
        offsets = np.concatenate([[0], np.cumsum(lengths)])
        # Observation positions of the kept tracks, in the new order: start of each kept track + 0..len-1.
        obs = np.repeat(self.track_offsets[index] - offsets[:-1], lengths) + np.arange(offsets[-1])
        return SfMModel(
            xyz=self.xyz[index], point_ids=self.point_ids[index], errors=self.errors[index],
            track_offsets=offsets, track_images=self.track_images[obs], track_xy=self.track_xy[obs],
            image_names=list(self.image_names), image_ids=self.image_ids.copy(), R=self.R.copy(),
            t=self.t.copy(), K=self.K.copy(), width=self.width.copy(), height=self.height.copy(),
            camera_models=list(self.camera_models), params=[p.copy() for p in self.params],
        )

    # -- images --------------------------------------------------------------------------------

    def image_index(self, name: str) -> int:
        """Array index of the image called ``name``; ValueError if absent."""
        try:
            return self.image_names.index(name)
        except ValueError:
            raise ValueError(f"image {name!r} is not in this model ({self.num_images} images)") from None

    def is_undistorted(self, i: int) -> bool:
        """True if image i's camera is a pinhole: a PINHOLE model, or a perspective model whose distortion
        coefficients are all zero. Callers that need pinhole images check this (or use :func:`undistort_model`)."""
        model = self.camera_models[i]
        if model in PINHOLE_MODELS:
            return True
        if model not in PERSPECTIVE_DISTORTION_MODELS:
            return False
        extra = _camera(model, self.width[i], self.height[i], self.params[i], 1).extra_params_idxs()
        return bool(np.all(self.params[i][extra] == 0.0))

    def all_undistorted(self) -> bool:
        """True if every image's camera is a pinhole (see :meth:`is_undistorted`)."""
        return all(self.is_undistorted(i) for i in range(self.num_images))


# ----------------------------------------------------------------------------------------------
# pycolmap <-> SfMModel
# ----------------------------------------------------------------------------------------------


def _camera(model_name: str, width, height, params, camera_id: int) -> pycolmap.Camera:
    try:
        camera = pycolmap.Camera(model=model_name, width=int(width), height=int(height),
                                 params=np.asarray(params, dtype=np.float64), camera_id=int(camera_id))
    except (ValueError, TypeError, RuntimeError) as err:
        raise ValueError(f"invalid COLMAP camera {model_name!r} with params {list(params)}: {err}") from err
    if not camera.verify_params():
        raise ValueError(f"COLMAP camera {model_name!r} expects params ({camera.params_info}), got {list(params)}")
    return camera


def pinhole_camera_params(K: np.ndarray) -> tuple[str, np.ndarray]:
    """(COLMAP model name, params) of a pinhole K (3, 3): SIMPLE_PINHOLE (f, cx, cy) if fx == fy, else
    PINHOLE (fx, fy, cx, cy). Raises ValueError if K has skew or is not an intrinsics matrix."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or K[0, 1] != 0 or K[1, 0] != 0 or np.any(K[2] != [0, 0, 1]) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"expected a pinhole intrinsics matrix [[fx,0,cx],[0,fy,cy],[0,0,1]], got {K.tolist()}")
    if K[0, 0] == K[1, 1]:
        return "SIMPLE_PINHOLE", np.array([K[0, 0], K[0, 2], K[1, 2]])
    return "PINHOLE", np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]])


def _model_from_reconstruction(rec: pycolmap.Reconstruction, image_order: Sequence[str] | None = None) -> SfMModel:
    """Convert a pycolmap Reconstruction (posed images only) to an :class:`SfMModel`.

    Images are listed by COLMAP image id, or in the order of ``image_order`` (names) when given.
    """
    posed = [i for i, img in rec.images.items() if img.has_pose]
    if image_order is None:
        posed.sort()
    else:
        rank = {name: r for r, name in enumerate(image_order)}
        posed.sort(key=lambda i: rank.get(rec.images[i].name, len(rank)))
    image_ids = np.array(posed, dtype=np.int64)
    names, models, params = [], [], []
    R = np.empty((len(image_ids), 3, 3))
    t = np.empty((len(image_ids), 3))
    K = np.empty((len(image_ids), 3, 3))
    width = np.empty(len(image_ids), dtype=np.int64)
    height = np.empty(len(image_ids), dtype=np.int64)
    # Observations are gathered from the image side: one pass over each image's triangulated keypoints gives
    # (image, keypoint index, point id, xy) without touching untriangulated keypoints or per-track objects.
    obs_image, obs_kp, obs_pid, obs_xy = [], [], [], []
    for k, iid in enumerate(image_ids):
        image = rec.images[int(iid)]
        camera = image.camera
        names.append(image.name)
        models.append(camera.model_name)
        params.append(np.array(camera.params, dtype=np.float64))
        K[k] = camera.calibration_matrix()
        width[k], height[k] = camera.width, camera.height
        pose = image.cam_from_world().matrix()
        R[k], t[k] = pose[:, :3], pose[:, 3]
        kp_idx = image.get_observation_point2D_idxs()
        if kp_idx:
            points2D = image.get_observation_points2D()
            obs_image.append(np.full(len(kp_idx), k, dtype=np.int64))
            obs_kp.append(np.asarray(kp_idx, dtype=np.int64))
            obs_pid.append(np.fromiter((p.point3D_id for p in points2D), dtype=np.int64, count=len(kp_idx)))
            obs_xy.append(np.array([p.xy for p in points2D], dtype=np.float64).reshape(-1, 2))
    unposed_obs = sum(img.num_points3D for img in rec.images.values() if not img.has_pose)
    if unposed_obs:
        raise ValueError(f"reconstruction has {unposed_obs} observations in images without a pose")

    point_ids = np.array(sorted(rec.points3D.keys()), dtype=np.int64)
    xyz = np.empty((len(point_ids), 3))
    errors = np.empty(len(point_ids))
    for p, pid in enumerate(point_ids):
        point = rec.points3D[int(pid)]
        xyz[p], errors[p] = point.xyz, point.error

    def cat(parts, dtype, shape=(0,)):
        return np.concatenate(parts) if parts else np.zeros(shape, dtype=dtype)

    obs_image, obs_kp, obs_pid = cat(obs_image, np.int64), cat(obs_kp, np.int64), cat(obs_pid, np.int64)
    obs_xy = cat(obs_xy, np.float64, (0, 2))
    obs_point = np.searchsorted(point_ids, obs_pid)
    if len(obs_pid) and (obs_point.max() >= len(point_ids) or np.any(point_ids[obs_point] != obs_pid)):
        raise ValueError("reconstruction has keypoints referring to 3D points that do not exist")
    order = np.lexsort((obs_kp, obs_image, obs_point))  # by point, then image, then keypoint index
    offsets = np.concatenate([[0], np.cumsum(np.bincount(obs_point, minlength=len(point_ids)))])
    return SfMModel(
        xyz=xyz, point_ids=point_ids, errors=errors, track_offsets=offsets, track_images=obs_image[order],
        track_xy=obs_xy[order], image_names=names, image_ids=image_ids, R=R, t=t, K=K, width=width,
        height=height, camera_models=models, params=params,
    )


def _reconstruction_from_model(model: SfMModel) -> pycolmap.Reconstruction:
    """Build a pycolmap Reconstruction from an :class:`SfMModel` (cameras shared where identical)."""
    rec = pycolmap.Reconstruction()
    camera_of_image = np.empty(model.num_images, dtype=np.int64)
    camera_ids: dict[tuple, int] = {}
    for i in range(model.num_images):
        key = (model.camera_models[i], int(model.width[i]), int(model.height[i]), tuple(model.params[i].tolist()))
        if key not in camera_ids:
            camera = _camera(*key[:3], key[3], len(camera_ids) + 1)
            if not np.allclose(camera.calibration_matrix(), model.K[i], rtol=1e-12, atol=1e-9):
                raise ValueError(f"image {model.image_names[i]!r}: K {model.K[i].tolist()} disagrees with its "
                                 f"{key[0]} params {list(key[3])}")
            camera_ids[key] = len(camera_ids) + 1
            rec.add_camera_with_trivial_rig(camera)
        camera_of_image[i] = camera_ids[key]

    # Keypoint index of each observation inside its image: observations grouped by image (stable, so an
    # image's keypoints follow the model's observation order), numbered 0.. within each image.
    by_image = np.argsort(model.track_images, kind="stable")
    counts = np.bincount(model.track_images, minlength=model.num_images)
    starts = np.concatenate([[0], np.cumsum(counts)])
    keypoint_index = np.empty(len(by_image), dtype=np.int64)
    keypoint_index[by_image] = np.arange(len(by_image)) - np.repeat(starts[:-1], counts)

    for i in range(model.num_images):
        keypoints = model.track_xy[by_image[starts[i] : starts[i + 1]]]
        image = pycolmap.Image(name=model.image_names[i], keypoints=keypoints,
                               camera_id=int(camera_of_image[i]), image_id=int(model.image_ids[i]))
        pose = pycolmap.Rigid3d(np.hstack([model.R[i], model.t[i][:, None]]))
        rec.add_image_with_trivial_frame(image, pose)

    obs_image_ids = model.image_ids[model.track_images].tolist()
    keypoint_index = keypoint_index.tolist()
    for p in range(model.num_points):
        track = pycolmap.Track()
        lo, hi = int(model.track_offsets[p]), int(model.track_offsets[p + 1])
        track.add_elements([pycolmap.TrackElement(obs_image_ids[k], keypoint_index[k]) for k in range(lo, hi)])
        point = pycolmap.Point3D(xyz=model.xyz[p], track=track, error=float(model.errors[p]))
        rec.add_point3D_with_id(int(model.point_ids[p]), point)
    return rec


# ----------------------------------------------------------------------------------------------
# Model folders
# ----------------------------------------------------------------------------------------------


def _model_files(model_dir: Path) -> list[Path]:
    return [model_dir / f"{stem}{ext}" for stem in _MODEL_STEMS + _OPTIONAL_STEMS for ext in (".bin", ".txt")
            if (model_dir / f"{stem}{ext}").is_file()]


def read_model(model_dir: str | os.PathLike) -> SfMModel:
    """Read a COLMAP model folder (cameras/images/points3D as ``.bin`` or ``.txt``; rigs/frames optional).

    Only images with a pose are kept. Raises :class:`ColmapModelError` if the folder or one of the three
    files is missing, the files cannot be parsed, or the model has no 3D points.
    """
    model_dir = Path(model_dir)
    if not model_dir.is_dir():
        raise ColmapModelError(model_dir, "missing COLMAP model folder (expected cameras, images, points3D "
                                          "as .bin or .txt)")
    for ext in (".bin", ".txt"):
        if all((model_dir / f"{stem}{ext}").is_file() for stem in _MODEL_STEMS):
            break
    else:
        found = sorted(p.name for p in _model_files(model_dir))
        raise ColmapModelError(model_dir, f"incomplete COLMAP model: need cameras, images and points3D, all .bin "
                                          f"or all .txt; found {found or 'none'}")
    rec = pycolmap.Reconstruction()
    try:
        rec.read(str(model_dir))
    except (ValueError, RuntimeError) as err:
        raise ColmapModelError(model_dir, f"cannot read COLMAP model: {err}") from err
    if rec.num_points3D() == 0:
        raise ColmapModelError(model_dir, "empty COLMAP model: no 3D points")
    try:
        return _model_from_reconstruction(rec)
    except ValueError as err:
        raise ColmapModelError(model_dir, f"inconsistent COLMAP model: {err}") from err


def write_model(model: SfMModel, model_dir: str | os.PathLike, text: bool = False) -> None:
    """Write ``model`` as a binary COLMAP model (cameras, images, points3D, rigs, frames ``.bin``; ``.txt``
    with ``text``).

    The files are written into a temporary folder beside ``model_dir`` which then replaces ``model_dir``,
    so a reader never sees a half-written model. An existing ``model_dir`` may hold only COLMAP model files
    (it is replaced as a whole); anything else there raises ValueError rather than being deleted.
    """
    model_dir = Path(model_dir)
    if model_dir.exists():
        if not model_dir.is_dir():
            raise ValueError(f"{model_dir}: exists and is not a folder; cannot write a COLMAP model there")
        ours = set(_model_files(model_dir)) | {model_dir / "project.ini"}  # COLMAP's GUI adds project.ini
        foreign = sorted(p.name for p in model_dir.iterdir() if p not in ours)
        if foreign:
            raise ValueError(f"{model_dir}: refusing to replace a folder that holds non-model files {foreign[:5]}")
    rec = _reconstruction_from_model(model)
    model_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{model_dir.name}.", suffix=".part", dir=model_dir.parent))
    try:
        (rec.write_text if text else rec.write_binary)(str(tmp))
        _replace_dir(tmp, model_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_posed_images(model_dir: str | os.PathLike, names: Sequence[str], K: np.ndarray, width, height,
                       R: np.ndarray, t: np.ndarray) -> None:
    """Write posed images without 3D points as a COLMAP text model (cameras.txt, images.txt, an empty
    points3D.txt; rigs.txt and frames.txt as COLMAP >= 3.12 writes them), e.g. estimated query poses to open in
    COLMAP's GUI beside a scene's SfM model (same world frame).

    Args:
        names: (I,) image names (the names COLMAP's GUI looks up in its image folder).
        K: (I, 3, 3) pinhole intrinsics at (width, height) (I,) pixels; images with equal K share a camera.
        R, t: (I, 3, 3), (I, 3) cam_from_world poses, metres.
    """
    names = [str(n) for n in names]
    K = np.asarray(K, dtype=np.float64).reshape(-1, 3, 3)
    cameras = [pinhole_camera_params(k) for k in K]
    num = len(names)
    model = SfMModel(xyz=np.zeros((0, 3)), point_ids=np.zeros(0), errors=np.zeros(0), track_offsets=[0],
                     track_images=np.zeros(0), track_xy=np.zeros((0, 2)), image_names=names,
                     image_ids=np.arange(1, num + 1), R=R, t=t, K=K,
                     width=np.broadcast_to(width, (num,)), height=np.broadcast_to(height, (num,)),
                     camera_models=[c[0] for c in cameras], params=[c[1] for c in cameras])
    write_model(model, model_dir, text=True)


def _replace_dir(src: Path, dst: Path) -> None:
    """Rename folder ``src`` to ``dst``, replacing an existing ``dst`` (moved aside first, then deleted)."""
    if not dst.exists():
        os.replace(src, dst)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{dst.name}.", suffix=".old", dir=dst.parent))
    os.replace(dst, old / dst.name)
    os.replace(src, dst)
    shutil.rmtree(old, ignore_errors=True)


# ----------------------------------------------------------------------------------------------
# Oracle model (unit tests)
# ----------------------------------------------------------------------------------------------


def oracle_model(points_xyz: np.ndarray, visible_PI: np.ndarray, image_names: Sequence[str], K: np.ndarray,
                 R: np.ndarray, t: np.ndarray, width: np.ndarray, height: np.ndarray, noise_px: float,
                 rng: np.random.Generator) -> SfMModel:
    """FOR UNIT TESTS ONLY: a model made by projecting known 3D points, no feature matching involved.

    Point p gets an observation in image i wherever ``visible_PI[p, i]`` is true: its projection with
    (R[i], t[i], K[i]) plus Gaussian noise of ``noise_px`` pixels per axis. Shapes: points_xyz (P, 3),
    visible_PI (P, I) bool, K/R (I, 3, 3), t (I, 3), width/height (I,). ``errors`` is each point's mean
    reprojection error over its (noisy) observations; point p has id p+1, image i has id i+1. A visible
    point must be in front of the camera and project inside the image (before noise), else ValueError.
    Cameras are SIMPLE_PINHOLE where fx == fy, else PINHOLE.
    """
    xyz = np.asarray(points_xyz, dtype=np.float64)
    visible = np.asarray(visible_PI, dtype=bool)
    K, R, t = (np.asarray(a, dtype=np.float64) for a in (K, R, t))
    width, height = np.asarray(width, dtype=np.int64), np.asarray(height, dtype=np.int64)
    P, I = len(xyz), len(image_names)
    if xyz.shape != (P, 3) or visible.shape != (P, I):
        raise ValueError(f"oracle_model: expected points_xyz (P, 3) and visible_PI (P, I={I}), got "
                         f"{xyz.shape} and {visible.shape}")
    if K.shape != (I, 3, 3) or R.shape != (I, 3, 3) or t.shape != (I, 3) or width.shape != (I,) or height.shape != (I,):
        raise ValueError(f"oracle_model: expected K, R (I, 3, 3), t (I, 3), width, height (I,) with I={I}, got "
                         f"{K.shape}, {R.shape}, {t.shape}, {width.shape}, {height.shape}")
    if noise_px < 0:
        raise ValueError(f"oracle_model: noise_px must be >= 0, got {noise_px}")

    point_of_obs, image_of_obs = np.nonzero(visible)  # point-major: each track ordered by image index
    uv = np.empty((len(point_of_obs), 2))
    for i in range(I):
        sel = image_of_obs == i
        uv_i, z_i = project(xyz[point_of_obs[sel]], R[i], t[i], K[i])
        bad = ~((z_i > 0) & inside_image(uv_i, int(width[i]), int(height[i])))
        if np.any(bad):
            raise ValueError(f"oracle_model: {int(bad.sum())} points marked visible in image {image_names[i]!r} "
                             f"are behind it or project outside its {width[i]}x{height[i]} pixels")
        uv[sel] = uv_i
    noisy = uv + rng.normal(0.0, noise_px, size=uv.shape) if noise_px > 0 else uv
    residual = np.linalg.norm(noisy - uv, axis=1)
    counts = np.bincount(point_of_obs, minlength=P)
    errors = np.bincount(point_of_obs, weights=residual, minlength=P) / np.maximum(counts, 1)

    models, params = zip(*(pinhole_camera_params(K[i]) for i in range(I)), strict=True) if I else ((), ())
    return SfMModel(
        xyz=xyz, point_ids=np.arange(1, P + 1), errors=errors,
        track_offsets=np.concatenate([[0], np.cumsum(counts)]), track_images=image_of_obs, track_xy=noisy,
        image_names=list(image_names), image_ids=np.arange(1, I + 1), R=R, t=t, K=K, width=width,
        height=height, camera_models=list(models), params=list(params),
    )


# ----------------------------------------------------------------------------------------------
# SfM with known poses
# ----------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _colmap_log_level(level: int):
    """Set COLMAP's glog threshold (0 INFO, 1 WARNING, 2 ERROR) for a block, restoring it afterwards."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = level
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


def select_image_pairs(R: np.ndarray, t: np.ndarray, num_neighbors: int = 15,
                       max_view_angle_deg: float = 60.0, block_size: int = 1024) -> np.ndarray:
    """Image pairs to match, chosen from known poses: each image with its ``num_neighbors`` nearest cameras
    (camera-centre distance) among those whose viewing directions differ by at most ``max_view_angle_deg``.

    R (I, 3, 3), t (I, 3) cam_from_world. Returns (M, 2) int64 pairs (i < j), sorted, without duplicates.
    Rows are processed in blocks, so memory is O(block_size * I) rather than O(I^2).
    """
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    n = len(R)
    if num_neighbors < 1:
        raise ValueError(f"num_neighbors must be >= 1, got {num_neighbors}")
    centers = -np.einsum("nji,nj->ni", R, t)  # C = -R^T t
    view_dirs = R[:, 2, :]  # camera z axis in world coordinates
    cos_max = np.cos(np.radians(max_view_angle_deg))
    k = min(num_neighbors, n - 1)
    if k < 1:
        return np.zeros((0, 2), dtype=np.int64)
    pairs = []
    for lo in range(0, n, block_size):
        hi = min(lo + block_size, n)
        dist = np.linalg.norm(centers[lo:hi, None, :] - centers[None, :, :], axis=-1)
        allowed = view_dirs[lo:hi] @ view_dirs.T >= cos_max
        allowed[np.arange(hi - lo), np.arange(lo, hi)] = False
        dist[~allowed] = np.inf
        nearest = np.argpartition(dist, k - 1, axis=1)[:, :k]
        rows = np.repeat(np.arange(lo, hi), k)
        cols = nearest.ravel()
        ok = np.isfinite(dist[rows - lo, cols])
        pairs.append(np.stack([rows[ok], cols[ok]], axis=1))
    pairs = np.sort(np.concatenate(pairs), axis=1)
    return np.unique(pairs, axis=0).reshape(-1, 2).astype(np.int64)


def _per_image(name: str, value, shape: tuple, count: int, dtype) -> np.ndarray:
    """Broadcast one value (shape ``shape``) to ``count`` images, or check a per-image array (count, *shape)."""
    arr = np.asarray(value, dtype=dtype)
    if arr.shape == shape:
        return np.broadcast_to(arr, (count, *shape)).copy()
    if arr.shape != (count, *shape):
        raise ValueError(f"{name}: expected shape {shape} or {(count, *shape)} for {count} images, got {arr.shape}")
    return arr


def _posed_reconstruction(database: pycolmap.Database, index_of_name: dict[str, int], R: np.ndarray,
                          t: np.ndarray) -> pycolmap.Reconstruction:
    """A Reconstruction holding the database's cameras and images (same ids) with the known poses."""
    rec = pycolmap.Reconstruction()
    for camera in database.read_all_cameras():
        rec.add_camera_with_trivial_rig(camera)
    for db_image in database.read_all_images():
        i = index_of_name[db_image.name]
        image = pycolmap.Image(name=db_image.name, camera_id=db_image.camera_id, image_id=db_image.image_id)
        rec.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.hstack([R[i], t[i][:, None]])))
    return rec


class _StepClock:
    """Wall and CPU seconds per pipeline step (CPU time counts all threads: a fair cost on a busy machine)."""

    def __init__(self, bar) -> None:
        self.bar = bar
        self.seconds: dict[str, float] = {}
        self.cpu_seconds: dict[str, float] = {}
        self._wall, self._cpu = time.perf_counter(), time.process_time()

    def done(self, step: str) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        self.seconds[step], self.cpu_seconds[step] = wall - self._wall, cpu - self._cpu
        self._wall, self._cpu = wall, cpu
        self.bar.set_postfix_str(f"{step} {self.seconds[step]:.1f}s")
        self.bar.update()
        log.info("SfM %s: %.1f s wall, %.1f s CPU", step, self.seconds[step], self.cpu_seconds[step])

    def summary(self) -> dict:
        return {"seconds": {**self.seconds, "total": sum(self.seconds.values())},
                "cpu_seconds": {**self.cpu_seconds, "total": sum(self.cpu_seconds.values())}}


def _import_images(database_path: Path, image_dir: Path, names: list[str], cameras: list[tuple[str, np.ndarray]],
                   width: np.ndarray, height: np.ndarray) -> tuple[pycolmap.CameraMode, pycolmap.ImageReaderOptions]:
    """Create the database with the images and their known cameras (flagged as prior focal lengths).

    One shared camera if all images have the same camera and size, else one camera per image. Returns the
    camera mode and reader options, which the feature extraction must be given again.
    """
    n = len(names)
    single = all(cameras[i][0] == cameras[0][0] and np.array_equal(cameras[i][1], cameras[0][1])
                 and width[i] == width[0] and height[i] == height[0] for i in range(n))
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = cameras[0][0]
    reader.camera_params = ",".join(repr(float(v)) for v in cameras[0][1])
    mode = pycolmap.CameraMode.SINGLE if single else pycolmap.CameraMode.PER_IMAGE
    pycolmap.Database.open(str(database_path)).close()  # import_images needs an existing database
    pycolmap.import_images(str(database_path), str(image_dir), mode, names, reader)
    index_of_name = {name: i for i, name in enumerate(names)}
    database = pycolmap.Database.open(str(database_path))
    try:
        db_images = database.read_all_images()
        if len(db_images) != n:
            raise SceneFormatError(image_dir, f"COLMAP imported only {len(db_images)} of {n} images "
                                              f"(unreadable image files?)")
        for db_image in db_images:
            i = index_of_name[db_image.name]
            camera = database.read_camera(db_image.camera_id)
            if (camera.width, camera.height) != (width[i], height[i]):
                raise SceneFormatError(image_dir / db_image.name, f"image is {camera.width}x{camera.height} "
                                                                  f"pixels, expected {width[i]}x{height[i]}")
            if not single:  # PER_IMAGE gave every image the first image's params: set its own
                replacement = _camera(cameras[i][0], width[i], height[i], cameras[i][1], db_image.camera_id)
                replacement.has_prior_focal_length = True
                database.update_camera(replacement)
    finally:
        database.close()
    return mode, reader



def _sift_options(max_num_features: int, first_octave: int, num_threads: int) -> pycolmap.FeatureExtractionOptions:
    """COLMAP's SIFT extraction options with the settings sldstar varies (the rest at COLMAP's defaults)."""
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = int(num_threads)
    extraction.sift.max_num_features = int(max_num_features)
    extraction.sift.first_octave = int(first_octave)
    return extraction


def _work_dir_with_pairs(work_dir: Path, names: list[str], R: np.ndarray, t: np.ndarray, num_neighbors: int,
                         max_view_angle_deg: float) -> tuple[Path, Path, np.ndarray]:
    """The pose-guided image pairs (:func:`select_image_pairs`) written to ``work_dir/pairs.txt``, and the path of
    the work database with any left by an earlier run removed. Returns (database path, pairs path, pairs)."""
    pairs = select_image_pairs(R, t, num_neighbors, max_view_angle_deg)
    if len(pairs) == 0:
        raise ValueError(f"no two cameras look within {max_view_angle_deg} deg of each other: nothing to match")
    work_dir.mkdir(parents=True, exist_ok=True)
    database_path = work_dir / "database.db"
    for stale in (database_path, work_dir / "database.db-wal", work_dir / "database.db-shm"):
        stale.unlink(missing_ok=True)  # never extend a database left by an earlier run
    pairs_path = work_dir / "pairs.txt"
    atomic_write_text(pairs_path, "".join(f"{names[i]} {names[j]}\n" for i, j in pairs))
    return database_path, pairs_path, pairs


def _match_verify_triangulate(database_path: Path, image_dir: Path, names: list[str], R: np.ndarray, t: np.ndarray,
                              pairs_path: Path, work_dir: Path, threads: int, max_epipolar_error_px: float,
                              min_track_length: int, clock: _StepClock) -> pycolmap.Reconstruction:
    """Steps 3-5 of :func:`reconstruct_with_known_poses` on a database that holds the images' features: match
    the listed pairs, keep the matches the known poses' epipolar geometry allows, triangulate with the poses
    held fixed. Returns the triangulated Reconstruction (also written to ``work_dir/triangulated``)."""
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = threads
    matching.skip_geometric_verification = True  # verified below against the known poses instead
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_path)
    pycolmap.match_image_pairs(str(database_path), matching, pairing)
    clock.done("matching")

    database = pycolmap.Database.open(str(database_path))
    try:
        rec = _posed_reconstruction(database, {name: i for i, name in enumerate(names)}, R, t)
    finally:
        database.close()
    two_view = pycolmap.TwoViewGeometryOptions()
    two_view.ransac.max_error = float(max_epipolar_error_px)
    two_view.ransac.random_seed = 0
    pycolmap.guided_geometric_verification(rec, str(database_path), two_view_geometry_options=two_view,
                                           num_threads=threads)
    clock.done("verification")

    mapper = pycolmap.IncrementalPipelineOptions()
    mapper.num_threads = threads
    mapper.random_seed = mapper.mapper.random_seed = mapper.triangulation.random_seed = 0  # reproducible
    mapper.triangulation.ignore_two_view_tracks = min_track_length > 2
    triangulated_dir = work_dir / "triangulated"
    triangulated_dir.mkdir(exist_ok=True)
    return pycolmap.triangulate_points(rec, str(database_path), str(image_dir), str(triangulated_dir),
                                       clear_points=True, options=mapper, refine_intrinsics=False)


def reconstruct_with_known_poses(
    image_dir: str | os.PathLike, image_names: Sequence[str], K: np.ndarray, R: np.ndarray, t: np.ndarray,
    width: np.ndarray, height: np.ndarray, work_dir: str | os.PathLike, out_model_dir: str | os.PathLike, *,
    max_num_features: int = 4096, num_neighbors: int = 15, min_track_length: int = 2, num_threads: int = -1,
    progress: bool = True, first_octave: int = -1, max_view_angle_deg: float = 60.0,
    max_epipolar_error_px: float = 4.0,
) -> SfMModel:
    """Sparse SfM of posed images: SIFT, pose-guided matching and verification, triangulation with fixed poses.

    Steps (all COLMAP; SIFT and matching on the CPU unless pycolmap was built with CUDA):

    1. import the images ``image_dir / name`` with SIMPLE_PINHOLE cameras (PINHOLE where fx != fy) holding
       the given intrinsics; one shared camera when all images have the same K and size;
    2. SIFT extraction, at most ``max_num_features`` per image. ``first_octave=-1`` (COLMAP's default)
       first doubles the image; 0 works at the native resolution, ~3x faster, but on the synthetic default
       scene gives 2.7x fewer 3D points and 2.3x fewer with tracks longer than 25 (what landmark
       selection needs, docs/official_code.md §2);
    3. matching of the pairs from :func:`select_image_pairs` (``num_neighbors``, ``max_view_angle_deg``);
    4. verification guided by the known poses: a match is kept if it lies within ``max_epipolar_error_px``
       of the epipolar line the poses predict (no RANSAC, so a pair that sees a single wall is not mistaken
       for a homography);
    5. COLMAP's point triangulator: triangulation, track merging and bundle adjustment of the points only,
       poses and intrinsics held fixed.

    Points with fewer than ``min_track_length`` observations are dropped. Shapes: K (3, 3) or (I, 3, 3),
    R (I, 3, 3), t (I, 3), width / height scalar or (I,). The database, pair list and ``timings.json``
    (wall and CPU seconds per step) live in ``work_dir``; the binary model goes to ``out_model_dir`` (see
    :func:`write_model`). The returned (and written) model lists images in the order of ``image_names``,
    with image ids 1..I.

    Cost, synthetic default scene (240 train images of 640x360, 2 threads, CPU seconds summed over threads):
    extraction 70, matching 32 (2k pairs), verification 1, triangulation 12: 116 CPU-s in all (181 s wall
    on 2 cores shared with other jobs). 47k points, 451 with tracks > 25, median 4.5 mm from the true mesh.
    With ``first_octave=0``: 34 CPU-s, 17.5k points, 198 with tracks > 25, median 5.7 mm.
    """
    image_dir, work_dir = Path(image_dir), Path(work_dir)
    names = [str(name) for name in image_names]
    n = len(names)
    if n < 2:
        raise ValueError(f"reconstruct_with_known_poses needs at least 2 images, got {n}")
    if len(set(names)) != n:
        raise ValueError("reconstruct_with_known_poses: image_names contains duplicates")
    if min_track_length < 2:
        raise ValueError(f"min_track_length must be >= 2 (a point needs two views), got {min_track_length}")
    K = _per_image("K", K, (3, 3), n, np.float64)
    R = _per_image("R", R, (3, 3), n, np.float64)
    t = _per_image("t", t, (3,), n, np.float64)
    width = _per_image("width", width, (), n, np.int64)
    height = _per_image("height", height, (), n, np.int64)
    cameras = [pinhole_camera_params(K[i]) for i in range(n)]
    missing = [name for name in names if not (image_dir / name).is_file()]
    if missing:
        raise SceneFormatError(image_dir / missing[0], f"missing image file ({len(missing)} of {n} images "
                                                       f"missing under {image_dir})")
    database_path, pairs_path, pairs = _work_dir_with_pairs(work_dir, names, R, t, num_neighbors, max_view_angle_deg)
    threads = int(num_threads)

    with _colmap_log_level(2), tqdm(total=5, desc="SfM with known poses", disable=not progress) as bar:
        clock = _StepClock(bar)
        mode, reader = _import_images(database_path, image_dir, names, cameras, width, height)
        clock.done("import")
        pycolmap.extract_features(str(database_path), str(image_dir), names, camera_mode=mode,
                                  reader_options=reader,
                                  extraction_options=_sift_options(max_num_features, first_octave, threads))
        clock.done("extraction")
        rec = _match_verify_triangulate(database_path, image_dir, names, R, t, pairs_path, work_dir, threads,
                                        max_epipolar_error_px, min_track_length, clock)
        model = _model_from_reconstruction(rec, image_order=names)
        # Renumber images 1..I in input order, so the written model reads back in that order too.
        model = dataclasses.replace(model.select_points(model.track_lengths() >= min_track_length),
                                    image_ids=np.arange(1, n + 1))
        clock.done("triangulation")

    if model.num_points == 0:
        raise ValueError(f"SfM of {n} images in {image_dir} triangulated no 3D points: the images have too "
                         f"little texture or overlap (matches: {database_path})")
    write_model(model, out_model_dir)
    stats = {**clock.summary(), "num_images": n, "num_pairs": len(pairs), "num_points": model.num_points,
             "num_observations": int(model.track_offsets[-1])}
    atomic_write_text(work_dir / "timings.json", json.dumps(stats, indent=2))
    log.info("SfM with known poses: %d images, %d pairs, %d points in %.1f s", n, len(pairs),
             model.num_points, stats["seconds"]["total"])
    return model


# ----------------------------------------------------------------------------------------------
# Structure-based localization: features of a posed map, query features, absolute pose
# ----------------------------------------------------------------------------------------------


@dataclass
class FeatureMap:
    """SIFT features of posed images and the 3D points triangulated from them (a structure-based map).

    Keypoints of image i are rows ``offsets[i]:offsets[i+1]`` of ``keypoints`` / ``descriptors`` /
    ``point_index`` (COLMAP's keypoint order); ``point_index`` is the row of the keypoint's 3D point in ``xyz``,
    -1 where it was not triangulated.
    """

    image_names: list[str]  # (I,)
    offsets: np.ndarray  # (I+1,) int64
    keypoints: np.ndarray  # (N, 2) float32 pixels, COLMAP convention (top-left pixel centre at (0.5, 0.5))
    descriptors: np.ndarray  # (N, 128) uint8 SIFT (COLMAP's L1-root normalisation)
    point_index: np.ndarray  # (N,) int64
    xyz: np.ndarray  # (P, 3) float64 world points, metres

    def rows(self, i: int) -> slice:
        return slice(int(self.offsets[i]), int(self.offsets[i + 1]))


def extract_sift_database(image_dir: str | os.PathLike, image_names: Sequence[str], K: np.ndarray,
                          width: np.ndarray, height: np.ndarray, database_path: str | os.PathLike, *,
                          max_num_features: int = 4096, first_octave: int = -1, num_threads: int = -1) -> None:
    """SIFT features of ``image_dir / name`` into a new COLMAP database (steps 1-2 of
    :func:`reconstruct_with_known_poses`, same cameras and options). Written under a temporary name and renamed,
    so ``database_path`` exists only when complete. Shapes: K (3, 3) or (I, 3, 3), width / height scalar or (I,).
    """
    image_dir, database_path = Path(image_dir), Path(database_path)
    names = [str(name) for name in image_names]
    n = len(names)
    K = _per_image("K", K, (3, 3), n, np.float64)
    width = _per_image("width", width, (), n, np.int64)
    height = _per_image("height", height, (), n, np.int64)
    missing = [name for name in names if not (image_dir / name).is_file()]
    if missing:
        raise SceneFormatError(image_dir / missing[0], f"missing image file ({len(missing)} of {n} images "
                                                       f"missing under {image_dir})")
    database_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = database_path.with_name(f".{database_path.name}.part")
    tmp.unlink(missing_ok=True)
    with _colmap_log_level(2):
        mode, reader = _import_images(tmp, image_dir, names, [pinhole_camera_params(k) for k in K], width, height)
        pycolmap.extract_features(str(tmp), str(image_dir), names, camera_mode=mode, reader_options=reader,
                                  extraction_options=_sift_options(max_num_features, first_octave, num_threads))
    os.replace(tmp, database_path)


def triangulate_feature_map(features_database: str | os.PathLike, image_dir: str | os.PathLike,
                            image_names: Sequence[str], R: np.ndarray, t: np.ndarray, work_dir: str | os.PathLike, *,
                            num_neighbors: int = 15, max_view_angle_deg: float = 60.0,
                            max_epipolar_error_px: float = 4.0, min_track_length: int = 2, num_threads: int = -1,
                            progress: bool = True) -> FeatureMap:
    """The map of a localizer: the images' features (a database from :func:`extract_sift_database`) matched
    and triangulated with the known poses held fixed (steps 3-5 of :func:`reconstruct_with_known_poses`, on a
    copy of the database in ``work_dir``), returned with every keypoint's descriptor and 3D point.
    Points with fewer than ``min_track_length`` observations are dropped (their keypoints get -1)."""
    work_dir = Path(work_dir)
    names = [str(name) for name in image_names]
    n = len(names)
    R = _per_image("R", R, (3, 3), n, np.float64)
    t = _per_image("t", t, (3,), n, np.float64)
    database_path, pairs_path, pairs = _work_dir_with_pairs(work_dir, names, R, t, num_neighbors, max_view_angle_deg)
    shutil.copyfile(features_database, database_path)
    with _colmap_log_level(2), tqdm(total=3, desc="map: match + triangulate", disable=not progress) as bar:
        clock = _StepClock(bar)
        rec = _match_verify_triangulate(database_path, Path(image_dir), names, R, t, pairs_path, work_dir,
                                        int(num_threads), max_epipolar_error_px, min_track_length, clock)
        clock.done("triangulation")
    point_ids = np.array([pid for pid, p in rec.points3D.items() if p.track.length() >= min_track_length],
                         dtype=np.int64)
    point_ids.sort()
    xyz = np.array([rec.points3D[int(pid)].xyz for pid in point_ids], dtype=np.float64).reshape(-1, 3)
    keypoints, descriptors, point_index = [], [], []
    by_name = {img.name: img for img in rec.images.values()}
    database = pycolmap.Database.open(str(database_path))
    try:
        for name in names:
            image = by_name[name]
            kp = database.read_keypoints(image.image_id)
            desc = np.asarray(database.read_descriptors(image.image_id).data, dtype=np.uint8)
            if len(kp) != len(desc):
                raise ValueError(f"{database_path}: image {name!r} has {len(kp)} keypoints but {len(desc)} "
                                 "descriptors")
            index = np.full(len(kp), -1, dtype=np.int64)
            kp_idx = image.get_observation_point2D_idxs()
            if kp_idx:
                pids = np.fromiter((p.point3D_id for p in image.get_observation_points2D()), dtype=np.int64,
                                   count=len(kp_idx))
                rows = np.searchsorted(point_ids, pids)
                kept = (rows < len(point_ids)) & (point_ids[np.minimum(rows, len(point_ids) - 1)] == pids)
                index[np.asarray(kp_idx, dtype=np.int64)[kept]] = rows[kept]
            keypoints.append(np.asarray(kp, dtype=np.float32).reshape(len(kp), -1)[:, :2])  # x, y, affine
            descriptors.append(desc.reshape(-1, 128))
            point_index.append(index)
    finally:
        database.close()
    atomic_write_text(work_dir / "timings.json", json.dumps({**clock.summary(), "num_images": n,
                                                             "num_pairs": len(pairs), "num_points": len(xyz)},
                                                            indent=2))
    if len(xyz) == 0:
        raise ValueError(f"map of {n} images in {image_dir} triangulated no 3D points (matches: {database_path})")
    return FeatureMap(names, np.concatenate([[0], np.cumsum([len(k) for k in keypoints])]).astype(np.int64),
                      np.concatenate(keypoints), np.concatenate(descriptors), np.concatenate(point_index), xyz)


class SiftExtractor:
    """COLMAP's SIFT on one image file at a time, with the options of :func:`extract_sift_database` (so query
    and map features are comparable); the image is read as COLMAP's reader does (grey, 8 bit)."""

    def __init__(self, max_num_features: int = 4096, first_octave: int = -1, num_threads: int = 1):
        with _colmap_log_level(2):
            self._extractor = pycolmap.FeatureExtractor.create(_sift_options(max_num_features, first_octave,
                                                                             num_threads))

    def __call__(self, path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (N, 2) float32 (COLMAP pixel convention) and descriptors (N, 128) uint8 of one image."""
        bitmap = pycolmap.Bitmap.read(str(path), False)
        if bitmap is None:
            raise SceneFormatError(Path(path), "cannot read image file")
        keypoints, descriptors = self._extractor.extract(bitmap)
        xy = np.array([(k.x, k.y) for k in keypoints], dtype=np.float32).reshape(-1, 2)
        return xy, np.asarray(descriptors.data, dtype=np.uint8).reshape(-1, 128)


def estimate_absolute_pose(points2D: np.ndarray, points3D: np.ndarray, K: np.ndarray, width: int, height: int, *,
                           max_error_px: float = 12.0, min_inlier_ratio: float = 0.01, max_num_trials: int = 10000,
                           random_seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """cam_from_world (R (3, 3), t (3,)) and the inlier mask (M,) of 2D-3D matches by COLMAP's LO-RANSAC P3P
    followed by non-linear refinement on the inliers (``pycolmap.estimate_and_refine_absolute_pose``), or None
    when no pose is found. points2D (M, 2) pixels (COLMAP convention), points3D (M, 3) world, K (3, 3) pinhole."""
    points2D = np.asarray(points2D, dtype=np.float64).reshape(-1, 2)
    points3D = np.asarray(points3D, dtype=np.float64).reshape(-1, 3)
    if len(points2D) != len(points3D):
        raise ValueError(f"estimate_absolute_pose: {len(points2D)} 2D points but {len(points3D)} 3D points")
    if len(points2D) < 4:
        return None
    model, params = pinhole_camera_params(K)
    camera = _camera(model, width, height, params, 1)
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = float(max_error_px)
    options.ransac.min_inlier_ratio = float(min_inlier_ratio)
    options.ransac.max_num_trials = int(max_num_trials)
    options.ransac.random_seed = int(random_seed)
    result = pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, options)
    if result is None:
        return None
    pose = result["cam_from_world"].matrix()
    return pose[:, :3].copy(), pose[:, 3].copy(), np.asarray(result["inlier_mask"], dtype=bool)


# ----------------------------------------------------------------------------------------------
# Undistortion
# ----------------------------------------------------------------------------------------------

_UNDISTORTED_ENTRIES = frozenset({"images", "sparse", "stereo", "run-colmap-geometric.sh",
                                  "run-colmap-photometric.sh"})


def undistort_model(model_dir: str | os.PathLike, image_dir: str | os.PathLike, output_dir: str | os.PathLike,
                    *, max_image_size: int = -1, num_threads: int = -1) -> tuple[Path, Path]:
    """Undistort a COLMAP model and its images with COLMAP's undistorter, so every camera becomes PINHOLE.

    Writes ``output_dir/sparse`` (the PINHOLE model: 3D points unchanged, keypoints moved into the
    undistorted images) and ``output_dir/images/<name>`` (undistorted images, possibly of a new size:
    COLMAP crops to the valid region), plus COLMAP's ``stereo`` scaffolding. All is written into a temporary
    folder that then replaces ``output_dir``; an existing ``output_dir`` must be an earlier undistortion
    output. ``max_image_size`` > 0 caps the longer side. Returns (model folder, image folder) of the output.
    """
    model_dir, image_dir, output_dir = Path(model_dir), Path(image_dir), Path(output_dir)
    model = read_model(model_dir)  # validates the folder with clear errors before COLMAP sees it
    missing = [name for name in model.image_names if not (image_dir / name).is_file()]
    if missing:
        raise SceneFormatError(image_dir / missing[0], f"missing image file ({len(missing)} of "
                                                       f"{model.num_images} images missing under {image_dir})")
    if output_dir.exists():
        foreign = sorted(p.name for p in output_dir.iterdir()) if output_dir.is_dir() else [output_dir.name]
        foreign = [name for name in foreign if name not in _UNDISTORTED_ENTRIES]
        if foreign:
            raise ValueError(f"{output_dir}: refusing to replace something that is not an undistortion output "
                             f"(found {foreign[:5]})")
    output_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{output_dir.name}.", suffix=".part", dir=output_dir.parent))
    try:
        options = pycolmap.UndistortCameraOptions()
        options.max_image_size = int(max_image_size)
        with _colmap_log_level(2):
            pycolmap.undistort_images(str(tmp), str(model_dir), str(image_dir), output_type="COLMAP",
                                      undistort_options=options, num_threads=int(num_threads))
        read_model(tmp / "sparse")  # fail here, not in the caller, if COLMAP wrote nothing usable
        _replace_dir(tmp, output_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return output_dir / "sparse", output_dir / "images"
