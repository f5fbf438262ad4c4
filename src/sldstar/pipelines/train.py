"""Training of an ensemble (``python src/train.py``): prepare -> partition -> one detector per part -> evaluate.

``run`` reads top to bottom: prepare the scene (sldstar.pipelines.prepare), split the first a x b landmarks into b
parts (sldstar.landmarks.partition), obtain each member from the member store (sldstar.pipelines.members: reused,
copied from a twin, or trained here by ``fit_member``), then evaluate the ensemble on the test split
(sldstar.pipelines.localize) once every member is finished.
"""

from __future__ import annotations

import logging
from pathlib import Path

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import EMAWeightAveraging, LearningRateMonitor, ModelCheckpoint, Timer
from omegaconf import DictConfig

from sldstar.data.datamodule import LandmarkDataModule
from sldstar.io_utils import atomic_write_text
from sldstar.landmarks.partition import part_coverage, partition_landmarks
from sldstar.localization.settings import EvaluationSettings
from sldstar.models.detectors import SLDStarShared, heatmap_stride
from sldstar.models.lightning_module import LandmarkDetectorModule
from sldstar.models.precision import resolve_precision
from sldstar.pipelines.artifacts import plain_config as _plain
from sldstar.pipelines.localize import ENSEMBLE_POINTER, evaluate_ensemble
from sldstar.pipelines.members import (
    BEST_CKPT,
    LAST_CKPT,
    ensemble_dir,
    member_seed,
    members_finished,
    obtain_member,
    record_done,
    write_manifest,
)
from sldstar.pipelines.prepare import PreparedScene, prepare_from_config
from sldstar.pipelines.tracking import finish_logger, hydra_run_dir, log_job_overrides, make_logger
from sldstar.pipelines.validate import validate_config

log = logging.getLogger(__name__)


def model_kwargs(cfg: DictConfig) -> dict:
    """Keyword arguments of sldstar.models.build_detector from the model and backbone groups."""
    m = {k: v for k, v in _plain(cfg.model).items()}
    b = _plain(cfg.backbone)
    m.update({"backbone": b["name"], "pretrained": b.get("pretrained", "none"),
              "stride_mode": b.get("stride_mode", "surgery")})
    return m


def train_member(cfg: DictConfig, prepared: PreparedScene, visibility: np.ndarray, member: int,
                 landmark_ids: np.ndarray, out_dir: Path, run_dir: Path, wait: bool = True) -> Path | None:
    """Member ``member`` of the ensemble in ``out_dir``: reused, copied or trained (see
    sldstar.pipelines.members.obtain_member); returns its best checkpoint, or None while another job trains the
    same network and ``wait`` is False."""

    def fit(member_dir: Path, record_key: str) -> Path:
        return fit_member(cfg, prepared, visibility, member, landmark_ids, member_dir, run_dir, record_key)

    return obtain_member(cfg, prepared, member, landmark_ids, out_dir, fit, wait=wait)


def fit_member(cfg: DictConfig, prepared: PreparedScene, visibility: np.ndarray, member: int,
                landmark_ids: np.ndarray, member_dir: Path, run_dir: Path, record_key: str) -> Path:
    """Train one member into ``member_dir`` (resuming from its last.ckpt if there is one); returns its best
    checkpoint."""
    best = member_dir / BEST_CKPT
    trainer_args = _plain(cfg.trainer)
    max_time = trainer_args.pop("max_time", None)  # enforced by our own Timer below, not by Trainer(max_time=)
    seed = member_seed(cfg, member)
    L.seed_everything(seed, workers=True)  # the network's initial weights: see member_key
    landmarks = prepared.landmarks
    dm_args = _plain(cfg.data)
    datamodule = LandmarkDataModule(
        scene_root=str(prepared.scene.root), scene_name=prepared.scene.name, landmark_ids=landmark_ids,
        landmarks_xyz=landmarks, visibility=visibility, image_downsample=cfg.scene.image_downsample,
        output_stride=heatmap_stride(**model_kwargs(cfg)), cache_dir=cfg.paths.cache_dir, seed=seed,
        **dm_args)
    datamodule.setup("fit")
    module = LandmarkDetectorModule(
        model=model_kwargs(cfg), landmark_ids=landmark_ids, landmarks_xyz=landmarks[landmark_ids],
        image_size=datamodule.image_size, optim=_plain(cfg.optim),
        detection={"threshold": cfg.solver.detection_threshold, "window": cfg.solver.window,
                   "method": cfg.solver.detection_method},
        scene={"name": prepared.scene.name, "root": str(prepared.scene.root),
               "landmarks": prepared.landmarks_path.name, "visibility": cfg.visibility.source, "member": member})
    if datamodule.channels_last:  # the batches arrive channels-last (build_batch); the weights must match
        module = module.to(memory_format=torch.channels_last)
    # No version counter: the ensemble reads best.ckpt, and a stale file of that name (e.g. left before a folder
    # was moved, when Lightning no longer recognises it as its own) must be replaced, not kept beside best-v1.ckpt.
    checkpoint = ModelCheckpoint(dirpath=member_dir, filename="best", monitor="val/median_angular_error_deg",
                                 mode="min", save_top_k=1, auto_insert_metric_name=False,
                                 enable_version_counter=False)
    # A second checkpoint of the newest epoch to resume from. Not save_last=True: Lightning writes that one only
    # in the epochs that improve the monitored metric, so a resume would repeat every epoch since the best one.
    # Saved at every epoch's end even when validation runs less often (trainer.check_val_every_n_epoch > 1, where
    # Lightning would otherwise save it only after a validation).
    latest = ModelCheckpoint(dirpath=member_dir, filename="last", save_top_k=1, every_n_epochs=1,
                             save_on_train_epoch_end=True, enable_version_counter=False)
    group = member_dir.parent.name  # the ensemble folder
    logger = make_logger(cfg, run_dir, group=group, name=f"{group}-m{member}")
    callbacks = [checkpoint, latest]
    if logger:
        callbacks.append(LearningRateMonitor(logging_interval="epoch"))
    # The guard checks the time at epoch ends only (Lightning's own max_time checks after every step): a member it
    # stops has whole epochs, so a resume continues exactly where it stopped.
    timer = Timer(duration=max_time, interval="epoch") if max_time else None
    if timer is not None:
        callbacks.append(timer)
    if cfg.optim.get("ema_decay") is not None:  # validation, best.ckpt and last.ckpt's state_dict hold the average
        callbacks.append(EMAWeightAveraging(decay=float(cfg.optim.ema_decay)))
    trainer_args["precision"] = resolve_precision(trainer_args.get("precision", "32-true"),
                                                  trainer_args.get("accelerator", "auto"))
    log.info("member %d: precision %s", member, trainer_args["precision"])
    trainer = L.Trainer(default_root_dir=str(member_dir), logger=logger, callbacks=callbacks, **trainer_args)
    last = member_dir / LAST_CKPT
    trainer.fit(module, datamodule=datamodule, ckpt_path=str(last) if (last.exists() and cfg.resume) else None)
    if not best.exists():  # e.g. fast_dev_run: no checkpoint callback runs; keep the weights anyway
        trainer.save_checkpoint(best)
    stopped_by_time = bool(timer is not None and timer.time_remaining() <= 0 and not _reached_the_end(trainer))
    if stopped_by_time:
        log.warning("member %d: trainer.max_time=%s stopped training after %d of %s epochs", member, max_time,
                    trainer.current_epoch, cfg.trainer.get("max_epochs"))
    record_done(member_dir, record_key, best, _score(checkpoint), trainer.current_epoch, max_time, stopped_by_time)
    finish_logger(logger)
    return best


def member_parts(cfg: DictConfig, parts: list[np.ndarray]) -> list[np.ndarray]:
    """The landmark ids of each network to train: one network per part, or with a shared-backbone model
    (``model=sldstar_shared``: one head per part) a single network of all parts in part order, so that its head k
    detects part k."""
    if cfg.model.architecture == SLDStarShared.architecture:
        return [np.concatenate(parts)]
    return parts


def _reached_the_end(trainer) -> bool:
    """Whether training ran to max_epochs (or max_steps), i.e. was not cut short."""
    if trainer.max_steps is not None and trainer.max_steps > 0 and trainer.global_step >= trainer.max_steps:
        return True
    return trainer.max_epochs is not None and trainer.max_epochs > 0 and trainer.current_epoch >= trainer.max_epochs


def _score(checkpoint) -> float | None:
    s = checkpoint.best_model_score
    return None if s is None else float(s)


def warn_if_one_part(criterion: str, num_parts: int, ensemble_name: str) -> None:
    """Warn that a partition criterion other than ``default`` changes nothing on an ensemble of one part (the
    quickstart's 1000 x 1): a sweep over criteria there compares one network with itself."""
    if num_parts == 1 and criterion != "default":
        log.warning("partition=%s on ensemble %s, one part: every criterion gives the same landmarks; compare "
                    "criteria on several parts (ablation=partition runs experiment=cpu_ensemble, 500 x 2)",
                    criterion, ensemble_name)


def run(cfg: DictConfig):
    """Hydra entry: returns the ensemble's recall at 5 cm / 5 deg (for sweepers), or None if not evaluated."""
    validate_config(cfg)  # every group, before any expensive work
    L.seed_everything(cfg.seed, workers=True)
    run_dir = Path(hydra_run_dir())
    prepared = prepare_from_config(cfg)
    a, b = int(cfg.ensemble.landmarks_per_member), int(cfg.ensemble.num_members)
    if a * b > prepared.num_landmarks:
        raise ValueError(f"ensemble {cfg.ensemble.name} needs {a * b} landmarks but the scene's landmark set has "
                         f"{prepared.num_landmarks}; raise scene.num_landmarks")
    landmarks = prepared.landmarks
    visibility = prepared.visibility(cfg.visibility.source)
    warn_if_one_part(cfg.partition.criterion, b, cfg.ensemble.name)
    parts = member_parts(cfg, partition_landmarks(landmarks[: a * b], b, cfg.partition.criterion,
                                                  seed=cfg.partition.seed))
    coverage = part_coverage(visibility, parts, prepared.scene.split_indices("train"))
    log.info("partition %s: training images that see any of a member's landmarks: %s", cfg.partition.criterion,
             ", ".join(f"{100 * c:.0f} %" for c in coverage))
    for split in ("train", "val"):
        seen = visibility[: a * b][:, prepared.scene.split_indices(split)].sum(axis=0)
        if seen.any():  # labels that exist for the training images only (visibility=sfm) have no val columns
            log.info("%s images: %s of the ensemble's %d landmarks visible (median; 10th percentile %.0f, least %d)",
                     split, f"{np.median(seen):.0f}", a * b, np.percentile(seen, 10), seen.min())
    out_dir = ensemble_dir(cfg, prepared)
    write_manifest(out_dir, cfg, prepared, parts, coverage)
    # the run and the ensemble carry the settings this config evaluates with (sldstar.localization.settings),
    # so that localize.py on either gives this run's answer
    settings = EvaluationSettings.from_train_config(cfg)
    settings.write(out_dir)
    settings.write(run_dir)
    atomic_write_text(run_dir / ENSEMBLE_POINTER, f"{out_dir}\n")
    members = range(len(parts)) if cfg.ensemble.member is None else [int(cfg.ensemble.member)]
    for k in members:
        if not 0 <= k < len(parts):
            raise ValueError(f"ensemble.member={k} is out of range for {len(parts)} members")
    # members another job is training right now (shared with its ensemble) come last: by then they are done
    deferred = [k for k in members
                if train_member(cfg, prepared, visibility, k, np.asarray(parts[k]), out_dir, run_dir,
                                wait=False) is None]
    for k in deferred:
        train_member(cfg, prepared, visibility, k, np.asarray(parts[k]), out_dir, run_dir)
    if not cfg.evaluate:
        return None
    if not members_finished(out_dir, len(parts)):
        log.info("ensemble not complete yet (%s); evaluation left to the job that finishes last", out_dir)
        return None
    # The ensemble-level run: grouped with its members, holds the test metrics.
    logger = make_logger(cfg, run_dir, group=out_dir.name, name=f"{out_dir.name}-ensemble", job_type="ensemble")
    log_job_overrides(logger)
    metrics = evaluate_ensemble(out_dir, settings, out_dir=run_dir, logger=logger or None,
                                runtime=cfg.ensemble.runtime, precision=cfg.ensemble.inference_precision)
    if logger:
        logger.finalize("success")
        finish_logger(logger)
    return metrics["recall_5cm_5deg"]
