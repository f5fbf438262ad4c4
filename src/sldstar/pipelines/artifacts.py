"""Config-keyed artifacts: a stage is skipped when its outputs exist for the same key, and redone otherwise.

Every output file gets a sidecar ``<file>.meta.json`` holding the stage name, the key (a JSON-able dict of the
config and input fingerprints that made it) and its hash. The sidecar is written last, after the outputs were
renamed into place, so an interrupted stage is detected (missing or stale sidecar) and redone.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable, Iterable
from pathlib import Path

from sldstar.io_utils import atomic_write_text, config_hash

log = logging.getLogger(__name__)


def plain_config(cfg) -> dict:
    """A resolved plain dict of an OmegaConf config (or a copy of a plain mapping; None -> {})."""
    from omegaconf import DictConfig, OmegaConf

    return OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else dict(cfg or {})


def meta_path(path: Path) -> Path:
    return path.with_name(path.name + ".meta.json")


def fingerprint(paths: Iterable[Path]) -> list:
    """Cheap identity of input files: (name, size, mtime_ns) of each existing file, sorted."""
    out = []
    for p in sorted(Path(p) for p in paths):
        if p.exists():
            st = p.stat()
            out.append([p.name, st.st_size, st.st_mtime_ns])
    return out


def is_fresh(outputs: list[Path], key: dict) -> bool:
    h = config_hash(key)
    for out in outputs:
        m = meta_path(out)
        if not out.exists() or not m.exists():
            return False
        try:
            if json.loads(m.read_text()).get("hash") != h:
                return False
        except json.JSONDecodeError:
            return False
    return True


def run_stage(name: str, outputs: list[Path], key: dict, compute: Callable[[], None]) -> bool:
    """Run ``compute`` (which writes ``outputs`` atomically) unless they are fresh for ``key``.

    Returns True if the stage ran, False if it was skipped.
    """
    outputs = [Path(p) for p in outputs]
    if is_fresh(outputs, key):
        log.info("[%s] up to date, skipped (%s)", name, outputs[0].name)
        return False
    start = time.perf_counter()
    log.info("[%s] running -> %s", name, ", ".join(p.name for p in outputs))
    compute()
    missing = [p for p in outputs if not p.exists()]
    if missing:
        raise RuntimeError(f"stage {name!r} finished without writing {missing}")
    blob = json.dumps({"stage": name, "hash": config_hash(key), "key": key}, indent=1, default=str)
    for out in outputs:
        atomic_write_text(meta_path(out), blob)
    log.info("[%s] done in %.1f s", name, time.perf_counter() - start)
    return True
