"""Ensemble inference per image: the runtimes side by side on a trained ensemble, or the members' execution modes.

    python benchmarks/bench_inference.py --threads 2                       # runtimes on the newest trained ensemble
    python benchmarks/bench_inference.py --ensemble data/models/synthetic/<ensemble> --threads 2 --rounds 5
    python benchmarks/bench_inference.py --random --repeats 2              # 125 x 8 random weights: modes, solver

Trained ensemble (default: the newest complete one under data/models/; or --ensemble, a folder or a training run):
every runtime of --runtimes (``runtime:precision``, sldstar.localization.runtime) localizes the whole test split
through the evaluation pipeline (sldstar.pipelines.localize; exports are made once per member and cached, and that
time is not counted), with the settings the ensemble records (sldstar.localization.settings; --override
solver.window=5 changes one). Network time per image: the median over --rounds rounds in which every runtime runs the
networks on the same --timing-images test images in turn, so a busy machine slows all of them alike; the ratio is
against eager PyTorch float32 in the same run. Agreement with eager float32: detections (the same landmarks detected,
median / max sub-pixel offset of the common ones) and poses (the same images localized, largest rotation and
translation difference between the two estimates). Eager float32 runs channels-last (the default, Ensemble); the
row "float32 contiguous" times it in the NCHW layout too, its detections compared (its poses are not solved).
Prints a markdown table with the machine and this command.

--random: randomly initialised networks (speed does not depend on the weights), sequential vs batched members, and
detection and solving on heatmaps that carry one Gaussian peak per visible landmark at its true projection plus
noise, so the solver sees a realistic number of matches (50 % of landmarks visible, 20 % of those outliers).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from sldstar.data.image_cache import load_resized_image, training_intrinsics
from sldstar.geometry import intrinsics_matrix, look_at, pose_error, project, quat_wxyz_to_matrix
from sldstar.localization.detections import detection_weights, extract_detections
from sldstar.localization.ensemble import Ensemble, find_ensemble_dir
from sldstar.localization.runtime import check_runtime
from sldstar.localization.settings import overrides_from_dotlist, resolve_settings
from sldstar.localization.solver import SolverConfig, solve_pose
from sldstar.models.lightning_module import LandmarkDetectorModule
from sldstar.pipelines.localize import detection_settings, ensemble_scene, evaluate_ensemble, predict

REPO = Path(__file__).resolve().parents[1]
DEFAULT_RUNTIMES = ("torch:float32,torch:bfloat16,onnxruntime:float32,onnxruntime:int8,openvino:float32,"
                    "openvino:bfloat16,openvino:int8")


def newest_ensemble(models_dir: Path) -> Path:
    """The most recently written ensemble folder whose members all finished training."""
    done = [d for d in models_dir.glob("*/*/ensemble.json")
            if all((d.parent / m["checkpoint"]).is_file() for m in json.loads(d.read_text())["members"])]
    if not done:
        raise SystemExit(f"no trained ensemble under {models_dir}: train one (python src/train.py) or pass --ensemble")
    return max(done, key=lambda p: p.stat().st_mtime).parent


def read_poses(path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(success (n,), R (n, 3, 3), t (n, 3)) of a poses.txt."""
    rows = np.loadtxt(path, usecols=range(1, 13), ndmin=2)
    R = np.stack([quat_wxyz_to_matrix(q) if ok else np.full((3, 3), np.nan) for ok, q in zip(rows[:, 0], rows[:, 5:9],
                                                                                            strict=True)])
    return rows[:, 0].astype(bool), R, rows[:, 9:12]


def test_images(ensemble_dir: Path, count: int) -> list[torch.Tensor]:
    """The first ``count`` test images at the network input size, (1, 3, H, W) float in [0, 1], as localize reads."""
    scene, downsample = ensemble_scene(ensemble_dir)
    images = []
    for j in scene.split_indices("test")[:count]:
        frame = scene.frames[j]
        _, size = training_intrinsics(frame, downsample)
        img = load_resized_image(scene.image_path(frame.name), (frame.width, frame.height), size)
        images.append(torch.from_numpy(img).permute(2, 0, 1)[None].float().div(255.0))
    return images


def trained_ensemble_table(a, argv) -> None:
    ensemble_dir = find_ensemble_dir(a.ensemble) if a.ensemble else newest_ensemble(REPO / "data" / "models")
    runtimes = [tuple(r.split(":")) for r in a.runtimes.split(",")]
    for runtime, precision in runtimes:
        check_runtime(runtime, precision)
    if runtimes[0] != ("torch", "float32"):
        runtimes.insert(0, ("torch", "float32"))  # the baseline of every ratio
    # (runtime, precision, channels_last): eager float32 also in the contiguous NCHW layout, what channels-last
    # eager inference (Ensemble's default) is measured against
    rows = [(r, p, True) for r, p in runtimes]
    rows.insert(1, ("torch", "float32", False))
    settings = resolve_settings(ensemble_dir, overrides_from_dotlist(a.override))
    detection = detection_settings(settings)  # the pipeline's predictions-cache key
    scene, downsample = ensemble_scene(ensemble_dir)
    frames = scene.split_indices("test")
    work = Path(tempfile.mkdtemp(prefix="bench_inference-"))
    results = {}
    for runtime, precision, channels_last in rows:  # accuracy on the whole test split (exports made once, untimed)
        label = precision if channels_last else f"{precision} contiguous"
        print(f"{runtime} {label}: localizing {len(frames)} test images", file=sys.stderr, flush=True)
        out = work / f"{runtime}-{label.replace(' ', '-')}"
        with contextlib.redirect_stdout(sys.stderr):  # the exporter's and the evaluation's own messages
            ensemble = Ensemble.from_dir(ensemble_dir, "cpu", runtime, precision, channels_last)
            pred = predict(ensemble, ensemble_dir, scene, frames, detection, "sequential", downsample,
                           use_cache=False, progress=False)
            metrics, poses = None, None  # the evaluation pipeline runs the default layout only
            if channels_last:
                metrics = evaluate_ensemble(ensemble_dir, settings, out_dir=out, device="cpu", progress=False,
                                            runtime=runtime, precision=precision)
                poses = read_poses(out / "poses.txt")
        results[runtime, label] = {"ensemble": ensemble, "pred": pred, "metrics": metrics, "poses": poses,
                                   "times": []}
    images = test_images(ensemble_dir, a.timing_images)
    for _ in range(a.rounds):  # interleaved: every runtime in every round
        for r in results.values():
            ens = r["ensemble"]
            ens.heatmaps(images[0])  # warm-up of this round
            for x in images:
                t0 = time.perf_counter()
                ens.heatmaps(x)
                r["times"].append(time.perf_counter() - t0)

    base = results["torch", "float32"]
    t_base = statistics.median(base["times"])
    ok0, R0, t0 = base["poses"]
    n = len(ok0)
    cmd = "python benchmarks/bench_inference.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"# Ensemble inference by runtime: {ensemble_dir.name} ({len(base['ensemble'].members)} networks, "
          f"{len(base['ensemble'].landmark_ids)} landmarks, {base['ensemble'].image_size[0]}x"
          f"{base['ensemble'].image_size[1]}), {n} test images, CPU")
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; {a.rounds} rounds x {len(images)} images; command: `{cmd.strip()}`\n")
    print("| runtime | precision | network time per image (s) | vs eager float32 | recall 5 cm / 5 deg | "
          "recall 10 cm / 10 deg | detections equal | uv offset median / max (px) | same poses | "
          "largest pose difference | files (MB) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for (runtime, precision), r in results.items():
        t_net = statistics.median(r["times"])
        m = r["metrics"]
        det0, det = base["pred"]["detected"], r["pred"]["detected"]
        common = det0 & det
        offset = np.linalg.norm(base["pred"]["uv"] - r["pred"]["uv"], axis=-1)[common]
        if m is None:  # detections only (the contiguous layout): their agreement is the check
            accuracy = "- | - | "
            poses = "- | - | - |"
        else:
            ok, R, t = r["poses"]
            both = ok & ok0
            diffs = [pose_error(R[i], t[i], R0[i], t0[i]) for i in np.flatnonzero(both)]
            d_rot = max((d[0] for d in diffs), default=0.0)
            d_trans = max((d[1] for d in diffs), default=0.0)
            accuracy = (f"{m['recall_5cm_5deg']:.1%} ({round(m['recall_5cm_5deg'] * n)}/{n}) | "
                        f"{m['recall_10cm_10deg']:.1%} | ")
            poses = (f"{int((ok == ok0).sum())}/{n} | {d_rot:.2g} deg, {100 * d_trans:.2g} cm | "
                     f"{m['export_size_mb']:.1f} |")
        print(f"| {runtime} | {precision} | {t_net:.3f} | {t_base / t_net:.2f}x | {accuracy}"
              f"{(det0 == det).mean():.2%} | {np.median(offset) if len(offset) else 0:.2f} / "
              f"{offset.max() if len(offset) else 0:.1f} | {poses}")
    print(f"\nsettings of the ensemble (with --override): detection {detection['detection_method']}, window "
          f"{detection['window']}, detection threshold {detection['detection_threshold']}, RANSAC threshold "
          f"{settings.solver.ransac_threshold_px} px, weights v^{settings.solver.weight_exponent}; 'same poses': "
          "images localized by both or by neither; the pose difference is over the images both localized; "
          "'float32 contiguous': eager PyTorch in the NCHW layout (Ensemble(channels_last=False)), its detections "
          "only")


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ensemble", help="trained ensemble folder or training run (default: the newest in data/models)")
    p.add_argument("--runtimes", default=DEFAULT_RUNTIMES, help="comma list of runtime:precision")
    p.add_argument("--rounds", type=int, default=3, help="timing rounds (every runtime once per round)")
    p.add_argument("--timing-images", type=int, default=8, help="test images timed per round")
    p.add_argument("--override", action="append", default=[], help="a setting, e.g. solver.window=5")
    p.add_argument("--threads", type=int, default=None, help="torch (and runtime) threads; default: torch's")
    p.add_argument("--random", action="store_true", help="random-weights table: execution modes, detection, solver")
    p.add_argument("--members", type=int, default=8, help="--random: networks")
    p.add_argument("--landmarks", type=int, default=125, help="--random: landmarks per member")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=352)
    p.add_argument("--repeats", type=int, default=3, help="--random: timed repeats")
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="--random: device")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    if a.random:
        random_ensemble_table(a, argv)
    else:
        trained_ensemble_table(a, argv)


def timed(fn, repeats):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def synthetic_heatmaps(members, landmarks, R, t, K, size, ds, rng):
    """Heatmaps (per member) with a unit Gaussian at each visible landmark's projection (+1 px noise)."""
    w, h = size
    uv, z = project(landmarks, R, t, K)
    visible = (z > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    visible &= rng.random(len(landmarks)) < 0.5 / max(visible.mean(), 1e-3)
    outlier = rng.random(len(landmarks)) < 0.2
    uv = uv + rng.normal(0, 1.0, uv.shape)
    uv[outlier] = rng.uniform([0, 0], [w, h], (outlier.sum(), 2))
    yy, xx = np.mgrid[0 : h // ds, 0 : w // ds]
    maps = np.zeros((len(landmarks), h // ds, w // ds), np.float32)
    for i in np.flatnonzero(visible):
        u, v = uv[i] / ds
        maps[i] = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 2.5**2)) * (0.6 if outlier[i] else 1.0)
    heat = torch.from_numpy(maps)[None]
    per = len(landmarks) // members
    return [heat[:, k * per : (k + 1) * per] for k in range(members)]


def random_ensemble_table(a, argv):
    """The --random table: sequential vs batched members of a randomly initialised ensemble, detection, solver."""
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    N = a.members * a.landmarks
    members = [LandmarkDetectorModule(model={"architecture": "sldstar", "backbone": "tf_efficientnet_lite0"},
                                      landmark_ids=range(k * a.landmarks, (k + 1) * a.landmarks),
                                      landmarks_xyz=np.zeros((a.landmarks, 3)), image_size=(a.width, a.height))
               for k in range(a.members)]
    ens = Ensemble(members, a.device)
    x = torch.rand(1, 3, a.height, a.width)
    sync = torch.cuda.synchronize if ens.device.type == "cuda" else (lambda: None)

    def net(mode):
        def run():
            out = ens.heatmaps(x, mode)
            sync()
            return out
        return run

    net("sequential")(), net("batched")()  # warm-up (and cuDNN autotune on GPUs)
    t_seq, heat_seq = timed(net("sequential"), a.repeats)
    t_bat, heat_bat = timed(net("batched"), a.repeats)
    max_diff = max(float((s - b).abs().max()) for s, b in zip(heat_seq, heat_bat, strict=True))

    # Detection + solver on realistic heatmaps: landmarks spread in a room seen by a 640x352 camera.
    K = intrinsics_matrix(0.78 * a.width, 0.78 * a.width, a.width / 2, a.height / 2)
    landmarks = rng.uniform([-3, -3, 0], [3, 3, 2.6], (N, 3)) + np.array([0, 4.0, 0])
    R, tt = look_at([0, 0, 1.4], [0, 4, 1.3])
    heat = synthetic_heatmaps(a.members, landmarks, R, tt, K, (a.width, a.height), 8, rng)
    heat = [h.to(ens.device) for h in heat]

    def detect():
        dets = [extract_detections(h, 8) for h in heat]
        sync()
        return dets

    t_det, dets = timed(detect, a.repeats)
    peak = torch.cat([d.peak for d in dets], 1)[0].cpu().numpy()
    uv = torch.cat([d.uv for d in dets], 1)[0].cpu().numpy().astype(np.float64)
    mask = torch.cat([d.detected for d in dets], 1)[0].cpu().numpy()
    cfg = SolverConfig()
    t_sol, res = timed(lambda: solve_pose(uv[mask], landmarks[mask], K, detection_weights(peak[mask], 2.0), cfg),
                       a.repeats)
    overhead = (t_det + t_sol) / min(t_seq, t_bat)
    cmd = "python benchmarks/bench_inference.py " + " ".join(argv if argv is not None else sys.argv[1:])
    gpu = f" ({torch.cuda.get_device_name(ens.device)})" if ens.device.type == "cuda" else ""
    print(f"# Ensemble inference, {a.members} x {a.landmarks} SLD* at {a.width}x{a.height}, device {ens.device}{gpu}")
    print(f"machine: {platform.platform()}, {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads; command: `{cmd.strip()}`\n")
    print("| stage | median time per image (s) | note |\n|---|---|---|")
    print(f"| networks, sequential members | {t_seq:.4f} | baseline |")
    print(f"| networks, batched members (vmap) | {t_bat:.4f} | {t_seq / t_bat:.2f}x vs sequential; "
          f"max |diff| {max_diff:.1e} |")
    print(f"| detection extraction ({N} heatmaps) | {t_det:.4f} | |")
    print(f"| pose solver ({int(mask.sum())} detections) | {t_sol:.4f} | success={res.success}, "
          f"{res.num_inliers} inliers |")
    print(f"| end to end (fastest networks + detection + solver) | {min(t_seq, t_bat) + t_det + t_sol:.4f} | |")
    print(f"\noverhead outside the networks: {100 * overhead:.1f} % of network time (target <= 10 %)")


if __name__ == "__main__":
    main()
