"""Hand-held capture trajectories: a smooth walk through every room, looking at walls and furniture.

One session is planned in four steps:
1. a route: random way points (``goals_per_room`` per room, in a band along the walls and furniture; the
   rooms in chain order, from either end), joined by cheapest paths on the navigation grid that stay
   ``camera_clearance`` away from walls and furniture (edge costs carry a smooth random field, so sessions
   take different routes);
2. a smooth path: the route resampled by arc length and Gaussian-smoothed (less where smoothing would cut
   a corner into an obstacle), walked so that every room gets about the same number of frames, at a
   smoothly varying speed; eye height varies smoothly too;
3. the heading: a Viterbi search over yaw bins that prefers views whose central rays hit something at the
   preferred viewing distance (``view_distance_range``), that do not stare at the floor, and that turn
   smoothly, with a slowly drifting preference for looking to one side of the walking direction; a query
   (validation / test) session also prefers what the training sessions mapped (:class:`Coverage`);
4. hand-held jitter: smooth random yaw, pitch and roll perturbations.
Every frame is checked: camera centre at least ``camera_clearance`` (minus one grid cell) from every
triangle; otherwise the session is re-planned with the next random stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from sldstar.geometry import look_at
from sldstar.scene.synthetic.config import SyntheticSceneConfig
from sldstar.scene.synthetic.render import Raycaster
from sldstar.scene.synthetic.world import NAV_CELL_M, World

YAW_BINS = 72  # 5 degree bins for the heading search
FAN_YAW_DEG = (-22.0, -11.0, 0.0, 11.0, 22.0)  # probe rays around the candidate view direction
FAN_PITCH_DEG = (-12.0, 0.0, 12.0)
MAX_TURN_DEG_PER_FRAME = 35.0


class TrajectoryError(ValueError):
    """No valid trajectory could be planned for a session."""


class Coverage:
    """How many training views saw each 0.2 m voxel of the scene surface.

    Validation and test sessions are planned after the training sessions and keep their views on what the
    training views mapped (a query is taken where a map exists, as in Indoor-6): they avoid voxels that few
    training views saw and prefer well-mapped ones.
    """

    VOXEL_M = 0.2
    PROBE_GRID = (24, 14)  # rays per view (across, down) used to mark what a view sees

    def __init__(self, world: World):
        self.lo = world.vertices.min(axis=0) - 1e-3
        self.shape = tuple(np.ceil((world.vertices.max(axis=0) + 1e-3 - self.lo) / self.VOXEL_M).astype(int))
        self.counts = np.zeros(int(np.prod(self.shape)), np.int32)

    def _flat(self, points: np.ndarray) -> np.ndarray:
        ijk = np.clip(((points - self.lo) / self.VOXEL_M).astype(np.int64), 0, np.array(self.shape) - 1)
        return np.ravel_multi_index(ijk.T, self.shape)

    def views_of(self, points: np.ndarray) -> np.ndarray:
        """Training views that saw the voxel of each point (...,) int."""
        flat = np.asarray(points).reshape(-1, 3)
        return self.counts[self._flat(flat)].reshape(np.asarray(points).shape[:-1])

    def add_views(self, caster: Raycaster, R: np.ndarray, t: np.ndarray, cfg: SyntheticSceneConfig) -> None:
        """Mark the voxels seen by the views (R (N, 3, 3), t (N, 3)); each voxel counts a view once."""
        half_w = math.tan(math.radians(cfg.hfov_deg) / 2)
        half_h = half_w * cfg.height / cfg.width
        gx, gy = np.meshgrid(np.linspace(-half_w, half_w, self.PROBE_GRID[0]),
                             np.linspace(-half_h, half_h, self.PROBE_GRID[1]))
        d_cam = np.stack([gx.ravel(), gy.ravel(), np.ones(gx.size)], axis=1)
        for Rk, tk in zip(R, t, strict=True):
            dirs = d_cam @ Rk
            origin = np.broadcast_to(-Rk.T @ tk, dirs.shape)
            s, prim = caster.cast(origin, dirs)
            hits = origin[prim >= 0] + s[prim >= 0, None] * dirs[prim >= 0]
            self.counts[np.unique(self._flat(hits))] += 1


@dataclass
class Trajectory:
    """Camera poses of one session (cam_from_world) and their centres."""

    R: np.ndarray  # (N, 3, 3)
    t: np.ndarray  # (N, 3)
    centres: np.ndarray  # (N, 3) world, metres

    def __len__(self) -> int:
        return len(self.t)


def smooth_noise(rng: np.random.Generator, n: int, sigma_frames: float, std: float = 1.0) -> np.ndarray:
    """Smooth random signal (n,) with std ``std``: Gaussian-filtered white noise (period ~ 4 sigma)."""
    if n == 1:
        return np.zeros(1)
    pad = int(4 * sigma_frames) + 1
    x = ndimage.gaussian_filter1d(rng.standard_normal(n + 2 * pad), sigma_frames, mode="wrap")[pad:pad + n]
    sd = x.std()
    return x * (std / sd) if sd > 1e-12 else x


class _NavGraph:
    """8-connected grid graph of the cells with enough clearance.

    Edge cost = length * (1 + 0.08 m / clearance) * exp(0.7 * field): a mild pull away from obstacles, and a
    smooth random ``field`` (one per session) so that sessions take different routes through a room.
    """

    def __init__(self, world: World, clearance_m: float, rng: np.random.Generator):
        clear = world.nav_clearance
        field = ndimage.gaussian_filter(rng.standard_normal(clear.shape), 0.6 / NAV_CELL_M, mode="wrap")
        field = np.exp(0.7 * field / max(field.std(), 1e-12))
        self.ok = clear >= clearance_m
        self.shape = clear.shape
        idx = -np.ones(self.shape, np.int64)
        self.cells = np.argwhere(self.ok)  # (M, 2) row, col
        idx[self.ok] = np.arange(len(self.cells))
        self.index = idx
        rows, cols, costs = [], [], []
        H, W = self.shape
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):
            r0, c0 = self.cells[:, 0], self.cells[:, 1]
            r1, c1 = r0 + dr, c0 + dc
            inside = (r1 >= 0) & (r1 < H) & (c1 >= 0) & (c1 < W)
            a = np.flatnonzero(inside)
            b = idx[r1[inside], c1[inside]]
            keep = b >= 0
            a, b = a[keep], b[keep]
            length = math.hypot(dr, dc) * NAV_CELL_M
            ra, ca, rb, cb = r0[a], c0[a], r1[inside][keep], c1[inside][keep]
            mean_clear = 0.5 * (clear[ra, ca] + clear[rb, cb])
            rows.append(a)
            cols.append(b)
            costs.append(length * (1.0 + 0.08 / np.maximum(mean_clear, 1e-3)) * 0.5 * (field[ra, ca] + field[rb, cb]))
        r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(costs)
        n = len(self.cells)
        self.graph = sparse.coo_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                                       shape=(n, n)).tocsr()

    def path(self, src: int, dst: int) -> np.ndarray:
        """Cell indices of the cheapest path src -> dst (inclusive)."""
        _, pred = csgraph.dijkstra(self.graph, indices=src, return_predecessors=True)
        if pred[dst] < 0 and src != dst:
            raise TrajectoryError("way points are not connected on the navigation grid")
        out = [dst]
        while out[-1] != src:
            out.append(int(pred[out[-1]]))
        return np.array(out[::-1])


def _route(world: World, graph: _NavGraph, cfg: SyntheticSceneConfig, rng: np.random.Generator) -> np.ndarray:
    """Polyline (M, 2) of world xy through ``goals_per_room`` random way points in every room."""
    # Rooms in chain order (room k joins room k - 1), in a random direction: every room is walked through
    # once, so the middle rooms are not mapped several times as often as the end rooms.
    order = np.arange(len(world.rooms)) if rng.random() < 0.5 else np.arange(len(world.rooms))[::-1]
    cell_room = world.nav_room[graph.cells[:, 0], graph.cells[:, 1]]
    clear = world.nav_clearance[graph.cells[:, 0], graph.cells[:, 1]]
    goals: list[int] = []
    for room in order:
        # Way points in a band along the walls and furniture (0.5-1.0 m clearance) where the room has one:
        # from there the camera looks across the room, as a person mapping a room walks along its sides.
        cand = np.flatnonzero((cell_room == room) & (clear >= 0.5) & (clear <= 1.0))
        if len(cand) == 0:
            cand = np.flatnonzero(cell_room == room)
        if len(cand) == 0:
            raise TrajectoryError(f"room {room} has no navigable cell")
        goals.extend(int(g) for g in rng.choice(cand, size=cfg.goals_per_room, replace=True))
    cells = [graph.path(goals[0], goals[0])]
    for a, b in zip(goals[:-1], goals[1:], strict=True):
        cells.append(graph.path(a, b)[1:])
    rc = graph.cells[np.concatenate(cells)]
    return world.nav_xy(rc[:, 0], rc[:, 1])


def _smooth_path(world: World, polyline: np.ndarray, min_clearance: float) -> np.ndarray:
    """Resample by arc length (5 cm) and smooth, keeping at least ``min_clearance`` everywhere."""
    seg = np.linalg.norm(np.diff(polyline, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    polyline = polyline[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(polyline, axis=0), axis=1))])
    if s[-1] < 1e-6:
        return polyline[:1]
    grid = np.arange(0.0, s[-1], 0.05)
    pts = np.stack([np.interp(grid, s, polyline[:, 0]), np.interp(grid, s, polyline[:, 1])], axis=1)
    for sigma_m in (0.5, 0.35, 0.25, 0.15, 0.08):
        smooth = ndimage.gaussian_filter1d(pts, sigma_m / 0.05, axis=0, mode="nearest")
        if np.all(world.clearance_at(smooth) >= min_clearance):
            return smooth
    return pts


def _walk(world: World, path: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n camera positions along ``path`` (M, 2) (5 cm samples), start and end included.

    The walking speed in each room is proportional to the path length inside it, so every room gets about
    the same number of frames (a small room is mapped as densely as a big one), times a smooth random
    variation of +-30 % (a person slows down and speeds up).
    """
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    room = world.room_of(path)
    known = np.flatnonzero(room >= 0)
    if len(known) == 0:
        raise TrajectoryError("the planned path never enters a room")
    room = room[known[np.clip(np.searchsorted(known, np.arange(len(room))), 0, len(known) - 1)]]  # door gaps
    length_in_room = np.bincount(room[1:], weights=seg, minlength=len(world.rooms))
    speed = length_in_room[room[1:]] * np.exp(smooth_noise(rng, len(seg), 30.0, 0.3))
    speed = ndimage.gaussian_filter1d(speed, 10.0, mode="nearest")  # no jumps at the doors
    tau = np.concatenate([[0.0], np.cumsum(seg / np.maximum(speed, 1e-9))])
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_frames = np.interp(np.linspace(0.0, tau[-1], n), tau, s)
    return np.stack([np.interp(s_frames, s, path[:, 0]), np.interp(s_frames, s, path[:, 1])], axis=1)


def _direction(yaw: np.ndarray, pitch: np.ndarray) -> np.ndarray:
    cp = np.cos(pitch)
    return np.stack([cp * np.cos(yaw), cp * np.sin(yaw), np.sin(pitch)], axis=-1)


def _view_costs(world: World, caster: Raycaster, cfg: SyntheticSceneConfig, centres: np.ndarray,
                pitch: np.ndarray, coverage: Coverage | None) -> np.ndarray:
    """Cost (N, YAW_BINS) of looking along each yaw bin from each centre (lower is better)."""
    N = len(centres)
    yaws = np.arange(YAW_BINS) * (2 * np.pi / YAW_BINS)
    fy, fp = np.meshgrid(np.radians(FAN_YAW_DEG), np.radians(FAN_PITCH_DEG))
    fy, fp = fy.ravel(), fp.ravel()
    Y = yaws[None, :, None] + fy[None, None, :]
    P = np.broadcast_to(pitch[:, None, None] + fp[None, None, :], (N, YAW_BINS, len(fy)))
    dirs = _direction(np.broadcast_to(Y, P.shape), P).reshape(-1, 3)
    origins = np.repeat(centres, YAW_BINS * len(fy), axis=0)
    s, prim = caster.cast(origins, dirs)
    dist = s.reshape(N, YAW_BINS, len(fy))
    hit_z = (origins[:, 2] + s * dirs[:, 2]).reshape(N, YAW_BINS, len(fy))
    near, far = cfg.view_distance_range
    pref = near**0.3 * far**0.7  # towards the far end: a view across the room sees more of it
    median = np.median(dist, axis=2)
    cost = (np.log(np.clip(median, 1e-3, 1e3) / pref) / (0.5 * math.log(far / near))) ** 2
    central = dist[:, :, len(fy) // 2]
    cost += 6.0 * (np.min(dist, axis=2) < 0.6 * near)  # something right in front of the lens
    cost += 6.0 * (np.median(dist, axis=2) < near) + 3.0 * (central < near) + 2.0 * (central > 1.5 * far)
    floor_fraction = np.mean(hit_z < 0.02, axis=2)
    cost += 3.0 * np.clip(floor_fraction - 0.34, 0.0, None)  # more than the bottom third of the view is floor
    if coverage is not None:  # a query session: avoid what few training views saw, prefer the well mapped
        hits = (origins + s[:, None] * dirs).reshape(N, YAW_BINS, len(fy), 3)
        views = coverage.views_of(np.where(np.isfinite(hits), hits, 0.0))
        cost += 3.0 * np.mean(views < 6, axis=2) + 1.5 * (1.0 - np.mean(np.minimum(views, 15) / 15.0, axis=2))
    return cost


def _viterbi_yaw(cost: np.ndarray, heading: np.ndarray, side: np.ndarray, sigma_turn_deg: float) -> np.ndarray:
    """Yaw (N,) radians minimising view cost + heading preference + turning cost (dynamic programming)."""
    N, B = cost.shape
    yaws = np.arange(B) * (2 * np.pi / B)
    pref = heading[:, None] + side[:, None]
    total = cost + 0.5 * (1 - np.cos(yaws[None, :] - pref)) / 2
    diff = np.angle(np.exp(1j * (yaws[:, None] - yaws[None, :])))  # (B, B) wrapped
    trans = (np.degrees(diff) / sigma_turn_deg) ** 2
    trans[np.abs(np.degrees(diff)) > MAX_TURN_DEG_PER_FRAME] = np.inf
    acc = total[0].copy()
    back = np.zeros((N, B), np.int64)
    for k in range(1, N):
        cand = acc[:, None] + trans  # from bin i to bin j
        back[k] = np.argmin(cand, axis=0)
        acc = cand[back[k], np.arange(B)] + total[k]
    best = np.empty(N, np.int64)
    best[-1] = int(np.argmin(acc))
    for k in range(N - 1, 0, -1):
        best[k - 1] = back[k, best[k]]
    return np.unwrap(yaws[best])


def _poses(centres: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray):
    R = np.empty((len(centres), 3, 3))
    t = np.empty((len(centres), 3))
    dirs = _direction(yaw, pitch)
    for k, (c, d, r) in enumerate(zip(centres, dirs, roll, strict=True)):
        R0, _ = look_at(c, c + d, up=(0.0, 0.0, 1.0))
        cr, sr = math.cos(r), math.sin(r)
        roll_cam = np.array([[cr, -sr, 0.0], [sr, cr, 0.0], [0.0, 0.0, 1.0]])  # about the optical axis
        R[k] = roll_cam @ R0
        t[k] = -R[k] @ c
    return R, t


def plan_trajectory(world: World, caster: Raycaster, cfg: SyntheticSceneConfig, num_frames: int,
                    rng: np.random.Generator, coverage: Coverage | None = None,
                    max_attempts: int = 8) -> Trajectory:
    """A smooth hand-held session of ``num_frames`` poses through all rooms (see the module docstring).

    ``coverage`` (of the training sessions) is given for a query session: it then looks at what the
    training sessions mapped.
    """
    for _attempt in range(max_attempts):
        graph = _NavGraph(world, cfg.camera_clearance, rng)
        if len(graph.cells) == 0:
            raise TrajectoryError(f"no floor cell has clearance >= camera_clearance={cfg.camera_clearance} m")
        route = _route(world, graph, cfg, rng)
        path = _smooth_path(world, route, cfg.camera_clearance)
        xy = _walk(world, path, num_frames, rng)
        lo, hi = cfg.eye_height_range
        base = rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))
        z = np.clip(base + smooth_noise(rng, num_frames, 6.0, 0.05 * (hi - lo)), lo, hi)
        centres = np.column_stack([xy, z])
        step = np.gradient(xy, axis=0) if num_frames > 1 else np.array([[1.0, 0.0]])
        heading = np.unwrap(np.arctan2(step[:, 1], step[:, 0]))
        heading = ndimage.gaussian_filter1d(heading, 2.0, mode="nearest")
        pmin, pmax = np.radians(cfg.max_pitch_deg)
        pitch = np.radians(rng.uniform(-12.0, -3.0)) + smooth_noise(rng, num_frames, 6.0, np.radians(4.0))
        side = smooth_noise(rng, num_frames, 10.0, np.radians(50.0)) + rng.choice([-1.0, 1.0]) * np.radians(25.0)
        cost = _view_costs(world, caster, cfg, centres, np.clip(pitch, pmin, pmax), coverage)
        yaw = _viterbi_yaw(cost, heading, side, sigma_turn_deg=12.0)
        yaw = ndimage.gaussian_filter1d(yaw, 1.2, mode="nearest")
        jy, jp, jr = np.radians(cfg.jitter_deg)
        yaw = yaw + smooth_noise(rng, num_frames, 1.5, jy)
        pitch = np.clip(pitch + smooth_noise(rng, num_frames, 1.5, jp), pmin, pmax)
        roll = smooth_noise(rng, num_frames, 2.0, jr) + np.radians(rng.normal(0.0, 1.0))
        clearance = caster.distance(centres)
        if np.all(clearance >= cfg.camera_clearance - NAV_CELL_M):
            R, t = _poses(centres, yaw, pitch, roll)
            return Trajectory(R, t, centres)
    raise TrajectoryError(f"no trajectory with camera clearance >= {cfg.camera_clearance} m after {max_attempts} "
                          "attempts")
