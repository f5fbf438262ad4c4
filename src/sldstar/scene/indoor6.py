"""Read and write the Indoor-6 scene layout exactly as the official SLD code expects it.

Layout (official ``dataloader/indoor6.py``, docs/official_code.md §1)::

    <root>/indoor6-colmap/<scene>-tr/sparse/0/{cameras,images,points3D}.bin   SfM of the train images
    <root>/<scene>/images/image-XXXXXX.color.jpg        RGB image
    <root>/<scene>/images/image-XXXXXX.pose.txt         3x4 [R|t], cam_from_world (x_cam = R x + t)
    <root>/<scene>/images/image-XXXXXX.intrinsics.txt   "W H f cx cy k <colmap image name>"
    <root>/<scene>/train_test_val.pkl                   {'train','val','test': [file], '*_idx': [int]}
    <root>/<scene>/landmarks/landmarks-<N><tag>.txt     "N" then N lines "i X Y Z"
    <root>/<scene>/landmarks/visibility-<N><tag>*.txt   N x M 0/1 matrix, column j = sorted image j
    <root>/<scene>/depth/image-XXXXXX.color.scaled_depth.npy   optional depth maps

Every reader validates what it reads and raises :class:`SceneFormatError` naming the file (and line).
Every writer writes to a temporary file and renames it into place.
"""

from __future__ import annotations

import io
import pickle
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from PIL import Image

from sldstar.geometry import intrinsics_matrix, is_rotation
from sldstar.io_utils import atomic_path, atomic_write_bytes, atomic_write_text

SPLITS = ("train", "val", "test")
COLOR_SUFFIX = ".color.jpg"


class SceneFormatError(ValueError):
    """A scene file is missing or does not follow the Indoor-6 format."""

    def __init__(self, path, message: str, line: int | None = None):
        where = f"{path}" + (f", line {line}" if line is not None else "")
        super().__init__(f"{where}: {message}")
        self.path = Path(path)
        self.line = line


# ----------------------------------------------------------------------------------------------
# Single files
# ----------------------------------------------------------------------------------------------


def _require_file(path: Path, what: str) -> None:
    if not path.is_file():
        raise SceneFormatError(path, f"missing {what}")


def _parse_floats(path: Path, line_no: int, tokens: list[str], expected: int) -> list[float]:
    if len(tokens) != expected:
        raise SceneFormatError(path, f"expected {expected} numbers, found {len(tokens)}: {' '.join(tokens)!r}",
                               line_no)
    try:
        values = [float(tok) for tok in tokens]
    except ValueError as err:
        raise SceneFormatError(path, f"expected numbers, found {' '.join(tokens)!r}", line_no) from err
    if not np.all(np.isfinite(values)):
        raise SceneFormatError(path, f"non-finite value in {' '.join(tokens)!r}", line_no)
    return values


def read_pose(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``*.pose.txt``: three lines of 4 floats, [R | t] cam_from_world. Returns R (3, 3), t (3,)."""
    path = Path(path)
    _require_file(path, "pose file (3 lines of 4 numbers, [R|t] world-to-camera)")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) not in (3, 4):
        raise SceneFormatError(path, f"expected 3 lines of 4 numbers ([R|t]), found {len(lines)} lines")
    rows = [_parse_floats(path, i + 1, ln.split(), 4) for i, ln in enumerate(lines[:3])]
    if len(lines) == 4:  # some tools append the homogeneous row
        last = _parse_floats(path, 4, lines[3].split(), 4)
        if not np.allclose(last, [0, 0, 0, 1]):
            raise SceneFormatError(path, "4th line must be '0 0 0 1' if present", 4)
    M = np.array(rows)
    R, t = M[:, :3], M[:, 3]
    if not is_rotation(R, tol=1e-3):
        raise SceneFormatError(path, f"rotation part is not a rigid rotation (R R^T != I or det != 1): {R.tolist()}")
    return R, t


def write_pose(path: str | Path, R: np.ndarray, t: np.ndarray) -> None:
    M = np.concatenate([np.asarray(R, float), np.asarray(t, float).reshape(3, 1)], axis=1)
    buf = io.StringIO()
    np.savetxt(buf, M, fmt="%.10f")
    atomic_write_text(path, buf.getvalue())


@dataclass(frozen=True)
class Intrinsics:
    """One ``*.intrinsics.txt``: image size, single focal length, principal point, distortion, COLMAP name."""

    width: int
    height: int
    f: float
    cx: float
    cy: float
    k: float = 0.0  # token 5, never read by the official code (a SIMPLE_RADIAL coefficient)
    colmap_name: str = ""

    @property
    def K(self) -> np.ndarray:
        return intrinsics_matrix(self.f, self.f, self.cx, self.cy)

    @property
    def session(self) -> int:
        """Capture session id: the integer before the first '-' of the COLMAP name."""
        return session_of(self.colmap_name)


def session_of(colmap_name: str) -> int:
    head = Path(colmap_name).name.split("-")[0]
    try:
        return int(head)
    except ValueError as err:
        raise ValueError(f"COLMAP image name {colmap_name!r} does not start with an integer session id "
                         "followed by '-' (e.g. '3-frame000120.jpg')") from err


def read_intrinsics(path: str | Path) -> Intrinsics:
    """Read ``W H f cx cy k name``. Robust to repeated spaces (the release has one double space)."""
    path = Path(path)
    _require_file(path, "intrinsics file ('W H f cx cy k colmap_name')")
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if len(lines) != 1:
        raise SceneFormatError(path, f"expected one line 'W H f cx cy k colmap_name', found {len(lines)} lines")
    tokens = lines[0].split()
    if len(tokens) < 7:
        raise SceneFormatError(path, f"expected 7 fields 'W H f cx cy k colmap_name', found {len(tokens)}", 1)
    w, h, f, cx, cy = _parse_floats(path, 1, tokens[:5], 5)
    if w != int(w) or h != int(h) or w <= 0 or h <= 0:
        raise SceneFormatError(path, f"width and height must be positive integers, found {tokens[0]} {tokens[1]}", 1)
    if f <= 0:
        raise SceneFormatError(path, f"focal length must be positive, found {tokens[2]}", 1)
    try:
        k = float(tokens[5])
    except ValueError:
        k = 0.0
    return Intrinsics(int(w), int(h), f, cx, cy, k, tokens[-1])


def write_intrinsics(path: str | Path, intr: Intrinsics) -> None:
    if not intr.colmap_name or any(c.isspace() for c in intr.colmap_name):
        raise ValueError(f"COLMAP image name must be non-empty without spaces: {intr.colmap_name!r}")
    atomic_write_text(path, f"{intr.width} {intr.height} {intr.f:.6f} {intr.cx:.6f} {intr.cy:.6f} "
                            f"{intr.k:.6f} {intr.colmap_name}\n")


def read_split(path: str | Path, image_names: list[str] | None = None) -> dict[str, list]:
    """Read ``train_test_val.pkl``; if ``image_names`` (sorted) is given, check that every ``*_idx`` entry is
    the position of its file in that list (the visibility column)."""
    path = Path(path)
    _require_file(path, "split file train_test_val.pkl")
    try:
        with open(path, "rb") as fh:
            split = pickle.load(fh)
    except Exception as err:  # noqa: BLE001 - any unpickling failure is a format error
        raise SceneFormatError(path, f"not a readable pickle: {err}") from err
    if not isinstance(split, dict):
        raise SceneFormatError(path, f"expected a dict, found {type(split).__name__}")
    for s in SPLITS:
        for key in (s, f"{s}_idx"):
            if key not in split:
                raise SceneFormatError(path, f"missing key {key!r} (expected train/val/test and *_idx)")
        if len(split[s]) != len(split[f"{s}_idx"]):
            raise SceneFormatError(path, f"{s!r} has {len(split[s])} files but {s}_idx has {len(split[s + '_idx'])}")
    out = {s: [str(n) for n in split[s]] for s in SPLITS}
    out.update({f"{s}_idx": [int(i) for i in split[f"{s}_idx"]] for s in SPLITS})
    if image_names is not None:
        position = {n: i for i, n in enumerate(image_names)}
        for s in SPLITS:
            for name, idx in zip(out[s], out[f"{s}_idx"], strict=True):
                if name not in position:
                    raise SceneFormatError(path, f"{s} lists {name!r}, which is not in images/")
                if position[name] != idx:
                    raise SceneFormatError(path, f"{s}_idx gives {idx} for {name!r}, but its position in the "
                                                 f"sorted image list is {position[name]}")
    return out


def write_split(path: str | Path, split: dict[str, list]) -> None:
    data = {s: list(map(str, split[s])) for s in SPLITS}
    data.update({f"{s}_idx": [int(i) for i in split[f"{s}_idx"]] for s in SPLITS})
    atomic_write_bytes(path, pickle.dumps(data, protocol=4))


def read_landmarks(path: str | Path) -> np.ndarray:
    """Read ``landmarks-<N><tag>.txt``: a count line N, then N lines ``i X Y Z``. Returns (N, 3)."""
    path = Path(path)
    _require_file(path, "landmark file ('N' then N lines 'i X Y Z')")
    lines = path.read_text().splitlines()
    if not lines or not lines[0].strip():
        raise SceneFormatError(path, "empty file; expected the landmark count N on the first line", 1)
    try:
        n = int(lines[0].split()[0])
    except ValueError as err:
        raise SceneFormatError(path, f"first line must be the landmark count, found {lines[0]!r}", 1) from err
    body = [ln for ln in lines[1:] if ln.strip()]
    if len(body) != n:
        raise SceneFormatError(path, f"the count line says {n} landmarks but {len(body)} landmark lines follow "
                                     f"(expected exactly {n} lines 'i X Y Z')", 1)
    xyz = np.array([_parse_floats(path, i + 2, body[i].split()[:4], 4)[1:] for i in range(n)]).reshape(n, 3)
    return xyz


def write_landmarks(path: str | Path, xyz_N3: np.ndarray) -> None:
    xyz = np.asarray(xyz_N3, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(xyz)):
        raise ValueError(f"landmark coordinates for {path} contain NaN or inf")
    text = f"{len(xyz)}\n" + "".join(f"{i} {x:4.4f} {y:4.4f} {z:4.4f}\n" for i, (x, y, z) in enumerate(xyz))
    atomic_write_text(path, text)


def read_visibility(path: str | Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read an N x M 0/1 visibility matrix (row = landmark, column = sorted image index) as bool."""
    path = Path(path)
    _require_file(path, "visibility file (N x M matrix of 0/1)")
    try:
        vis = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise SceneFormatError(path, f"expected a matrix of 0/1 integers: {err}") from err
    if not np.all((vis == 0) | (vis == 1)):
        raise SceneFormatError(path, "entries must be 0 or 1")
    if shape is not None and vis.shape != tuple(shape):
        raise SceneFormatError(path, f"expected {shape[0]} rows (landmarks) x {shape[1]} columns (images), "
                                     f"found {vis.shape[0]} x {vis.shape[1]}")
    return vis.astype(bool)


def write_visibility(path: str | Path, vis_NM: np.ndarray) -> None:
    vis = np.asarray(vis_NM).astype(np.uint8)
    if vis.ndim != 2:
        raise ValueError(f"visibility for {path} must be 2-D (landmarks x images), got shape {vis.shape}")
    # Row-wise join is much faster than np.savetxt for 1000 x 6000 matrices.
    lut = np.array(["0", "1"])
    text = "\n".join(" ".join(lut[row]) for row in vis) + "\n"
    atomic_write_text(path, text)


def read_depth(path: str | Path) -> np.ndarray:
    """Read a depth map ``.npy`` (H, W) float, metres (or the unknown scale of a monocular network)."""
    path = Path(path)
    _require_file(path, "depth map (.npy, H x W float)")
    try:
        d = np.load(path)
    except Exception as err:  # noqa: BLE001
        raise SceneFormatError(path, f"not a readable .npy array: {err}") from err
    if d.ndim != 2:
        raise SceneFormatError(path, f"expected a 2-D depth map, found shape {d.shape}")
    return d.astype(np.float32)


def read_image(path: str | Path, expected_size: tuple[int, int] | None = None,
               resize_to: tuple[int, int] | None = None) -> np.ndarray:
    """Decode an image file as RGB uint8 (H, W, 3): the one image reader of the project.

    Grayscale, palette and RGBA files are converted as PIL's ``convert("RGB")`` does. ``expected_size`` (W, H):
    the size the intrinsics file states; another size raises (it would silently break the intrinsics scaling).
    ``resize_to`` (W', H'): stretch with PIL BILINEAR, the official loader's resize
    (``Indoor6._load_and_resize_image``). Any decoding failure (missing, truncated, not an image) raises
    :class:`SceneFormatError` naming the file.
    """
    path = Path(path)
    _require_file(path, "image file")
    try:
        with Image.open(path) as img:
            if expected_size is not None and img.size != tuple(expected_size):
                raise SceneFormatError(path, f"image is {img.size[0]}x{img.size[1]} but its intrinsics file says "
                                             f"{expected_size[0]}x{expected_size[1]}")
            rgb = img.convert("RGB")  # decodes the whole file: a truncated one fails here, inside the try
    except SceneFormatError:
        raise
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as err:
        raise SceneFormatError(path, f"cannot decode image ({type(err).__name__}: {err})") from err
    if resize_to is not None and rgb.size != tuple(resize_to):
        # PIL's BILINEAR is an antialiasing filter when shrinking; OpenCV/torch bilinear differ
        # (the official Indoor6._load_and_resize_image uses PIL's).
        rgb = rgb.resize(tuple(resize_to), resample=Image.BILINEAR)
    return np.array(rgb, dtype=np.uint8)  # a writable copy (np.asarray of a PIL image is read-only)


def write_depth(path: str | Path, depth_HW: np.ndarray) -> None:
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.save(fh, np.asarray(depth_HW, dtype=np.float32))


# ----------------------------------------------------------------------------------------------
# A whole scene
# ----------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    """One image of a scene with its calibration and ground-truth pose."""

    index: int  # global index = position in the sorted image list = visibility column
    name: str  # file name in images/, e.g. image-000123.color.jpg
    intrinsics: Intrinsics
    R: np.ndarray  # cam_from_world rotation (3, 3)
    t: np.ndarray  # cam_from_world translation (3,)

    @property
    def K(self) -> np.ndarray:
        return self.intrinsics.K

    @property
    def width(self) -> int:
        return self.intrinsics.width

    @property
    def height(self) -> int:
        return self.intrinsics.height


def mono_depth_name(image_name: str) -> str:
    """``image-XXXXXX.color.jpg`` -> ``image-XXXXXX.color.npy``: the file name of an image's monocular depth."""
    return image_name.replace(".jpg", ".npy")


class Indoor6Scene:
    """An Indoor-6 scene folder ``<root>/<name>`` (and its COLMAP model under ``<root>/indoor6-colmap``)."""

    def __init__(self, root: str | Path, name: str):
        self.root = Path(root)
        self.name = name
        if not self.scene_dir.is_dir():
            raise SceneFormatError(self.scene_dir, "scene folder does not exist")
        if not self.images_dir.is_dir():
            raise SceneFormatError(self.images_dir, "missing images/ folder")

    # paths -------------------------------------------------------------------------------------
    @property
    def scene_dir(self) -> Path:
        return self.root / self.name

    @property
    def images_dir(self) -> Path:
        return self.scene_dir / "images"

    @property
    def landmarks_dir(self) -> Path:
        return self.scene_dir / "landmarks"

    @property
    def depth_dir(self) -> Path:
        return self.scene_dir / "depth"

    @property
    def split_path(self) -> Path:
        return self.scene_dir / "train_test_val.pkl"

    def colmap_dir(self, train_only: bool = True) -> Path:
        """``indoor6-colmap/<scene>-tr/sparse/0`` (train images only) or ``<scene>/sparse/0`` (all)."""
        return self.root / "indoor6-colmap" / (f"{self.name}-tr" if train_only else self.name) / "sparse" / "0"

    def landmark_path(self, num: int, tag: str = "") -> Path:
        return self.landmarks_dir / f"landmarks-{num}{tag}.txt"

    def visibility_path(self, num: int, tag: str = "", suffix: str = "") -> Path:
        """``visibility-<N><tag><suffix>.txt``; suffix e.g. '' (SfM, official), '_depth_normal', '_mesh'."""
        return self.landmarks_dir / f"visibility-{num}{tag}{suffix}.txt"

    def depth_path(self, image_name: str) -> Path:
        """Metric depth as the Indoor-6 release ships it: depth/image-XXXXXX.color.scaled_depth.npy."""
        return self.depth_dir / image_name.replace(".jpg", ".scaled_depth.npy")

    def mono_depth_path(self, image_name: str) -> Path:
        """Monocular depth of unknown affine scale (a depth network's output): depth/image-XXXXXX.color.npy."""
        return self.depth_dir / mono_depth_name(image_name)

    def image_path(self, image_name: str) -> Path:
        return self.images_dir / image_name

    # contents ----------------------------------------------------------------------------------
    @cached_property
    def image_names(self) -> list[str]:
        """Sorted ``*.color.jpg`` file names; the position is the global image index."""
        names = sorted(p.name for p in self.images_dir.glob(f"*{COLOR_SUFFIX}"))
        if not names:
            raise SceneFormatError(self.images_dir, f"no *{COLOR_SUFFIX} images found")
        return names

    @cached_property
    def frames(self) -> list[Frame]:
        frames = []
        for i, name in enumerate(self.image_names):
            stem = self.images_dir / name[: -len("color.jpg")]
            intr = read_intrinsics(f"{stem}intrinsics.txt")
            R, t = read_pose(f"{stem}pose.txt")
            frames.append(Frame(i, name, intr, R, t))
        return frames

    @cached_property
    def split(self) -> dict[str, list]:
        return read_split(self.split_path, self.image_names)

    def split_indices(self, split: str) -> np.ndarray:
        if split == "all":
            return np.arange(len(self.image_names))
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; expected one of {SPLITS + ('all',)}")
        return np.asarray(self.split[f"{split}_idx"], dtype=np.int64)

    @property
    def num_images(self) -> int:
        return len(self.image_names)

    def poses(self, indices=None) -> tuple[np.ndarray, np.ndarray]:
        """Stacked R (M, 3, 3) and t (M, 3) of the given global indices (all by default)."""
        frames = self.frames if indices is None else [self.frames[i] for i in indices]
        return np.stack([f.R for f in frames]), np.stack([f.t for f in frames])

    def intrinsics_matrices(self, indices=None) -> np.ndarray:
        frames = self.frames if indices is None else [self.frames[i] for i in indices]
        return np.stack([f.K for f in frames])

    def read_landmarks(self, num: int, tag: str = "") -> np.ndarray:
        return read_landmarks(self.landmark_path(num, tag))

    def read_visibility(self, num: int, tag: str = "", suffix: str = "") -> np.ndarray:
        return read_visibility(self.visibility_path(num, tag, suffix), shape=(num, self.num_images))

    def validate(self) -> None:
        """Read every pose, intrinsics and the split once, so format errors surface early."""
        missing = [n for n in self.image_names if not (self.images_dir / n).is_file()]
        if missing:
            raise SceneFormatError(self.images_dir / missing[0], "missing image")
        _ = self.frames
        _ = self.split
        if not self.split["train"]:
            raise SceneFormatError(self.split_path, "the train split is empty; preparation and training need at "
                                                    "least one train image (expected a non-empty 'train' list)")
