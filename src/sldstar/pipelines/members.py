"""The member store: where an ensemble and its members live, when a member need not be trained, and who trains it.

An ensemble lives in ``<models_dir>/<scene>/<name>-<hash>/`` where the hash covers every setting that changes the
trained networks (scene, landmarks, labels, model, partition, ensemble size, data, optimiser, epochs, seed) and
nothing else (not the member index, logger or solver). So

- ``ensemble.member=k`` jobs of one sweep (``-m ensemble.member='range(0,8)'``) all write into the same ensemble,
  each its own ``member_<k>/``, and whichever job finds every member finished runs the evaluation;
- a rerun of the same config skips finished members and resumes an interrupted one from its ``last.ckpt``.

``trainer.max_time`` is a guard, not part of the key: a member it stopped is recorded as such in its ``done.json``
(``stopped_by_max_time``, ``epochs``) and is reused while the guard stays the same; a rerun with a larger guard (or
none) resumes it from ``last.ckpt`` and trains the remaining epochs.

A member is a function of its own key (``member_key``: the ensemble key without the ensemble size and partition,
plus the member's landmark ids and seed; every member is seeded with ``seed + k`` before its network is built, so
it does not depend on what the process trained before). Members with equal keys are the same network, and a
finished one is copied instead of trained again: the default partition cuts contiguous blocks of the saliency
order, so member k of 25x6, 25x8 and 25x12 are one network, and so are the capacity sweep's 20x1 and member 0 of
20x3. The ensemble grid of the paper's Table 2 trains 18 networks instead of 35. ``member.json`` in each member
folder holds its key; a copied member's ``done.json`` names its source (``copied_from``). Jobs running at once
(joblib, slurm) that need the same network train it once: the one that trains it holds a file lock on its key,
and the others train their other members first, then wait for it and copy it.

``ensemble.json`` in an ensemble folder lists the members (landmark ids, checkpoint), ``config.yaml`` the
resolved config.

The key fingerprints the content of what training reads (the landmark and label files, every camera, the images,
the train/val split), not only their names. ``done.json`` records the size and SHA-256 of the best checkpoint it
vouches for, and a member is reused only while its checkpoint still matches; an unreadable checkpoint is recovered
(``repair_member``): a bad ``last.ckpt`` is replaced by ``best.ckpt`` (a resume continues from the best epoch), a
bad ``best.ckpt`` is restored from ``last.ckpt`` when that holds the same epoch, and otherwise the member is trained
again, each with a warning naming the file (docs/reliability.md).
"""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Callable
from pathlib import Path

import filelock
import numpy as np
import torch
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.callbacks import Timer
from omegaconf import DictConfig, OmegaConf

from sldstar.io_utils import (
    ArtifactError,
    atomic_path,
    atomic_write_text,
    config_hash,
    file_record,
    file_sha256,
    file_stat,
    matches_record,
    zip_problem,
)
from sldstar.pipelines.artifacts import plain_config as _plain
from sldstar.pipelines.prepare import PreparedScene

log = logging.getLogger(__name__)

BEST_CKPT = "best.ckpt"
LAST_CKPT = "last.ckpt"
DONE_RECORD = "done.json"  # a finished (or guard-stopped) member: best checkpoint, score, epochs, guard
MEMBER_RECORD = "member.json"  # a member folder's key (member_key) and its hash
# the solver keys that validation detects with (LandmarkDetectorModule's ``detection`` hyper-parameters)
VALIDATION_DETECTION_KEYS = ("detection_threshold", "window", "detection_method")

# fit(member_dir, record_key) -> best checkpoint: trains one member into its folder (sldstar.pipelines.train)
FitMember = Callable[[Path, str], Path]


# data keys added after maps were trained, with the value that leaves the training as it was: left out of the key
# at that value, so that the maps trained before they existed stay valid
DATA_KEYS_OFF = {"exposure_stops": 0.0, "noise_std": 0.0, "colour_stops": 0.0}
OPTIM_KEYS_OFF = {"ema_decay": None}  # the same for the optim keys
# the trainer keys that change the kept network (how long it trains, in what precision); not the guard max_time
TRAINER_KEYS = ("max_epochs", "max_steps", "limit_train_batches", "precision")
# trainer keys that also change it (fewer batches, other updates, other validation epochs choosing best.ckpt), left
# out of the key at Lightning's default, with which the maps trained before they entered the key were trained:
# without them a `trainer=debug` member (fast_dev_run, one batch) was reused by the full run of the same config
TRAINER_KEYS_OFF = {"fast_dev_run": False, "accumulate_grad_batches": 1, "gradient_clip_val": None,
                    "gradient_clip_algorithm": None, "limit_val_batches": 1.0, "check_val_every_n_epoch": 1,
                    "val_check_interval": None, "min_epochs": None, "min_steps": None}


def data_key(data: DictConfig) -> dict:
    """The data settings that change the trained weights."""
    # neither the number of workers nor the memory layout changes the weights
    return {k: v for k, v in _without_off(_plain(data), DATA_KEYS_OFF).items()
            if k not in ("num_workers", "channels_last")}


def _without_off(settings: dict, off: dict) -> dict:
    """``settings`` less the keys that hold their ``off`` value (keys added after maps were trained)."""
    return {k: v for k, v in settings.items() if not (k in off and v == off[k])}


def ensemble_key(cfg: DictConfig, prepared: PreparedScene) -> dict:
    """Everything that changes the trained networks (see the module docstring)."""
    # not max_time: a guard that stopped a member is recorded in its done.json (see the module docstring)
    trainer = {k: v for k, v in _plain(cfg.trainer).items()
               if k in TRAINER_KEYS or (k in TRAINER_KEYS_OFF and v != TRAINER_KEYS_OFF[k])}
    labels = prepared.visibility_paths.get(cfg.visibility.source)
    inputs = prepared.inputs
    read = {"landmarks": inputs.file(prepared.landmarks_path), "labels": inputs.file(labels),
            "cameras": inputs.cameras, "images": inputs.images(),
            "split": {s: inputs.split(s) for s in ("train", "val")}}
    inputs.save()
    return {"scene": {"name": cfg.scene.name, "kind": cfg.scene.kind, "downsample": cfg.scene.image_downsample,
                      "landmarks": prepared.landmarks_path.name},
            "visibility": {"source": cfg.visibility.source, "params": _plain(cfg.visibility.params),
                           "file": (labels or Path("")).name},
            "inputs": read,
            "backbone": _plain(cfg.backbone), "model": _plain(cfg.model), "partition": _plain(cfg.partition),
            "ensemble": [cfg.ensemble.landmarks_per_member, cfg.ensemble.num_members],
            "data": data_key(cfg.data),
            "optim": _without_off(_plain(cfg.optim), OPTIM_KEYS_OFF), "trainer": trainer, "seed": cfg.seed,
            # validation picks best.ckpt with these detection settings, so they change the kept network
            "validation_detection": {k: cfg.solver[k] for k in VALIDATION_DETECTION_KEYS}}


def member_key(cfg: DictConfig, prepared: PreparedScene, landmark_ids: np.ndarray, member: int) -> dict:
    """Everything that changes one member's network: not the ensemble's size or partition, only which landmarks
    (in heatmap-channel order) the member detects and its seed."""
    key = ensemble_key(cfg, prepared)
    del key["ensemble"], key["partition"]
    key.update(landmark_ids=[int(i) for i in landmark_ids], seed=member_seed(cfg, member))
    return key


def member_seed(cfg: DictConfig, member: int) -> int:
    """The seed of member k (its initial weights and its patch sampling): seed + k."""
    return int(cfg.seed) + member


def ensemble_dir(cfg: DictConfig, prepared: PreparedScene) -> Path:
    name = f"{cfg.model.architecture}-{cfg.ensemble.name}-{cfg.partition.criterion}-{cfg.visibility.source}"
    return Path(cfg.paths.models_dir) / cfg.scene.name / f"{name}-{config_hash(ensemble_key(cfg, prepared))[:8]}"


def write_manifest(out_dir: Path, cfg: DictConfig, prepared: PreparedScene, parts: list[np.ndarray],
                   coverage: np.ndarray) -> None:
    """ensemble.json: scene, landmark ids and checkpoint per member, and each member's training-image coverage
    (fraction of training images that see at least one of its landmarks, by the training labels)."""
    manifest = {
        "scene": {"root": str(prepared.scene.root), "name": prepared.scene.name,
                  "landmarks": str(prepared.landmarks_path), "image_downsample": cfg.scene.image_downsample},
        "ensemble": cfg.ensemble.name, "partition": cfg.partition.criterion,
        "members": [{"member": k, "landmark_ids": ids.tolist(), "checkpoint": f"member_{k}/{BEST_CKPT}",
                     "train_image_coverage": round(float(c), 4)}
                    for k, (ids, c) in enumerate(zip(parts, coverage, strict=True))],
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "ensemble.json", json.dumps(manifest, indent=1))
    atomic_write_text(out_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))


def members_finished(out_dir: Path, num_members: int) -> bool:
    return all((out_dir / f"member_{k}" / DONE_RECORD).exists() for k in range(num_members))


def obtain_member(cfg: DictConfig, prepared: PreparedScene, member: int, landmark_ids: np.ndarray, out_dir: Path,
                  fit: FitMember, wait: bool = True) -> Path | None:
    """Reuse a finished member, copy a finished twin, or ``fit`` it (train or resume); returns its best checkpoint.

    While another job trains the same network (equal member key, see ``member_lock``) this one waits for it and
    then copies it; with ``wait=False`` it returns None instead, so the caller can train other members first.
    """
    member_dir = out_dir / f"member_{member}"
    key = member_key(cfg, prepared, landmark_ids, member)
    key_hash = config_hash(key)
    record_key = json.dumps({"hash": key_hash, "key": key})  # MEMBER_RECORD, written once the folder exists
    if member_dir.exists():  # (a new member's folder is made by its checkpoints: Lightning warns on a full one)
        atomic_write_text(member_dir / MEMBER_RECORD, record_key)
    reused = reuse_finished(cfg, member, member_dir, key_hash, record_key)
    if reused is not None:
        return reused
    lock = member_lock(out_dir.parent, key_hash)
    try:
        lock.acquire(timeout=0)
    except filelock.Timeout:
        if not wait:
            log.info("member %d: another job is training the same network (lock %s); its other members first",
                     member, lock.lock_file)
            return None
        log.info("member %d: another job is training the same network (lock %s); waiting for it", member,
                 lock.lock_file)
        lock.acquire()
    try:  # the job that held the lock may have finished this network meanwhile
        reused = reuse_finished(cfg, member, member_dir, key_hash, record_key)
        if reused is not None:
            return reused
        if cfg.resume and member_dir.exists():
            repair_member(member_dir, member)
            reused = reuse_finished(cfg, member, member_dir, key_hash, record_key)  # best restored from last?
            if reused is not None:
                return reused
        return fit(member_dir, record_key)
    finally:
        lock.release()


def member_lock(scene_models_dir: Path, key_hash: str) -> filelock.FileLock:
    """The lock a job holds while it trains the network of member key ``key_hash``, in
    ``<models_dir>/<scene>/.locks/``: jobs running at once (joblib, slurm) that need the same member train it once.
    An OS file lock, so a killed job's lock is released with it (on NFS it needs NFSv4 or a lockd)."""
    locks = scene_models_dir / ".locks"
    locks.mkdir(parents=True, exist_ok=True)
    return filelock.FileLock(locks / f"{key_hash}.lock")


def reuse_finished(cfg: DictConfig, member: int, member_dir: Path, key_hash: str, record_key: str) -> Path | None:
    """The best checkpoint of this member if it need not be trained: finished in its own folder (or stopped by a
    time guard that was not raised since), or copied from a finished twin in another ensemble. None otherwise."""
    if not cfg.resume:
        return None
    max_time = _plain(cfg.trainer).get("max_time")
    best, done = member_dir / BEST_CKPT, member_dir / DONE_RECORD
    record = read_record(done) if done.exists() and best.exists() else None
    if record is not None and (problem := checkpoint_problem(best, record)) is not None:
        log.warning("member %d: %s: %s; not reused (recovered before training)", member, best, problem)
        record = None
    if record is not None and not record.get("checkpoint"):  # an older record, verified by the zip check above
        record["checkpoint"] = file_record(best)
        atomic_write_text(done, json.dumps(record))
    if record is not None:
        if not record.get("stopped_by_max_time"):
            log.info("member %d already trained: %s", member, best)
            return best
        if not guard_raised(record.get("max_time"), max_time):
            log.warning("member %d was stopped by trainer.max_time=%s after %s epochs; reused as it is (raise "
                        "trainer.max_time to train the remaining epochs): %s", member, record.get("max_time"),
                        record.get("epochs"), best)
            return best
        log.info("member %d: stopped by trainer.max_time=%s after %s epochs; to be resumed with max_time=%s "
                 "(unless a finished twin can be copied)", member, record.get("max_time"), record.get("epochs"),
                 max_time)
    twin = find_trained_twin(member_dir.parent, key_hash)
    if twin is None:
        return None
    log.info("member %d is the same network as %s (equal member key): copied, not trained", member, twin)
    best = copy_member(twin, member_dir)
    atomic_write_text(member_dir / MEMBER_RECORD, record_key)
    return best


def record_done(member_dir: Path, record_key: str, best: Path, best_score: float | None, epochs: int, max_time,
                stopped_by_max_time: bool) -> None:
    """Mark a member trained: its key (MEMBER_RECORD) and what its training gave (DONE_RECORD), with the size and
    SHA-256 of the best checkpoint it vouches for."""
    problem = zip_problem(best)
    if problem is not None:  # never vouch for a checkpoint that cannot be read back
        raise ArtifactError(best, f"the checkpoint just written is unreadable: {problem}")
    atomic_write_text(member_dir / MEMBER_RECORD, record_key)
    atomic_write_text(member_dir / DONE_RECORD, json.dumps({"best": str(best), "best_score": best_score,
                                                            "epochs": int(epochs), "max_time": max_time,
                                                            "stopped_by_max_time": stopped_by_max_time,
                                                            "checkpoint": file_record(best)}))


def read_record(path: Path) -> dict | None:
    """A JSON record (done.json, member.json), or None with a warning naming it when it is unreadable."""
    try:
        record = json.loads(Path(path).read_text())
    except FileNotFoundError:
        return None
    except (ValueError, OSError) as err:
        log.warning("%s: unreadable record (%s); ignored", path, err)
        return None
    if not isinstance(record, dict):
        log.warning("%s: expected a JSON object, found %s; ignored", path, type(record).__name__)
        return None
    return record


def checkpoint_problem(checkpoint: Path, done: dict | None = None) -> str | None:
    """What is wrong with a member's checkpoint, or None when it is intact.

    With the ``done.json`` that vouches for it: size and SHA-256 against its record (the stat fast path reads
    nothing). A record without a checksum (written before they were recorded) or none: the zip integrity check."""
    if not checkpoint.is_file():
        return "missing"
    recorded = (done or {}).get("checkpoint")
    if recorded:
        if matches_record(checkpoint, recorded):
            return None
        return (f"not the checkpoint done.json vouches for ({checkpoint.stat().st_size} bytes, recorded "
                f"{recorded.get('size')} bytes, or another SHA-256)")
    return zip_problem(checkpoint)


def checkpoint_digest(checkpoint: Path) -> str:
    """SHA-256 of a member's checkpoint: from its done.json while the file is unchanged, else by reading it."""
    recorded = ((read_record(checkpoint.parent / DONE_RECORD) or {}).get("checkpoint") or {})
    if recorded and all(recorded.get(k) == v for k, v in file_stat(checkpoint).items()):
        return recorded["sha256"]
    return file_sha256(checkpoint)


def _best_epoch_state(last: Path) -> tuple[bool, int | None]:
    """(whether ``last`` holds the epoch best.ckpt was saved at, its epoch): from the state the best-checkpoint
    callback stored in it (its score at that epoch equals the best score)."""
    ckpt = torch.load(last, map_location="cpu", weights_only=False)  # our own file, verified by zip_problem
    for state in (ckpt.get("callbacks") or {}).values():
        if isinstance(state, dict) and Path(str(state.get("best_model_path") or "")).name == BEST_CKPT:
            best, current = state.get("best_model_score"), state.get("current_score")
            same = best is not None and current is not None and float(best) == float(current)
            return same, ckpt.get("epoch")
    return False, ckpt.get("epoch")


def repair_member(member_dir: Path, member: int) -> None:
    """Recover a member whose checkpoints cannot be read (truncated, overwritten), before it is trained.

    - bad ``last.ckpt``: replaced by a copy of an intact ``best.ckpt`` (a full checkpoint of the best epoch: the
      resume continues from there), else deleted (training starts again);
    - bad ``best.ckpt``: restored from an intact ``last.ckpt`` that holds the same epoch, else the member's
      checkpoints and done.json are deleted and it is trained again (the best epoch's weights are gone).

    Each step logs a warning naming the file. Call it under the member's lock.
    """
    best, last, done = member_dir / BEST_CKPT, member_dir / LAST_CKPT, member_dir / DONE_RECORD
    record = read_record(done)
    if done.exists() and record is None:
        done.unlink()
    best_problem = checkpoint_problem(best, record) if best.exists() else None
    last_problem = zip_problem(last) if last.exists() else None
    if last_problem is not None:
        if best.exists() and best_problem is None:
            log.warning("member %d: %s: %s; resuming from %s instead (the best epoch)", member, last, last_problem,
                        best.name)
            _copy_checkpoint(best, last)
        else:
            log.warning("member %d: %s: %s; deleted", member, last, last_problem)
            last.unlink()
    if best_problem is None:
        return
    same_epoch, epoch = _best_epoch_state(last) if last.exists() else (False, None)
    if same_epoch:
        log.warning("member %d: %s: %s; restored from %s, which holds the same epoch (%s)", member, best,
                    best_problem, last.name, epoch)
        _copy_checkpoint(last, best)
        if record is not None:
            record["checkpoint"] = file_record(best)
            atomic_write_text(done, json.dumps(record))
        return
    why = "no last.ckpt" if not last.exists() else f"{last.name} holds epoch {epoch}, not the best one"
    log.warning("member %d: %s: %s; the best epoch cannot be recovered (%s): the member is trained again", member,
                best, best_problem, why)
    for path in (best, last, done):
        path.unlink(missing_ok=True)


def _copy_checkpoint(source: Path, target: Path) -> None:
    with atomic_path(target) as tmp:
        shutil.copyfile(source, tmp)


def find_trained_twin(out_dir: Path, key_hash: str) -> Path | None:
    """A member folder of another ensemble of the same scene with this member key that finished training (not one
    a time guard stopped: that one resumes in its own ensemble)."""
    own = out_dir.resolve()
    for record in sorted(out_dir.parent.glob(f"*/member_*/{MEMBER_RECORD}")):
        twin = record.parent
        if twin.parent.resolve() == own or (read_record(record) or {}).get("hash") != key_hash:
            continue
        done = read_record(twin / DONE_RECORD)
        if done is None or done.get("stopped_by_max_time") or not (twin / BEST_CKPT).exists():
            continue
        problem = checkpoint_problem(twin / BEST_CKPT, done)
        if problem is not None:
            log.warning("%s: %s; not copied", twin / BEST_CKPT, problem)
            continue
        return twin
    return None


def copy_member(twin: Path, member_dir: Path) -> Path:
    """Copy a finished member (its best checkpoint and training record) into ``member_dir``; returns the copy's
    best checkpoint. A copy, not a link: a retrain of either folder (``resume=false``) must not rewrite the other."""
    best = member_dir / BEST_CKPT
    record = read_record(twin / DONE_RECORD)
    if record is None:
        raise ArtifactError(twin / DONE_RECORD, "unreadable record of the twin to copy")
    _copy_checkpoint(twin / BEST_CKPT, best)
    copied = file_record(best)
    if record.get("checkpoint") and copied["sha256"] != record["checkpoint"]["sha256"]:
        best.unlink()
        raise ArtifactError(best, f"the copy of {twin / BEST_CKPT} differs from it (SHA-256); not used")
    record.update(best=str(best), copied_from=str(twin), checkpoint=copied)
    atomic_write_text(member_dir / DONE_RECORD, json.dumps(record))
    return best


def guard_raised(old, new) -> bool:
    """Whether the time guard ``new`` allows more training than ``old`` (trainer.max_time values: None, a
    "DD:HH:MM:SS" string or a dict of timedelta fields, as Lightning takes them)."""
    if new is None:
        return True
    if old is None:
        return False
    return _guard_seconds(new) > _guard_seconds(old)


def _guard_seconds(guard) -> float:
    """Seconds of a trainer.max_time value, parsed by Lightning's own Timer (the one that enforces it)."""
    if not isinstance(guard, str | dict):  # Lightning's Timer fails on anything else without naming the key
        raise ValueError(f"trainer.max_time={guard!r}: expected \"DD:HH:MM:SS\" or a dict of timedelta fields")
    try:
        return Timer(duration=guard).time_remaining()
    except MisconfigurationException as e:
        raise ValueError(f"trainer.max_time={guard!r}: {e}") from e
