"""The settings an ensemble is evaluated with, and where a run keeps them (``evaluation.json``).

One run, one answer: the settings that produced a ``metrics.json`` travel with it, so evaluating the same folder
again gives the same figures.

- ``train.py`` writes the evaluation settings of its config (``solver`` group, ``ensemble.inference``,
  ``eval_split``) into the ensemble folder and into its run folder before training;
- every evaluation (``evaluate_ensemble``: the end of ``train.py``, and ``localize.py``) writes the settings it
  used beside its ``metrics.json`` (and ``ensemble_dir.txt``, so that its output folder is a run folder too);
- ``localize.py run_dir=<folder>``, ``Localizer.from_run(<folder>)`` and ``evaluate_ensemble(<folder>)`` start
  from the folder's recorded settings and apply only what the caller sets explicitly (:func:`resolve_settings`).

A folder written before ``evaluation.json`` existed is read through its training config instead (``config.yaml``
of an ensemble folder, ``.hydra/config.yaml`` of a training run folder), which holds the same keys.

``evaluation.json`` has the layout of the Hydra config (the ``solver`` group flat, as in ``conf/solver/*.yaml``)::

    {"split": "test", "inference": "sequential", "max_images": null, "landmarks": "sfm",
     "solver": {"detection_threshold": 0.3, "detection_method": "window", "window": 17, "method": "prosac", ...}}

The image downsampling is not a choice of the evaluation: it is the ensemble's input size, recorded in its
``ensemble.json`` (``scene.image_downsample``) and always used.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from omegaconf import OmegaConf

from sldstar.io_utils import atomic_write_text
from sldstar.localization.detections import DetectionConfig
from sldstar.localization.ensemble import INFERENCE_MODES
from sldstar.localization.solver import SolverConfig

SETTINGS_FILE = "evaluation.json"
#: The solver group's keys that configure the detection (DetectionConfig), not the pose solver (SolverConfig).
DETECTION_KEYS = {"detection_threshold": "threshold", "window": "window", "detection_method": "method",
                  "refine_scales": "refine_scales", "candidate_scales": "candidate_scales"}
TOP_KEYS = ("split", "inference", "max_images", "landmarks", "solver")
#: Where the localizer takes each landmark's 3D point: the SfM point its network was trained on, or the point
#: re-triangulated from the ensemble's own detections in the train images (sldstar.landmarks.retriangulation).
LANDMARK_POSITIONS = ("sfm", "retriangulated")
# Where a folder written before evaluation.json keeps its training config (same keys, other layout).
_TRAIN_CONFIGS = ("config.yaml", ".hydra/config.yaml")


class EvaluationSettingsError(ValueError):
    """Evaluation settings are missing, unknown or out of range."""


def solver_group_keys() -> tuple[str, ...]:
    """Every key of the ``solver`` config group: the detection keys, then the SolverConfig fields."""
    return (*DETECTION_KEYS, *(f.name for f in dataclasses.fields(SolverConfig)))


@dataclass
class EvaluationSettings:
    """Everything an evaluation of an ensemble depends on besides the ensemble and the scene.

    ``split``: the scene split evaluated; ``inference``: sequential | batched; ``max_images``: evaluate only the
    first n images of the split (None: all); ``landmarks``: one of LANDMARK_POSITIONS (config
    ``ensemble.landmarks``; a record without it was evaluated on the SfM points); ``detection`` and ``solver``: the
    ``solver`` group. The defaults are those of ``solver=prosac`` (the paper's values) on the SfM points of the full
    test split.
    """

    solver: SolverConfig = field(default_factory=SolverConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    split: str = "test"
    inference: str = "sequential"
    max_images: int | None = None
    landmarks: str = "sfm"

    def validate(self) -> EvaluationSettings:
        self.solver.validate()
        self.detection.validate()
        if self.inference not in INFERENCE_MODES:
            raise EvaluationSettingsError(f"inference must be one of {INFERENCE_MODES}, got {self.inference!r}")
        if self.landmarks not in LANDMARK_POSITIONS:
            raise EvaluationSettingsError(f"landmarks must be one of {LANDMARK_POSITIONS}, got {self.landmarks!r}")
        if self.max_images is not None and (int(self.max_images) != self.max_images or self.max_images < 1):
            raise EvaluationSettingsError(f"max_images must be a positive integer or null, got {self.max_images}")
        return self

    def solver_group(self) -> dict:
        """The settings of the ``solver`` config group, flat (detection keys first)."""
        detection = {key: getattr(self.detection, name) for key, name in DETECTION_KEYS.items()}
        for key in ("refine_scales", "candidate_scales"):
            detection[key] = [float(f) for f in detection[key]]  # YAML / JSON lists
        return {**detection, **dataclasses.asdict(self.solver)}

    def to_dict(self) -> dict:
        """The layout of evaluation.json and of the Hydra config."""
        return {"split": self.split, "inference": self.inference, "max_images": self.max_images,
                "landmarks": self.landmarks, "solver": self.solver_group()}

    @classmethod
    def from_dict(cls, d: Mapping, source: str = "settings") -> EvaluationSettings:
        """Settings from the layout of :meth:`to_dict`; keys left out take the defaults (a folder written by an
        older version records fewer solver keys). Unknown keys raise EvaluationSettingsError naming ``source``."""
        unknown = sorted(set(d) - set(TOP_KEYS))
        solver = dict(d.get("solver") or {})
        unknown += sorted(f"solver.{k}" for k in set(solver) - set(solver_group_keys()))
        if unknown:
            raise EvaluationSettingsError(f"{source}: unknown evaluation setting(s) {unknown}; expected "
                                          f"{list(TOP_KEYS)} and solver.{{{', '.join(solver_group_keys())}}}")
        detection = DetectionConfig(**{name: solver.pop(key) for key, name in DETECTION_KEYS.items()
                                       if key in solver})

        top = {k: d[k] for k in TOP_KEYS if k != "solver" and k in d}
        try:
            return cls(solver=SolverConfig(**solver), detection=detection, **top).validate()
        except ValueError as err:
            raise EvaluationSettingsError(f"{source}: {err}") from err

    @classmethod
    def from_train_config(cls, cfg) -> EvaluationSettings:
        """The evaluation a training config asks for: its ``solver`` group, ``ensemble.inference``,
        ``ensemble.landmarks``, ``eval_split``."""
        return cls.from_dict(_train_config_settings(cfg), "the training config")

    def write(self, folder: str | Path) -> Path:
        """Write ``<folder>/evaluation.json``; returns its path."""
        path = Path(folder) / SETTINGS_FILE
        atomic_write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")
        return path


def _train_config_settings(cfg) -> dict:
    """The evaluation settings of a (plain or OmegaConf) train config, in the layout of evaluation.json."""
    cfg = OmegaConf.create(cfg) if not OmegaConf.is_config(cfg) else cfg
    return {"split": cfg.eval_split, "inference": cfg.ensemble.inference,
            "landmarks": cfg.ensemble.get("landmarks", "sfm"),  # a config from before the key: the SfM points
            "solver": OmegaConf.to_container(cfg.solver, resolve=True)}


def recorded_settings(folder: str | Path) -> tuple[dict, Path] | None:
    """The evaluation settings a run, localize output or ensemble folder records (layout of evaluation.json),
    and the file they were read from; None if it records none."""
    folder = Path(folder)
    path = folder / SETTINGS_FILE
    if path.is_file():
        try:
            return json.loads(path.read_text()), path
        except json.JSONDecodeError as err:
            raise EvaluationSettingsError(f"{path}: not valid JSON ({err})") from err
    for name in _TRAIN_CONFIGS:
        path = folder / name
        if path.is_file():
            cfg = OmegaConf.load(path)
            if "eval_split" in cfg and "solver" in cfg:  # a training config (not, e.g., a localize job's)
                return _train_config_settings(cfg), path
    return None


def overrides_from_dotlist(dotlist: list[str]) -> dict:
    """``["solver.window=5"]`` -> ``{"solver": {"window": 5}}``: command-line settings in the layout of
    evaluation.json, for :func:`resolve_settings` (values parsed as YAML)."""
    changes: dict = {}
    for override in dotlist:
        key, _, value = override.partition("=")
        *parents, leaf = key.split(".")
        target = changes
        for parent in parents:
            target = target.setdefault(parent, {})
        target[leaf] = yaml.safe_load(value)
    return changes


def resolve_settings(folder: str | Path, overrides: Mapping | None = None) -> EvaluationSettings:
    """The settings to evaluate ``folder`` with: its recorded settings, with ``overrides`` on top.

    ``overrides`` has the layout of evaluation.json and holds only what the caller set (``{"solver": {"window":
    5}}`` changes the window and nothing else). A record without ``solver.refine_threshold_factors`` (written
    before the key) is read as ``[]``, what those runs did, so that its figures come out again. A folder that
    records no settings needs them all in ``overrides``; otherwise EvaluationSettingsError says which are missing.
    """
    overrides = dict(overrides or {})
    found = recorded_settings(folder)
    if found is None:
        missing = [k for k in ("split", "inference") if k not in overrides]
        missing += [f"solver.{k}" for k in solver_group_keys() if k not in (overrides.get("solver") or {})]
        if missing:
            raise EvaluationSettingsError(
                f"{folder}: records no evaluation settings (no {SETTINGS_FILE}, {' or '.join(_TRAIN_CONFIGS)}), "
                f"and these are not set: {missing[:6]}{' ...' if len(missing) > 6 else ''}; pass them, e.g. "
                "solver=prosac split=test inference=sequential")
        return EvaluationSettings.from_dict(overrides, "the requested settings")
    recorded, source = found
    if "refine_threshold_factors" not in (recorded.get("solver") or {}):
        # recorded before the key existed: those runs refined at the RANSAC threshold alone
        recorded = {**recorded, "solver": {**(recorded.get("solver") or {}), "refine_threshold_factors": []}}
    merged = {**recorded, **{k: v for k, v in overrides.items() if k != "solver"},
              "solver": {**(recorded.get("solver") or {}), **(overrides.get("solver") or {})}}
    return EvaluationSettings.from_dict(merged, f"{source} with the requested changes")
