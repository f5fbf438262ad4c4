"""Configuration checks before any expensive work: types, ranges and combinations of every config group.

``validate_config(cfg)`` is the first thing ``train``, ``prepare`` and ``localize`` do. It reads the resolved
config only (no scene, no network), so a wrong value fails within seconds of the start, and it lists every bad
key at once, each with the value found and what was expected::

    sldstar.pipelines.validate.ConfigError: 2 configuration problems:
      solver.weight_exponent='abc': expected a number >= 0
      data.patch_size=60: expected a multiple of the heatmap stride 8 (model.architecture=sldstar)

Groups backed by a dataclass (``solver``: SolverConfig, ``scene.selection``: SelectionConfig,
``scene.alignment``: DepthAlignmentConfig, ``scene.generator``: SyntheticSceneConfig, mesh ``visibility.params``:
MeshVisibilityConfig) are checked against its field types and then by its own validation, so the ranges live in
one place; the other groups by the tables below, whose allowed values come from the modules that use them.
"""

from __future__ import annotations

import dataclasses
import difflib
import inspect
import types
import typing
from collections.abc import Callable
from pathlib import Path

from omegaconf import MISSING, DictConfig, OmegaConf

from sldstar.landmarks.partition import PARTITION_CRITERIA
from sldstar.landmarks.selection import SelectionConfig
from sldstar.scene.indoor6 import SPLITS
from sldstar.scene.synthetic.config import SyntheticSceneConfig
from sldstar.visibility.depth_alignment import DepthAlignmentConfig
from sldstar.visibility.mesh_visibility import MeshVisibilityConfig

# The groups of training and localization (model, backbone, optim, trainer, solver, ensemble) import their allowed
# values from the torch / Lightning / timm modules inside their checks: a prepare config has none of these groups,
# and a no-op `python src/prepare.py` must not pay those imports (about 5 s here).

SCENE_KINDS = ("synthetic", "indoor6", "imported")
LABEL_SOURCES = ("mesh", "sfm", "sfm_depth", "file")  # visibility.source (file: visibility=release)
LOGGER_KINDS = ("csv", "tensorboard", "mlflow", "wandb", "none")  # sldstar.pipelines.tracking.make_logger
WANDB_MODES = ("auto", "online", "offline", "disabled")
LOSS_REDUCTIONS = ("sum", "mean")
# set by the training code itself (train.fit_member), not by the trainer group
TRAINER_KEYS_SET_BY_SLDSTAR = ("default_root_dir", "logger", "callbacks")

# A check returns None when the value is fine, else a description of what was expected.
Check = Callable[[object], "str | None"]


class ConfigError(ValueError):
    """Configuration values of the wrong type, out of range or inconsistent; the message names every key."""

    def __init__(self, problems: list[str]):
        self.problems = list(problems)
        count = f"{len(problems)} configuration problem{'s' if len(problems) > 1 else ''}"
        super().__init__(f"{count}:\n  " + "\n  ".join(problems))


# ----------------------------------------------------------------------------------------------
# Value checks
# ----------------------------------------------------------------------------------------------


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return (isinstance(v, int | float) and not isinstance(v, bool)) and v == v and abs(v) != float("inf")


def _range_text(lo, hi, lo_open, hi_open) -> str:
    parts = []
    if lo is not None:
        parts.append(f"{'>' if lo_open else '>='} {lo}")
    if hi is not None:
        parts.append(f"{'<' if hi_open else '<='} {hi}")
    return " and ".join(parts)


def _in_range(v, lo, hi, lo_open, hi_open) -> bool:
    return ((lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or (v < hi if hi_open else v <= hi)))


def integer(lo=None, hi=None) -> Check:
    def check(v):
        if not _is_int(v) or not _in_range(v, lo, hi, False, False):
            return " ".join(filter(None, ["an integer", _range_text(lo, hi, False, False)]))
        return None
    return check


def number(lo=None, hi=None, lo_open=False, hi_open=False) -> Check:
    def check(v):
        if not _is_number(v) or not _in_range(v, lo, hi, lo_open, hi_open):
            return " ".join(filter(None, ["a number", _range_text(lo, hi, lo_open, hi_open)]))
        return None
    return check


def boolean() -> Check:
    return lambda v: None if isinstance(v, bool) else "true or false"


def text(nonempty: bool = True) -> Check:
    return lambda v: None if isinstance(v, str) and (v or not nonempty) else "a non-empty string" if nonempty \
        else "a string"


def choice(options) -> Check:
    options = tuple(options)
    shown = ", ".join(dict.fromkeys(map(str, options)))  # 32 and "32" read the same
    return lambda v: None if isinstance(v, str | int) and not isinstance(v, bool) and v in options \
        else f"one of {shown}"


def optional(check: Check) -> Check:
    return lambda v: None if v is None else (None if check(v) is None else f"null or {check(v)}")


def either(*checks: Check) -> Check:
    def check(v):
        found = [c(v) for c in checks]
        return None if None in found else " or ".join(found)
    return check


def list_of(item: Check, length: int | None = None, min_length: int = 0) -> Check:
    def check(v):
        size = f"{length} " if length is not None else ""
        expected = f"a list of {size}items, each {item(object())}"
        if not isinstance(v, list | tuple) or (length is not None and len(v) != length) or len(v) < min_length:
            return expected
        return expected if any(item(x) is not None for x in v) else None
    return check


def _check_for_annotation(annotation) -> Check | None:
    """The value check of a dataclass field's type (int, float, bool, str, list[...], X | None)."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        rest = [a for a in args if a is not type(None)]
        inner = _check_for_annotation(rest[0]) if len(rest) == 1 else None
        return optional(inner) if inner and type(None) in args else inner
    if origin in (list, tuple):
        inner = _check_for_annotation(args[0]) if args else None
        return list_of(inner) if inner else None
    return {int: integer(), float: number(), bool: boolean(), str: text(nonempty=False)}.get(annotation)


# ----------------------------------------------------------------------------------------------
# The checker
# ----------------------------------------------------------------------------------------------


def _join(prefix: str, key: str) -> str:
    return f"{prefix}.{key}" if prefix else key


class _Checker:
    def __init__(self):
        self.problems: list[str] = []

    def add(self, key: str, value, expected: str) -> None:
        self.problems.append(f"{key}={value!r}: expected {expected}")

    def unknown(self, key: str, allowed: set[str]) -> None:
        name = key.rsplit(".", 1)[-1]
        if len(allowed) <= 12:
            hint = f"expected one of {', '.join(sorted(allowed))}"
        else:
            close = difflib.get_close_matches(name, sorted(allowed), n=3)
            hint = f"did you mean {' or '.join(close)}?" if close else f"{len(allowed)} keys are accepted"
        self.problems.append(f"{key}: unknown key; {hint}")

    def table(self, prefix: str, values, schema: dict[str, Check], required=(), accepted=None) -> dict:
        """Check ``values`` (a mapping) against ``schema``; keys outside ``accepted`` (default: the schema's) are
        unknown. Returns the values for further checks."""
        if not isinstance(values, dict):
            self.add(prefix, values, "a group of keys")
            return {}
        allowed = set(schema) if accepted is None else set(accepted)
        for key in sorted(set(values) - allowed):
            self.unknown(_join(prefix, key), allowed)
        for key in required:
            if key not in values:
                self.problems.append(f"{_join(prefix, key)}: missing")
        for key, check in schema.items():
            if key in values and (expected := check(values[key])) is not None:
                self.add(_join(prefix, key), values[key], expected)
        return values

    def dataclass(self, prefix: str, cls, values, extra: dict[str, Check] | None = None):
        """Check ``values`` against the fields of dataclass ``cls`` (types), then build it (its own range checks).
        ``extra``: further keys of the group that are not fields. Returns the instance, or None."""
        extra = extra or {}
        hints = typing.get_type_hints(cls)
        fields = {f.name: _check_for_annotation(hints[f.name]) for f in dataclasses.fields(cls)}
        schema = {k: c for k, c in fields.items() if c is not None} | extra
        before = len(self.problems)
        values = self.table(prefix, values, schema, accepted=set(fields) | set(extra))
        if len(self.problems) > before:
            return None
        try:
            obj = cls(**{k: v for k, v in values.items() if k in fields})
            if hasattr(obj, "validate"):
                obj.validate()
            return obj
        except (ValueError, TypeError) as err:
            message = str(err)
            for name in (cls.__name__, prefix):  # the dataclass's own message names the field, not the group
                message = message.replace(f"{name}.", "")
            self.problems.append(f"{prefix}: {message}")
            return None


# ----------------------------------------------------------------------------------------------
# Groups
# ----------------------------------------------------------------------------------------------


def _scene(c: _Checker, scene) -> None:
    c.table("scene", scene, {
        "kind": choice(SCENE_KINDS), "root": text(), "name": text(), "image_downsample": integer(1),
        "num_landmarks": integer(1), "landmark_tag": text(nonempty=False),
    }, required=("kind", "root", "name", "image_downsample", "num_landmarks"),
        accepted=("kind", "root", "name", "image_downsample", "num_landmarks", "landmark_tag", "generator",
                  "selection", "alignment", "tsdf"))
    if not isinstance(scene, dict):
        return
    if isinstance(scene.get("name"), str) and ("/" in scene["name"] or scene["name"] in (".", "..")):
        c.add("scene.name", scene["name"], "a folder name (no '/')")
    if scene.get("kind") == "synthetic":
        c.dataclass("scene.generator", SyntheticSceneConfig, scene.get("generator") or {})
    c.dataclass("scene.selection", SelectionConfig, scene.get("selection") or {})
    c.dataclass("scene.alignment", DepthAlignmentConfig, scene.get("alignment") or {})
    tsdf = c.table("scene.tsdf", scene.get("tsdf") or {}, {
        "voxel_size": number(0, lo_open=True), "sdf_trunc": number(0, lo_open=True),
        "depth_max": number(0, lo_open=True), "weight_threshold": number(0), "device": text()})
    if _is_number(tsdf.get("voxel_size")) and _is_number(tsdf.get("sdf_trunc")) \
            and not tsdf["sdf_trunc"] > tsdf["voxel_size"]:
        c.add("scene.tsdf.sdf_trunc", tsdf["sdf_trunc"], f"> scene.tsdf.voxel_size={tsdf['voxel_size']}")


def _visibility(c: _Checker, prefix: str, vis) -> None:
    vis = c.table(prefix, vis, {
        "source": choice(LABEL_SOURCES), "file_suffix": text(nonempty=False), "landmark_file": text(),
        "visibility_file": text()}, required=("source",),
        accepted=("source", "file_suffix", "params", "landmark_file", "visibility_file"))
    source, params = vis.get("source"), vis.get("params") or {}
    if source == "mesh":
        c.dataclass(f"{prefix}.params", MeshVisibilityConfig, params)
    elif source == "sfm_depth":  # keyword arguments of sldstar.visibility.sfm_depth.sfm_depth_visibility
        c.table(f"{prefix}.params", params, {"compat": boolean(), "image_batch": integer(1)})
    elif source in ("sfm", "file"):
        c.table(f"{prefix}.params", params, {})
    if source == "file":
        for key in ("landmark_file", "visibility_file"):
            if key not in vis:
                c.problems.append(f"{prefix}.{key}: missing (visibility=release names the shipped files)")


def _prepare(c: _Checker, prep) -> None:
    prep = c.table("prepare", prep, {"sources": list_of(choice(("mesh", "sfm", "sfm_depth"))),
                                     "label_quality": boolean(), "pictures": boolean(),
                                     "view_coverage_angle_deg": optional(number(0, 180, lo_open=True))},
                   accepted=("sources", "label_quality", "pictures", "source_configs", "view_coverage_angle_deg"))
    for source, group in (prep.get("source_configs") or {}).items():
        _visibility(c, f"prepare.source_configs.{source}", group)


def _backbone(c: _Checker, backbone) -> None:
    # torch / Lightning / timm: imported inside the check (see the note at the top)
    import timm

    from sldstar.models.backbones import PRETRAINED_MODES, STRIDE_MODES

    backbone = c.table("backbone", backbone, {
        "name": text(), "pretrained": choice(PRETRAINED_MODES), "stride_mode": choice(STRIDE_MODES),
        "pretrained_file": optional(text())}, required=("name",))
    name = backbone.get("name")
    if isinstance(name, str) and name and not timm.is_model(name):
        c.add("backbone.name", name, "a timm model name (timm.list_models('*pattern*') lists them)")


def _model(c: _Checker, model) -> None:
    # torch / Lightning / timm: imported inside the check (see the note at the top)
    from sldstar.models.detectors import DETECTORS, NORMALIZE_MODES
    from sldstar.models.heads import OUTPUT_ACTIVATIONS

    model = c.table("model", model, {"architecture": choice(DETECTORS)}, required=("architecture",),
                    accepted=None if not isinstance(model, dict) else set(model))
    arch = model.get("architecture")
    if arch not in DETECTORS:
        return
    # keyword arguments of the detector; backbone, pretrained and stride_mode come from the backbone group
    from_backbone = ("backbone", "pretrained", "pretrained_file", "stride_mode", "num_landmarks")
    params = [p for p in inspect.signature(DETECTORS[arch].__init__).parameters if p != "self"]
    accepted = ["architecture", *(p for p in params if p not in from_backbone)]
    c.table("model", model, {
        "output_stride": choice((1, 2, 4, 8, 16, 32)), "branch_channels": integer(1),
        "feature_channels": integer(1), "dilations": list_of(integer(1), min_length=1),
        "normalize_input": choice(NORMALIZE_MODES), "output_activation": choice(OUTPUT_ACTIVATIONS),
        "upsample": boolean(), "upsample_channels": optional(integer(1)), "num_heads": integer(1)},
        accepted=accepted)


def _ensemble(c: _Checker, ens, scene, vis) -> None:
    # torch / Lightning / timm: imported inside the check (see the note at the top)
    from sldstar.localization.ensemble import INFERENCE_MODES
    from sldstar.localization.runtime import PRECISIONS, RUNTIMES, SUPPORTED
    from sldstar.localization.settings import LANDMARK_POSITIONS

    ens = c.table("ensemble", ens, {
        "name": text(), "landmarks_per_member": integer(1), "num_members": integer(1),
        "member": optional(integer(0)), "inference": choice(INFERENCE_MODES), "runtime": choice(RUNTIMES),
        "inference_precision": choice(PRECISIONS), "landmarks": choice(LANDMARK_POSITIONS)},
        required=("name", "landmarks_per_member", "num_members"))
    runtime, precision = ens.get("runtime", "torch"), ens.get("inference_precision", "float32")
    if runtime in SUPPORTED and precision in PRECISIONS and precision not in SUPPORTED[runtime]:
        c.add("ensemble.inference_precision", precision, f"one that ensemble.runtime={runtime} offers: "
              f"{', '.join(SUPPORTED[runtime])}")
    a, b, member = ens.get("landmarks_per_member"), ens.get("num_members"), ens.get("member")
    if _is_int(b) and _is_int(member) and not member < b:
        c.add("ensemble.member", member, f"a member index in [0, {b}) (ensemble.num_members={b})")
    num = (scene or {}).get("num_landmarks")
    if _is_int(a) and _is_int(b) and _is_int(num) and (vis or {}).get("source") != "file" and a * b > num:
        c.problems.append(f"ensemble={ens.get('name')}: needs {a * b} landmarks ({a} x {b}) but scene.num_landmarks="
                          f"{num}; raise scene.num_landmarks or choose a smaller ensemble")


def _data(c: _Checker, data, model) -> None:
    data = c.table("data", data, {
        "patch_size": integer(1), "positives": integer(0), "randoms": integer(0), "batch_size": integer(1),
        "augment": boolean(), "rotation_range": number(0), "focal_range": list_of(number(0, lo_open=True), 2),
        "max_outside": number(0, 1), "photometric": boolean(), "exposure_stops": number(0),
        "noise_std": number(0), "colour_stops": number(0), "sigma": optional(number(0, lo_open=True)),
        "num_workers": integer(0), "channels_last": boolean(), "val_max_images": optional(integer(1)),
        "eval_batch_size": integer(1), "pin_memory": boolean()})
    if data.get("positives") == 0 and data.get("randoms") == 0:
        c.add("data.positives", 0, "at least one patch per item (data.positives + data.randoms >= 1)")
    focal = data.get("focal_range")
    if list_of(number(0, lo_open=True), 2)(focal) is None and not focal[0] <= focal[1]:
        c.add("data.focal_range", focal, "[low, high] with low <= high")
    # torch / Lightning / timm: imported inside the check (see the note at the top)
    from sldstar.models.detectors import DETECTORS, heatmap_stride

    patch = data.get("patch_size")
    if _is_int(patch) and isinstance(model, dict) and model.get("architecture") in DETECTORS:
        try:
            stride = heatmap_stride(**{k: v for k, v in model.items()
                                       if k in ("architecture", "output_stride", "upsample")})
        except (ValueError, TypeError):
            return  # a bad model group is reported by _model
        if patch % stride:
            c.add("data.patch_size", patch, f"a multiple of the heatmap stride {stride} "
                                            f"(model.architecture={model['architecture']})")


def _optim(c: _Checker, optim, model) -> None:
    # torch / Lightning / timm: imported inside the check (see the note at the top)
    from sldstar.models.lightning_module import DEFAULT_OPTIM, LOSSES, SIGMOID_LOSSES

    optim = c.table("optim", optim, {
        "loss": choice(LOSSES), "lr": number(0, lo_open=True), "betas": list_of(number(0, 1, hi_open=True), 2),
        "eps": number(0, lo_open=True), "weight_decay": number(0), "lr_step_epochs": integer(1),
        "lr_gamma": number(0, 1, lo_open=True), "min_lr": number(0), "loss_reduction": choice(LOSS_REDUCTIONS),
        "grad_spike_threshold": optional(number(0, lo_open=True)),
        "ema_decay": optional(number(0, 1, lo_open=True, hi_open=True))}, accepted=set(DEFAULT_OPTIM))
    activation = (model or {}).get("output_activation", "none") if isinstance(model, dict) else None
    loss = optim.get("loss")
    if loss in SIGMOID_LOSSES and activation not in (None, "sigmoid"):
        c.add("model.output_activation", activation, f"sigmoid with optim.loss={loss} (heatmaps in (0, 1)); the "
                                                      f"loss={loss} group sets both")


def _precision_values() -> tuple:
    # torch / Lightning / timm: imported inside the check (see the note at the top)
    from sldstar.models.precision import AUTO

    try:  # Lightning's accepted values (a private Literal; if it moves, Lightning checks them itself)
        from lightning.fabric.connector import _PRECISION_INPUT
    except ImportError:
        return ()

    def flat(t):
        return [x for a in typing.get_args(t) for x in (flat(a) if typing.get_args(a) else [a])]

    return (AUTO, *flat(_PRECISION_INPUT))


def _trainer(c: _Checker, trainer) -> None:
    # torch / Lightning / timm: imported inside the check (see the note at the top)
    import lightning as L

    from sldstar.pipelines.members import guard_raised

    accepted = [p for p in inspect.signature(L.Trainer.__init__).parameters
                if p not in ("self", *TRAINER_KEYS_SET_BY_SLDSTAR)]
    precisions = _precision_values()
    batches = either(integer(0), number(0, 1))
    trainer = c.table("trainer", trainer, {
        "accelerator": text(), "devices": either(integer(-1), text(), list_of(integer(0))),
        "precision": choice(precisions) if precisions else either(text(), integer()),
        "max_epochs": optional(integer(-1)), "min_epochs": optional(integer(0)), "max_steps": integer(-1),
        "limit_train_batches": optional(batches), "limit_val_batches": optional(batches),
        "check_val_every_n_epoch": optional(integer(1)), "log_every_n_steps": optional(integer(1)),
        "enable_progress_bar": optional(boolean()), "enable_checkpointing": optional(boolean()),
        "deterministic": optional(either(boolean(), choice(("warn",)))),
        "fast_dev_run": either(boolean(), integer(0)), "accumulate_grad_batches": integer(1),
        "gradient_clip_val": optional(number(0)), "num_sanity_val_steps": optional(integer(-1))},
        accepted=accepted)
    for key in TRAINER_KEYS_SET_BY_SLDSTAR:
        if isinstance(trainer, dict) and key in trainer:
            c.problems.append(f"trainer.{key}: set by sldstar itself (the member folder, its logger and "
                              "checkpoint callbacks); remove it from the trainer group")
    max_time = trainer.get("max_time")
    if max_time is not None:
        try:
            guard_raised(max_time, max_time)  # parses it with Lightning's own Timer
        except ValueError:
            c.add("trainer.max_time", max_time, 'null, "DD:HH:MM:SS" or a dict of timedelta fields')


def _logger(c: _Checker, logger) -> None:
    c.table("logger", logger, {"kind": choice(LOGGER_KINDS), "project": text(), "mode": choice(WANDB_MODES),
                               "save_dir": optional(text()), "experiment": optional(text()),
                               "tracking_uri": optional(text())}, required=("kind",))


def _solver(c: _Checker, solver) -> None:
    # torch / Lightning / timm: imported inside the check (see the note at the top)
    from sldstar.localization.detections import DETECTION_METHODS, WINDOW_METHODS
    from sldstar.localization.solver import SolverConfig

    solver = solver if isinstance(solver, dict) else {}
    detection = {"detection_threshold": number(), "detection_method": choice(DETECTION_METHODS),
                 "window": integer(1), "refine_scales": list_of(number(0, lo_open=True)),
                 "candidate_scales": list_of(number(0, lo_open=True))}
    c.dataclass("solver", SolverConfig, solver, extra=detection)
    window = solver.get("window")
    # only the window methods read the window (the CPU experiments' quadratic peaks do not)
    if solver.get("detection_method", "window") in WINDOW_METHODS and _is_int(window) and window % 2 == 0:
        c.add("solver.window", window, "an odd number of heatmap cells (the window is centred on the peak)")


def _without_unset(values):
    """``values`` without the keys whose value is OmegaConf's missing marker ``???`` (recursively)."""
    if isinstance(values, dict):
        return {k: _without_unset(v) for k, v in values.items() if v != MISSING}
    return values


def _paths(c: _Checker, paths) -> None:
    c.table("paths", paths, {"data_dir": text(), "models_dir": text(), "cache_dir": text()})


def _top_level(task: str) -> dict[str, Check]:
    """The top-level keys of a train, prepare or localize config."""
    seed = {"seed": integer(0, 2**32 - 1)}
    if task == "prepare":
        return seed
    if task == "localize":
        # torch / Lightning / timm: imported inside the check (see the note at the top)
        from sldstar.localization.ensemble import INFERENCE_MODES
        from sldstar.localization.runtime import PRECISIONS, RUNTIMES
        from sldstar.localization.settings import LANDMARK_POSITIONS

        return {**seed, "run_dir": text(), "split": choice((*SPLITS, "all")), "inference": choice(INFERENCE_MODES),
                "device": text(), "batch_size": integer(1), "max_images": optional(integer(1)),
                "landmarks": choice(LANDMARK_POSITIONS),
                "runtime": choice(RUNTIMES), "inference_precision": choice(PRECISIONS)}
    return {**seed, "resume": boolean(), "evaluate": boolean(), "eval_split": choice((*SPLITS, "all"))}


def validate_config(cfg: DictConfig | dict) -> None:
    """Check every configuration group present in ``cfg`` (a train, prepare or localize config).

    Raises :class:`ConfigError` listing each bad key with the value found and what was expected."""
    c = _Checker()
    if isinstance(cfg, DictConfig):
        try:
            cfg = OmegaConf.to_container(cfg, resolve=True)
        except Exception as err:  # noqa: BLE001 - an interpolation that cannot be resolved, named by OmegaConf
            raise ConfigError([f"cannot resolve the configuration: {err}"]) from err
    if cfg.get("task") == "localize":
        # localize.py's ??? keys are the run's own settings, filled (and checked) once the run is read
        # (sldstar.localization.settings); only what the user set is checked here
        cfg = _without_unset(cfg)
    schema = _top_level(cfg.get("task", "train"))
    c.table("", {k: v for k, v in cfg.items() if k in schema}, schema)
    groups: dict[str, Callable[[], None]] = {
        "paths": lambda: _paths(c, cfg["paths"]),
        "scene": lambda: _scene(c, cfg["scene"]),
        "visibility": lambda: _visibility(c, "visibility", cfg["visibility"]),
        "prepare": lambda: _prepare(c, cfg["prepare"]),
        "backbone": lambda: _backbone(c, cfg["backbone"]),
        "model": lambda: _model(c, cfg["model"]),
        "partition": lambda: c.table("partition", cfg["partition"], {"criterion": choice(PARTITION_CRITERIA),
                                                                     "seed": integer(0)}),
        "ensemble": lambda: _ensemble(c, cfg["ensemble"], cfg.get("scene"), cfg.get("visibility")),
        "data": lambda: _data(c, cfg["data"], cfg.get("model")),
        "optim": lambda: _optim(c, cfg["optim"], cfg.get("model")),
        "trainer": lambda: _trainer(c, cfg["trainer"]),
        "logger": lambda: _logger(c, cfg["logger"]),
        "solver": lambda: _solver(c, cfg["solver"]),
    }
    for group, check in groups.items():
        if group in cfg:
            check()
    if cfg.get("task") == "localize" and isinstance(cfg.get("run_dir"), str) and not Path(cfg["run_dir"]).exists():
        c.add("run_dir", cfg["run_dir"], "an existing training run or ensemble folder")
    if c.problems:
        raise ConfigError(c.problems)
