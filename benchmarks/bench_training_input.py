"""Training-input throughput: the fast patch pipeline vs the official-style per-patch reference.

Fast:      cached uint8 images -> PatchDataset (CPU: parameters, windows) -> collate -> build_batch (batched).
Reference: per item, decode + resize the JPEG of every patch with PIL, warp and label patch by patch
           (sldstar.data.reference, what the official Indoor6Patches does).

Both run in this one process (no DataLoader workers) on the same items and parameters, so the numbers are
per-process throughput; the one-time cache build is reported separately. Scene: the synthetic scene under
data/synthetic if it exists, else a generated scene of random-texture JPEGs (default 1280x720, Indoor-6).

    python benchmarks/bench_training_input.py [--runs 5] [--batches 4] [--device cpu] [--threads 1]
                                              [--scene-root data/synthetic] [--size 1280x720]
"""

from __future__ import annotations

import argparse
import os
import platform
import shlex
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from sldstar.data import PatchSampler, collate_patch_items, load_or_build_image_cache
from sldstar.data.reference import ReferencePatchDataset, collate_reference_items
from sldstar.geometry import look_at, project_many
from sldstar.scene import indoor6 as io6
from sldstar.scene.indoor6 import Indoor6Scene, Intrinsics

REPO = Path(__file__).resolve().parents[1]


def find_synthetic_scene(root: Path) -> Indoor6Scene | None:
    """The first folder under ``root`` laid out as an Indoor-6 scene (images/ and train_test_val.pkl)."""
    if not root.is_dir():
        return None
    for split in sorted(root.glob("**/train_test_val.pkl")):
        if (split.parent / "images").is_dir():
            return Indoor6Scene(split.parent.parent, split.parent.name)
    return None


def benchmark_scene(scene_root: Path, tmp: Path, num_images: int, size_wxh: str, seed: int = 0):
    """The synthetic scene under ``scene_root`` if there is one, else random-texture JPEGs written under ``tmp``.

    Returns (scene, label for the table, whether it was found).
    """
    scene = find_synthetic_scene(scene_root)
    if scene is not None:
        return scene, f"{scene.scene_dir}", True
    size = tuple(int(v) for v in size_wxh.lower().split("x"))
    scene = write_random_scene(tmp, num_images, size, seed=seed)
    return scene, f"generated: {num_images} random-texture {size[0]}x{size[1]} JPEGs", False


def write_random_scene(root: Path, num_images: int, size=(1280, 720), seed: int = 0) -> Indoor6Scene:
    """Random-texture JPEGs of ``size`` with cameras around a room centre; 3/4 train, the rest val/test."""
    rng = np.random.default_rng(seed)
    images = root / "bench" / "images"
    images.mkdir(parents=True)
    W, H = size
    for i in range(num_images):
        coarse = rng.integers(0, 256, (H // 16, W // 16, 3), dtype=np.uint8)  # blocky texture: JPEG-realistic
        pixels = np.asarray(Image.fromarray(coarse).resize((W, H), Image.BICUBIC))
        pixels = np.clip(pixels + rng.normal(0, 8, pixels.shape), 0, 255).astype(np.uint8)
        stem = images / f"image-{i:06d}."
        Image.fromarray(pixels).save(f"{stem}color.jpg", quality=90)
        angle = 2 * np.pi * i / num_images
        R, t = look_at([0.5 * np.cos(angle), 0.5 * np.sin(angle), 1.5], [3 * np.cos(angle + 0.3),
                       3 * np.sin(angle + 0.3), 1.2])
        io6.write_pose(f"{stem}pose.txt", R, t)
        io6.write_intrinsics(f"{stem}intrinsics.txt",
                             Intrinsics(W, H, 0.7 * W, W / 2, H / 2, 0.0, f"0-f{i}.jpg"))
    names = sorted(p.name for p in images.glob("*.color.jpg"))
    n_train = max(1, 3 * num_images // 4)
    n_val = (num_images - n_train) // 2
    idx = list(range(num_images))
    io6.write_split(root / "bench" / "train_test_val.pkl",
                    {"train": names[:n_train], "val": names[n_train:n_train + n_val],
                     "test": names[n_train + n_val:], "train_idx": idx[:n_train],
                     "val_idx": idx[n_train:n_train + n_val], "test_idx": idx[n_train + n_val:]})
    return Indoor6Scene(root, "bench")


def scene_landmarks(scene: Indoor6Scene, num: int, downsample: int, seed: int = 0):
    """(L, 3) landmarks and (L, M) visibility: the scene's landmark files if any, else points 1.5-4 m in
    front of random train cameras, visible wherever they project inside the image."""
    files = sorted(scene.landmarks_dir.glob("landmarks-*.txt")) if scene.landmarks_dir.is_dir() else []
    for lm_file in files:
        stem = lm_file.name[len("landmarks-"):-len(".txt")]
        for vis_file in sorted(scene.landmarks_dir.glob(f"visibility-{stem}*.txt")):
            xyz = io6.read_landmarks(lm_file)
            vis = io6.read_visibility(vis_file, shape=(len(xyz), scene.num_images))
            return xyz[:num], vis[:num], f"{lm_file.name} + {vis_file.name}"
    rng = np.random.default_rng(seed)
    R, t = scene.poses()
    K = scene.intrinsics_matrices()
    frames = rng.choice(scene.split_indices("train"), num)
    W, H = scene.frames[0].width, scene.frames[0].height
    pix = np.stack([rng.uniform(0, W, num), rng.uniform(0, H, num), np.ones(num)], 1)
    rays = np.einsum("nij,nj->ni", np.linalg.inv(K[frames]), pix) * rng.uniform(1.5, 4.0, (num, 1))
    xyz = np.einsum("nji,nj->ni", R[frames], rays - t[frames])  # R^T (x_cam - t)
    uv, z = project_many(xyz, R, t, K)
    vis = ((z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)).T
    return xyz, vis, "generated (projection visibility)"


def time_runs(make_batch, keys_of_run, runs: int, device: torch.device) -> list[float]:
    """Seconds of each run (every run builds all its batches)."""
    times = []
    for run in range(runs):
        start = time.perf_counter()
        for keys in keys_of_run(run):
            make_batch(keys)
            if device.type == "cuda":
                torch.cuda.synchronize(device)
        times.append(time.perf_counter() - start)
    return times


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scene-root", type=Path, default=REPO / "data" / "synthetic")
    parser.add_argument("--images", type=int, default=16, help="images of the generated scene")
    parser.add_argument("--size", default="1280x720", help="image size WxH of the generated scene")
    parser.add_argument("--landmarks", type=int, default=125)
    parser.add_argument("--batch-size", type=int, default=8, help="items per batch (8 patches each)")
    parser.add_argument("--batches", type=int, default=4, help="batches per run")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--device", default="cpu", help="device of the fast path's batched part")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (1: per-core throughput)")
    parser.add_argument("--cache-dir", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    with tempfile.TemporaryDirectory() as tmp:
        scene, scene_label, _ = benchmark_scene(args.scene_root, Path(tmp), args.images, args.size)
        frame = scene.frames[0]
        downsample = 2 if frame.width >= 1280 else 1  # Indoor-6 1280x720 -> 640x352; synthetic 640x360 -> 640x352
        xyz, vis, landmark_label = scene_landmarks(scene, args.landmarks, downsample)

        start = time.perf_counter()
        cache = load_or_build_image_cache(scene, downsample, args.cache_dir or Path(tmp) / "cache", progress=False)
        cache_seconds = time.perf_counter() - start
        R, t = scene.poses()
        sampler = PatchSampler(xyz, vis, scene.split_indices("train"), cache.K, R, t, cache.size)
        fast_ds = sampler.dataset(cache, seed=0)
        ref_ds = ReferencePatchDataset(sampler, scene, downsample, seed=0)
        n_items = len(fast_ds)

        def keys_of_run(run: int):
            order = np.random.default_rng(run).integers(0, n_items, (args.batches, args.batch_size))
            return [[(run, int(i)) for i in row] for row in order]

        def fast_batch(keys):
            return sampler.build_batch(collate_patch_items([fast_ds[k] for k in keys]), device)

        def reference_batch(keys):
            return collate_reference_items([ref_ds[k] for k in keys])

        fast_batch(keys_of_run(0)[0])  # warm-up: page cache, torch kernels
        reference_batch(keys_of_run(0)[0])
        fast = time_runs(fast_batch, keys_of_run, args.runs, device)
        reference = time_runs(reference_batch, keys_of_run, args.runs, device)

    patches = args.batches * args.batch_size * sampler.patches_per_item
    fast_rate, ref_rate = patches / statistics.median(fast), patches / statistics.median(reference)
    per_batch = args.batch_size * sampler.patches_per_item
    cpu = platform.processor() or platform.machine()
    print(f"## Training input throughput (patches per second, median of {args.runs} runs)\n")
    print(f"- machine: {platform.node()} {cpu}, {torch.get_num_threads()} torch thread(s) of "
          f"{os.cpu_count()} CPUs, torch {torch.__version__}, fast-path device {device}")
    print(f"- scene: {scene_label}; training size {cache.width}x{cache.height}; {len(xyz)} landmarks "
          f"({landmark_label}); {per_batch} patches of {sampler.patch_size} px per batch")
    print(f"- one-time image cache build: {cache_seconds:.2f} s for {cache.num_images} images")
    print(f"- command: python {shlex.join(['benchmarks/bench_training_input.py'] + sys.argv[1:])}\n")
    print("| pipeline | patches/s | ms per batch | speed-up |")
    print("|---|---:|---:|---:|")
    for name, rate in (("reference (per-patch, JPEG decode per item)", ref_rate),
                       ("fast (image cache + batched build_batch)", fast_rate)):
        print(f"| {name} | {rate:,.0f} | {1000 * per_batch / rate:.1f} | {rate / ref_rate:.1f}x |")


if __name__ == "__main__":
    main()
