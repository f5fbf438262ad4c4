"""Speed of the dense-mesh stage: robust depth alignment + TSDF fusion, vs a plain least-squares alignment.

On the synthetic scene under data/ (``python src/prepare.py`` writes it), with the scene config's alignment and
TSDF settings (conf/scene/synthetic.yaml), wired as ``sldstar.pipelines.prepare.mesh_stage`` does:

- track-length pruning: ``track_length_mask`` over all SfM observations (points seen in >= N images);
- robust alignment: ``align_depths`` (RANSAC over two-point samples, MSAC, least-squares refinement) on the
  train images' observations;
- baseline alignment: what one would write first, per image a plain least-squares line
  ``np.polyfit(d_mono, d_sfm, 1)`` through ALL its usable observations (same observation filters as
  align_depths: track length, SfM depth range, reprojection error, a valid depth sample; no RANSAC);
- TSDF fusion: ``fuse_tsdf`` of the images the robust alignment keeps, at the scene's voxel size.

Both alignments are compared by time and by how many images pass the mean-residual test at 5 cm (paper) and
8 cm (the synthetic scene's setting), and, where the generator's ground truth exists
(data/ground_truth/<scene>/depth_affine.json: d_metric = a d_mono + b), by the error of the fitted (a, b).
The depth maps of the images are read once before timing (page cache warm for every method); the time of
reading them alone is reported as a lower bound. Times are medians over --repeats runs.

    nice -n 10 python benchmarks/bench_mesh.py [--repeats 3] [--max-images N] [--voxel-size 0.02]
    python benchmarks/bench_mesh.py --repeats 1 --max-images 20     # quick check
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from omegaconf import OmegaConf

from sldstar.data.datamodule import evenly_spaced
from sldstar.geometry import project
from sldstar.pipelines.prepare import DepthSource, camera_arrays, depth_files, frame_of_sfm_image
from sldstar.scene.colmap import read_model
from sldstar.scene.indoor6 import Indoor6Scene, SceneFormatError
from sldstar.scene.synthetic import ground_truth_dir
from sldstar.visibility.depth_alignment import (
    DepthAlignmentConfig,
    align_depths,
    sample_depth_bilinear,
    track_length_mask,
    try_load_depth,
)
from sldstar.visibility.tsdf import fuse_tsdf

REPO = Path(__file__).resolve().parents[1]
RESIDUAL_TESTS_M = (0.05, 0.08)  # paper (DPT depth on Indoor-6); conf/scene/synthetic.yaml


def least_squares_alignment(load_depth, K, R, t, obs_frame, obs_xy, obs_xyz, frames, cfg: DepthAlignmentConfig):
    """Baseline: per image of ``frames``, ``np.polyfit(d_mono, d_sfm, 1)`` over all its usable observations.

    The observation filters are those of :func:`align_depths` (so only the estimator differs). Returns
    scale, shift, mean |residual| in metres (NaN where the image has fewer than ``cfg.min_points_per_image``
    usable observations or no depth map) and the number of usable observations, each (M,).
    """
    m = len(K)
    scale, shift, mean_residual = np.full(m, np.nan), np.full(m, np.nan), np.full(m, np.nan)
    num_points = np.zeros(m, dtype=np.int64)
    order = np.argsort(obs_frame, kind="stable")
    starts = np.searchsorted(obs_frame[order], np.arange(m + 1))
    for j in frames:
        sel = order[starts[j]:starts[j + 1]]
        if len(sel) < cfg.min_points_per_image:
            num_points[j] = len(sel)
            continue
        depth = try_load_depth(load_depth, j)
        if depth is None:
            continue
        uv, z = project(obs_xyz[sel], R[j], t[j], K[j])
        d_mono = sample_depth_bilinear(depth, obs_xy[sel])
        usable = ((z > cfg.min_sfm_depth_m) & (z < cfg.max_sfm_depth_m) & np.isfinite(d_mono)
                  & (np.linalg.norm(uv - obs_xy[sel], axis=1) <= cfg.max_reprojection_error_px))
        d_mono, d_sfm = d_mono[usable], z[usable]
        num_points[j] = len(d_sfm)
        if len(d_sfm) < cfg.min_points_per_image or np.ptp(d_mono) <= 1e-12:
            continue
        scale[j], shift[j] = np.polyfit(d_mono, d_sfm, 1)
        mean_residual[j] = np.mean(np.abs(d_sfm - (scale[j] * d_mono + shift[j])))
    return scale, shift, mean_residual, num_points


def timed(fn, repeats: int):
    """(median seconds, result of the last run) of ``fn()`` over ``repeats`` runs."""
    seconds, result = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        result = fn()
        seconds.append(time.perf_counter() - start)
    return statistics.median(seconds), result


def affine_errors(scene: Indoor6Scene, frames: np.ndarray, scale: np.ndarray, shift: np.ndarray):
    """Median |a / a_true - 1| (%) and |b - b_true| (cm) over ``frames`` with a fit; None without ground truth."""
    path = ground_truth_dir(scene.root, scene.name) / "depth_affine.json"
    if not path.exists():
        return None
    truth = json.loads(path.read_text())
    a_true = np.array([truth[scene.image_names[j]]["a"] for j in frames])
    b_true = np.array([truth[scene.image_names[j]]["b"] for j in frames])
    fitted = np.isfinite(scale[frames])
    if not fitted.any():
        return None
    return (100 * float(np.median(np.abs(scale[frames][fitted] / a_true[fitted] - 1))),
            100 * float(np.median(np.abs(shift[frames][fitted] - b_true[fitted]))))


def machine() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if line.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or platform.machine()
    return (f"{platform.platform()}, {cpu}, {os.cpu_count()} CPUs, Python {platform.python_version()}, "
            f"numpy {np.__version__}, open3d {o3d.__version__}")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-dir", type=Path, default=REPO / "data", help="root of the prepared scene")
    parser.add_argument("--scene-config", type=Path, default=REPO / "conf" / "scene" / "synthetic.yaml",
                        help="scene config: its name, alignment and tsdf settings")
    parser.add_argument("--max-images", type=int, default=None,
                        help="use at most this many evenly spaced train images (default: all)")
    parser.add_argument("--voxel-size", type=float, default=None, help="TSDF voxel in metres (default: config)")
    parser.add_argument("--tsdf-device", default="CPU:0", help="open3d device of the TSDF fusion (CUDA:0)")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    if args.repeats < 1 or (args.max_images is not None and args.max_images < 1):
        parser.error("--repeats and --max-images must be positive")

    scene_cfg = OmegaConf.load(args.scene_config)
    try:
        scene = Indoor6Scene(args.data_dir, scene_cfg.name)
        missing = None if scene.colmap_dir().is_dir() else f"{scene.colmap_dir()}: SfM model folder does not exist"
    except SceneFormatError as err:
        missing = str(err)
    if missing:
        print(f"{missing}\nNo prepared synthetic scene under {args.data_dir}: run `python src/prepare.py` first "
              "(it generates the scene and its SfM model).", file=sys.stderr)
        return 2
    align_cfg = OmegaConf.to_container(scene_cfg.alignment)
    tsdf_cfg = OmegaConf.to_container(scene_cfg.tsdf)
    if args.voxel_size is not None:
        tsdf_cfg["voxel_size"] = args.voxel_size
    cfg = DepthAlignmentConfig(**align_cfg)
    files = depth_files(scene)
    K, R, t, W, H = camera_arrays(scene)
    frames = evenly_spaced(scene.split_indices("train"), args.max_images)

    start = time.perf_counter()
    model = read_model(scene.colmap_dir())
    read_s = time.perf_counter() - start
    frame = frame_of_sfm_image(scene, model.image_names)
    point_of_obs = np.repeat(np.arange(model.num_points), model.track_lengths())
    obs_frame = frame[model.track_images]
    obs_xyz = model.xyz[point_of_obs]
    prune_s, use = timed(lambda: track_length_mask(point_of_obs, obs_frame, cfg.min_point_track_length),
                         args.repeats)
    use &= (obs_frame >= 0) & np.isin(obs_frame, frames)  # as mesh_stage, restricted to the benchmark's images

    provisional = DepthSource(scene, files, np.ones(len(files)), np.zeros(len(files)))
    with_depth = [j for j in frames if files[j] is not None]
    for j in with_depth:  # warm the page cache: every method below reads the same files
        provisional.raw(j)
    load_s, _ = timed(lambda: [provisional.raw(j) for j in with_depth], args.repeats)
    robust_s, robust = timed(lambda: align_depths(provisional.raw, K, R, t, obs_frame, model.track_xy, obs_xyz, cfg,
                                                  obs_mask=use), args.repeats)
    baseline_s, baseline = timed(lambda: least_squares_alignment(
        provisional.raw, K, R, t, obs_frame[use], model.track_xy[use], obs_xyz[use], frames, cfg), args.repeats)

    kept = np.flatnonzero(robust.kept & np.isin(np.arange(scene.num_images), frames))
    source = DepthSource(scene, files, np.asarray(robust.scale), np.asarray(robust.shift))
    tsdf_s, mesh = timed(lambda: fuse_tsdf(source.metric, K, R, t, W, H, kept, device=args.tsdf_device,
                                           progress=False, **tsdf_cfg), args.repeats)

    n = len(frames)
    rows = [
        ("depth map loading only (read_depth; lower bound)", load_s, None, None, None),
        ("robust: align_depths (RANSAC + LS refinement)", robust_s, robust.mean_residual_m, robust.scale,
         robust.shift),
        ("baseline: np.polyfit on all observations", baseline_s, baseline[2], baseline[0], baseline[1]),
    ]
    print(f"## Dense mesh stage: depth alignment + TSDF fusion (median of {args.repeats} run(s))\n")
    print(f"- machine: {machine()}")
    print(f"- scene: {scene.scene_dir}; {n} of {len(scene.split_indices('train'))} train images "
          f"({len(with_depth)} with a depth map, {W[0]}x{H[0]} px); SfM model {model.num_points} points, "
          f"{len(obs_frame)} observations (read in {read_s:.2f} s, not included below)")
    print(f"- alignment settings ({args.scene_config.name}): {align_cfg}; track_length_mask "
          f"(points seen in >= {cfg.min_point_track_length} images) over all observations: {prune_s * 1e3:.1f} ms, "
          f"keeps {int(use.sum())} observations of these images")
    print(f"- command: python {shlex.join(['benchmarks/bench_mesh.py'] + list(argv or sys.argv[1:]))}\n")
    gt_header = " | scale error (median %) | shift error (median cm)"
    print("| alignment | time (s) | images/s | " + " | ".join(f"mean residual <= {100 * r:g} cm"
                                                              for r in RESIDUAL_TESTS_M) + gt_header + " |")
    print("|---|---:|---:|" + "---:|" * len(RESIDUAL_TESTS_M) + "---:|---:|")
    for name, seconds, residual, scale, shift in rows:
        cells = [name, f"{seconds:.3f}", f"{n / seconds:,.1f}"]
        if residual is None:
            cells += ["-"] * (len(RESIDUAL_TESTS_M) + 2)
        else:
            residual = np.asarray(residual)[frames]
            cells += [f"{int(np.sum(residual <= r))} of {n}" for r in RESIDUAL_TESTS_M]  # NaN (no fit) fails
            errors = affine_errors(scene, frames, np.asarray(scale), np.asarray(shift))
            cells += ["n/a", "n/a"] if errors is None else [f"{errors[0]:.2f}", f"{errors[1]:.2f}"]
        print("| " + " | ".join(cells) + " |")
    print(f"\n| TSDF fusion (fuse_tsdf, {args.tsdf_device}) | voxel (m) | images fused | time (s) | images/s "
          f"| triangles |")
    print("|---|---:|---:|---:|---:|---:|")
    print(f"| images kept by the robust alignment | {tsdf_cfg['voxel_size']:g} | {len(kept)} | {tsdf_s:.3f} "
          f"| {len(kept) / tsdf_s:,.1f} | {len(mesh.triangles):,} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
