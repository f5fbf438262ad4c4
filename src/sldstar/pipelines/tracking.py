"""Experiment tracking shared by the entry points: the run folder Hydra made and the configured Lightning logger."""

from __future__ import annotations

import os
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from lightning.pytorch.loggers import CSVLogger, WandbLogger
from omegaconf import DictConfig

from sldstar.pipelines.artifacts import plain_config as _plain


def make_logger(cfg: DictConfig, run_dir: Path, group: str, name: str, job_type: str = "member"):
    """The Lightning logger of ``cfg.logger`` (False for ``none``). ``group`` gathers the runs of one ensemble
    (its members and its evaluation), ``name`` is this run's."""
    kind = cfg.logger.kind
    if kind == "csv":
        return CSVLogger(save_dir=cfg.logger.save_dir or str(run_dir), name=name)
    if kind == "wandb":
        mode = cfg.logger.mode
        if mode == "auto":
            mode = "online" if (os.environ.get("WANDB_API_KEY") or _netrc_has_wandb()) else "offline"
        if os.environ.get("WANDB_MODE"):
            mode = os.environ["WANDB_MODE"]
        Path(cfg.logger.save_dir).mkdir(parents=True, exist_ok=True)
        return WandbLogger(project=cfg.logger.project, save_dir=cfg.logger.save_dir, group=group, name=name,
                           job_type=job_type, offline=(mode != "online"), config=_plain(cfg))
    if kind in (None, "none"):
        return False
    raise ValueError(f"unknown logger.kind {kind!r}; expected wandb, csv or none")


def finish_logger(logger) -> None:
    """Close a run: wandb keeps one run per process open until told, so the next member would log into it."""
    if isinstance(logger, WandbLogger):
        import wandb  # installed with the wandb logger; imported only where a wandb run exists

        wandb.finish()


def _netrc_has_wandb() -> bool:
    netrc = Path.home() / ".netrc"
    return netrc.exists() and "api.wandb.ai" in netrc.read_text(errors="ignore")


def hydra_run_dir() -> str:
    """The output folder of the current Hydra job, or the working directory when called without Hydra."""
    try:
        return HydraConfig.get().runtime.output_dir
    except ValueError:  # HydraConfig was not set: no Hydra job
        return os.getcwd()
