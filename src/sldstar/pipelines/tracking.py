"""Experiment tracking shared by the entry points: the run folder Hydra made and the configured Lightning logger.

``logger=`` picks one of Lightning's own loggers (conf/logger/): ``csv`` (a metrics.csv per run), ``tensorboard``
(event files), ``mlflow`` (an SQLite tracking database and an artifact folder) and ``wandb`` (offline unless logged
in). tensorboard and mlflow need no account and no network: their dashboards run on your machine
(docs/dashboards.md).

How runs are grouped, so that a dashboard compares what belongs together:

- every member's training is a run (``<ensemble>-m<k>``), and so is every evaluation (``<ensemble>-ensemble`` at the
  end of train.py, ``<ensemble>-localize`` for localize.py);
- the runs of one Hydra sweep (``-m``) form one *experiment* (mlflow) or folder (tensorboard), named after the sweep
  (``<task>-<sweep folder>``), and each run name starts with its job's folder (``3_partition=fps/...``), so the
  jobs of an ablation sit side by side;
- outside a sweep the experiment is the ensemble folder's name: its members, its evaluation and every later
  ``localize.py`` of it;
- ``logger.experiment=<name>`` puts any runs into one experiment of your choice.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from lightning.pytorch.loggers import CSVLogger, MLFlowLogger, TensorBoardLogger, WandbLogger
from omegaconf import DictConfig

from sldstar.pipelines.artifacts import plain_config as _plain
from sldstar.pipelines.validate import LOGGER_KINDS


def make_logger(cfg: DictConfig, run_dir: Path, group: str, name: str, job_type: str = "member"):
    """The Lightning logger of ``cfg.logger`` (False for ``none``). ``group`` gathers the runs of one ensemble
    (its members and its evaluation), ``name`` is this run's; ``job_type`` is member, ensemble or localize."""
    kind = cfg.logger.kind
    if kind == "csv":
        return CSVLogger(save_dir=cfg.logger.save_dir or str(run_dir), name=name)
    if kind == "tensorboard":
        experiment, run = dashboard_names(cfg, group, name)
        # the run's folder <save_dir>/<experiment>/<run>: tensorboard --logdir <save_dir> lists it as experiment/run
        return TensorBoardLogger(save_dir=cfg.logger.save_dir, name=experiment, version=run, default_hp_metric=False)
    if kind == "mlflow":
        experiment, run = dashboard_names(cfg, group, name)
        tracking_uri, artifacts = mlflow_locations(cfg.logger)
        tags = {"ensemble": group, "job_type": job_type, "task": str(cfg.get("task", "")), **_job_tags()}
        return MLFlowLogger(experiment_name=experiment, run_name=run, tracking_uri=tracking_uri, tags=tags,
                            artifact_location=artifacts)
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
    raise ValueError(f"unknown logger.kind {kind!r}; expected one of {', '.join(LOGGER_KINDS)}")


def log_job_overrides(logger) -> None:
    """Log the Hydra job's command-line overrides as hyper-parameters (``job/<key>``) of an evaluation run, so that a
    dashboard's comparison of a sweep's evaluations has the swept values as columns. Nothing outside a Hydra job."""
    overrides = _job_overrides()
    if logger and overrides:
        logger.log_hyperparams({f"job/{k}": v for k, v in overrides.items()})


def dashboard_names(cfg: DictConfig, group: str, name: str) -> tuple[str, str]:
    """(experiment, run) of a run for tensorboard and mlflow; see the module docstring."""
    experiment = cfg.logger.get("experiment")
    sweep = _sweep()
    if sweep is not None:
        sweep_dir, job_dir = sweep
        return experiment or f"{cfg.get('task', 'run')}-{sweep_dir.name}", f"{job_dir.name}/{name}"
    return experiment or group, name


def mlflow_locations(logger_cfg) -> tuple[str, str]:
    """(tracking URI, artifact location) of ``logger=mlflow``: ``logger.tracking_uri`` if set (e.g. a server), else
    the SQLite database ``<save_dir>/mlflow.db`` (mlflow 3 refuses a plain folder as its store) and the artifact
    folder ``<save_dir>/artifacts``."""
    save_dir = Path(logger_cfg.save_dir).absolute()
    save_dir.mkdir(parents=True, exist_ok=True)
    uri = logger_cfg.get("tracking_uri") or f"sqlite:///{save_dir / 'mlflow.db'}"
    return uri, (save_dir / "artifacts").as_uri()


def finish_logger(logger) -> None:
    """Close a run: wandb keeps one run per process open until told, so the next member would log into it."""
    if isinstance(logger, WandbLogger):
        import wandb  # installed with the wandb logger; imported only where a wandb run exists

        wandb.finish()


def _netrc_has_wandb() -> bool:
    netrc = Path.home() / ".netrc"
    return netrc.exists() and "api.wandb.ai" in netrc.read_text(errors="ignore")


def _hydra():
    """The current Hydra job's config, or None without Hydra (a test, the Python API)."""
    return HydraConfig.get() if HydraConfig.initialized() else None


def _sweep() -> tuple[Path, Path] | None:
    """(sweep folder, this job's folder) in a Hydra multirun, else None."""
    hc = _hydra()
    if hc is None or hc.mode != RunMode.MULTIRUN:
        return None
    return Path(hc.sweep.dir), Path(hc.runtime.output_dir)


def _job_overrides() -> dict[str, str]:
    """The Hydra job's command-line overrides {key: value}, keys made valid mlflow names (``group@pkg`` ->
    ``group_pkg``: mlflow keys take letters, digits, ``_ - . /`` and spaces only)."""
    hc = _hydra()
    if hc is None:
        return {}
    pairs = (o.split("=", 1) for o in hc.overrides.task if "=" in o)
    return {re.sub(r"[^\w\-. /]", "_", k.lstrip("+~")): v for k, v in pairs}


def _job_tags() -> dict[str, str]:
    """mlflow tags of a Hydra job: its folder (``job``) and its overrides (``override.<key>``)."""
    sweep = _sweep()
    tags = {f"override.{k}": v for k, v in _job_overrides().items()}
    if sweep is not None:
        tags["job"] = sweep[1].name
    return tags


def hydra_run_dir() -> str:
    """The output folder of the current Hydra job, or the working directory when called without Hydra."""
    hc = _hydra()
    return hc.runtime.output_dir if hc is not None else os.getcwd()
