"""The authors' released SLD* models as an ensemble folder, and our members in their layout.

    python -m sldstar.models.import_official <checkpoint_dir>/<experiment> --scene-root data/indoor6 \
        --out data/models/scene6/official-1000-125_v10
    python src/localize.py run_dir=data/models/scene6/official-1000-125_v10

The official layout (microsoft/SceneLandmarkLocalization, branch 3dv24: ``local_training.py`` writes it,
``local_inference.py`` reads it): an experiment folder ``<checkpoint_dir>/<experiment>/`` holding one
``<scene>-SSS-EEE/model-best_median.ckpt`` per part (a plain ``EfficientNetSLD`` state_dict of the network for
landmarks SSS..EEE-1), and beside it the experiment file ``<checkpoint_dir>/<experiment>.txt``, one line per part
in landmark order::

    <scene> <scene>-SSS-EEE <landmark_config> <visibility_config> local

e.g. ``scene6 scene6-000-125 landmarks/landmarks-1000v10 landmarks/visibility-1000v10_depth_normal local``; the
landmarks are ``<scene>/<landmark_config>.txt`` of the data set (the release's ``landmarks-1000v10.txt``).

The released networks are SLD* at 8x stride trained on [0, 1] images (the official loader does not normalise,
``dataloader/indoor6.py``), so an imported member is built with ``normalize_input=none`` and a raw output. The ensemble
folder records the official 3dv24 inference (``solver=official``: global centroid, raw peak > sqrt(0.3), weights
v^2, 125 P3P RANSAC hypotheses) as its evaluation settings; ``--solver prosac`` records the paper's instead
(either can be changed per run: ``localize.py run_dir=<folder> solver=prosac``).

:func:`export_official` writes members of one of our ensembles in that layout (for the official code, or to
check the import by a round trip).
"""

from __future__ import annotations

import argparse
import json
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import lightning
import numpy as np
import torch

from sldstar.geometry import resized_size
from sldstar.io_utils import atomic_path, atomic_write_text
from sldstar.localization.detections import DetectionConfig
from sldstar.localization.settings import EvaluationSettings
from sldstar.localization.solver import SolverConfig
from sldstar.models.backbones import ModelConfigError
from sldstar.models.detectors import convert_official_state_dict, to_official_state_dict
from sldstar.models.lightning_module import LandmarkDetectorModule
from sldstar.scene.indoor6 import Indoor6Scene, SceneFormatError, read_landmarks

log = logging.getLogger(__name__)

CHECKPOINT = "model-best_median.ckpt"  # the official best checkpoint of a part (lowest val median angular error)
#: The released networks: SLD* at 8x stride on the official stride surgery, fed [0, 1] images, raw linear output
#: (the constructor arguments of sldstar.models.build_detector).
OFFICIAL_MODEL = {"architecture": "sldstar", "backbone": "tf_efficientnet_lite0", "output_stride": 8,
                  "branch_channels": 80, "dilations": [1, 2, 3, 4], "pretrained": "none", "stride_mode": "surgery",
                  "normalize_input": "none", "output_activation": "none"}
_BLOCK = re.compile(r"^(?P<scene>[^-\s]+)-(?P<start>\d+)-(?P<stop>\d+)$")


def official_3dv24_settings() -> EvaluationSettings:
    """The official 3dv24 inference (conf/solver/official.yaml): global centroid detection, P3P RANSAC."""
    return EvaluationSettings(solver=SolverConfig(method="official"),
                              detection=DetectionConfig(method="global_centroid"))


SOLVERS = {"official": official_3dv24_settings, "prosac": EvaluationSettings}  # the conf/solver groups


@dataclass(frozen=True)
class Part:
    """One line of an experiment file: the network for landmarks [start, stop) of ``scene``."""

    scene: str
    name: str  # <scene>-SSS-EEE, the sub-model folder
    start: int
    stop: int
    landmark_config: str  # e.g. landmarks/landmarks-1000v10 (no extension)
    visibility_config: str


def read_experiment_file(path: str | Path) -> list[Part]:
    """The parts of an official experiment file, checked: 5 fields per line, one scene, contiguous blocks from 0
    (what ``local_inference.py`` requires). Raises SceneFormatError naming the file and line."""
    path = Path(path)
    if not path.is_file():
        raise SceneFormatError(path, "missing experiment file (one line per part: '<scene> <scene>-SSS-EEE "
                                     "<landmark_config> <visibility_config> local')")
    parts = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        fields = line.split()
        if len(fields) != 5:
            raise SceneFormatError(path, f"expected 5 fields '<scene> <scene>-SSS-EEE <landmark_config> "
                                         f"<visibility_config> local', found {len(fields)}: {line!r}", number)
        scene, name, landmark_config, visibility_config, _ = fields
        match = _BLOCK.match(name)
        if match is None or match["scene"] != scene:
            raise SceneFormatError(path, f"part {name!r} is not '{scene}-SSS-EEE'", number)
        start, stop = int(match["start"]), int(match["stop"])
        expected_start = parts[-1].stop if parts else 0
        if start != expected_start or stop <= start:
            raise SceneFormatError(path, f"part {name!r}: blocks must be contiguous from 0 in landmark order "
                                         f"(expected a block starting at {expected_start})", number)
        if parts and (scene, landmark_config) != (parts[0].scene, parts[0].landmark_config):
            raise SceneFormatError(path, f"part {name!r}: every part must share the scene and landmark file of "
                                         "the first line", number)
        parts.append(Part(scene, name, start, stop, landmark_config, visibility_config))
    if not parts:
        raise SceneFormatError(path, "no parts")
    return parts


def import_official(experiment_dir: str | Path, scene_root: str | Path, out_dir: str | Path,
                    experiment_file: str | Path | None = None, landmarks_file: str | Path | None = None,
                    image_downsample: int = 2, solver: str = "official") -> Path:
    """Turn a released experiment folder into an ensemble folder (ensemble.json, member_<k>/best.ckpt,
    evaluation.json) that ``localize.py run_dir=<out_dir>`` evaluates; returns ``out_dir``.

    Args:
        experiment_dir: ``<checkpoint_dir>/<experiment>`` with one ``<scene>-SSS-EEE/model-best_median.ckpt`` per
            part.
        scene_root: the folder holding ``<scene>/`` (Indoor-6 layout).
        experiment_file: default ``<experiment_dir>.txt``.
        landmarks_file: default ``<scene_root>/<scene>/<landmark_config>.txt`` of the experiment file.
        image_downsample: the input downsampling the networks were trained at (2: 1280 x 720 -> 640 x 352).
        solver: the evaluation settings to record, ``official`` (3dv24 inference) or ``prosac`` (the paper's).
    """
    experiment_dir, out_dir = Path(experiment_dir), Path(out_dir)
    experiment_file = Path(experiment_file) if experiment_file else experiment_dir.with_name(
        experiment_dir.name + ".txt")
    if solver not in SOLVERS:
        raise ValueError(f"solver must be one of {sorted(SOLVERS)}, got {solver!r}")
    parts = read_experiment_file(experiment_file)
    scene = Indoor6Scene(scene_root, parts[0].scene)
    landmarks_file = Path(landmarks_file) if landmarks_file else scene.scene_dir / f"{parts[0].landmark_config}.txt"
    landmarks = read_landmarks(landmarks_file)
    if len(landmarks) < parts[-1].stop:
        raise SceneFormatError(landmarks_file, f"{len(landmarks)} landmarks, but {experiment_file} has parts up to "
                                               f"landmark {parts[-1].stop}")
    image_size = _network_input_size(scene, image_downsample)
    settings = SOLVERS[solver]()
    detection = {"threshold": settings.detection.threshold, "window": settings.detection.window,
                 "method": settings.detection.method}
    members = []
    for k, part in enumerate(parts):
        source = experiment_dir / part.name / CHECKPOINT
        if not source.is_file():
            raise FileNotFoundError(f"{source}: missing checkpoint of part {part.name} (listed in {experiment_file})")
        ids = np.arange(part.start, part.stop)
        module = LandmarkDetectorModule(
            model=dict(OFFICIAL_MODEL), landmark_ids=ids, landmarks_xyz=landmarks[ids], image_size=image_size,
            detection=detection,
            scene={"name": scene.name, "root": str(scene.root), "landmarks": landmarks_file.name,
                   "visibility": part.visibility_config, "member": k, "imported_from": str(source)})
        state = torch.load(source, map_location="cpu", weights_only=True)
        try:
            module.net.load_state_dict(convert_official_state_dict(state), strict=True)
        except (ModelConfigError, RuntimeError) as err:
            raise ModelConfigError(f"{source}: not an official SLD* network for the {len(ids)} landmarks of "
                                   f"{part.name}: {err}") from err
        checkpoint = f"member_{k}/best.ckpt"
        _save_checkpoint(module, out_dir / checkpoint)
        members.append({"member": k, "landmark_ids": ids.tolist(), "checkpoint": checkpoint,
                        "imported_from": str(source)})
        log.info("imported %s (landmarks %d-%d)", source, part.start, part.stop - 1)
    manifest = {
        "scene": {"root": str(scene.root), "name": scene.name, "landmarks": str(landmarks_file),
                  "image_downsample": int(image_downsample)},
        "ensemble": f"{parts[0].stop - parts[0].start}x{len(parts)}", "partition": "official blocks",
        "imported_from": {"experiment": str(experiment_dir), "experiment_file": str(experiment_file)},
        "members": members,
    }
    atomic_write_text(out_dir / "ensemble.json", json.dumps(manifest, indent=1))
    settings.write(out_dir)
    return out_dir


def _network_input_size(scene: Indoor6Scene, downsample: int) -> tuple[int, int]:
    """(W', H') of the scene's images at ``downsample`` (Indoor-6 rule), the same for every image."""
    sizes = {(f.width, f.height) for f in scene.frames}
    if len(sizes) != 1:
        raise SceneFormatError(scene.images_dir, f"images of several sizes {sorted(sizes)}; one ensemble has one "
                                                 "input size")
    width, height = resized_size(*sizes.pop(), downsample)
    if width <= 0 or height <= 0:
        raise ValueError(f"image_downsample={downsample} leaves no image of {sizes} (needs {32 * downsample} px)")
    return width, height


def _save_checkpoint(module: LandmarkDetectorModule, path: Path) -> None:
    """A checkpoint ``LandmarkDetectorModule.load_from_checkpoint`` reads (Lightning's keys, no training state)."""
    with atomic_path(path) as tmp:
        torch.save({"state_dict": module.state_dict(), "hyper_parameters": dict(module.hparams),
                    "pytorch-lightning_version": lightning.__version__}, tmp)


def export_official(ensemble_dir: str | Path, checkpoint_dir: str | Path, experiment: str) -> Path:
    """Write the members of one of our ensembles in the official layout: ``<checkpoint_dir>/<experiment>/
    <scene>-SSS-EEE/model-best_median.ckpt`` and ``<checkpoint_dir>/<experiment>.txt``; returns the experiment
    folder. The members must be networks the official code can hold (OFFICIAL_MODEL: SLD* on
    tf_efficientnet_lite0 with the official surgery, 4 x 80 branches, [0, 1] input, raw output) and contiguous
    blocks of the landmark order from 0 (the default partition); otherwise ModelConfigError says what differs."""
    ensemble_dir, checkpoint_dir = Path(ensemble_dir), Path(checkpoint_dir)
    manifest = json.loads((ensemble_dir / "ensemble.json").read_text())
    scene = manifest["scene"]["name"]
    landmark_config = f"landmarks/{Path(manifest['scene']['landmarks']).stem}"
    experiment_dir = checkpoint_dir / experiment
    lines, start = [], 0
    for entry in manifest["members"]:
        ckpt = ensemble_dir / entry["checkpoint"]
        module = LandmarkDetectorModule.load_from_checkpoint(ckpt, map_location="cpu")
        model = dict(module.hparams.model)
        differs = {k: model.get(k) for k, v in OFFICIAL_MODEL.items() if k != "pretrained" and model.get(k) != v}
        if differs:
            raise ModelConfigError(f"{ckpt}: the official network has {({k: OFFICIAL_MODEL[k] for k in differs})}, "
                                   f"this member {differs}")
        ids = np.asarray(entry["landmark_ids"])
        if not np.array_equal(ids, np.arange(start, start + len(ids))):
            raise ModelConfigError(f"{ckpt}: landmarks {ids[:3].tolist()}... are not the contiguous block from "
                                   f"{start} that the official layout needs (use partition=default)")
        name = f"{scene}-{start:03d}-{start + len(ids):03d}"
        with atomic_path(experiment_dir / name / CHECKPOINT) as tmp:
            torch.save(to_official_state_dict(module.net.state_dict()), tmp)
        lines.append(f"{scene} {name} {landmark_config} landmarks/{_label_file(ckpt.parent).stem} local")
        start += len(ids)
    atomic_write_text(checkpoint_dir / f"{experiment}.txt", "\n".join(lines) + "\n")
    return experiment_dir


def _label_file(member_dir: Path) -> Path:
    """The label (visibility) file a member was trained on, from its member key (member.json)."""
    record = member_dir / "member.json"
    key = json.loads(record.read_text()).get("key", {}) if record.is_file() else {}
    name = key.get("visibility", {}).get("file")
    if not name:
        raise FileNotFoundError(f"{record}: no member key naming the member's label file (a member trained by "
                                "train.py has one); the official experiment file needs it")
    return Path(name)


def main(argv: list[str] | None = None) -> Path:
    parser = argparse.ArgumentParser(prog="python -m sldstar.models.import_official", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("experiment_dir", type=Path,
                        help="<checkpoint_dir>/<experiment>, holding <scene>-SSS-EEE/model-best_median.ckpt")
    parser.add_argument("--scene-root", type=Path, required=True, help="the folder holding <scene>/ (Indoor-6)")
    parser.add_argument("--out", type=Path, required=True, help="the ensemble folder to write")
    parser.add_argument("--experiment-file", type=Path, help="default: <experiment_dir>.txt")
    parser.add_argument("--landmarks", type=Path, help="default: <scene-root>/<scene>/<landmark_config>.txt")
    parser.add_argument("--image-downsample", type=int, default=2, help="training input downsampling (default 2)")
    parser.add_argument("--solver", choices=sorted(SOLVERS), default="official",
                        help="evaluation settings to record (default: the official 3dv24 inference)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = import_official(args.experiment_dir, args.scene_root, args.out, args.experiment_file, args.landmarks,
                          args.image_downsample, args.solver)
    print(f"ensemble folder: {out}\nevaluate it: python src/localize.py run_dir={out}")
    return out


if __name__ == "__main__":
    main()
