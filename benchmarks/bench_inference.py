"""Ensemble inference per image: sequential vs batched members, detection extraction, pose solving, end to end.

    python benchmarks/bench_inference.py                       # 125 x 8 SLD* ensemble at 640 x 352
    python benchmarks/bench_inference.py --members 2 --landmarks 150 --repeats 3

Networks are randomly initialised (speed does not depend on the weights). Detection and solving run on
heatmaps that carry one Gaussian peak per visible landmark at its true projection plus noise, so the solver
sees a realistic number of matches (50 % of landmarks visible, 20 % of those outliers).
Prints a markdown table (median of --repeats runs) with the machine and this command.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time

import numpy as np
import torch

from sldstar.geometry import intrinsics_matrix, look_at, project
from sldstar.localization.detections import detection_weights, extract_detections
from sldstar.localization.ensemble import Ensemble
from sldstar.localization.solver import SolverConfig, solve_pose
from sldstar.models.lightning_module import LandmarkDetectorModule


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


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--members", type=int, default=8)
    p.add_argument("--landmarks", type=int, default=125, help="landmarks per member")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=352)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    a = p.parse_args(argv)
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
