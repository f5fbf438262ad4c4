"""Speed of sldstar.visibility.mesh_visibility vs a full-image ray-casting baseline.

Scene: a generated 10 x 8 x 3 m room with 20 boxes of furniture, every face subdivided (about 1M
triangles, the size of a TSDF mesh); landmarks sampled on its surface; cameras at random positions inside
the room looking at random targets, 1280 x 720 px, f = 900 px (Indoor-6-like).

mesh_visibility casts one ray per (landmark, image) pair that projects inside the image. The baseline is
what one would write first: render the full depth and normal image of every camera by ray casting all
1280 x 720 pixels, then look up the landmark pixels. It runs on a subset of the images and is
extrapolated linearly (its cost per image does not depend on the number of images); the table says so.

Reproduce (from the repository root):
    nice -n 10 python benchmarks/bench_visibility.py              # 1000 x 6000 and 300 x 1000
    python benchmarks/bench_visibility.py --sizes 200x100 --baseline-images 5   # quick check
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import open3d as o3d
import open3d.core as o3c

from sldstar.geometry import camera_center, intrinsics_matrix, look_at, project
from sldstar.visibility import MeshRaycaster, MeshVisibilityConfig, mesh_visibility

WIDTH, HEIGHT = 1280, 720
K = intrinsics_matrix(900.0, 900.0, 640.0, 360.0)
ROOM = np.array([10.0, 8.0, 3.0])


def room_mesh(rng: np.random.Generator, subdivisions: int = 6) -> o3d.geometry.TriangleMesh:
    """Room (normals inward) plus 20 boxes (normals outward), each face subdivided 4^subdivisions times."""
    room = o3d.geometry.TriangleMesh.create_box(*ROOM)
    room.triangles = o3d.utility.Vector3iVector(np.asarray(room.triangles)[:, ::-1].copy())
    meshes = [room]
    for _ in range(20):
        size = rng.uniform([0.4, 0.4, 0.4], [1.5, 1.5, 1.8])
        corner = rng.uniform([0.5, 0.5, 0.0], ROOM - size - [0.5, 0.5, ROOM[2] - size[2]])
        meshes.append(o3d.geometry.TriangleMesh.create_box(*size).translate(corner))
    mesh = o3d.geometry.TriangleMesh()
    for part in meshes:
        mesh += part.subdivide_midpoint(number_of_iterations=subdivisions)
    mesh.compute_vertex_normals()
    return mesh


def random_cameras(n: int, rng: np.random.Generator):
    Rs, ts = [], []
    while len(Rs) < n:
        eye = rng.uniform([0.3, 0.3, 0.8], ROOM - [0.3, 0.3, 0.8])
        target = rng.uniform([0.0, 0.0, 0.0], ROOM)
        if np.linalg.norm(target - eye) < 1.5:
            continue
        R, t = look_at(eye, target)
        Rs.append(R)
        ts.append(t)
    return np.stack(Rs), np.stack(ts)


def baseline_visibility(scene, landmarks, R, t, cfg: MeshVisibilityConfig):
    """Full-image baseline: ray cast every pixel of every camera, then test the landmark pixels."""
    u, v = np.meshgrid(np.arange(WIDTH) + 0.5, np.arange(HEIGHT) + 0.5)
    dirs_cam = (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T).astype(np.float32)  # z = 1
    vis = np.zeros((len(landmarks), len(R)), bool)
    cos_max = np.cos(np.radians(cfg.max_normal_angle_deg))
    for j in range(len(R)):
        C = camera_center(R[j], t[j])
        dirs = dirs_cam @ R[j].astype(np.float32)
        rays = np.concatenate([np.broadcast_to(C.astype(np.float32), dirs.shape), dirs], -1)
        hit = scene.cast_rays(o3c.Tensor(rays))
        depth = hit["t_hit"].numpy()  # z-depth image, (H, W)
        normal = hit["primitive_normals"].numpy()  # (H, W, 3)
        uv, z = project(landmarks, R[j], t[j], K)
        inside = (z > cfg.min_depth_m) & (uv[:, 0] >= 0) & (uv[:, 0] < WIDTH) & (uv[:, 1] >= 0) & (uv[:, 1] < HEIGHT)
        idx = np.flatnonzero(inside)
        px, py = uv[idx, 0].astype(np.int64), uv[idx, 1].astype(np.int64)
        depth_ok = np.abs(depth[py, px] - z[idx]) <= cfg.depth_tolerance(z[idx])
        to_cam = C - landmarks[idx]
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        facing = np.sum(normal[py, px] * to_cam, axis=1) >= cos_max
        vis[idx, j] = depth_ok & facing
    return vis


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next(line.split(":", 1)[1].strip() for line in fh if line.startswith("model name"))
    except (OSError, StopIteration):
        pass
    return (f"{cpu}, {len(os.sched_getaffinity(0))} usable cores, Python {platform.python_version()}, "
            f"open3d {o3d.__version__}, numpy {np.__version__}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", nargs="+", default=["1000x6000", "300x1000"],
                        help="landmarks x images to time (default: 1000x6000 300x1000)")
    parser.add_argument("--baseline-images", type=int, default=12,
                        help="images the full-image baseline really runs on (then extrapolated)")
    parser.add_argument("--subdivisions", type=int, default=6, help="mesh face subdivisions (6: ~1M triangles)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    sizes = [tuple(int(v) for v in s.lower().split("x")) for s in args.sizes]

    rng = np.random.default_rng(args.seed)
    mesh = room_mesh(rng, args.subdivisions)
    n_max = max(n for n, _ in sizes)
    m_max = max(m for _, m in sizes)
    o3d.utility.random.seed(args.seed)
    landmarks_all = np.asarray(mesh.sample_points_uniformly(number_of_points=n_max).points)
    R_all, t_all = random_cameras(m_max, rng)
    cfg = MeshVisibilityConfig()

    t0 = time.perf_counter()
    caster = MeshRaycaster(mesh)
    build_s = time.perf_counter() - t0

    rows = []
    for n, m in sizes:
        X, R, t = landmarks_all[:n], R_all[:m], t_all[:m]
        t0 = time.perf_counter()
        vis = mesh_visibility(caster, X, K, R, t, WIDTH, HEIGHT, cfg)
        ours_s = time.perf_counter() - t0
        rows.append((f"{n} x {m}", "mesh_visibility (landmark rays)", ours_s, n * m / ours_s,
                     f"measured; {vis.mean() * 100:.1f} % visible"))

        nb = min(args.baseline_images, m)
        t0 = time.perf_counter()
        base = baseline_visibility(caster.scene, X, R[:nb], t[:nb], cfg)
        base_s = (time.perf_counter() - t0) * m / nb
        agree = np.mean(base == vis[:, :nb]) * 100
        rows.append((f"{n} x {m}", "baseline (full-image ray cast)", base_s, n * m / base_s,
                     f"extrapolated from {nb} images; agrees with ours on {agree:.2f} % of pairs"))

    print(f"## mesh_visibility benchmark\n\nMachine: {machine()}\n")
    print(f"Mesh: {len(mesh.triangles)} triangles ({build_s:.2f} s to build the ray-casting scene, not "
          f"included below); images {WIDTH} x {HEIGHT}.\n")
    print("| landmarks x images | method | time (s) | landmark-image pairs / s | note |")
    print("|---|---|---|---|---|")
    for size, method, secs, rate, note in rows:
        print(f"| {size} | {method} | {secs:.2f} | {rate:,.0f} | {note} |")
    print(f"\nReproduce: `{' '.join(['python', 'benchmarks/bench_visibility.py', *(argv or sys.argv[1:])])}`")


if __name__ == "__main__":
    main()
