"""Run every member of an ensemble on images and merge their detections by global landmark id.

Two execution modes (config ``ensemble.inference`` / ``localize.inference``):

- ``sequential``: one member after the other (lowest memory; what the paper times).
- ``batched``: all members as one computation. Their parameters are stacked with ``torch.func.stack_module_state``
  and the network is evaluated under ``torch.vmap`` over the member axis, so B images x b members run in one call.
  Outputs equal the sequential ones (tested).

Who runs a member's network (config ``ensemble.runtime`` / ``localize.runtime``, with ``inference_precision``):
eager PyTorch (``torch``, the default) or an exported graph run by ONNX Runtime or OpenVINO on the CPU, each member
exported once into its folder (sldstar.localization.runtime). ``batched`` is a PyTorch float32 mode.
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sldstar.localization import runtime as runtimes
from sldstar.localization.detections import (
    DetectionConfig,
    candidates_apart,
    extract_detections,
    refine_across_scales,
    scaled_input_size,
)
from sldstar.models.lightning_module import load_detector

INFERENCE_MODES = ("sequential", "batched")
ENSEMBLE_POINTER = "ensemble_dir.txt"  # a run folder's pointer to its ensemble folder


@dataclass
class EnsembleDetections:
    """Detections of all members for a batch of images, in global landmark order of ``landmark_ids``.

    peak (B, N) raw peak values v; uv (B, N, 2) sub-pixel positions in network-input pixels; detected (B, N) bool;
    landmark_ids (N,) global ids of the columns. The candidates across input scales (C of them, 0 without
    ``solver.candidate_scales``; sldstar.localization.detections): candidate_peak (C, B, N), candidate_uv
    (C, B, N, 2) in native network-input pixels, candidate_detected (C, B, N) bool, the ones kept as candidates.
    """

    peak: np.ndarray
    uv: np.ndarray
    detected: np.ndarray
    landmark_ids: np.ndarray
    candidate_peak: np.ndarray | None = None
    candidate_uv: np.ndarray | None = None
    candidate_detected: np.ndarray | None = None

    def __post_init__(self):
        if self.candidate_peak is None:
            self.candidate_peak = np.zeros((0, *self.peak.shape), self.peak.dtype)
            self.candidate_uv = np.zeros((0, *self.uv.shape), self.uv.dtype)
            self.candidate_detected = np.zeros((0, *self.detected.shape), bool)

    def matches(self, image_index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The matches of one image for the pose solver: the native detections, then the candidates.

        Returns:
            columns (K,) int64 of ``landmark_ids`` (a landmark repeats once per candidate), uv (K, 2) float64
            network-input pixels, peak (K,) float64, candidate (K,) bool.
        """
        return image_matches(self.peak[image_index], self.uv[image_index], self.detected[image_index],
                             self.candidate_peak[:, image_index], self.candidate_uv[:, image_index],
                             self.candidate_detected[:, image_index])


def image_matches(peak_N, uv_N2, detected_N, candidate_peak_CN, candidate_uv_CN2, candidate_detected_CN):
    """:meth:`EnsembleDetections.matches` of one image from its arrays (the shapes there, less the batch axis)."""
    columns = [np.flatnonzero(detected_N)] + [np.flatnonzero(d) for d in candidate_detected_CN]
    found = list(zip(candidate_uv_CN2, candidate_peak_CN, columns[1:], strict=True))
    uv = [np.asarray(uv_N2)[columns[0]]] + [np.asarray(u)[c] for u, _, c in found]
    peak = [np.asarray(peak_N)[columns[0]]] + [np.asarray(p)[c] for _, p, c in found]
    candidate = np.repeat([False] + [True] * (len(columns) - 1), [len(c) for c in columns])
    return (np.concatenate(columns).astype(np.int64), np.concatenate(uv).astype(np.float64).reshape(-1, 2),
            np.concatenate(peak).astype(np.float64), candidate)


class Ensemble:
    """The trained members of one ensemble folder (see sldstar.pipelines.train), in evaluation mode."""

    def __init__(self, members: list, device: str | torch.device = "cpu", runners: list | None = None,
                 runtime: str = "torch", precision: str = "float32", channels_last: bool = True):
        """``runners``: one callable per member (sldstar.localization.runtime.Runner) that runs its network with
        ``runtime`` at ``precision``; None runs the members themselves (eager PyTorch, float32).
        ``channels_last``: eager PyTorch runs the members and their inputs in channels-last memory format, as
        training does (data.channels_last): the same heatmaps to float rounding, 1.17x faster on the 2-core CPU
        (benchmarks/bench_inference.py, the "contiguous" row); False keeps the contiguous NCHW layout."""
        if not members:
            raise ValueError("an ensemble needs at least one member")
        runtimes.check_runtime(runtime, precision)
        self.device = torch.device(device)
        if runtime != "torch" and self.device.type != "cpu":
            raise ValueError(f"runtime={runtime} runs on the CPU; use device=cpu (or runtime=torch on {device})")
        self.runtime, self.precision = runtime, precision
        # the exports trace their own contiguous copy (sldstar.localization.runtime), so only eager runs change
        self.memory_format = (torch.channels_last if channels_last and runtime == "torch"
                              else torch.contiguous_format)
        self.members = [m.to(self.device, memory_format=self.memory_format).eval() for m in members]
        self.runners = list(runners) if runners is not None else list(self.members)
        if len(self.runners) != len(self.members):
            raise ValueError(f"{len(self.runners)} runners for {len(self.members)} members")
        strides = {m.output_stride for m in self.members}
        sizes = {tuple(m.hparams.image_size) for m in self.members}
        if len(strides) != 1 or len(sizes) != 1:
            raise ValueError(f"members disagree on output stride {strides} or input size {sizes}")
        self.output_stride = strides.pop()
        self.image_size = sizes.pop()  # (width, height)
        self.landmark_ids = np.concatenate([m.landmark_ids for m in self.members])
        if len(np.unique(self.landmark_ids)) != len(self.landmark_ids):
            raise ValueError("ensemble members share landmark ids; parts must be disjoint")
        self.landmarks_xyz = np.concatenate([m.landmarks_xyz for m in self.members])
        self._stacked = None
        # An exported graph has one input size: the runners of each other size (the refinement's stretched inputs)
        # are made on first use by ``export_at(size)`` (set by from_dir), one export per member and size.
        self._runners_at = {tuple(self.image_size): self.runners}
        self.export_at = None

    @classmethod
    def from_dir(cls, ensemble_dir: str | Path, device="cpu", runtime: str = "torch",
                 precision: str = "float32", channels_last: bool = True) -> Ensemble:
        """The members of an ensemble folder; with an exported ``runtime`` (or a precision other than float32) each
        member is exported on first use and run from its export (sldstar.localization.runtime)."""
        ensemble_dir = Path(ensemble_dir)
        manifest_path = ensemble_dir / "ensemble.json"
        if not manifest_path.is_file():
            raise FileNotFoundError(f"{manifest_path}: not an ensemble folder (no ensemble.json); pass the folder "
                                    "that `python src/train.py` printed or wrote to <run dir>/ensemble_dir.txt")
        manifest = json.loads(manifest_path.read_text())
        members = []
        for entry in manifest["members"]:
            ckpt = ensemble_dir / entry["checkpoint"]
            if not ckpt.is_file():
                raise FileNotFoundError(f"{ckpt}: member {entry['member']} has no checkpoint (not trained yet?)")
            members.append(load_detector(ckpt).eval())
        runtimes.check_runtime(runtime, precision)
        if (runtime, precision) == ("torch", "float32"):
            return cls(members, device, None, runtime, precision, channels_last)

        def export_at(size):
            """Each member's runner at input size (W, H), exported (and calibrated, for int8) at that size."""
            calibration, calibration_key = None, None
            if precision == "int8":
                calibration, calibration_key = runtimes.ensemble_calibration(manifest, size)
            return [runtimes.member_runner(m, ensemble_dir / entry["checkpoint"], size, runtime, precision,
                                           calibration, calibration_key)
                    for m, entry in zip(members, manifest["members"], strict=True)]

        ensemble = cls(members, device, export_at(tuple(members[0].hparams.image_size)), runtime, precision,
                       channels_last)
        ensemble.export_at = export_at
        return ensemble

    @property
    def export_files(self) -> list[Path]:
        """The exported files the runners read (empty for runtime=torch)."""
        return [] if self.runtime == "torch" else [f for r in self.runners for f in getattr(r, "files", [])]

    @property
    def checkpoint_bytes(self) -> int:
        """Model storage: fp32 parameters and buffers of all members (what a deployed map needs)."""
        return sum(sum(t.numel() * t.element_size() for t in (*m.parameters(), *m.buffers())) for m in self.members)

    # --- networks ----------------------------------------------------------------------------
    @torch.no_grad()
    def heatmaps(self, images_B3HW: torch.Tensor, mode: str = "sequential") -> list[torch.Tensor]:
        """Heatmaps of every member: list of (B, L_k, h, w)."""
        images = images_B3HW.to(self.device, memory_format=self.memory_format)
        if mode == "sequential":
            return [run(images) for run in self.runners_for(images)]
        if mode == "batched":
            if (self.runtime, self.precision) != ("torch", "float32"):
                raise ValueError(f"inference=batched is a PyTorch float32 mode; runtime={self.runtime} at "
                                 f"{self.precision} runs the members sequentially (inference=sequential)")
            return list(self._batched_forward(images))
        raise ValueError(f"unknown inference mode {mode!r}; expected one of {INFERENCE_MODES}")

    def runners_for(self, images_B3HW: torch.Tensor) -> list:
        """The runners for images of this size: the members themselves in eager PyTorch (any size), else the
        exports at that size (made on first use, see ``export_at``)."""
        if self.runtime == "torch" or self.export_at is None:
            return self.runners
        size = (int(images_B3HW.shape[-1]), int(images_B3HW.shape[-2]))
        if size not in self._runners_at:
            self._runners_at[size] = self.export_at(size)
        return self._runners_at[size]

    def _batched_forward(self, images):
        sizes = {len(m.landmark_ids) for m in self.members}
        if len(sizes) != 1:  # vmap needs equal shapes; unequal parts fall back to the sequential loop
            return [m(images) for m in self.members]
        if self._stacked is None:
            params, buffers = torch.func.stack_module_state([m.net for m in self.members])
            base = copy.deepcopy(self.members[0].net).to("meta")
            self._stacked = (params, buffers, base)
        params, buffers, base = self._stacked

        def run_one(p, b, x):
            return torch.func.functional_call(base, (p, b), (x,))

        out = torch.vmap(run_one, in_dims=(0, 0, None))(params, buffers, images)  # (b, B, L, h, w)
        return out.unbind(0)

    @torch.no_grad()
    def detect(self, images_B3HW: torch.Tensor, mode: str = "sequential",
               threshold: float = DetectionConfig.threshold, window: int = DetectionConfig.window,
               method: str = DetectionConfig.method) -> EnsembleDetections:
        """Detections of every landmark of every member, merged in global-id order of the members' parts."""
        return self.detect_heatmaps(self.heatmaps(images_B3HW, mode), threshold, window, method)

    @staticmethod
    def input_scales(refine_scales=(), candidate_scales=()) -> list[float]:
        """The input scales an image runs at: 1.0 (native), the refinement scales, then the candidate scales not
        among them (sldstar.localization.detections)."""
        scales = [1.0]
        for s in (*refine_scales, *candidate_scales):
            if float(s) not in scales:
                scales.append(float(s))
        return scales

    def input_sizes(self, refine_scales=(), candidate_scales=()) -> list[tuple[int, int]]:
        """(W, H) of each network input of an image, one per :meth:`input_scales`."""
        return [tuple(self.image_size) if s == 1.0 else scaled_input_size(self.image_size, s, self.output_stride)
                for s in self.input_scales(refine_scales, candidate_scales)]

    @torch.no_grad()
    def detect_at_sizes(self, inputs: list[torch.Tensor], mode: str = "sequential",
                        threshold: float = DetectionConfig.threshold, window: int = DetectionConfig.window,
                        method: str = DetectionConfig.method, refine_scales=(),
                        candidate_scales=()) -> tuple[EnsembleDetections, float, float]:
        """Detections of one batch given at the sizes of ``input_sizes(refine_scales, candidate_scales)``
        (``inputs[0]`` native): the native detections with their positions refined by the refinement scales
        (``refine_across_scales``) and the candidates of the candidate scales (``candidates_apart``). Returns them
        and the seconds spent in the networks and in the detection."""
        scales = self.input_scales(refine_scales, candidate_scales)
        if len(inputs) != len(scales):
            raise ValueError(f"detect_at_sizes got {len(inputs)} inputs for the {len(scales)} input scales {scales}")
        sync = torch.cuda.synchronize if self.device.type == "cuda" else (lambda: None)
        found, t_network, t_detection = [], 0.0, 0.0
        for x in inputs:
            sync()
            t0 = time.perf_counter()
            heat = self.heatmaps(x, mode)
            sync()
            t1 = time.perf_counter()
            det = self.detect_heatmaps(heat, threshold, window, method)
            if found:  # back to native network-input pixels
                det.uv = det.uv * (np.array(self.image_size) / np.array([x.shape[-1], x.shape[-2]]))
            found.append(det)
            t_network, t_detection = t_network + t1 - t0, t_detection + time.perf_counter() - t1
        native = found[0]
        t0 = time.perf_counter()
        refining = [found[0]] + [found[scales.index(float(s))] for s in refine_scales]
        if len(refining) > 1:
            native.uv = refine_across_scales(np.stack([d.uv for d in refining]), np.stack([d.peak for d in refining]),
                                             np.stack([d.detected for d in refining])).astype(native.uv.dtype)
        if len(candidate_scales):
            candidates = [found[scales.index(float(s))] for s in candidate_scales]
            native.candidate_uv = np.stack([d.uv for d in candidates]).astype(native.uv.dtype)
            native.candidate_peak = np.stack([d.peak for d in candidates])
            detected = np.stack([d.detected for d in candidates])
            native.candidate_detected = candidates_apart(native.candidate_uv, detected, native.uv, native.detected)
        t_detection += time.perf_counter() - t0
        return native, t_network, t_detection

    def detect_heatmaps(self, heatmaps: list[torch.Tensor], threshold: float = DetectionConfig.threshold,
                        window: int = DetectionConfig.window,
                        method: str = DetectionConfig.method) -> EnsembleDetections:
        peaks, uvs, detected = [], [], []
        for heat in heatmaps:
            det = extract_detections(heat, self.output_stride, threshold=threshold, window=window, method=method)
            peaks.append(det.peak.float().cpu())
            uvs.append(det.uv.float().cpu())
            detected.append(det.detected.cpu())
        return EnsembleDetections(torch.cat(peaks, 1).numpy(), torch.cat(uvs, 1).numpy(),
                                  torch.cat(detected, 1).numpy(), self.landmark_ids)


def find_ensemble_dir(run_dir) -> Path:
    """Accept an ensemble folder or a run folder (a training run or a localize output, which record their ensemble
    in ensemble_dir.txt)."""
    run_dir = Path(run_dir)
    if (run_dir / "ensemble.json").is_file():
        return run_dir
    pointer = run_dir / ENSEMBLE_POINTER
    if pointer.is_file():
        return Path(pointer.read_text().strip())
    raise FileNotFoundError(f"{run_dir}: neither an ensemble folder (ensemble.json) nor a run folder "
                            f"({ENSEMBLE_POINTER})")
