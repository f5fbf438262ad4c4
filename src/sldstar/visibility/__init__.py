"""Landmark visibility labels: depth alignment to SfM, TSDF mesh, mesh ray-cast visibility, the official
depth + normal procedure, and label-quality metrics.

Pipeline (paper "Landmark Visibility Estimation", docs/official_code.md §3)::

    align_depths(mono depth, SfM observations) -> per-image affine (a, b), kept images
    fuse_tsdf(a * d_mono + b of the kept images)   -> mesh (write_mesh / read_mesh)
    mesh_visibility(mesh, landmarks, cameras)      -> (N, M) bool      [label source 'mesh']
    sfm_depth_visibility(sfm_vis, ..., depth)      -> (N, M) bool, normals   [label source 'sfm_depth']
    label_quality(pred, truth) / quality_table     -> comparison

Inputs are plain arrays and a depth-loader callable ``j -> (H, W) array | None``; nothing here reads a scene.
"""

from sldstar.visibility.depth_alignment import (
    Cameras,
    DepthAlignmentConfig,
    DepthAlignmentResult,
    DepthDataError,
    align_depths,
    apply_alignment,
    as_cameras,
    fit_affine_depth,
    sample_depth_bilinear,
    track_length_mask,
    try_load_depth,
)
from sldstar.visibility.mesh_visibility import MeshRaycaster, MeshVisibilityConfig, mesh_visibility
from sldstar.visibility.quality import label_quality, quality_table
from sldstar.visibility.sfm_depth import SfmDepthConfig, sfm_depth_visibility, window_plane_normals
from sldstar.visibility.tsdf import MeshError, fuse_tsdf, read_mesh, write_mesh

__all__ = [
    "Cameras",
    "DepthAlignmentConfig",
    "DepthAlignmentResult",
    "DepthDataError",
    "MeshError",
    "MeshRaycaster",
    "MeshVisibilityConfig",
    "SfmDepthConfig",
    "align_depths",
    "apply_alignment",
    "as_cameras",
    "fit_affine_depth",
    "fuse_tsdf",
    "label_quality",
    "mesh_visibility",
    "quality_table",
    "read_mesh",
    "sample_depth_bilinear",
    "sfm_depth_visibility",
    "track_length_mask",
    "try_load_depth",
    "window_plane_normals",
    "write_mesh",
]
