"""Deployable inference: each ensemble member exported once (ONNX; OpenVINO IR) and run by ONNX Runtime or OpenVINO.

``ensemble.runtime`` (train) / ``runtime`` (localize) picks who runs the networks, ``inference_precision`` in what:

| runtime | float32 | bfloat16 | int8 |
|---|---|---|---|
| ``torch`` (eager, the default) | yes | CPU autocast | - |
| ``onnxruntime`` (CPU execution provider) | yes | - | static QDQ (``onnxruntime.quantization``) |
| ``openvino`` (CPU plugin) | yes | ``INFERENCE_PRECISION_HINT=bf16`` | the same QDQ model |

Files, per member, in ``<ensemble>/member_<k>/export/`` (each with a ``.meta.json`` sidecar holding its key, see
sldstar.pipelines.artifacts; a file is remade when its key changes, e.g. a retrained checkpoint):

- ``model.onnx``: float32 graph from ``torch.onnx.export`` (the torch.export-based exporter), batch 1 at the
  ensemble's input size, input ``images`` (1, 3, H, W) float in [0, 1], output ``heatmaps`` (1, L, H/8, W/8). Keyed
  by the checkpoint's CONTENT (sha256), the input size, the opset and the torch version.
- ``model-int8.onnx``: static int8 quantization of ``model.onnx`` in QDQ format (uint8 activations, int8 per-channel
  weights), calibrated on CALIBRATION_IMAGES evenly spaced train images of the ensemble's scene (the map's own
  images). ONNX Runtime runs it with its int8 kernels; OpenVINO reads the QDQ pairs as its own quantization.
- ``model.xml`` / ``.bin``, ``model-int8.xml`` / ``.bin``: OpenVINO IR of the two ONNX files (float32 weights; the
  precision hint chooses the inference precision when the model is compiled).

Both runtimes get the thread count torch has (``torch.get_num_threads()``), so a comparison uses the same cores. They
run on the CPU. Exports run once: ``python -m sldstar.localization.runtime <ensemble> --runtime openvino
--precision int8`` does it ahead of time (otherwise the first ``localize`` does).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import tempfile
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch

from sldstar.io_utils import atomic_path
from sldstar.pipelines.artifacts import run_stage

log = logging.getLogger(__name__)

RUNTIMES = ("torch", "onnxruntime", "openvino")
PRECISIONS = ("float32", "bfloat16", "int8")
SUPPORTED = {"torch": ("float32", "bfloat16"), "onnxruntime": ("float32", "int8"),
             "openvino": ("float32", "bfloat16", "int8")}
OPSET = 18
CALIBRATION_IMAGES = 32  # train images for the int8 activation ranges (min/max over them)
EXPORT_DIR = "export"
INPUT_NAME, OUTPUT_NAME = "images", "heatmaps"
OPENVINO_PRECISION = {"float32": "f32", "bfloat16": "bf16", "int8": "f32"}  # int8: the ops left unquantized in f32

# A runner maps images (B, 3, H, W) float in [0, 1] (torch, CPU) to heatmaps (B, L, h, w) float32 (torch).
Runner = Callable[[torch.Tensor], torch.Tensor]


class RuntimeConfigError(ValueError):
    """An unknown runtime or precision, or a combination a runtime does not offer."""


def check_runtime(runtime: str, precision: str) -> None:
    if runtime not in RUNTIMES:
        raise RuntimeConfigError(f"runtime={runtime!r}: expected one of {RUNTIMES}")
    if precision not in SUPPORTED[runtime]:
        raise RuntimeConfigError(f"inference_precision={precision!r} is not offered by runtime={runtime}; "
                                 f"it runs {SUPPORTED[runtime]}")


def _import_runtime(runtime: str):
    """The runtime's Python package; both are optional (``pip install -e ".[deploy]"``), hence imported here."""
    try:
        if runtime == "onnxruntime":
            import onnxruntime
            return onnxruntime
        import openvino
        return openvino
    except ImportError as e:
        raise RuntimeConfigError(f"runtime={runtime} needs the {runtime} package: pip install -e \".[deploy]\"") from e


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


# --- export ---------------------------------------------------------------------------------------------------
def export_onnx(module: torch.nn.Module, checkpoint: Path, image_size: tuple[int, int], out_dir: Path) -> Path:
    """``model.onnx`` of one member (see the module docstring), exported unless fresh for its key."""
    import onnx  # installed with the deploy extra, as the runtimes (optional)

    path = out_dir / "model.onnx"
    width, height = (int(s) for s in image_size)
    key = {"checkpoint_sha256": file_sha256(checkpoint), "input": [1, 3, height, width], "opset": OPSET,
           "torch": torch.__version__}

    def compute():
        net = module.net if hasattr(module, "net") else module
        net = net.to("cpu").eval().to(memory_format=torch.contiguous_format)
        example = torch.rand(1, 3, height, width)
        with torch.no_grad():
            program = torch.onnx.export(net, (example,), None, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME],
                                        opset_version=OPSET, dynamo=True, verbose=False)
        with atomic_path(path) as tmp:
            program.save(str(tmp))
        onnx.checker.check_model(str(path))

    run_stage(f"export {checkpoint.parent.name} onnx", [path], key, compute)
    return path


def quantize_int8(onnx_path: Path, calibration: Callable[[], np.ndarray], calibration_key: dict) -> Path:
    """``model-int8.onnx``: ONNX Runtime's static quantization (QDQ, per-channel int8 weights, uint8 activations,
    min/max ranges over ``calibration()`` images (N, 3, H, W) float32)."""
    ort = _import_runtime("onnxruntime")
    from onnxruntime.quantization import (  # part of the onnxruntime package (optional, see _import_runtime)
        CalibrationDataReader,
        QuantFormat,
        QuantType,
        quant_pre_process,
        quantize_static,
    )

    path = onnx_path.with_name("model-int8.onnx")
    key = {"onnx": json.loads(_meta(onnx_path))["hash"], "calibration": calibration_key,
           "onnxruntime": ort.__version__, "format": "QDQ", "weights": "int8 per channel", "activations": "uint8"}

    class Images(CalibrationDataReader):
        def __init__(self, images: np.ndarray):
            self.items = iter([{INPUT_NAME: img[None]} for img in images])

        def get_next(self):
            return next(self.items, None)

    def compute():
        with tempfile.TemporaryDirectory(dir=path.parent) as scratch, atomic_path(path) as tmp:
            pre = Path(scratch) / "preprocessed.onnx"
            quant_pre_process(str(onnx_path), str(pre))  # shape inference + graph cleanup, as the docs advise
            quantize_static(str(pre), str(tmp), Images(calibration()), quant_format=QuantFormat.QDQ,
                            per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8)

    run_stage(f"quantize {onnx_path.parent.parent.name} int8", [path], key, compute)
    return path


def openvino_ir(onnx_path: Path) -> Path:
    """OpenVINO IR (``.xml`` + ``.bin``) of an exported ONNX file, converted unless fresh."""
    ov = _import_runtime("openvino")
    xml = onnx_path.with_suffix(".xml")
    key = {"onnx": json.loads(_meta(onnx_path))["hash"], "openvino": ov.__version__}

    def compute():
        model = ov.convert_model(str(onnx_path))
        # the .bin first, then the .xml that names it: a reader never sees an .xml without its weights
        with atomic_path(xml) as tmp_xml:
            ov.save_model(model, str(tmp_xml), compress_to_fp16=False)
            os.replace(tmp_xml.with_suffix(".bin"), xml.with_suffix(".bin"))

    run_stage(f"openvino ir {onnx_path.name}", [xml, xml.with_suffix(".bin")], key, compute)
    return xml


def _meta(path: Path) -> str:
    return path.with_name(path.name + ".meta.json").read_text()


def export_dir_name(module, image_size) -> str:
    """The member's export folder for an input size: ``export`` at its training size, ``export-<W>x<H>`` at another
    (the refinement's stretched inputs, solver.refine_scales): an exported graph has one fixed input size."""
    width, height = (int(s) for s in image_size)
    native = tuple(int(s) for s in module.hparams.image_size) if hasattr(module, "hparams") else (width, height)
    return EXPORT_DIR if (width, height) == native else f"{EXPORT_DIR}-{width}x{height}"


def export_member(module, checkpoint: Path, image_size, runtime: str, precision: str,
                  calibration: Callable[[], np.ndarray] | None = None, calibration_key: dict | None = None) -> Path:
    """The file ``runtime`` runs for one member at ``precision`` (exported, quantized, converted as needed)."""
    check_runtime(runtime, precision)
    if runtime == "torch":
        return checkpoint
    path = export_onnx(module, checkpoint, image_size, checkpoint.parent / export_dir_name(module, image_size))
    if precision == "int8":
        if calibration is None:
            raise RuntimeConfigError("int8 needs calibration images (see ensemble_calibration)")
        path = quantize_int8(path, calibration, calibration_key or {})
    return openvino_ir(path) if runtime == "openvino" else path


# --- runners ----------------------------------------------------------------------------------------------------
def torch_runner(module: torch.nn.Module, precision: str) -> Runner:
    """Eager PyTorch; bfloat16 through CPU autocast (the heatmaps come out float32)."""

    def run(images: torch.Tensor) -> torch.Tensor:
        context = torch.autocast("cpu", dtype=torch.bfloat16) if precision == "bfloat16" else nullcontext()
        with context:
            return module(images).float()

    return module if precision == "float32" else run


def onnxruntime_runner(path: Path, threads: int | None = None) -> Runner:
    ort = _import_runtime("onnxruntime")
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads or torch.get_num_threads()
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    return _per_image(lambda x: session.run(None, {INPUT_NAME: x})[0])


def openvino_runner(xml: Path, precision: str, threads: int | None = None) -> Runner:
    ov = _import_runtime("openvino")
    compiled = ov.Core().compile_model(str(xml), "CPU", {
        # explicit: on CPUs with native bf16 (AMX, AVX512-BF16) OpenVINO's default inference precision is bf16
        "INFERENCE_PRECISION_HINT": OPENVINO_PRECISION[precision],
        "INFERENCE_NUM_THREADS": int(threads or torch.get_num_threads()),
        "PERFORMANCE_HINT": "LATENCY",
    })
    request = compiled.create_infer_request()
    return _per_image(lambda x: request.infer({0: x})[0])


def _per_image(run_one: Callable[[np.ndarray], np.ndarray]) -> Runner:
    """A runner over a batch from a runner of the exported batch-1 graph, one image after the other (localization
    runs one query at a time; a batch is rare and gains little on a CPU)."""

    def run(images: torch.Tensor) -> torch.Tensor:
        x = images.detach().to("cpu", torch.float32).contiguous().numpy()
        return torch.from_numpy(np.concatenate([np.asarray(run_one(x[i : i + 1])) for i in range(len(x))]))

    return run


def member_runner(module, checkpoint: Path, image_size, runtime: str, precision: str,
                  calibration: Callable[[], np.ndarray] | None = None, calibration_key: dict | None = None,
                  threads: int | None = None) -> Runner:
    """The callable that runs one member (exported first if needed, see ``export_member``); an exported one lists
    the files it reads in ``.files``."""
    check_runtime(runtime, precision)
    if runtime == "torch":
        return torch_runner(module, precision)
    path = export_member(module, checkpoint, image_size, runtime, precision, calibration, calibration_key)
    if runtime == "onnxruntime":
        runner = onnxruntime_runner(path, threads)
        runner.files = [path]
    else:
        runner = openvino_runner(path, precision, threads)
        runner.files = [path, path.with_suffix(".bin")]
    return runner


# --- calibration ------------------------------------------------------------------------------------------------
def ensemble_calibration(manifest: dict, image_size, count: int = CALIBRATION_IMAGES, split: str = "train"):
    """(images loader, key) of the int8 calibration set: ``count`` evenly spaced ``split`` images (train: the
    calibration set) of the ensemble's scene at the network input size, (N, 3, H, W) float32 in [0, 1], decoded as
    localization decodes a query."""
    from sldstar.data.datamodule import evenly_spaced
    from sldstar.data.image_cache import load_resized_image
    from sldstar.scene.indoor6 import Indoor6Scene

    scene = Indoor6Scene(manifest["scene"]["root"], manifest["scene"]["name"])
    frames = evenly_spaced(scene.split_indices(split), count)
    names = [scene.image_names[i] for i in frames]

    def load() -> np.ndarray:
        images = [load_resized_image(scene.image_path(scene.frames[i].name),
                                     (scene.frames[i].width, scene.frames[i].height), tuple(image_size))
                  for i in frames]
        return (np.stack(images).transpose(0, 3, 1, 2).astype(np.float32) / 255.0).copy()

    return load, {"scene": manifest["scene"]["name"], "images": names, "size": list(image_size), "method": "minmax"}


def export_ensemble(ensemble_dir: str | Path, runtime: str, precision: str) -> list[Path]:
    """Export every member of an ensemble folder for ``runtime`` at ``precision`` (no-op where fresh)."""
    from sldstar.models.lightning_module import LandmarkDetectorModule

    ensemble_dir = Path(ensemble_dir)
    manifest = json.loads((ensemble_dir / "ensemble.json").read_text())
    paths, calibration = [], None
    for entry in manifest["members"]:
        checkpoint = ensemble_dir / entry["checkpoint"]
        module = LandmarkDetectorModule.load_from_checkpoint(checkpoint, map_location="cpu").eval()
        if precision == "int8" and calibration is None:
            calibration = ensemble_calibration(manifest, module.hparams.image_size)
        load, key = calibration or (None, None)
        paths.append(export_member(module, checkpoint, module.hparams.image_size, runtime, precision, load, key))
    return paths


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description="Export every member of a trained ensemble for a runtime (cached).")
    p.add_argument("ensemble_dir", type=Path, help="ensemble folder (with ensemble.json) or training run folder")
    p.add_argument("--runtime", default="openvino", choices=RUNTIMES[1:])
    p.add_argument("--precision", default="float32", choices=PRECISIONS)
    a = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    from sldstar.localization.ensemble import find_ensemble_dir  # ensemble.py imports this module: a cycle

    check_runtime(a.runtime, a.precision)
    for path in export_ensemble(find_ensemble_dir(a.ensemble_dir), a.runtime, a.precision):
        print(path)


if __name__ == "__main__":
    main()
