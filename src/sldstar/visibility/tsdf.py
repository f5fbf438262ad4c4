"""TSDF fusion of metric depth maps into a triangle mesh (paper: "TSDF fusion + isosurface", docs/official_code.md §3).

Uses ``open3d.t.geometry.VoxelBlockGrid`` (a sparse voxel-block hash map that grows as needed). The legacy
``ScalableTSDFVolume`` is deliberately not used: it returns an empty mesh in open3d 0.20.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import open3d as o3d
import open3d.core as o3c
from tqdm import tqdm

from sldstar.geometry import scale_intrinsics
from sldstar.io_utils import atomic_path
from sldstar.visibility.depth_alignment import DepthDataError, DepthLoader, as_cameras, try_load_depth

# Initial number of 16^3 voxel blocks (32 KiB each for tsdf + weight; allocating costs time, so start
# small): the hash map rehashes (grows) when full.
_INITIAL_BLOCKS = 1024
_BLOCK_RESOLUTION = 16


class MeshError(ValueError):
    """A mesh is empty or cannot be read / written."""


def fuse_tsdf(load_depth_metric: DepthLoader, K, R, t, width, height, frames: Sequence[int],
              voxel_size: float = 0.02, sdf_trunc: float = 0.08, depth_max: float = 6.0,
              device: str = "CPU:0", progress: bool = True, weight_threshold: float = 3.0,
              load_color: Callable[[int], np.ndarray] | None = None) -> o3d.geometry.TriangleMesh:
    """Fuse the metric depth maps of ``frames`` into a mesh with per-vertex normals.

    Args:
        load_depth_metric: ``j -> (H, W)`` metric depth in metres (0 = no depth) or None (no file).
        K, R, t: (M, 3, 3), (M, 3, 3), (M, 3) intrinsics and cam_from_world poses of all images.
        width, height: image sizes in pixels, (M,) or scalars. A depth map of another resolution is fused
            with K rescaled to its grid.
        frames: global indices of the images to fuse (e.g. ``DepthAlignmentResult.kept_frames``).
        voxel_size, sdf_trunc, depth_max: metres; the truncation is ``sdf_trunc`` (= voxel_size x multiplier).
        device: open3d device string, "CPU:0" or "CUDA:0".
        weight_threshold: minimum accumulated weight (about: number of observing frames) of an extracted
            surface voxel.
        load_color: optional ``j -> (H, W, 3) uint8`` image; if given, the mesh gets vertex colours.
    Raises:
        DepthDataError if no frame has a depth map; MeshError if the fused mesh is empty.
    """
    if not (voxel_size > 0 and sdf_trunc > voxel_size and depth_max > 0):
        raise ValueError(f"need voxel_size > 0, sdf_trunc > voxel_size, depth_max > 0; got {voxel_size}, "
                         f"{sdf_trunc}, {depth_max}")
    cams = as_cameras(K, R, t, width, height, require_size=True)
    frames = np.asarray(frames, dtype=np.int64).reshape(-1)
    if len(frames) == 0:
        raise DepthDataError("no frames to fuse (is every image dropped by the depth alignment?)")
    if frames.min() < 0 or frames.max() >= cams.num_images:
        raise ValueError(f"frames must be image indices in [0, {cams.num_images})")
    dev = o3c.Device(device)
    names, dtypes, channels = ["tsdf", "weight"], [o3c.float32, o3c.float32], [1, 1]
    if load_color is not None:
        names.append("color")
        dtypes.append(o3c.float32)
        channels.append(3)
    grid = o3d.t.geometry.VoxelBlockGrid(names, dtypes, channels, voxel_size=voxel_size,
                                          block_resolution=_BLOCK_RESOLUTION, block_count=_INITIAL_BLOCKS,
                                          device=dev)
    trunc_multiplier = sdf_trunc / voxel_size
    iterator = frames
    if progress:
        iterator = tqdm(frames, desc="TSDF fusion", unit="img")
    fused = empty = 0
    for j in iterator:
        depth = try_load_depth(load_depth_metric, int(j))
        if depth is None:
            continue
        usable = np.isfinite(depth) & (depth > 0)
        if not np.any(usable & (depth < depth_max)):
            empty += 1  # open3d aborts on a frame that touches no voxel block
            continue
        depth = np.ascontiguousarray(np.where(usable, depth, 0.0), dtype=np.float32)
        h, w = depth.shape
        intrinsic = scale_intrinsics(cams.K[j], w / cams.width[j], h / cams.height[j])  # depth-map grid
        extrinsic = np.eye(4)
        extrinsic[:3, :3], extrinsic[:3, 3] = cams.R[j], cams.t[j]
        intrinsic_t = o3c.Tensor(intrinsic, o3c.float64)
        extrinsic_t = o3c.Tensor(extrinsic, o3c.float64)
        depth_img = o3d.t.geometry.Image(o3c.Tensor(depth)).to(dev)
        blocks = grid.compute_unique_block_coordinates(depth_img, intrinsic_t, extrinsic_t, 1.0, depth_max,
                                                       trunc_multiplier)
        if load_color is None:
            grid.integrate(blocks, depth_img, intrinsic_t, extrinsic_t, 1.0, depth_max, trunc_multiplier)
        else:
            color = np.asarray(load_color(int(j)))
            if color.shape[:2] != (h, w) or color.ndim != 3 or color.shape[2] != 3:
                raise ValueError(f"colour image of frame {j} must be ({h}, {w}, 3) like its depth map, "
                                 f"got {color.shape}")
            color_img = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(color, np.float32) / 255.0)).to(dev)
            grid.integrate(blocks, depth_img, color_img, intrinsic_t, intrinsic_t, extrinsic_t, 1.0, depth_max,
                           trunc_multiplier)
        fused += 1
    if fused == 0 and empty == 0:
        raise DepthDataError(f"none of the {len(frames)} frames to fuse has a depth map")
    if fused == 0:
        raise MeshError(f"empty mesh: none of the {empty} depth maps has a valid pixel (0 < d < depth_max = "
                        f"{depth_max} m)")
    mesh = grid.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
    if len(mesh.triangles) == 0:
        raise MeshError(f"TSDF fusion of {fused} depth maps gave an empty mesh (voxel_size={voxel_size} m, "
                        f"depth_max={depth_max} m, weight_threshold={weight_threshold}): are the depths metric "
                        "and the poses cam_from_world?")
    mesh.compute_vertex_normals()
    return mesh


def write_mesh(mesh: o3d.geometry.TriangleMesh, path: str | os.PathLike) -> None:
    """Write a mesh atomically (a temp file with the same suffix, e.g. .ply, then rename)."""
    if len(mesh.triangles) == 0:
        raise MeshError(f"refusing to write an empty mesh to {path}")
    with atomic_path(path) as tmp:
        if not o3d.io.write_triangle_mesh(str(tmp), mesh):
            raise MeshError(f"open3d could not write a mesh to {path} (unsupported suffix {Path(path).suffix!r}?)")


def read_mesh(path: str | os.PathLike) -> o3d.geometry.TriangleMesh:
    """Read a triangle mesh (vertex normals computed if the file has none)."""
    path = Path(path)
    if not path.is_file():
        raise MeshError(f"{path}: mesh file does not exist")
    mesh = o3d.io.read_triangle_mesh(str(path))
    if len(mesh.triangles) == 0:
        raise MeshError(f"{path}: no triangles read (empty or not a mesh file)")
    if not mesh.has_vertex_normals():
        mesh.compute_vertex_normals()
    return mesh
