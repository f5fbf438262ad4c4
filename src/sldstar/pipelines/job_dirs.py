"""The name of a sweep job's folder (``hydra.sweep.subdir`` in conf/hydra/default.yaml).

Hydra names a job folder after its overrides; a sweep with many fixed overrides gives a name longer than the 255
bytes a file system allows per folder name, and the job dies in ``mkdir``. The entry scripts register
:func:`job_dir_name` as the resolver ``job_dir_name`` before Hydra composes their config.
"""

from __future__ import annotations

from omegaconf import OmegaConf

from sldstar.io_utils import config_hash

#: Longest job folder name in bytes (file systems allow 255; the rest is room for the tools that add suffixes).
MAX_JOB_DIR_NAME = 200


def job_dir_name(num: int, override_dirname: str) -> str:
    """``<num>_<overrides>``; when longer than MAX_JOB_DIR_NAME bytes, the overrides are cut and end in the first
    10 hex digits of their hash (``config_hash``), so that two jobs never share a folder (the full overrides are in
    the job's ``.hydra/overrides.yaml``, which src/report.py reads)."""
    name = f"{num}_{override_dirname}"
    if len(name.encode()) <= MAX_JOB_DIR_NAME:
        return name
    digest = config_hash(override_dirname)[:10]
    head = name.encode()[: MAX_JOB_DIR_NAME - len(digest) - 1].decode(errors="ignore")
    return f"{head}-{digest}"


def register_resolvers() -> None:
    """Make ``${job_dir_name:...}`` known to OmegaConf (idempotent)."""
    OmegaConf.register_new_resolver("job_dir_name", job_dir_name, replace=True)
