"""Tests of sldstar.visibility on a synthetic box room (4 x 3 x 2.5 m) with an occluding box in the middle.

Ground truth comes from independent computations: depth maps and visibility by ray casting the exact
room mesh with open3d (visibility by casting from the landmark towards the camera, the reverse of what
mesh_visibility does), and a loop-by-loop port of the official code for the sfm_depth compat mode.
"""

from __future__ import annotations

import numpy as np
import open3d as o3d
import open3d.core as o3c
import pytest

from sldstar.geometry import camera_center, intrinsics_matrix, look_at, resized_size, scale_intrinsics
from sldstar.visibility import (
    DepthAlignmentConfig,
    DepthDataError,
    MeshError,
    MeshRaycaster,
    MeshVisibilityConfig,
    SfmDepthConfig,
    align_depths,
    apply_alignment,
    as_cameras,
    fuse_tsdf,
    label_quality,
    mesh_visibility,
    quality_table,
    read_mesh,
    sample_depth_bilinear,
    sfm_depth_visibility,
    track_length_mask,
    write_mesh,
)

W, H = 160, 120
K0 = intrinsics_matrix(120.0, 120.0, 80.0, 60.0)
ROOM = (np.zeros(3), np.array([4.0, 3.0, 2.5]))
OCCLUDER = (np.array([1.6, 1.1, 0.0]), np.array([2.4, 1.9, 1.2]))
TRUE_A, TRUE_B = 1.7, -1.0  # metric = a * mono + b


# ----------------------------------------------------------------------------------------------
# Synthetic scene
# ----------------------------------------------------------------------------------------------


def make_box(lo, hi, inward: bool) -> o3d.geometry.TriangleMesh:
    """Axis-aligned box with 4 own vertices per face (so vertex normals equal face normals)."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    verts, tris = [], []
    for axis in range(3):
        for side, value in ((-1, lo[axis]), (1, hi[axis])):
            u, v = [a for a in range(3) if a != axis]
            quad = []
            for cu, cv in ((lo[u], lo[v]), (hi[u], lo[v]), (hi[u], hi[v]), (lo[u], hi[v])):
                p = np.zeros(3)
                p[axis], p[u], p[v] = value, cu, cv
                quad.append(p)
            base = len(verts)
            verts += quad
            # Orient so the normal points outward (side) or inward (-side).
            normal = np.cross(quad[1] - quad[0], quad[2] - quad[0])
            want = side * (-1 if inward else 1)
            order = [0, 1, 2, 0, 2, 3] if np.sign(normal[axis]) == want else [0, 2, 1, 0, 3, 2]
            tris += [[base + order[0], base + order[1], base + order[2]],
                     [base + order[3], base + order[4], base + order[5]]]
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.array(verts)),
                                     o3d.utility.Vector3iVector(np.array(tris)))
    mesh.compute_vertex_normals()
    return mesh


def true_mesh() -> o3d.geometry.TriangleMesh:
    mesh = make_box(*ROOM, inward=True) + make_box(*OCCLUDER, inward=False)
    mesh.compute_vertex_normals()
    mesh.compute_triangle_normals()
    return mesh


def render_depth(scene, K, R, t, w=W, h=H) -> np.ndarray:
    """z-depth (h, w) by ray casting through pixel centres (index + 0.5, COLMAP convention); 0 = no hit."""
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    dirs_cam = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T  # z component 1: t_hit = z depth
    dirs = dirs_cam @ R  # R^T d
    origin = np.broadcast_to(camera_center(R, t), dirs.shape)
    t_hit = scene.cast_rays(o3c.Tensor(np.concatenate([origin, dirs], -1).astype(np.float32)))["t_hit"].numpy()
    return np.where(np.isfinite(t_hit), t_hit, 0.0)


def surface_point_at_pixel(scene, R, t, uv) -> np.ndarray:
    """(1, 3) first surface point seen at pixel uv (COLMAP coordinates) of camera (R, t)."""
    C = camera_center(R, t)
    d = R.T @ (np.linalg.inv(K0) @ np.array([*uv, 1.0]))
    s = scene.cast_rays(o3c.Tensor(np.concatenate([C, d])[None].astype(np.float32)))["t_hit"].numpy()[0]
    return (C + s * d)[None]


def sample_surface(mesh, n, rng):
    """n uniform points on the mesh surface with their face normals."""
    V, T = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    tri = V[T]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    pick = rng.choice(len(T), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    pts = ((1 - s)[:, None] * tri[pick, 0] + (s * (1 - r2))[:, None] * tri[pick, 1]
           + (s * r2)[:, None] * tri[pick, 2])
    return pts, np.asarray(mesh.triangle_normals)[pick]


def brute_force_visibility(scene, points, normals, K, R, t, w, h, min_depth=0.1, max_angle=80.0):
    """Reference (N, M) visibility: in front, inside, nothing between the point and the camera (ray cast
    from the point towards the camera), true face normal within max_angle of the point->camera direction."""
    n, m = len(points), len(R)
    vis = np.zeros((n, m), bool)
    for j in range(m):
        C = camera_center(R[j], t[j])
        p_cam = points @ R[j].T + t[j]
        z = p_cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x = K[j][0, 0] * p_cam[:, 0] / z + K[j][0, 2]
            y = K[j][1, 1] * p_cam[:, 1] / z + K[j][1, 2]
        inside = (z > min_depth) & (x >= 0) & (x < w[j]) & (y >= 0) & (y < h[j])
        to_cam = C - points
        dist = np.linalg.norm(to_cam, axis=1)
        unit = to_cam / dist[:, None]
        origin = points + 1e-4 * unit
        hit = scene.cast_rays(o3c.Tensor(np.concatenate([origin, to_cam], 1).astype(np.float32)))["t_hit"].numpy()
        free = ~(hit < 1.0 - 1e-3)
        facing = np.sum(normals * unit, axis=1) >= np.cos(np.radians(max_angle))
        vis[:, j] = inside & free & facing
    return vis


class Room:
    """Everything the tests need, built once per module."""

    def __init__(self):
        rng = np.random.default_rng(7)
        self.mesh = true_mesh()
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(self.mesh))
        Rs, ts = [], []
        while len(Rs) < 40:
            eye = np.array([rng.uniform(0.3, 3.7), rng.uniform(0.3, 2.7), rng.uniform(0.6, 2.0)])
            if np.all((eye > OCCLUDER[0] - 0.3) & (eye < OCCLUDER[1] + 0.3)):
                continue
            target = np.array([rng.uniform(0, 4), rng.uniform(0, 3), rng.uniform(0.2, 2.2)])
            if np.linalg.norm(target - eye) < 1.0:
                continue
            R, t = look_at(eye, target)
            Rs.append(R)
            ts.append(t)
        self.R, self.t = np.stack(Rs), np.stack(ts)
        self.M = len(self.R)
        self.K = np.broadcast_to(K0, (self.M, 3, 3)).copy()
        self.width, self.height = np.full(self.M, W), np.full(self.M, H)
        self.depth = [render_depth(self.scene, K0, R, t) for R, t in zip(self.R, self.t, strict=True)]
        # Mono depth: (true - b) / a + noise; image 0 gets a non-affine warp (scale drifting by +-20 %
        # across the image, like a monocular network's low-frequency error).
        noise = [rng.normal(0, 0.001, (H, W)) for _ in range(self.M)]
        self.mono = [np.where(d > 0, (d - TRUE_B) / TRUE_A + e, 0.0) for d, e in zip(self.depth, noise, strict=True)]
        drift = 1.0 + 0.4 * (np.arange(W) / W - 0.5)
        self.mono[0] = self.mono[0] * drift[None, :]
        # Synthetic SfM: 1200 surface points, observed where truly visible, keypoints with 0.1 px noise.
        self.sfm_xyz, self.sfm_normals = sample_surface(self.mesh, 1200, rng)
        self.sfm_vis = brute_force_visibility(self.scene, self.sfm_xyz, self.sfm_normals, self.K, self.R, self.t,
                                              self.width, self.height)
        pt, fr = np.nonzero(self.sfm_vis)
        p_cam = np.einsum("tij,tj->ti", self.R[fr], self.sfm_xyz[pt]) + self.t[fr]
        uv = p_cam[:, :2] / p_cam[:, 2:3] * np.diag(K0)[:2] + K0[:2, 2]
        keep = np.ones(len(fr), bool)
        first_obs = np.flatnonzero(fr == 1)
        assert len(first_obs) > 20
        keep[first_obs[10:]] = False  # image 1 keeps 10 observations: 'too few points'
        self.obs_point, self.obs_frame = pt[keep], fr[keep]
        self.obs_xy = uv[keep] + rng.normal(0, 0.1, (keep.sum(), 2))
        self.obs_xyz = self.sfm_xyz[self.obs_point]

    def load_mono(self, j):
        if j == 2:
            raise FileNotFoundError(f"depth of image {j}")
        return self.mono[j]


@pytest.fixture(scope="module")
def room():
    return Room()


@pytest.fixture(scope="module")
def alignment(room):
    return align_depths(room.load_mono, room.K, room.R, room.t, room.obs_frame, room.obs_xy, room.obs_xyz,
                        DepthAlignmentConfig(min_points_per_image=20))


@pytest.fixture(scope="module")
def fused_mesh(room, alignment):
    def load_metric(j):
        return apply_alignment(room.load_mono(j), alignment.scale[j], alignment.shift[j])

    return fuse_tsdf(load_metric, room.K, room.R, room.t, W, H, alignment.kept_frames, progress=False)


# ----------------------------------------------------------------------------------------------
# Depth alignment
# ----------------------------------------------------------------------------------------------


def test_bilinear_sampling_uses_colmap_pixel_centres():
    depth = np.arange(12, dtype=float).reshape(3, 4) + 1.0  # value = 1 + 4 row + col
    xy = np.array([[0.5, 0.5], [1.5, 2.5], [1.0, 1.0], [3.9, 0.7], [4.1, 1.0], [2.0, -0.2]])
    got = sample_depth_bilinear(depth, xy)
    # At (x, y) the index is (x - 0.5, y - 0.5), clamped within the half-pixel border, NaN outside.
    np.testing.assert_allclose(got[:4], [1.0, 1 + 4 * 2 + 1, 1 + 4 * 0.5 + 0.5, 1 + 4 * 0.2 + 3])
    assert np.isnan(got[4]) and np.isnan(got[5])
    depth[0, 0] = 0.0  # a "no depth" neighbour makes the sample unusable
    assert np.isnan(sample_depth_bilinear(depth, np.array([[0.9, 0.9]]))[0])


def test_align_depths_recovers_affine_and_flags_bad_images(room, alignment):
    good = np.arange(3, room.M)
    assert alignment.kept[good].mean() > 0.9
    kept = alignment.kept_frames
    assert np.all(kept >= 3)
    assert np.all(np.abs(alignment.scale[kept] / TRUE_A - 1) < 0.01)
    assert np.all(np.abs(alignment.shift[kept] / TRUE_B - 1) < 0.01)
    assert np.all(np.abs(alignment.shift[kept] - TRUE_B) < 0.01)  # metres
    assert np.median(alignment.mean_residual_m[kept]) < 0.01  # mixed-depth samples at edges add a few mm
    assert alignment.reason[0].startswith("residual ") and alignment.reason[0].endswith(" m > 0.05 m")
    assert alignment.mean_residual_m[0] > 0.05
    assert alignment.reason[1] == "too few points" and alignment.num_points[1] == 10
    assert alignment.reason[2] == "no depth file"
    assert set(alignment.reason[kept]) == {"ok"}
    assert alignment.summary()["no depth file"] == 1


def test_align_depths_is_robust_to_outlier_observations(room):
    # Corrupt 25 % of the SfM depths of image 5 by +-1 m: RANSAC must still find a, b.
    sel = np.flatnonzero(room.obs_frame == 5)
    rng = np.random.default_rng(1)
    bad = rng.choice(sel, len(sel) // 4, replace=False)
    xyz = room.obs_xyz.copy()
    C = camera_center(room.R[5], room.t[5])
    ray = (xyz[bad] - C) / np.linalg.norm(xyz[bad] - C, axis=1, keepdims=True)
    xyz[bad] += ray * rng.choice([-1.0, 1.0], len(bad))[:, None]  # along the ray: same pixel, other depth
    mask = room.obs_frame == 5
    res = align_depths(room.load_mono, room.K, room.R, room.t, room.obs_frame, room.obs_xy, xyz,
                       DepthAlignmentConfig(max_mean_residual_m=1.0), obs_mask=mask)
    assert res.kept[5] and res.kept.sum() == 1  # the mask removed every other image's observations
    assert abs(res.scale[5] / TRUE_A - 1) < 0.01 and abs(res.shift[5] / TRUE_B - 1) < 0.01
    assert res.num_inliers[5] <= len(sel) - len(bad)


def test_align_depths_resamples_depth_of_another_resolution_to_the_image(room):
    mask = room.obs_frame == 4
    half = {4: room.mono[4][::2, ::2]}  # half-resolution depth, resampled to W x H before sampling
    res = align_depths(lambda j: half.get(j), room.K, room.R, room.t, room.obs_frame, room.obs_xy, room.obs_xyz,
                       DepthAlignmentConfig(max_mean_residual_m=0.1, inlier_threshold_m=0.1), obs_mask=mask,
                       width=W, height=H)
    assert res.kept[4] and abs(res.scale[4] / TRUE_A - 1) < 0.03


def test_align_depths_without_any_depth_file_raises(room):
    def missing(j):
        raise FileNotFoundError(j)

    with pytest.raises(DepthDataError, match="no depth map could be loaded"):
        align_depths(missing, room.K, room.R, room.t, room.obs_frame, room.obs_xy, room.obs_xyz)


def test_align_depths_rejects_bad_shapes(room):
    with pytest.raises(ValueError, match="obs_xy"):
        align_depths(room.load_mono, room.K, room.R, room.t, room.obs_frame, room.obs_xy[:5], room.obs_xyz)
    with pytest.raises(ValueError, match="t must have shape"):
        as_cameras(room.K, room.R, room.t[:3])


def test_track_length_mask_counts_distinct_images():
    point = np.array([7, 7, 7, 3, 3, 9])
    frame = np.array([0, 1, 1, 0, 2, 5])  # point 7: images {0, 1}; point 3: {0, 2}; point 9: {5}
    np.testing.assert_array_equal(track_length_mask(point, frame, 2), [1, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(track_length_mask(point, frame, 3), [0, 0, 0, 0, 0, 0])


def test_apply_alignment_marks_invalid_pixels():
    out = apply_alignment(np.array([[1.0, 0.0], [np.nan, 0.1]]), 2.0, -0.5)
    np.testing.assert_allclose(out, [[1.5, 0.0], [0.0, 0.0]])  # 2 * 0.1 - 0.5 < 0 -> invalid
    assert out.dtype == np.float32


# ----------------------------------------------------------------------------------------------
# TSDF mesh
# ----------------------------------------------------------------------------------------------


def test_fuse_tsdf_mesh_lies_on_true_surface(room, fused_mesh):
    V = np.asarray(fused_mesh.vertices)
    assert len(fused_mesh.triangles) > 1000 and fused_mesh.has_vertex_normals()
    closest = room.scene.compute_closest_points(o3c.Tensor(V.astype(np.float32)))
    dist = np.linalg.norm(closest["points"].numpy() - V, axis=1)
    assert np.median(dist) < 0.02 and np.percentile(dist, 90) < 0.04
    # Normals point into free space like the true mesh's (room inward, occluder outward).
    true_n = closest["primitive_normals"].numpy()
    assert np.mean(np.sum(true_n * np.asarray(fused_mesh.vertex_normals), axis=1) > 0.5) > 0.95


def test_mesh_roundtrip_and_errors(fused_mesh, tmp_path):
    path = tmp_path / "mesh" / "scene.ply"
    write_mesh(fused_mesh, path)
    assert [p.name for p in path.parent.iterdir()] == ["scene.ply"]  # no temp file left
    back = read_mesh(path)
    assert len(back.triangles) == len(fused_mesh.triangles) and back.has_vertex_normals()
    with pytest.raises(MeshError, match="does not exist"):
        read_mesh(tmp_path / "missing.ply")
    with pytest.raises(MeshError, match="empty"):
        write_mesh(o3d.geometry.TriangleMesh(), tmp_path / "empty.ply")


def test_fuse_tsdf_errors(room):
    zeros = np.zeros((H, W), np.float32)
    with pytest.raises(MeshError, match="empty mesh"):
        fuse_tsdf(lambda j: zeros, room.K, room.R, room.t, W, H, [3, 4], progress=False)
    with pytest.raises(DepthDataError, match="none of the 2 frames"):
        fuse_tsdf(lambda j: None, room.K, room.R, room.t, W, H, [3, 4], progress=False)
    with pytest.raises(DepthDataError, match="no frames"):
        fuse_tsdf(lambda j: zeros, room.K, room.R, room.t, W, H, [], progress=False)


def test_fuse_tsdf_rescales_intrinsics_for_low_resolution_depth(room):
    frames = np.arange(3, 23)
    mesh = fuse_tsdf(lambda j: room.depth[j][::2, ::2].astype(np.float32), room.K, room.R, room.t, W, H,
                     frames, voxel_size=0.04, sdf_trunc=0.16, progress=False)
    V = np.asarray(mesh.vertices)
    dist = np.linalg.norm(room.scene.compute_closest_points(o3c.Tensor(V.astype(np.float32)))["points"].numpy()
                          - V, axis=1)
    assert np.median(dist) < 0.02


def test_fuse_tsdf_with_colour(room):
    colour = np.zeros((H, W, 3), np.uint8)
    colour[..., 0] = 200  # uniform red
    mesh = fuse_tsdf(lambda j: room.depth[j].astype(np.float32), room.K, room.R, room.t, W, H, np.arange(3, 6),
                     voxel_size=0.05, sdf_trunc=0.2, progress=False, weight_threshold=1.0,
                     load_color=lambda j: colour)
    np.testing.assert_allclose(np.median(np.asarray(mesh.vertex_colors), axis=0), [200 / 255, 0, 0], atol=0.02)
    with pytest.raises(ValueError, match="colour image of frame 3"):
        fuse_tsdf(lambda j: room.depth[j], room.K, room.R, room.t, W, H, [3], progress=False,
                  load_color=lambda j: colour[:10])


# ----------------------------------------------------------------------------------------------
# Mesh visibility
# ----------------------------------------------------------------------------------------------


def test_mesh_visibility_constructed_cases(room):
    # Camera at x = 0.5 looking along +x at the far wall (x = 4) through the occluder.
    R, t = look_at([0.5, 1.5, 0.8], [4.0, 1.5, 0.8])
    outside_R, outside_t = look_at([-1.0, 1.5, 1.2], [0.0, 1.5, 1.2])  # outside the room, facing wall x = 0
    landmarks = np.array([
        [4.0, 1.5, 0.6],   # far wall behind the occluder: occluded
        [4.0, 0.4, 2.2],   # far wall, above and beside the occluder: visible
        [0.0, 1.5, 1.0],   # wall behind the camera: behind
        [2.0, 0.0, 1.0],   # side wall, projects far outside the image
        [0.0, 1.3, 1.2],   # wall x = 0 seen from outside the room: back-facing for the outside camera
        [1.6, 1.5, 0.6],   # occluder front face: visible
    ])
    Ks = np.stack([K0, K0])
    vis = mesh_visibility(room.mesh, landmarks, Ks, np.stack([R, outside_R]), np.stack([t, outside_t]), W, H)
    np.testing.assert_array_equal(vis[:, 0], [False, True, False, False, False, True])
    np.testing.assert_array_equal(vis[:, 1], [False, False, False, False, False, False])
    # The same point seen from inside the room is visible (only the facing test differs).
    R_in, t_in = look_at([1.0, 1.3, 1.2], [0.0, 1.3, 1.2])
    assert mesh_visibility(room.mesh, landmarks[4:5], K0, R_in[None], t_in[None], W, H)[0, 0]
    # A grazing view (about 84 deg from the wall normal) fails the 80 deg normal test, passes at 89 deg.
    R_g, t_g = look_at([0.3, 0.1, 1.0], [0.3, 3.0, 1.0])
    graze = np.array([[0.0, 2.95, 1.0]])
    assert not mesh_visibility(room.mesh, graze, K0, R_g[None], t_g[None], W, H)[0, 0]
    assert mesh_visibility(room.mesh, graze, K0, R_g[None], t_g[None], W, H,
                           MeshVisibilityConfig(max_normal_angle_deg=89.0))[0, 0]


def test_mesh_visibility_matches_brute_force_on_true_mesh(room):
    rng = np.random.default_rng(3)
    points, normals = sample_surface(room.mesh, 300, rng)
    truth = brute_force_visibility(room.scene, points, normals, room.K, room.R, room.t, room.width, room.height)
    caster = MeshRaycaster(room.mesh)
    vis = mesh_visibility(caster, points, room.K, room.R, room.t, room.width, room.height, chunk=1000)
    assert truth.sum() > 1000
    assert np.mean(vis == truth) > 0.995
    q = label_quality(vis, truth)
    assert q["precision"] > 0.99 and q["recall"] > 0.99
    # The chunk size only changes the batching.
    np.testing.assert_array_equal(vis, mesh_visibility(caster, points, room.K, room.R, room.t, W, H, chunk=97))


def test_mesh_visibility_on_fused_mesh_is_precise(room, fused_mesh):
    rng = np.random.default_rng(4)
    points, normals = sample_surface(room.mesh, 400, rng)
    truth = brute_force_visibility(room.scene, points, normals, room.K, room.R, room.t, room.width, room.height)
    vis = mesh_visibility(fused_mesh, points, room.K, room.R, room.t, room.width, room.height)
    q = label_quality(vis, truth)
    assert q["precision"] >= 0.95 and q["recall"] >= 0.8


def test_mesh_visibility_margin_and_errors(room):
    R, t = look_at([0.5, 1.5, 0.8], [4.0, 1.5, 0.8])
    point = surface_point_at_pixel(room.scene, R, t, [3.0, 60.0])  # 3 px from the left border
    assert mesh_visibility(room.mesh, point, K0, R[None], t[None], W, H)[0, 0]
    assert not mesh_visibility(room.mesh, point, K0, R[None], t[None], W, H, MeshVisibilityConfig(margin_px=5))[0, 0]
    with pytest.raises(MeshError, match="empty mesh"):
        mesh_visibility(o3d.geometry.TriangleMesh(), point, K0, R[None], t[None], W, H)
    with pytest.raises(ValueError, match="landmarks"):
        mesh_visibility(room.mesh, point[:, :2], K0, R[None], t[None], W, H)


# ----------------------------------------------------------------------------------------------
# The official depth + normal procedure (sfm_depth)
# ----------------------------------------------------------------------------------------------


def official_reference(sfm_vis, X, K, R, t, width, height, depth, cfg):
    """Loop-by-loop port of utils/generate_visibility_depth_normal.py (3dv24 ``extract``), generalised to any image
    size and window; depth[j] is None for an image without a depth file."""
    n, m = sfm_vis.shape
    vis_depth = sfm_vis.copy()
    for j in range(m):  # stage 1, with the resized K (1280x720 -> 1280x704 style)
        if depth[j] is None:
            continue
        w1, h1 = resized_size(int(width[j]), int(height[j]), 1)
        Kq = scale_intrinsics(K[j], w1 / width[j], h1 / height[j])
        for lm in range(n):
            cp = R[j] @ X[lm] + t[j]
            pix = Kq @ cp
            px, py = pix[0] / pix[2], pix[1] / pix[2]
            if 0.3 < cp[2] < 15.0 and 0 <= px < w1 and 0 <= py < h1 and not vis_depth[lm, j]:
                if abs(cp[2] - depth[j][int(py), int(px)]) / cp[2] < 0.3:
                    vis_depth[lm, j] = True
    half = cfg.window_half_size_px
    new_vis = vis_depth.copy()
    normals = np.zeros((n, 3))
    for lm in range(n):
        imgs = np.flatnonzero(sfm_vis[lm])
        bsum = np.zeros(3)
        for j in imgs:
            g = X[lm] + R[j].T @ t[j]
            bsum -= g / np.linalg.norm(g)
        with np.errstate(invalid="ignore"):
            bsum /= np.linalg.norm(bsum)
        bref = np.zeros(3)
        for j in imgs:
            if depth[j] is None:
                continue
            cp = K[j] @ (R[j] @ X[lm] + t[j])
            x, y = int(cp[0] / cp[2]), int(cp[1] / cp[2])
            if half <= x < width[j] - half and half <= y < height[j] - half:
                d = depth[j][y - half:y + half, x - half:x + half].reshape(-1)
                uu, vv = np.meshgrid(np.arange(x - half, x + half), np.arange(y - half, y + half))
                pcd = np.linalg.inv(K[j]) @ (np.stack([uu.reshape(-1), vv.reshape(-1), np.ones(d.size)]) * d)
                A = np.concatenate([pcd, np.ones((1, d.size))])
                evals, evecs = np.linalg.eig(A @ A.T)
                sn = R[j].T @ evecs[:3, np.argsort(evals)[0]]
                sn /= np.linalg.norm(sn)
                if np.sum(bsum * sn) > 0:
                    bref += sn
                elif np.sum(bsum * sn) < 0:
                    bref -= sn
        if np.linalg.norm(bref) == 0:
            normals[lm] = bsum
        else:
            bref /= np.linalg.norm(bref)
            normals[lm] = bref
        for j in np.flatnonzero(vis_depth[lm]):
            g = X[lm] + R[j].T @ t[j]
            g /= np.linalg.norm(g)
            if np.sum(bref * g) > -0.2:
                new_vis[lm, j] = False
    return new_vis, normals


@pytest.fixture(scope="module")
def sfm_case(room):
    rng = np.random.default_rng(5)
    points, normals = sample_surface(room.mesh, 80, rng)
    truth = brute_force_visibility(room.scene, points, normals, room.K, room.R, room.t, room.width, room.height)
    sfm_vis = truth & (rng.random(truth.shape) < 0.4)  # SfM finds 40 % of the true observations
    return points, normals, truth, sfm_vis


def test_sfm_depth_adds_true_visibilities_and_estimates_normals(room, sfm_case):
    points, normals, truth, sfm_vis = sfm_case
    loads = []

    def load(j):
        loads.append(j)
        return None if j == 7 else room.depth[j]

    cfg = SfmDepthConfig(window_half_size_px=8)
    vis, est = sfm_depth_visibility(sfm_vis, points, room.K, room.R, room.t, W, H, load, cfg=cfg)
    assert sorted(loads) == list(range(room.M))  # every depth map loaded exactly once
    before, after = label_quality(sfm_vis, truth), label_quality(vis, truth)
    assert after["recall"] > before["recall"] + 0.3 and after["precision"] > 0.9
    assert not np.any(vis[:, 7] & ~sfm_vis[:, 7])  # no depth map: nothing added in that image
    has_obs = sfm_vis.any(axis=1)
    angle = np.degrees(np.arccos(np.clip(np.sum(est[has_obs] * normals[has_obs], axis=1), -1, 1)))
    assert np.median(angle) < 5.0
    assert np.all(np.isnan(est[~has_obs]))


def test_sfm_depth_compat_matches_official_loops(room, sfm_case):
    points, _, _, sfm_vis = sfm_case
    cfg = SfmDepthConfig(window_half_size_px=8)
    depth = [None if j == 7 else room.depth[j] for j in range(room.M)]
    sub = slice(0, 40)  # the port is slow; 40 landmarks x 40 images is enough
    ref_vis, ref_n = official_reference(sfm_vis[sub], points[sub], room.K, room.R, room.t, room.width,
                                        room.height, depth, cfg)
    vis, est = sfm_depth_visibility(sfm_vis[sub], points[sub], room.K, room.R, room.t, W, H, depth.__getitem__,
                                    compat=True, cfg=cfg)
    np.testing.assert_array_equal(vis, ref_vis)
    finite = np.all(np.isfinite(ref_n), axis=1)
    np.testing.assert_allclose(est[finite], ref_n[finite], atol=1e-6)
    np.testing.assert_array_equal(np.isfinite(est).all(axis=1), finite)


def test_sfm_depth_quirk_704_vs_720():
    # One 1280x720 camera at the origin looking along +z; the landmark projects to row 710.
    K = intrinsics_matrix(600.0, 600.0, 640.0, 360.0)
    z = 2.0
    X = np.array([[0.0, (710.5 - 360.0) / 600.0 * z, z]])
    depth = np.full((720, 1280), z)
    depth[690:705] = 5.0  # the compat K (rows scaled by 704/720) reads row 694
    cfg = SfmDepthConfig(max_normal_dot=1.0)  # a dot product never exceeds 1: stage 2 removes nothing
    args = (np.zeros((1, 1), bool), X, K, np.eye(3)[None], np.zeros((1, 3)))
    fixed, _ = sfm_depth_visibility(*args, 1280, 720, lambda j: depth, cfg=cfg)
    compat, _ = sfm_depth_visibility(*args, 1280, 720, lambda j: depth, compat=True, cfg=cfg)
    assert fixed[0, 0] and not compat[0, 0]
    # At a size the resize rule keeps (1280x704), compat behaves like the default.
    X704 = np.array([[0.0, (690.5 - 352.0) / 600.0 * z, z]])
    K704 = intrinsics_matrix(600.0, 600.0, 640.0, 352.0)
    d704 = np.full((704, 1280), z)
    d704[670:689] = 5.0
    args704 = (np.zeros((1, 1), bool), X704, K704, np.eye(3)[None], np.zeros((1, 3)))
    assert sfm_depth_visibility(*args704, 1280, 704, lambda j: d704, compat=True, cfg=cfg)[0][0, 0]


def test_sfm_depth_zero_n_ref_bug(room):
    # A landmark on the far wall seen by SfM only in images where it projects near the border (no window fits):
    # the official code wipes all its visibilities, the default keeps them (normal n0 from the cameras).
    R, t = look_at([0.5, 1.5, 1.2], [4.0, 1.5, 1.2])
    C = camera_center(R, t)
    X = surface_point_at_pixel(room.scene, R, t, [3.0, 60.0])
    sfm_vis = np.ones((1, 1), bool)
    depth = render_depth(room.scene, K0, R, t)
    cfg = SfmDepthConfig(window_half_size_px=8)
    args = (sfm_vis, X, K0, R[None], t[None], W, H, lambda j: depth)
    fixed, n_fixed = sfm_depth_visibility(*args, cfg=cfg)
    compat, n_compat = sfm_depth_visibility(*args, compat=True, cfg=cfg)
    assert fixed[0, 0] and not compat[0, 0]
    np.testing.assert_allclose(n_fixed, n_compat)  # both report n0 as the normal
    np.testing.assert_allclose(n_fixed[0], (C - X[0]) / np.linalg.norm(C - X[0]))


def test_sfm_depth_errors(room):
    args = (np.zeros((2, room.M), bool), np.ones((2, 3)), room.K, room.R, room.t, W, H)
    with pytest.raises(DepthDataError, match="none of the 40 images"):
        sfm_depth_visibility(*args, lambda j: None)
    with pytest.raises(DepthDataError, match="expected \\(120, 160\\)"):
        sfm_depth_visibility(*args, lambda j: np.ones((10, 10)))
    with pytest.raises(ValueError, match="sfm_vis must have shape"):
        sfm_depth_visibility(np.zeros((3, room.M), bool), *args[1:], lambda j: None)


# ----------------------------------------------------------------------------------------------
# Label quality
# ----------------------------------------------------------------------------------------------


def test_label_quality_on_hand_made_matrices():
    pred = np.array([[1, 1, 0, 0], [0, 1, 1, 0]], bool)
    truth = np.array([[1, 0, 1, 0], [0, 1, 1, 1]], bool)
    q = label_quality(pred, truth)
    assert (q["tp"], q["fp"], q["fn"]) == (3, 1, 2)
    assert q["precision"] == pytest.approx(0.75) and q["recall"] == pytest.approx(0.6)
    assert q["f1"] == pytest.approx(2 * 0.75 * 0.6 / 1.35)
    np.testing.assert_array_equal(q["positives_per_landmark"], [2, 2])
    np.testing.assert_array_equal(q["truth_positives_per_landmark"], [2, 3])
    np.testing.assert_allclose(q["precision_per_landmark"], [0.5, 1.0])
    np.testing.assert_allclose(q["recall_per_landmark"], [0.5, 2 / 3])
    q2 = label_quality(pred, truth, columns=[0, 1])
    assert (q2["tp"], q2["fp"], q2["fn"]) == (2, 1, 0)
    q3 = label_quality(pred, truth, columns=np.array([False, False, False, True]))
    assert (q3["tp"], q3["fp"], q3["fn"]) == (0, 0, 1) and np.isnan(q3["precision"]) and q3["recall"] == 0
    table = quality_table({"mesh": q, "sfm": q3})
    assert "| mesh | 0.750 | 0.600 | 0.667 | 3 | 1 | 2 | 2.0 |" in table
    assert "| sfm | - | 0.000 |" in table
    with pytest.raises(ValueError, match="same shape"):
        label_quality(pred, truth[:, :3])
