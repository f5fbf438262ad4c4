"""Decode every image of a scene once, at training resolution, into a memory-mapped uint8 array.

The official code decodes and resizes up to five full JPEGs per training item (``Indoor6Patches``). Here each
image is decoded once with the official resize (``Indoor6._modify_intrinsic``: ``W' = (W // (32 s)) * 32``, same
for H, non-uniform stretch with PIL BILINEAR, K scaled per axis) and stored as ``images.npy`` (M, H', W', 3)
uint8, row j = global image index j, beside ``K.npy`` (M, 3, 3) with the scaled intrinsics. Patches are then
cropped from the memory map, so only the pages that are read ever leave the disk cache.

Cache folder: ``<cache_dir>/<scene>-<W'>x<H'>-<key>/`` where ``key`` hashes the resolved scene path, the
training size, the image list (names, byte sizes, modification times) and the scaled intrinsics; any change
of those gives a new folder, so stale images are never reused. Every file is written to a temporary name
and renamed; ``meta.json`` is written last and marks a complete cache.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
from tqdm import tqdm

from sldstar.geometry import resized_size, scale_intrinsics
from sldstar.io_utils import atomic_path, atomic_write_text, config_hash
from sldstar.scene.indoor6 import Frame, Indoor6Scene, SceneFormatError, read_image

try:  # POSIX advisory lock: parallel ensemble members on one machine build the cache once.
    import fcntl
except ImportError:  # pragma: no cover - non-POSIX platforms build without a lock
    fcntl = None

IMAGES_FILE = "images.npy"
INTRINSICS_FILE = "K.npy"
META_FILE = "meta.json"
CACHE_FORMAT_VERSION = 1

log = logging.getLogger(__name__)


def training_intrinsics(frame: Frame, downsample: int) -> tuple[np.ndarray, tuple[int, int]]:
    """K (3, 3) of ``frame`` at training resolution and that size (W', H') (``Indoor6._modify_intrinsic``).

    sx = W'/W and sy = H'/H differ in general (Indoor-6 at s=2: 0.5 and 352/720), so fx != fy afterwards.
    """
    width, height = resized_size(frame.width, frame.height, downsample)
    if width <= 0 or height <= 0:
        raise SceneFormatError(frame.name, f"image {frame.width}x{frame.height} is too small for input "
                                           f"downsample {downsample} (needs at least {32 * downsample} px)")
    K = scale_intrinsics(frame.K, width / frame.width, height / frame.height)
    return K, (width, height)


def load_resized_image(path: str | Path, source_size: tuple[int, int], target_size: tuple[int, int]) -> np.ndarray:
    """Decode an image and stretch it to ``target_size`` (W', H') with PIL BILINEAR, as the official loader.

    Returns uint8 (H', W', 3). ``source_size`` (W, H) is the size the intrinsics file states; a JPEG of
    another size raises :class:`SceneFormatError`, as does any decoding error (see
    :func:`sldstar.scene.indoor6.read_image`, the one image reader).
    """
    return read_image(path, expected_size=source_size, resize_to=target_size)


class ImageCache:
    """A built cache: ``images`` (M, H, W, 3) uint8 memory map, ``K`` (M, 3, 3) scaled intrinsics.

    The memory map is opened lazily and not pickled, so DataLoader workers (fork or spawn) each map the
    same file instead of copying gigabytes of pixels.
    """

    def __init__(self, folder: str | Path):
        self.folder = Path(folder)
        meta = json.loads((self.folder / META_FILE).read_text())
        self.width, self.height = int(meta["width"]), int(meta["height"])
        self.num_images = int(meta["num_images"])
        self.image_names: list[str] = list(meta["image_names"])
        self.K = np.load(self.folder / INTRINSICS_FILE)
        self._images: np.ndarray | None = None

    @property
    def images(self) -> np.ndarray:
        if self._images is None:
            self._images = np.load(self.folder / IMAGES_FILE, mmap_mode="r")
        return self._images

    @property
    def size(self) -> tuple[int, int]:
        """Training image size (W, H) in pixels."""
        return self.width, self.height

    def __len__(self) -> int:
        return self.num_images

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_images"] = None
        return state


def _cache_key(scene: Indoor6Scene, size: tuple[int, int], K_M33: np.ndarray) -> str:
    files = []
    for name in scene.image_names:
        st = scene.image_path(name).stat()
        files.append([name, st.st_size, st.st_mtime_ns])
    return config_hash({"version": CACHE_FORMAT_VERSION, "scene": str(scene.scene_dir.resolve()),
                        "size": list(size), "images": config_hash(files),
                        "K": np.round(K_M33, 9).tolist()})


def _is_complete(folder: Path, key: str, shape: tuple[int, ...]) -> bool:
    """Whether ``folder`` holds a complete cache for ``key``; an unreadable file is named in a warning (and the
    cache then rebuilt by the caller)."""
    meta_path = folder / META_FILE
    if not meta_path.is_file():
        return False
    path = meta_path
    try:
        meta = json.loads(meta_path.read_text())
        path = folder / IMAGES_FILE
        images = np.load(path, mmap_mode="r")
        path = folder / INTRINSICS_FILE
        K = np.load(path, mmap_mode="r")
    except (OSError, ValueError) as err:
        log.warning("%s: image cache file unreadable (%s); the cache is rebuilt", path, err)
        return False
    return meta.get("key") == key and images.shape == shape and images.dtype == np.uint8 and K.shape == (shape[0], 3, 3)


@contextlib.contextmanager
def _build_lock(folder: Path):
    folder.mkdir(parents=True, exist_ok=True)
    if fcntl is None:
        yield
        return
    with open(folder / ".lock", "w") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def default_cache_dir() -> Path:
    """``$SLDSTAR_CACHE/images`` if set, else ``~/.cache/sldstar/images``."""
    return Path(os.environ.get("SLDSTAR_CACHE", Path.home() / ".cache" / "sldstar")) / "images"


def load_or_build_image_cache(scene: Indoor6Scene, downsample: int, cache_dir: str | Path | None = None,
                              num_threads: int | None = None, progress: bool = True) -> ImageCache:
    """Return the scene's image cache at input downsample ``downsample``, decoding the images only if needed.

    Args:
        scene: the Indoor-6 scene; all ``scene.image_names`` are cached, row j = global image index j.
        downsample: the official ``input_image_downsample`` s (2 for Indoor-6 1280x720 -> 640x352).
        cache_dir: parent folder of the caches (default :func:`default_cache_dir`).
        num_threads: decoding threads (PIL releases the GIL while decoding and resizing).
        progress: show a tqdm bar while decoding.
    """
    if int(downsample) != downsample or downsample < 1:
        raise ValueError(f"downsample must be a positive integer, got {downsample!r}")
    K_list, size = [], None
    for frame in scene.frames:
        K, frame_size = training_intrinsics(frame, int(downsample))
        if size is None:
            size = frame_size
        elif frame_size != size:
            raise SceneFormatError(scene.image_path(frame.name),
                                   f"resizes to {frame_size[0]}x{frame_size[1]} but the first image resizes to "
                                   f"{size[0]}x{size[1]}; all images of a scene must share one training size")
        K_list.append(K)
    K_M33 = np.stack(K_list)
    width, height = size
    shape = (scene.num_images, height, width, 3)
    key = _cache_key(scene, size, K_M33)
    folder = Path(cache_dir or default_cache_dir()) / f"{scene.name}-{width}x{height}-{key}"
    if _is_complete(folder, key, shape):
        return ImageCache(folder)
    with _build_lock(folder):
        if not _is_complete(folder, key, shape):  # another process may have built it while we waited
            _build(scene, folder, key, shape, K_M33, num_threads, progress)
    return ImageCache(folder)


def _build(scene: Indoor6Scene, folder: Path, key: str, shape: tuple[int, ...], K_M33: np.ndarray,
           num_threads: int | None, progress: bool) -> None:
    (folder / META_FILE).unlink(missing_ok=True)  # the folder is incomplete until meta.json is renamed in
    height, width = shape[1], shape[2]
    frames = scene.frames
    threads = num_threads or min(8, os.cpu_count() or 1)

    def decode(frame: Frame) -> np.ndarray:
        return load_resized_image(scene.image_path(frame.name), (frame.width, frame.height), (width, height))

    with atomic_path(folder / INTRINSICS_FILE) as tmp:
        np.save(tmp, K_M33)
    with atomic_path(folder / IMAGES_FILE) as tmp:
        out = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.uint8, shape=shape)
        with ThreadPoolExecutor(max_workers=threads) as pool:
            bar = tqdm(pool.map(decode, frames), total=len(frames), disable=not progress,
                       desc=f"caching {scene.name} images at {width}x{height}", unit="img")
            for i, pixels in enumerate(bar):
                out[i] = pixels
        out.flush()
        del out
    meta = {"key": key, "scene": str(scene.scene_dir.resolve()), "width": width, "height": height,
            "num_images": shape[0], "image_names": list(scene.image_names)}
    atomic_write_text(folder / META_FILE, json.dumps(meta, indent=1))
