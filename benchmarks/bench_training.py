"""Training throughput of an SLD* detector: the fast input pipeline vs the per-patch reference, same network.

Each timed step is a full training step of :class:`sldstar.models.lightning_module.LandmarkDetectorModule`
(the configured network: conf/model/sldstar.yaml + conf/backbone/<name>.yaml): next batch from a torch
DataLoader, forward, ``heatmap_loss`` (official summed squared error), backward, AdamW step as
``configure_optimizers`` builds it (conf/optim/official.yaml).

Fast:      cached uint8 images -> PatchDataset (windows, in the DataLoader) -> collate_patch_items ->
           PatchSampler.build_batch on the training device (what LandmarkDataModule does), channels_last
           input and network (data.channels_last, the default; --no-channels-last turns it off); in float32,
           and again with bfloat16 autocast (trainer.precision=bf16-mixed, what ``auto`` picks) where the
           device runs bf16 natively (sldstar.models.precision.bf16_supported; --no-bf16 skips that row).
Reference: ReferencePatchDataset (decodes the JPEG of every patch, warps and labels patch by patch, as the
           official Indoor6Patches) -> collate_reference_items -> the same network (a copy of the same
           initial weights, its own optimiser).

Both read the same (epoch, item) keys, so they train on the same patches; both use the same number of
DataLoader workers. The step time is the median over --steps steps after --warmup steps; "input wait" is the
part of it spent waiting for the batch (and, for the fast path, in build_batch). Epoch estimate:
train images / items per batch x median step time (one item per train image per epoch).
Scene: the synthetic scene under data/synthetic if it exists, else a generated scene of random-texture JPEGs.

    nice -n 10 python benchmarks/bench_training.py [--num-workers 2] [--steps 20] [--device cuda]
    python benchmarks/bench_training.py --steps 2 --warmup 1 --batch-size 1 --patch-size 32 --landmarks 10
"""

from __future__ import annotations

import argparse
import copy
import itertools
import os
import platform
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch
from bench_training_input import benchmark_scene, scene_landmarks
from omegaconf import OmegaConf
from torch.utils.data import DataLoader

from sldstar.data import EpochShuffleSampler, PatchSampler, collate_patch_items, load_or_build_image_cache
from sldstar.data.reference import ReferencePatchDataset, collate_reference_items
from sldstar.models import STRIDE_MODES, count_parameters
from sldstar.models.lightning_module import LandmarkDetectorModule
from sldstar.models.precision import bf16_supported
from sldstar.pipelines.train import model_kwargs

REPO = Path(__file__).resolve().parents[1]
CONF = REPO / "conf"


class Pipeline(NamedTuple):
    """One timed row: its dataset and collate function, the batch preparation, and how the network runs."""
    dataset: object
    collate: object
    prepare: object
    channels_last: bool
    bf16: bool


def cpu_name() -> str:
    """The CPU model (from /proc/cpuinfo where available)."""
    try:
        with open("/proc/cpuinfo") as fh:
            return next(line.split(":", 1)[1].strip() for line in fh if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def build_module(backbone: str, stride_mode: str, landmarks_xyz: np.ndarray, image_size, seed: int):
    """The configured SLD* module (randomly initialised from ``seed``) for ``landmarks_xyz`` (L, 3)."""
    cfg = OmegaConf.create({"model": OmegaConf.load(CONF / "model" / "sldstar.yaml"),
                            "backbone": OmegaConf.load(CONF / "backbone" / f"{backbone}.yaml")})
    cfg.backbone.stride_mode = stride_mode
    cfg.backbone.pretrained = False  # no network here; the step cost does not depend on the weights
    torch.manual_seed(seed)
    module = LandmarkDetectorModule(model=model_kwargs(cfg), landmark_ids=range(len(landmarks_xyz)),
                                    landmarks_xyz=landmarks_xyz, image_size=image_size,
                                    optim=OmegaConf.to_container(OmegaConf.load(CONF / "optim" / "official.yaml")))
    return module


def endless(loader: DataLoader, shuffle: EpochShuffleSampler):
    """Batches of ``loader`` over consecutive epochs (a fresh shuffle each, as Lightning's set_epoch)."""
    for epoch in itertools.count():
        shuffle.set_epoch(epoch)
        yield from loader


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_training(batches, to_training_batch, module: LandmarkDetectorModule, device: torch.device,
                  warmup: int, steps: int, bf16: bool = False) -> tuple[list[float], list[float], float]:
    """Seconds per full step and seconds waiting for the input, of the ``steps`` steps after ``warmup``;
    and the last loss (a finite number shows the step did real work). ``bf16``: forward and loss under
    bfloat16 autocast, as Lightning's ``bf16-mixed`` runs them."""
    optimizer = module.configure_optimizers()["optimizer"]
    module.train()
    step_s, input_s = [], []
    loss = torch.tensor(float("nan"))
    for k in range(warmup + steps):
        sync(device)
        start = time.perf_counter()
        batch = to_training_batch(next(batches))
        sync(device)
        ready = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            pred = module(batch["image"])
            loss = module.heatmap_loss(pred, batch["heatmap"], batch["mask"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        sync(device)
        if k >= warmup:
            step_s.append(time.perf_counter() - start)
            input_s.append(ready - start)
    return step_s, input_s, float(loss.detach())


def format_duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.1f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.2f} h"


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene-root", type=Path, default=REPO / "data" / "synthetic",
                        help="folder searched for an Indoor-6 scene (else a random scene is generated)")
    parser.add_argument("--images", type=int, default=16, help="images of the generated scene")
    parser.add_argument("--size", default="1280x720", help="image size WxH of the generated scene")
    parser.add_argument("--downsample", type=int, default=None,
                        help="input downsample (default: 2 for >= 1280 px wide images, else 1)")
    parser.add_argument("--patch-size", type=int, default=96)
    parser.add_argument("--batch-size", type=int, default=8, help="items per batch (8 patches each)")
    parser.add_argument("--landmarks", type=int, default=125, help="landmarks (heatmap channels) of the detector")
    parser.add_argument("--backbone", default="tf_efficientnet_lite0", help="conf/backbone/<name>.yaml")
    parser.add_argument("--stride-mode", default="surgery", choices=STRIDE_MODES)
    parser.add_argument("--channels-last", action=argparse.BooleanOptionalAction, default=True,
                        help="fast path: channels_last input and network, as training does (data.channels_last)")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True,
                        help="also time the fast path under bfloat16 autocast (where the device supports it)")
    parser.add_argument("--num-workers", type=int, default=0, help="DataLoader workers of both pipelines")
    parser.add_argument("--steps", type=int, default=10, help="timed steps per pipeline")
    parser.add_argument("--warmup", type=int, default=2, help="untimed steps first (workers start, kernels warm)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads of the training process")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="image cache parent (default: data/cache for the found scene, a temp dir otherwise)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.steps < 1 or args.warmup < 0 or args.batch_size < 1 or args.num_workers < 0 or args.threads < 1:
        parser.error("need --steps >= 1, --warmup >= 0, --batch-size >= 1, --num-workers >= 0, --threads >= 1")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    with tempfile.TemporaryDirectory() as tmp:
        scene, scene_label, found = benchmark_scene(args.scene_root, Path(tmp), args.images, args.size, args.seed)
        cache_dir = args.cache_dir or (REPO / "data" / "cache" if found else Path(tmp) / "cache")
        downsample = args.downsample or (2 if scene.frames[0].width >= 1280 else 1)
        xyz, vis, landmark_label = scene_landmarks(scene, args.landmarks, downsample, seed=args.seed)
        cache = load_or_build_image_cache(scene, downsample, cache_dir, progress=False)
        R, t = scene.poses()
        template = build_module(args.backbone, args.stride_mode, xyz, cache.size, args.seed)
        sampler = PatchSampler(xyz, vis, scene.split_indices("train"), cache.K, R, t, cache.size,
                               patch_size=args.patch_size, output_stride=template.output_stride)
        n_train = len(sampler.train_frames)
        if args.batch_size > n_train:
            parser.error(f"--batch-size {args.batch_size} exceeds the {n_train} train images (items per epoch)")

        def fast_batch(batch):
            return sampler.build_batch(batch, device, channels_last=args.channels_last)

        def reference_batch(batch):
            return {k: v.to(device, non_blocking=True) for k, v in batch.items()}

        pipelines = {
            "reference": Pipeline(ReferencePatchDataset(sampler, scene, downsample, seed=args.seed),
                                  collate_reference_items, reference_batch, channels_last=False, bf16=False),
            "fast": Pipeline(sampler.dataset(cache, seed=args.seed), collate_patch_items, fast_batch,
                             channels_last=args.channels_last, bf16=False),
        }
        if args.bf16 and bf16_supported(device.type):
            pipelines["fast_bf16"] = pipelines["fast"]._replace(bf16=True)
        results = {}
        for name, (dataset, collate, prepare, channels_last, bf16) in pipelines.items():
            module = copy.deepcopy(template).to(device)  # same initial weights, own optimiser
            if channels_last:
                module.to(memory_format=torch.channels_last)
            shuffle = EpochShuffleSampler(n_train, args.seed)  # same (epoch, item) keys: the same patches
            loader = DataLoader(dataset, batch_size=args.batch_size, sampler=shuffle, collate_fn=collate,
                                num_workers=args.num_workers, drop_last=True, pin_memory=device.type == "cuda",
                                persistent_workers=args.num_workers > 0)
            batches = endless(loader, shuffle)
            results[name] = time_training(batches, prepare, module, device, args.warmup, args.steps, bf16)
            batches.close()
            del batches, loader, module  # stop this pipeline's workers before the next one starts its own

    patches = args.batch_size * sampler.patches_per_item
    steps_per_epoch = n_train / args.batch_size
    gpu = f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""
    print(f"## Training throughput, SLD* (median of {args.steps} full steps after {args.warmup} warm-up)\n")
    print(f"- machine: {platform.platform()}, {cpu_name()}, {os.cpu_count()} CPUs; torch {torch.__version__}, "
          f"{torch.get_num_threads()} torch thread(s); device {device}{gpu}; "
          f"{args.num_workers} DataLoader worker(s) per pipeline")
    print(f"- scene: {scene_label}; training size {cache.width}x{cache.height}; {len(xyz)} landmarks "
          f"({landmark_label}); {n_train} train images = {steps_per_epoch:g} steps per epoch")
    print(f"- network: {args.backbone}, stride mode {args.stride_mode}, output stride {template.output_stride}, "
          f"{count_parameters(template.net) / 1e6:.2f} M parameters; AdamW (conf/optim/official.yaml)")
    print(f"- batch: {args.batch_size} items x {sampler.patches_per_item} patches = {patches} patches of "
          f"{sampler.patch_size} px")
    if args.bf16 and "fast_bf16" not in results:
        print(f"- bf16-mixed row skipped: {device.type} has no native bfloat16 kernels here")
    print(f"- command: python {shlex.join(['benchmarks/bench_training.py'] + list(argv or sys.argv[1:]))}\n")
    print("| pipeline | ms / step | of which input wait (ms) | patches/s | est. time / epoch | speed-up | last loss |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    reference_step = statistics.median(results["reference"][0])
    fast_label = "fast (image cache + batched build_batch" + (", channels_last" if args.channels_last else "")
    labels = {"reference": "reference (JPEG decode + per-patch warp per item, float32)",
              "fast": fast_label + ", float32)", "fast_bf16": fast_label + ", bf16-mixed)"}
    for name in results:
        step_s, input_s, loss = results[name]
        step = statistics.median(step_s)
        print(f"| {labels[name]} | {1000 * step:.1f} | {1000 * statistics.median(input_s):.1f} | "
              f"{patches / step:,.1f} | {format_duration(steps_per_epoch * step)} | {reference_step / step:.2f}x | "
              f"{loss:.4g} |")


if __name__ == "__main__":
    main()
