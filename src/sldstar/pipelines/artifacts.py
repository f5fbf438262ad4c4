"""Config-keyed artifacts: a stage is skipped when its outputs exist for the same key, and redone otherwise.

Every output file gets a sidecar ``<file>.meta.json`` holding the stage name, the key (a JSON-able dict of the
config and input fingerprints that made it), its hash and a record of each output (size, times, SHA-256). The
sidecar is written last, after the outputs were renamed into place, so an interrupted stage is detected (missing
or stale sidecar) and redone; an output changed after it was written (edited, truncated) no longer matches its
record, and its stage is redone with a warning naming the file.

Input fingerprints are content hashes (:class:`FileDigests`): a file is hashed once and its hash reused while
its size and times stay those it was hashed with, so a run that changed nothing reads no input twice.

A stage holds a file lock while it computes (``<lock_dir>/.locks/<output>.lock``): a second process waits and
then finds the outputs fresh. See docs/reliability.md.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

import filelock
from omegaconf import DictConfig, OmegaConf

from sldstar.io_utils import (
    atomic_write_text,
    config_hash,
    file_record,
    file_sha256,
    file_stat,
    matches_record,
    stale_partial_files,
)

log = logging.getLogger(__name__)

DIGESTS_FILE = ".digests.json"  # a scene's FileDigests store, in the scene folder
LOCKS_DIR = ".locks"


def plain_config(cfg) -> dict:
    """A resolved plain dict of an OmegaConf config (or a copy of a plain mapping; None -> {})."""
    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg or {})


def meta_path(path: Path) -> Path:
    return path.with_name(path.name + ".meta.json")


# ----------------------------------------------------------------------------------------------
# Input fingerprints
# ----------------------------------------------------------------------------------------------


class FileDigests:
    """SHA-256 of input files, each read once: a file whose size, mtime and ctime equal those it was hashed with is
    not read again. The records persist in ``store`` (JSON, paths relative to its folder, so a moved data folder
    keeps them); an unreadable store is discarded with a warning and rebuilt. ``store=None``: in memory only."""

    def __init__(self, store: str | os.PathLike | None = None):
        self.store = Path(store) if store is not None else None
        self._records: dict[str, dict] = {}
        self._dirty = False
        if self.store is not None and self.store.is_file():
            try:
                records = json.loads(self.store.read_text())
                if not isinstance(records, dict):
                    raise ValueError(f"expected a JSON object, found {type(records).__name__}")
                self._records = records
            except (ValueError, OSError) as err:
                log.warning("%s: unreadable digest records (%s); discarded, inputs are hashed again", self.store,
                            err)

    def _name(self, path: Path) -> str:
        return os.path.relpath(os.path.abspath(path), self.store.parent) if self.store else os.path.abspath(path)

    def digest(self, path: str | os.PathLike) -> str:
        """SHA-256 (hex) of ``path``'s content; FileNotFoundError if it does not exist."""
        path = Path(path)
        name = self._name(path)
        stat = file_stat(path)
        known = self._records.get(name)
        if known and all(known.get(k) == v for k, v in stat.items()):
            return known["sha256"]
        digest = file_sha256(path)
        if file_stat(path) == stat:  # not modified while it was read: the hash belongs to these times
            self._records[name] = {**stat, "sha256": digest}
            self._dirty = True
        return digest

    def remember(self, path: str | os.PathLike, record: dict) -> None:
        """Take the :func:`~sldstar.io_utils.file_record` of a file just written, so that it is not hashed again."""
        self._records[self._name(Path(path))] = dict(record)
        self._dirty = True

    def fingerprint(self, paths: Iterable[str | os.PathLike]) -> list:
        """[name, sha256] of each existing file, sorted by name (a missing file is left out)."""
        return [[p.name, self.digest(p)] for p in sorted(Path(p) for p in paths) if p.is_file()]

    def save(self) -> None:
        """Write the records (atomically) if new files were hashed; a failure to write only costs re-hashing."""
        if not (self._dirty and self.store is not None):
            return
        try:
            atomic_write_text(self.store, json.dumps(self._records, indent=0, sort_keys=True))
            self._dirty = False
        except OSError as err:
            log.warning("%s: could not save digest records (%s); inputs will be hashed again", self.store, err)


def fingerprint(paths: Iterable[Path], digests: FileDigests | None = None) -> list:
    """Content identity of input files: [name, sha256] of each existing file, sorted by name."""
    return (digests or FileDigests()).fingerprint(paths)


# ----------------------------------------------------------------------------------------------
# Locks
# ----------------------------------------------------------------------------------------------


@contextlib.contextmanager
def hold_lock(lock_file: str | os.PathLike, what: str) -> Iterator[None]:
    """Hold an OS file lock (released with a killed process); says so when it has to wait for another process."""
    lock_file = Path(lock_file)
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    lock = filelock.FileLock(lock_file)
    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        log.info("%s: another process holds %s; waiting for it", what, lock_file)
        start = time.perf_counter()
        lock.acquire()
        log.info("%s: lock acquired after %.0f s", what, time.perf_counter() - start)
    try:
        yield
    finally:
        lock.release()


def scene_lock_file(root: str | os.PathLike, name: str) -> Path:
    """The lock of a scene's folder ``<root>/<name>`` (beside it: generation replaces the folder as a whole)."""
    return Path(root) / LOCKS_DIR / f"{name}.lock"


def remove_stale_generation(root: str | os.PathLike, name: str) -> list[Path]:
    """Delete the temporary folders ``<root>/.<name>.generating-*`` an interrupted generation left behind.

    Only safe under the scene lock (:func:`scene_lock_file`), which every generation through ``prepare`` holds."""
    stale = sorted(p for p in Path(root).glob(f".{name}.generating-*") if p.is_dir())
    for folder in stale:
        log.warning("removing %s, left by an interrupted scene generation", folder)
        shutil.rmtree(folder, ignore_errors=True)
    return stale


# ----------------------------------------------------------------------------------------------
# Stages
# ----------------------------------------------------------------------------------------------


def _read_meta(out: Path) -> dict | None:
    m = meta_path(out)
    if not m.exists():
        return None
    try:
        meta = json.loads(m.read_text())
        return meta if isinstance(meta, dict) else None
    except (ValueError, OSError) as err:
        log.warning("%s: unreadable stage record (%s); its stage is redone", m, err)
        return None


def is_fresh(outputs: list[Path], key: dict) -> bool:
    """Whether every output exists, was made for ``key`` and still has the content its record vouches for.

    An output whose content no longer matches (edited, truncated, overwritten) is reported with a warning."""
    h = config_hash(key)
    refreshed = []
    for out in map(Path, outputs):
        meta = _read_meta(out) if out.exists() else None
        if meta is None or meta.get("hash") != h:
            return False
        record = (meta.get("outputs") or {}).get(out.name)
        if record is None:
            return False  # written before outputs were recorded: cannot be verified
        if not matches_record(out, record):
            log.warning("%s was changed after its stage %r wrote it (size or SHA-256 differ from %s); it is made "
                        "again", out, meta.get("stage"), meta_path(out).name)
            return False
        if file_stat(out) != {k: record.get(k) for k in ("size", "mtime_ns", "ctime_ns")}:
            refreshed.append((out, meta))  # same content, new times (a copy, a touch): re-arm the fast path
    for out, meta in refreshed:
        meta["outputs"][out.name] = file_record(out)
        atomic_write_text(meta_path(out), json.dumps(meta, indent=1, default=str))
    return True


def run_stage(name: str, outputs: list[Path], key: dict, compute: Callable[[], None],
              lock_dir: str | os.PathLike | None = None, digests: FileDigests | None = None) -> bool:
    """Run ``compute`` (which writes ``outputs`` atomically) unless they are fresh for ``key``.

    While it computes, the stage holds ``<lock_dir>/.locks/<first output>.lock`` (default ``lock_dir``: the first
    output's folder): a second process waits, then reuses what the first one wrote. Partial files a killed writer
    left beside the outputs are deleted first. ``digests`` learns the new outputs' hashes (later stages key on
    them). Returns True if the stage ran, False if it was skipped.
    """
    outputs = [Path(p) for p in outputs]
    if is_fresh(outputs, key):
        log.info("[%s] up to date, skipped (%s)", name, outputs[0].name)
        return False
    lock_file = Path(lock_dir or outputs[0].parent) / LOCKS_DIR / f"{outputs[0].name}.lock"
    with hold_lock(lock_file, f"[{name}]"):
        if is_fresh(outputs, key):
            log.info("[%s] made by another process meanwhile, reused (%s)", name, outputs[0].name)
            return False
        for out in outputs:
            for part in stale_partial_files(out):
                log.warning("removing %s, left by an interrupted write", part)
                part.unlink(missing_ok=True)
        start = time.perf_counter()
        log.info("[%s] running -> %s", name, ", ".join(p.name for p in outputs))
        compute()
        missing = [p for p in outputs if not p.exists()]
        if missing:
            raise RuntimeError(f"stage {name!r} finished without writing {missing}")
        records = {out.name: file_record(out) for out in outputs}
        if digests is not None:
            for out in outputs:
                digests.remember(out, records[out.name])
        blob = json.dumps({"stage": name, "hash": config_hash(key), "key": key, "outputs": records}, indent=1,
                          default=str)
        for out in outputs:
            atomic_write_text(meta_path(out), blob)
    log.info("[%s] done in %.1f s", name, time.perf_counter() - start)
    return True
