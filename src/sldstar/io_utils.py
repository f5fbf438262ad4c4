"""Crash-safe file writing (every artifact is written to a temporary file and renamed into place), and reading
artifacts back with a check that they are what was written (content hashes, zip integrity, errors naming the file)."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import zipfile
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """Yield a temporary path beside ``path``; on success rename it to ``path``, on error delete it.

    An interrupted writer therefore never leaves a half-written file under the final name.
    The temporary name keeps the suffix so that libraries choosing a format by extension still work.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".part" + path.suffix,
                               dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        # mkstemp creates the file owner-only (0600); give it the permissions a plain open() would.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def config_hash(obj) -> str:
    """Stable short hash of a JSON-serialisable config (dict keys sorted)."""
    blob = json.dumps(obj, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


# ----------------------------------------------------------------------------------------------
# Reading artifacts back: content hashes, integrity checks, named errors
# ----------------------------------------------------------------------------------------------


class ArtifactError(RuntimeError):
    """An artifact that is read back (checkpoint, cache, record) is unreadable or not what was written."""

    def __init__(self, path, message: str):
        super().__init__(f"{path}: {message}")
        self.path = Path(path)


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 of a file's content (hex); about 650 MB/s on one core here."""
    with open(path, "rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def file_stat(path: str | os.PathLike) -> dict:
    """What the cheap identity check compares: size, modification and status-change times (ns).

    ctime is there because an edit that restores the mtime (``cp -p``, ``touch -r``) still sets it."""
    st = os.stat(path)
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "ctime_ns": st.st_ctime_ns}


def file_record(path: str | os.PathLike) -> dict:
    """``file_stat`` plus the content hash: what a record vouching for a file stores."""
    return {**file_stat(path), "sha256": file_sha256(path)}


def matches_record(path: str | os.PathLike, record: dict) -> bool:
    """Whether ``path`` still has the content ``record`` (a :func:`file_record`) vouches for.

    Fast path: the same size and times means the same file, no read. Another size is another file. Same size,
    other times (a copy, a touch): the content is hashed and compared."""
    try:
        stat = file_stat(path)
    except FileNotFoundError:
        return False
    if stat["size"] != record.get("size"):
        return False
    if all(stat[k] == record.get(k) for k in ("mtime_ns", "ctime_ns")):
        return True
    return file_sha256(path) == record.get("sha256")


def zip_problem(path: str | os.PathLike) -> str | None:
    """What is wrong with a zip archive (a torch checkpoint, an ``.npz``), or None when it is intact.

    Reads the whole file once and checks every member's CRC-32 (torch writes them by default), so a truncated,
    cut or bit-flipped file is found without unpickling it."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except FileNotFoundError:
        return "file does not exist"
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as err:
        return f"not a complete zip archive ({err}; truncated or overwritten?)"
    return None if bad is None else f"member {bad!r} fails its CRC check (the file is corrupt)"


def stale_partial_files(path: str | os.PathLike) -> list[Path]:
    """Temporary files :func:`atomic_path` left beside ``path`` when its writer was killed (kill -9, power loss)."""
    path = Path(path)
    pattern = f".{path.stem}.*{path.suffix}.part{path.suffix}"
    return sorted(path.parent.glob(pattern)) if path.parent.is_dir() else []


def array_hash(*arrays) -> str:
    """Stable short hash of numeric arrays (their dtype, shape and bytes): a content key for parsed inputs."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]
