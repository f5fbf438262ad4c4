"""The synthetic world: connected rooms with furniture, as a triangle mesh with a texture mapping per triangle.

Coordinates: metres, z up, floor at z = 0. Rooms are axis-aligned boxes joined in a chain by door openings
through walls of thickness ``wall_thickness`` (each side of a wall is its own surface, so there is no
z-fighting). Every planar piece of geometry belongs to a :class:`Surface`; every triangle stores the affine
map from a 3D point on it to the surface-local (u, v) coordinates in metres used for texture lookup::

    uv = ((p - origin) . u_axis + uv0[0], (p - origin) . v_axis + uv0[1])

with ``normal = u_axis x v_axis`` pointing out of the solid, towards the free space a camera can be in.
A wall with a door is one surface whose triangles skip the opening, so its texture runs on across it.

The navigation grid (a 2D occupancy map of the free floor, with the clearance to the nearest wall or piece of
furniture) is what camera trajectories are planned on; :func:`build_world` also checks that every room is
reachable from every other through the doors.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np
import open3d as o3d
from scipy import ndimage

from sldstar.scene.synthetic.config import SyntheticSceneConfig
from sldstar.scene.synthetic.textures import hsv

NAV_CELL_M = 0.05  # navigation grid resolution
MIN_NAVIGABLE_FRACTION = 0.4  # furniture may not take more of a room's floor away from the cameras
Z_AXIS = np.array([0.0, 0.0, 1.0])


class WorldGenerationError(ValueError):
    """The layout could not be generated for this config (e.g. rooms could not be joined)."""


@dataclass
class Surface:
    """One textured surface. ``size_uv`` is its (u, v) extent in metres (the texture covers exactly that)."""

    material: str
    size_uv: tuple[float, float]
    params: dict
    role: str  # "floor", "ceiling", "wall", "door", "furniture", "window"
    name: str
    texture_of: int = -1  # >= 0: shares the texture of that (earlier) surface (config repeated_furniture)


@dataclass
class Room:
    index: int
    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def centre(self) -> np.ndarray:
        return np.array([(self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2])

    @property
    def size(self) -> np.ndarray:
        return np.array([self.x1 - self.x0, self.y1 - self.y0])

    def contains(self, xy: np.ndarray, margin: float = 0.0) -> np.ndarray:
        xy = np.atleast_2d(xy)
        return ((xy[:, 0] >= self.x0 + margin) & (xy[:, 0] <= self.x1 - margin)
                & (xy[:, 1] >= self.y0 + margin) & (xy[:, 1] <= self.y1 - margin))


@dataclass
class Door:
    """An opening between rooms a and b through a wall perpendicular to ``axis`` (0: wall x = const)."""

    room_a: int
    room_b: int
    axis: int
    plane_a: float  # wall face of room a (coordinate along ``axis``)
    plane_b: float  # wall face of room b
    lo: float  # opening along the wall (coordinate along the other axis)
    hi: float
    height: float

    def centre_xy(self) -> np.ndarray:
        c = np.empty(2)
        c[self.axis] = (self.plane_a + self.plane_b) / 2
        c[1 - self.axis] = (self.lo + self.hi) / 2
        return c


@dataclass
class Window:
    """A window pane on the inner face of a wall (config windows_per_room): daylight enters through it."""

    room: int
    centre: list[float]  # world, metres, on the wall's inner face
    normal: list[float]  # unit, into the room
    u_axis: list[float]  # unit, horizontal along the wall
    half_size: list[float]  # half width (along u_axis) and half height, metres

    @property
    def area(self) -> float:
        return 4.0 * self.half_size[0] * self.half_size[1]


@dataclass
class Footprint:
    """Oriented rectangle on the floor: centre (2,), half extents (2,), yaw in radians."""

    centre: np.ndarray
    half: np.ndarray
    yaw: float

    def corners(self, margin: float = 0.0) -> np.ndarray:
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        ex, ey = np.array([c, s]), np.array([-s, c])
        hx, hy = self.half + margin
        return np.array([self.centre + sx * hx * ex + sy * hy * ey for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])


@dataclass
class World:
    """Geometry, surfaces and navigation grid of one generated scene (see the module docstring)."""

    rooms: list[Room]
    doors: list[Door]
    surfaces: list[Surface]
    furniture: list[dict]  # {"name", "kind", "room", "footprint": Footprint}
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int32, counter-clockwise seen from the front (normal side)
    tri_surface: np.ndarray  # (T,) int32
    tri_origin: np.ndarray  # (T, 3)
    tri_u: np.ndarray  # (T, 3) unit
    tri_v: np.ndarray  # (T, 3) unit
    tri_uv0: np.ndarray  # (T, 2)
    tri_normal: np.ndarray  # (T, 3) unit, = u x v
    room_height: float
    nav_origin: np.ndarray  # (2,) world xy of the centre of nav cell (0, 0)
    nav_clearance: np.ndarray  # (rows = y, cols = x) float32 metres to the nearest obstacle (0 inside)
    nav_room: np.ndarray  # (rows, cols) int16 room index of each cell, -1 outside rooms (door gaps: -2)
    windows: list[Window] = field(default_factory=list)

    # -- navigation grid ----------------------------------------------------------------------
    def nav_cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(row, col) float cell coordinates of world xy (N, 2)."""
        xy = np.atleast_2d(xy)
        return (xy[:, 1] - self.nav_origin[1]) / NAV_CELL_M, (xy[:, 0] - self.nav_origin[0]) / NAV_CELL_M

    def nav_xy(self, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
        return np.stack([self.nav_origin[0] + np.asarray(cols) * NAV_CELL_M,
                         self.nav_origin[1] + np.asarray(rows) * NAV_CELL_M], axis=-1)

    def clearance_at(self, xy: np.ndarray) -> np.ndarray:
        """Bilinear clearance (metres) at world xy (N, 2); 0 outside the grid."""
        r, c = self.nav_cell(xy)
        return ndimage.map_coordinates(self.nav_clearance, [r, c], order=1, mode="constant", cval=0.0)

    def room_of(self, xy: np.ndarray) -> np.ndarray:
        """Room index (N,) of world xy (N, 2), -1 outside every room (e.g. in a door gap)."""
        xy = np.atleast_2d(xy)
        out = np.full(len(xy), -1, np.int64)
        for room in self.rooms:
            out[room.contains(xy)] = room.index
        return out

    def door_path(self, room_from: int, room_to: int) -> list[Door]:
        """The doors a walk from one room to another passes, in order (rooms are joined in a tree)."""
        paths = {room_from: []}
        frontier = [room_from]
        while frontier:
            r = frontier.pop()
            for d in self.doors:
                if r in (d.room_a, d.room_b):
                    nxt = d.room_b if r == d.room_a else d.room_a
                    if nxt not in paths:
                        paths[nxt] = paths[r] + [d]
                        frontier.append(nxt)
        if room_to not in paths:
            raise ValueError(f"room {room_to} cannot be reached from room {room_from}")
        return paths[room_to]

    # -- export -------------------------------------------------------------------------------
    def legacy_mesh(self, surface_colours: np.ndarray | None = None) -> o3d.geometry.TriangleMesh:
        """open3d legacy TriangleMesh (vertex colours = each surface's mean texture colour, if given)."""
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(self.vertices),
                                         o3d.utility.Vector3iVector(self.triangles.astype(np.int32)))
        if surface_colours is not None:
            colours = np.zeros((len(self.vertices), 3))
            colours[self.triangles.ravel()] = np.repeat(surface_colours[self.tri_surface] / 255.0, 3, axis=0)
            mesh.vertex_colors = o3d.utility.Vector3dVector(colours)
        mesh.compute_triangle_normals()
        mesh.compute_vertex_normals()
        return mesh

    def triangle_areas(self) -> np.ndarray:
        a, b, c = (self.vertices[self.triangles[:, k]] for k in range(3))
        return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)

    def sample_surface_points(self, n: int, rng: np.random.Generator, roles: tuple[str, ...] | None = None):
        """Area-uniform random points on the mesh (restricted to surfaces of ``roles``).

        Returns points (n, 3), unit normals (n, 3) and triangle ids (n,).
        """
        areas = self.triangle_areas()
        if roles is not None:
            keep = np.array([s.role in roles for s in self.surfaces])[self.tri_surface]
            areas = np.where(keep, areas, 0.0)
        tri = rng.choice(len(areas), size=n, p=areas / areas.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        a, b, c = (self.vertices[self.triangles[tri, k]] for k in range(3))
        pts = (1 - s)[:, None] * a + (s * (1 - r2))[:, None] * b + (s * r2)[:, None] * c
        return pts, self.tri_normal[tri], tri


# ----------------------------------------------------------------------------------------------
# Mesh building
# ----------------------------------------------------------------------------------------------


def _cross(a, b) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross costs ~20 us per call; the builder makes ~1e5 calls)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


class _MeshBuilder:
    """Collects textured planar pieces; each piece is a quad or a fan in one surface's (u, v) frame."""

    def __init__(self) -> None:
        self.surfaces: list[Surface] = []
        self.vertices: list[np.ndarray] = []
        self.triangles: list[np.ndarray] = []
        self.maps: list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._count = 0

    def new_surface(self, material: str, size_uv, params: dict, role: str, name: str) -> int:
        self.surfaces.append(Surface(material, (float(size_uv[0]), float(size_uv[1])), dict(params), role, name))
        return len(self.surfaces) - 1

    def _add(self, sid: int, corners: np.ndarray, tris: np.ndarray, origin, u, v, uv0) -> None:
        self.vertices.append(corners)
        self.triangles.append(tris + self._count)
        self._count += len(corners)
        for _ in range(len(tris)):
            self.maps.append((sid, np.asarray(origin, float), np.asarray(u, float), np.asarray(v, float),
                              np.asarray(uv0, float)))

    def add_piece(self, sid: int, origin, u, v, u_range, v_range, uv0=(0.0, 0.0)) -> None:
        """The rectangle ``origin + s u + r v`` for s in u_range, r in v_range (u, v unit and orthogonal)."""
        origin, u, v = (np.asarray(a, float) for a in (origin, u, v))
        (s0, s1), (r0, r1) = u_range, v_range
        if s1 - s0 <= 1e-6 or r1 - r0 <= 1e-6:
            return
        corners = np.array([origin + s0 * u + r0 * v, origin + s1 * u + r0 * v, origin + s1 * u + r1 * v,
                            origin + s0 * u + r1 * v])
        self._add(sid, corners, np.array([[0, 1, 2], [0, 2, 3]]), origin, u, v, uv0)

    def add_rect_surface(self, material: str, params: dict, role: str, name: str, centre, normal, u_axis,
                         size_u: float, size_v: float) -> int:
        """A whole rectangular surface centred at ``centre``; v = normal x u."""
        n, u = np.asarray(normal, float), np.asarray(u_axis, float)
        v = _cross(n, u)
        sid = self.new_surface(material, (size_u, size_v), params, role, name)
        origin = np.asarray(centre, float) - 0.5 * size_u * u - 0.5 * size_v * v
        self.add_piece(sid, origin, u, v, (0.0, size_u), (0.0, size_v))
        return sid

    def add_fan(self, sid: int, centre, ring: np.ndarray, origin, u, v) -> None:
        """Triangle fan (a convex polygon) from ``centre`` over the closed ``ring`` (N, 3), CCW about u x v."""
        corners = np.vstack([np.asarray(centre, float)[None], ring])
        n = len(ring)
        tris = np.array([[0, 1 + k, 1 + (k + 1) % n] for k in range(n)])
        self._add(sid, corners, tris, origin, u, v, (0.0, 0.0))

    def add_box(self, material: str, params: dict, name: str, centre_xy, z0: float, size, yaw: float,
                front_params: dict | None = None, role: str = "furniture") -> None:
        """A box (sx along its local x, sy, sz) rotated by ``yaw``; its local -y face is the front.

        Every face is its own surface (its own texture); the bottom is left out when it rests on the floor.
        """
        sx, sy, sz = size
        c, s = math.cos(yaw), math.sin(yaw)
        ex, ey = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
        centre = np.array([centre_xy[0], centre_xy[1], z0 + sz / 2])
        faces = [("front", -ey, sx, sz), ("back", ey, sx, sz), ("right", ex, sy, sz), ("left", -ex, sy, sz)]
        for label, n, w, h in faces:
            u = _cross(Z_AXIS, n)
            p = front_params if (label == "front" and front_params is not None) else params
            half = sy / 2 if label in ("front", "back") else sx / 2
            self.add_rect_surface(material, p, role, f"{name}.{label}", centre + half * n, n, u, w, h)
        self.add_rect_surface(material, params, role, f"{name}.top", centre + sz / 2 * Z_AXIS, Z_AXIS, ex, sx, sy)
        if z0 > 1e-3:
            self.add_rect_surface(material, params, role, f"{name}.bottom", centre - sz / 2 * Z_AXIS, -Z_AXIS, ex,
                                  sx, sy)

    def add_cylinder(self, material: str, params: dict, name: str, centre_xy, z0: float, radius: float,
                     height: float, segments: int = 24, cap_top: bool = True) -> None:
        """A vertical prism of ``segments`` facets approximating a cylinder; one surface wraps around it."""
        ang = np.linspace(0, 2 * np.pi, segments + 1)
        ring = np.stack([centre_xy[0] + radius * np.cos(ang), centre_xy[1] + radius * np.sin(ang)], 1)
        facet = float(np.linalg.norm(ring[1] - ring[0]))
        sid = self.new_surface(material, (facet * segments, height), params, "furniture", f"{name}.side")
        for k in range(segments):
            a = np.array([ring[k, 0], ring[k, 1], z0])
            b = np.array([ring[k + 1, 0], ring[k + 1, 1], z0])
            u = (b - a) / facet  # CCW around the axis: u x z points outwards
            self.add_piece(sid, a, u, Z_AXIS, (0.0, facet), (0.0, height), uv0=(k * facet, 0.0))
        if cap_top:
            top = z0 + height
            sid = self.new_surface(material, (2 * radius, 2 * radius), params, "furniture", f"{name}.top")
            pts = np.column_stack([ring[:-1], np.full(segments, top)])
            origin = np.array([centre_xy[0] - radius, centre_xy[1] - radius, top])
            self.add_fan(sid, [centre_xy[0], centre_xy[1], top], pts, origin, [1.0, 0, 0], [0, 1.0, 0])

    def arrays(self):
        V = np.concatenate(self.vertices)
        T = np.concatenate(self.triangles).astype(np.int32)
        sid = np.array([m[0] for m in self.maps], np.int32)
        origin, u, v, uv0 = (np.array([m[k] for m in self.maps]) for k in (1, 2, 3, 4))
        return V, T, sid, origin, u, v, uv0


# ----------------------------------------------------------------------------------------------
# Layout: rooms and doors
# ----------------------------------------------------------------------------------------------

_SIDES = ((0, +1), (1, +1), (1, -1), (0, -1))  # (axis, direction) a new room is attached on


def _layout_rooms(cfg: SyntheticSceneConfig, rng: np.random.Generator) -> tuple[list[Room], list[Door]]:
    """Rooms in a chain (the chain may turn); room k+1 shares a wall with a door with room k."""
    lo, hi = cfg.room_size_range
    T, dw = cfg.wall_thickness, cfg.door_width
    rooms = [Room(0, 0.0, 0.0, *rng.uniform(lo, hi, 2))]
    doors: list[Door] = []
    for k in range(1, cfg.num_rooms):
        parent = rooms[-1]
        for _attempt in range(100):
            axis, direction = _SIDES[int(rng.integers(0, 4))]
            w, d = rng.uniform(lo, hi, 2)
            size = np.array([w, d])
            p_lo = np.array([parent.x0, parent.y0])
            p_hi = np.array([parent.x1, parent.y1])
            new_lo = np.empty(2)
            new_lo[axis] = p_hi[axis] + T if direction > 0 else p_lo[axis] - T - size[axis]
            other = 1 - axis
            min_overlap = dw + 0.8
            # offset along the shared wall so that the overlap with the parent is at least min_overlap
            o_min = p_lo[other] - size[other] + min_overlap
            o_max = p_hi[other] - min_overlap
            if o_max < o_min:
                continue
            new_lo[other] = rng.uniform(o_min, o_max)
            new_hi = new_lo + size
            room = Room(k, new_lo[0], new_lo[1], new_hi[0], new_hi[1])
            clash = any(room.x0 < r.x1 + T * 0.99 and r.x0 < room.x1 + T * 0.99 and room.y0 < r.y1 + T * 0.99
                        and r.y0 < room.y1 + T * 0.99 for r in rooms)
            if clash:
                continue
            overlap_lo = max(new_lo[other], p_lo[other]) + 0.4
            overlap_hi = min(new_hi[other], p_hi[other]) - 0.4
            centre = rng.uniform(overlap_lo + dw / 2, overlap_hi - dw / 2)
            plane_a = p_hi[axis] if direction > 0 else p_lo[axis]
            plane_b = plane_a + direction * T
            doors.append(Door(parent.index, k, axis, plane_a, plane_b, centre - dw / 2, centre + dw / 2,
                              cfg.door_height))
            rooms.append(room)
            break
        else:
            raise WorldGenerationError(f"could not attach room {k} to room {k - 1} without overlapping another "
                                       f"room (room_size_range={cfg.room_size_range}, seed={cfg.seed})")
    return rooms, doors


def _wall_palette(rng) -> dict:
    return {"colour": hsv(rng.random(), rng.uniform(0.05, 0.35), rng.uniform(0.68, 0.93))}


def _floor_material(rng) -> tuple[str, dict]:
    kind = ("tiles", "planks", "carpet")[int(rng.choice(3, p=[0.4, 0.4, 0.2]))]
    if kind == "tiles":
        return kind, {"colour": hsv(rng.uniform(0.03, 0.12), rng.uniform(0.0, 0.4), rng.uniform(0.45, 0.9)),
                      "tile_m": float(rng.choice([0.3, 0.4, 0.5, 0.6])),
                      "grout": tuple(hsv(0.08, 0.1, rng.uniform(0.25, 0.6)))}
    if kind == "planks":
        return kind, {"colour": hsv(rng.uniform(0.05, 0.11), rng.uniform(0.4, 0.65), rng.uniform(0.45, 0.85)),
                      "plank_m": float(rng.uniform(0.1, 0.2))}
    return kind, {"colour": hsv(rng.random(), rng.uniform(0.2, 0.5), rng.uniform(0.3, 0.6))}


def _plain(cfg: SyntheticSceneConfig, difficulty_rng: np.random.Generator | None) -> bool:
    """Is the next wall or ceiling plain paint (config plain_wall_fraction; its own random stream)?"""
    return (difficulty_rng is not None and cfg.plain_wall_fraction > 0
            and difficulty_rng.random() < cfg.plain_wall_fraction)


def _build_room_shell(b: _MeshBuilder, cfg: SyntheticSceneConfig, rooms: list[Room], doors: list[Door],
                      rng: np.random.Generator, difficulty_rng: np.random.Generator | None = None) -> list[tuple]:
    """Floors, ceilings, walls and door reveals. Returns the walls without a door opening as (room, wall origin,
    u axis, inner normal, length), where windows may go."""
    H = cfg.room_height
    free_walls = []
    for room in rooms:
        palette = _wall_palette(rng)
        floor_kind, floor_params = _floor_material(rng)
        w, d = room.size
        b.add_rect_surface(floor_kind, floor_params, "floor", f"room{room.index}.floor",
                           [*room.centre, 0.0], Z_AXIS, [1.0, 0, 0], w, d)
        ceiling_params = {"colour": hsv(0.1, rng.uniform(0, 0.08), rng.uniform(0.85, 0.97))}
        if _plain(cfg, difficulty_rng):
            ceiling_params["plain"] = True
        b.add_rect_surface("ceiling", ceiling_params,
                           "ceiling", f"room{room.index}.ceiling", [*room.centre, H], -Z_AXIS, [1.0, 0, 0], w, d)
        # Walls: inner faces, normal into the room; u = z x n so that u x v(=z) = n.
        for label, n, corner in (("south", (0, 1, 0), (room.x1, room.y0)), ("north", (0, -1, 0), (room.x0, room.y1)),
                                 ("west", (1, 0, 0), (room.x0, room.y0)), ("east", (-1, 0, 0), (room.x1, room.y1))):
            n = np.array(n, float)
            u = _cross(Z_AXIS, n)
            origin = np.array([corner[0], corner[1], 0.0])
            length = w if n[1] != 0 else d
            r = rng.random()
            if r < 0.55:
                material, params = "painted_wall", palette
            elif r < 0.75:
                material, params = "wallpaper", _wall_palette(rng)
            elif r < 0.88:
                material, params = "brick_wall", {"colour": hsv(rng.uniform(0.0, 0.07), rng.uniform(0.4, 0.7),
                                                                 rng.uniform(0.35, 0.7))}
            else:
                material, params = "concrete", {"colour": hsv(0.1, rng.uniform(0, 0.1), rng.uniform(0.45, 0.7))}
            if _plain(cfg, difficulty_rng):
                material, params = "painted_wall", {**palette, "plain": True}
            elif cfg.poster_density != 1.0:
                params = {**params, "posters": float(cfg.poster_density)}
            sid = b.new_surface(material, (length, H), params, "wall", f"room{room.index}.wall_{label}")
            axis = 0 if n[0] != 0 else 1  # walls perpendicular to x have axis 0
            plane = origin[axis]
            holes = []
            for door in doors:
                if room.index not in (door.room_a, door.room_b) or door.axis != axis:
                    continue
                if not np.isclose(plane, door.plane_a if room.index == door.room_a else door.plane_b):
                    continue
                along = [(c - origin[1 - axis]) * u[1 - axis] for c in (door.lo, door.hi)]  # s = (p - o) . u
                holes.append((min(along), max(along), door.height))
            holes.sort()
            if not holes:
                free_walls.append((room.index, origin, u, n, length))
            s = 0.0
            for h0, h1, dh in holes:
                b.add_piece(sid, origin, u, Z_AXIS, (s, h0), (0.0, H))
                b.add_piece(sid, origin, u, Z_AXIS, (h0, h1), (dh, H))
                s = h1
            b.add_piece(sid, origin, u, Z_AXIS, (s, length), (0.0, H))
    for k, door in enumerate(doors):  # the opening's reveal: two jambs, soffit and threshold
        frame = {"colour": hsv(rng.uniform(0.05, 0.12), rng.uniform(0.2, 0.6), rng.uniform(0.3, 0.9))}
        a, o = door.axis, 1 - door.axis
        lo_p, hi_p = sorted((door.plane_a, door.plane_b))
        depth = hi_p - lo_p
        mid = (lo_p + hi_p) / 2
        for side, coord, sign in (("jamb_lo", door.lo, +1.0), ("jamb_hi", door.hi, -1.0)):
            n = np.zeros(3)
            n[o] = sign
            c = np.zeros(3)
            c[a], c[o], c[2] = mid, coord, door.height / 2
            b.add_rect_surface("wood", frame, "door", f"door{k}.{side}", c, n, _cross(Z_AXIS, n), depth,
                               door.height)
        for side, z, n in (("soffit", door.height, -Z_AXIS), ("threshold", 0.0, Z_AXIS)):
            c = np.zeros(3)
            c[a], c[o], c[2] = mid, (door.lo + door.hi) / 2, z
            u_axis = np.zeros(3)
            u_axis[o] = 1.0
            b.add_rect_surface("wood", frame, "door", f"door{k}.{side}", c, n, u_axis, door.hi - door.lo, depth)
    return free_walls


# ----------------------------------------------------------------------------------------------
# Furniture
# ----------------------------------------------------------------------------------------------


def _wood_params(rng) -> dict:
    return {"colour": hsv(rng.uniform(0.05, 0.11), rng.uniform(0.35, 0.7), rng.uniform(0.35, 0.85)),
            "ring_m": float(rng.uniform(0.008, 0.02))}


def _metal_params(rng) -> dict:
    return {"colour": hsv(rng.random(), rng.uniform(0.05, 0.5), rng.uniform(0.4, 0.85))}


def _cabinet(b, rng, name, xy, yaw, max_h, room_height):
    w, d, h = rng.uniform(0.6, 1.4), rng.uniform(0.4, 0.6), rng.uniform(0.8, min(2.0, max_h))
    if b is None:
        return w, d
    material, params = ("wood", _wood_params(rng)) if rng.random() < 0.5 else ("painted_metal", _metal_params(rng))
    b.add_box(material, params, name, xy, 0.0, (w, d, h), yaw, front_params={**params, "panels": True})
    return w, d


def _bookshelf(b, rng, name, xy, yaw, max_h, room_height):
    w, d, h = rng.uniform(0.8, 1.5), rng.uniform(0.3, 0.4), rng.uniform(1.5, min(2.1, max_h))
    if b is None:
        return w, d
    board = 0.02
    wood = _wood_params(rng)
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ey = np.array([c, s]), np.array([-s, c])
    centre = np.asarray(xy, float)
    local = lambda x, y: centre + x * ex + y * ey  # noqa: E731 - local frame of the shelf
    b.add_box("wood", wood, f"{name}.back", local(0, d / 2 - board / 2), 0.0, (w, board, h), yaw)
    for side, x in (("left", -w / 2 + board / 2), ("right", w / 2 - board / 2)):
        b.add_box("wood", wood, f"{name}.{side}", local(x, 0), 0.0, (board, d - board, h), yaw)
    n_shelves = int(rng.integers(4, 7))
    levels = np.linspace(0.08, h - board, n_shelves)
    inner_w = w - 2 * board
    for k, z in enumerate(levels):
        b.add_box("wood", wood, f"{name}.board{k}", local(0, -board / 2), z - board, (inner_w, d - board, board), yaw)
        if k == len(levels) - 1:
            break
        gap = levels[k + 1] - z - board
        x = -inner_w / 2 + rng.uniform(0, 0.05)
        while x < inner_w / 2 - 0.08:  # a row of books (and the odd box) on every shelf
            if rng.random() < 0.12:
                x += rng.uniform(0.03, 0.15)
                continue
            bw = rng.uniform(0.02, 0.06)
            bh = min(gap - 0.01, rng.uniform(0.15, 0.32))
            bd = rng.uniform(0.15, min(0.27, d - 0.04))
            if bh < 0.05 or x + bw > inner_w / 2:
                break
            book = {"colour": hsv(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.9))}
            y = -d / 2 + board + bd / 2 + rng.uniform(0.0, 0.03)
            b.add_box("book", book, f"{name}.book{k}_{x:.2f}", local(x + bw / 2, y), z, (bw, bd, bh), yaw)
            x += bw + rng.uniform(0.0, 0.004)
    return w, d


def _table(b, rng, name, xy, yaw, max_h, room_height):
    w, d, h = rng.uniform(1.0, 1.7), rng.uniform(0.6, 0.9), rng.uniform(0.72, 0.77)
    if b is None:
        return w, d
    wood = _wood_params(rng)
    top = 0.04
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ey = np.array([c, s]), np.array([-s, c])
    centre = np.asarray(xy, float)
    material, params = ("wood", wood) if rng.random() < 0.7 else ("painted_metal", _metal_params(rng))
    b.add_box(material, params, f"{name}.top", centre, h - top, (w, d, top), yaw)
    leg = 0.05
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = centre + sx * (w / 2 - leg) * ex + sy * (d / 2 - leg) * ey
            b.add_box("painted_metal", _metal_params(rng), f"{name}.leg{sx}{sy}", p, 0.0, (leg, leg, h - top), yaw)
    for k in range(int(rng.integers(1, 4))):  # objects on the table: boxes, book stacks, a screen
        kind = rng.random()
        p = centre + rng.uniform(-0.3, 0.3) * w * ex + rng.uniform(-0.25, 0.25) * d * ey
        oyaw = yaw + rng.uniform(-0.5, 0.5)
        if kind < 0.4:
            size = (rng.uniform(0.15, 0.4), rng.uniform(0.15, 0.35), rng.uniform(0.08, 0.3))
            b.add_box("cardboard", {"colour": hsv(0.08, rng.uniform(0.3, 0.5), rng.uniform(0.55, 0.75))},
                      f"{name}.obj{k}", p, h, size, oyaw)
        elif kind < 0.7:
            size = (rng.uniform(0.15, 0.3), rng.uniform(0.2, 0.3), rng.uniform(0.02, 0.12))
            b.add_box("book", {"colour": hsv(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.2, 0.9))},
                      f"{name}.obj{k}", p, h, size, oyaw)
        else:
            size = (rng.uniform(0.4, 0.6), 0.04, rng.uniform(0.28, 0.4))
            screen = {"colour": hsv(rng.random(), 0.3, 0.25), "panels": False}
            b.add_box("painted_metal", screen, f"{name}.screen{k}", p, h + 0.08, size, oyaw)
            b.add_box("painted_metal", screen, f"{name}.stand{k}", p, h, (0.08, 0.08, 0.08), oyaw)
    return w, d


def _chair(b, rng, name, xy, yaw, max_h, room_height):
    seat, seat_h, back_h = rng.uniform(0.4, 0.5), rng.uniform(0.43, 0.48), rng.uniform(0.35, 0.5)
    if b is None:
        return seat, seat
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ey = np.array([c, s]), np.array([-s, c])
    centre = np.asarray(xy, float)
    material, params = ("fabric", {"colour": hsv(rng.random(), rng.uniform(0.3, 0.7), rng.uniform(0.25, 0.7))}) \
        if rng.random() < 0.5 else ("wood", _wood_params(rng))
    b.add_box(material, params, f"{name}.seat", centre, seat_h - 0.05, (seat, seat, 0.05), yaw)
    b.add_box(material, params, f"{name}.back", centre + (seat / 2 - 0.02) * ey, seat_h, (seat, 0.04, back_h), yaw)
    leg = 0.035
    metal = _metal_params(rng)
    for sx in (-1, 1):
        for sy in (-1, 1):
            p = centre + sx * (seat / 2 - leg) * ex + sy * (seat / 2 - leg) * ey
            b.add_box("painted_metal", metal, f"{name}.leg{sx}{sy}", p, 0.0, (leg, leg, seat_h - 0.05), yaw)
    return seat, seat


def _couch(b, rng, name, xy, yaw, max_h, room_height):
    w, d = rng.uniform(1.5, 2.2), rng.uniform(0.8, 0.95)
    if b is None:
        return w, d
    fab = {"colour": hsv(rng.random(), rng.uniform(0.25, 0.7), rng.uniform(0.25, 0.7))}
    c, s = math.cos(yaw), math.sin(yaw)
    ex, ey = np.array([c, s]), np.array([-s, c])
    centre = np.asarray(xy, float)
    arm = 0.18
    b.add_box("fabric", fab, f"{name}.base", centre - 0.1 * ey, 0.0, (w - 2 * arm, d - 0.2, 0.42), yaw)
    b.add_box("fabric", fab, f"{name}.back", centre + (d / 2 - 0.1) * ey, 0.0, (w, 0.2, 0.85), yaw)
    for sx in (-1, 1):
        b.add_box("fabric", fab, f"{name}.arm{sx}", centre + sx * (w / 2 - arm / 2) * ex - 0.1 * ey, 0.0,
                  (arm, d - 0.2, 0.6), yaw)
    for k in range(int(rng.integers(0, 3))):  # cushions
        cush = {"colour": hsv(rng.random(), rng.uniform(0.3, 0.8), rng.uniform(0.4, 0.9))}
        p = centre + rng.uniform(-0.3, 0.3) * w * ex + (d / 2 - 0.3) * ey
        b.add_box("fabric", cush, f"{name}.cushion{k}", p, 0.42, (0.4, 0.15, 0.38), yaw + rng.uniform(-0.2, 0.2))
    return w, d


def _boxes(b, rng, name, xy, yaw, max_h, room_height):
    base = rng.uniform(0.35, 0.65, 2)
    if b is None:
        return base[0] * 1.1, base[1] * 1.1
    z = 0.0
    n = int(rng.integers(1, 4))
    for k in range(n):
        shrink = 1.0 - 0.15 * k
        size = (base[0] * shrink * rng.uniform(0.85, 1.0), base[1] * shrink * rng.uniform(0.85, 1.0),
                rng.uniform(0.25, 0.5))
        p = np.asarray(xy, float) + rng.uniform(-0.04, 0.04, 2)
        b.add_box("cardboard", {"colour": hsv(0.08, rng.uniform(0.3, 0.55), rng.uniform(0.5, 0.78))},
                  f"{name}.box{k}", p, z, size, yaw + rng.uniform(-0.25, 0.25))
        z += size[2]
    return base[0] * 1.1, base[1] * 1.1


def _pillar(b, rng, name, xy, yaw, max_h, room_height):
    material = "concrete" if rng.random() < 0.6 else "painted_wall"
    params = {"colour": hsv(rng.uniform(0, 1), rng.uniform(0, 0.2), rng.uniform(0.5, 0.85))}
    round_, r, side = rng.random() < 0.5, rng.uniform(0.15, 0.25), rng.uniform(0.3, 0.45)
    if b is None:
        return (2 * r, 2 * r) if round_ else (side, side)
    if round_:
        b.add_cylinder(material, params, name, xy, 0.0, r, room_height, cap_top=False)
        return 2 * r, 2 * r
    b.add_box(material, params, name, xy, 0.0, (side, side, room_height - 1e-3), yaw)
    return side, side


# kind -> (builder, placed against a wall?)
_FURNITURE = {
    "cabinet": (_cabinet, True),
    "bookshelf": (_bookshelf, True),
    "couch": (_couch, True),
    "desk": (_table, True),
    "boxes": (_boxes, False),
    "table": (_table, False),
    "chair": (_chair, False),
    "pillar": (_pillar, False),
}
_WALL_KINDS = ("cabinet", "bookshelf", "bookshelf", "couch", "desk", "boxes", "cabinet")
_FREE_KINDS = ("table", "chair", "pillar", "boxes", "table", "chair")


class _NavGrid:
    """Occupancy rasteriser used while placing furniture (free = inside a room or a door gap)."""

    def __init__(self, rooms: list[Room], doors: list[Door], T: float):
        lo = np.array([min(r.x0 for r in rooms), min(r.y0 for r in rooms)]) - T - 0.2
        hi = np.array([max(r.x1 for r in rooms), max(r.y1 for r in rooms)]) + T + 0.2
        self.origin = lo
        self.shape = tuple((np.ceil((hi - lo) / NAV_CELL_M).astype(int) + 1)[::-1])  # (rows, cols)
        rows, cols = np.mgrid[0:self.shape[0], 0:self.shape[1]]
        self.xy = np.stack([lo[0] + cols * NAV_CELL_M, lo[1] + rows * NAV_CELL_M], -1)
        self.room = np.full(self.shape, -1, np.int16)
        for r in rooms:
            inside = ((self.xy[..., 0] > r.x0) & (self.xy[..., 0] < r.x1) & (self.xy[..., 1] > r.y0)
                      & (self.xy[..., 1] < r.y1))
            self.room[inside] = r.index
        self.door_gap = np.zeros(self.shape, bool)
        self.keepout = np.zeros(self.shape, bool)  # no furniture in front of doors
        for d in doors:
            a, o = d.axis, 1 - d.axis
            lo_p, hi_p = sorted((d.plane_a, d.plane_b))
            along = (self.xy[..., o] > d.lo) & (self.xy[..., o] < d.hi)
            self.door_gap |= along & (self.xy[..., a] >= lo_p - 1e-9) & (self.xy[..., a] <= hi_p + 1e-9)
            wide = (self.xy[..., o] > d.lo - 0.35) & (self.xy[..., o] < d.hi + 0.35)
            self.keepout |= wide & (self.xy[..., a] > lo_p - 1.1) & (self.xy[..., a] < hi_p + 1.1)
        self.room[self.door_gap] = -2
        self.occupied = np.zeros(self.shape, bool)

    def footprint_mask(self, fp: Footprint, margin: float) -> np.ndarray:
        mask = np.zeros(self.shape, np.uint8)
        pts = (fp.corners(margin) - self.origin) / NAV_CELL_M
        cv2.fillPoly(mask, [np.round(pts * 16).astype(np.int32)], 1, cv2.LINE_8, shift=4)
        return mask.astype(bool)

    def free(self) -> np.ndarray:
        return (self.room != -1) & ~self.occupied

    def clearance(self) -> np.ndarray:
        return (ndimage.distance_transform_edt(self.free()) * NAV_CELL_M).astype(np.float32)


def _rooms_connected(grid: _NavGrid, clearance_m: float, rooms: list[Room], min_free_fraction: float) -> bool:
    """True if the cells with enough clearance form one component reaching every room, each room keeping
    at least ``min_free_fraction`` of its floor navigable (so cameras can walk around, not along one lane)."""
    nav = grid.clearance() >= clearance_m
    labels, _ = ndimage.label(nav)
    main = labels[nav]
    if main.size == 0:
        return False
    biggest = np.bincount(main).argmax()
    comp = labels == biggest
    return all((comp & (grid.room == r.index)).sum() * NAV_CELL_M**2 >= min_free_fraction * np.prod(r.size)
               for r in rooms)


def _place_furniture(b: _MeshBuilder, cfg: SyntheticSceneConfig, rooms: list[Room], grid: _NavGrid,
                     rng: np.random.Generator, difficulty_rng: np.random.Generator | None = None) -> list[dict]:
    """Place 'furniture_per_room' pieces per room: wall pieces back to a wall, others free-standing.

    A piece is kept only if its footprint (plus 4 cm) is inside its room, clear of other pieces and of the
    zones in front of doors, and if all rooms stay connected with enough navigable floor.
    """
    placed: list[dict] = []
    # config repeated_furniture: kind -> (piece seed, first surface, number of surfaces) of its first piece; a
    # copy is built from the same seed (same size and layout) and shares that piece's textures
    templates: dict[str, tuple[int, int, int]] = {}
    max_h = cfg.room_height - 0.45  # lights hang above every piece of furniture
    nav_clear = cfg.camera_clearance + 0.05
    # Wall sides: (coordinate range along the wall, position of the piece's centre, yaw turning the
    # piece's back (local +y) towards the wall).
    for room in rooms:
        n_items = int(rng.integers(cfg.furniture_per_room[0], cfg.furniture_per_room[1] + 1))
        n_wall = int(round(n_items * rng.uniform(0.6, 0.85)))
        kinds = [_WALL_KINDS[int(rng.integers(0, len(_WALL_KINDS)))] for _ in range(n_wall)]
        kinds += [_FREE_KINDS[int(rng.integers(0, len(_FREE_KINDS)))] for _ in range(n_items - n_wall)]
        for k, kind in enumerate(kinds):
            builder, against_wall = _FURNITURE[kind]
            name = f"room{room.index}.{kind}{k}"
            for _attempt in range(40):
                # Every builder draws the piece's dimensions first and returns them when called without a
                # mesh builder: a dry run with the piece's seed tells the footprint before it is placed.
                piece_seed = int(rng.integers(1 << 62))
                copy_of = None
                if (difficulty_rng is not None and cfg.repeated_furniture > 0 and kind in templates
                        and difficulty_rng.random() < cfg.repeated_furniture):
                    copy_of = templates[kind]
                    piece_seed = copy_of[0]
                w, d = builder(None, np.random.default_rng(piece_seed), name, None, 0.0, max_h, cfg.room_height)
                if against_wall:
                    side = int(rng.integers(0, 4))
                    along = ((room.x0, room.x1), (room.y0, room.y1))[side % 2]
                    if along[1] - along[0] < w + 0.1:
                        continue
                    s = rng.uniform(along[0] + w / 2 + 0.05, along[1] - w / 2 - 0.05)
                    off = d / 2 + 0.06  # back 6 cm off the wall: the 4 cm placement margin stays in the room
                    xy = ((s, room.y0 + off), (room.x1 - off, s), (s, room.y1 - off), (room.x0 + off, s))[side]
                    yaw = (math.pi, -math.pi / 2, 0.0, math.pi / 2)[side]  # south, east, north, west wall
                else:
                    margin = 0.7 + max(w, d) / 2
                    if room.size.min() < 2 * margin:
                        continue
                    xy = (rng.uniform(room.x0 + margin, room.x1 - margin), rng.uniform(room.y0 + margin,
                                                                                      room.y1 - margin))
                    yaw = rng.uniform(-math.pi, math.pi)
                fp = Footprint(np.asarray(xy, float), np.array([w, d]) / 2, yaw)
                body = grid.footprint_mask(fp, 0.0)
                if np.any(body & (grid.room != room.index)) or np.any(grid.footprint_mask(fp, 0.04)
                                                                      & (grid.occupied | grid.keepout)):
                    continue
                grid.occupied |= body
                if not _rooms_connected(grid, nav_clear, rooms, MIN_NAVIGABLE_FRACTION):
                    grid.occupied &= ~body
                    continue
                first = len(b.surfaces)
                builder(b, np.random.default_rng(piece_seed), name, np.asarray(xy, float), yaw, max_h, cfg.room_height)
                count = len(b.surfaces) - first
                if copy_of is not None and count == copy_of[2]:
                    for k in range(count):
                        b.surfaces[first + k].texture_of = copy_of[1] + k
                elif kind not in templates:
                    templates[kind] = (piece_seed, first, count)
                placed.append({"name": name, "kind": kind, "room": room.index, "footprint": fp})
                break
    return placed


# ----------------------------------------------------------------------------------------------
# Entry point
# ----------------------------------------------------------------------------------------------


def _add_windows(b: _MeshBuilder, cfg: SyntheticSceneConfig, free_walls: list[tuple],
                 rng: np.random.Generator) -> list[Window]:
    """Up to ``windows_per_room`` window panes per room, on walls without a door, 2 mm in front of the wall (the
    wall itself stays closed: daylight is computed through the pane's rectangle, see render.py)."""
    windows = []
    by_room: dict[int, list[tuple]] = {}
    for wall in free_walls:
        by_room.setdefault(wall[0], []).append(wall)
    for room, walls in sorted(by_room.items()):
        chosen = rng.permutation(len(walls))[:cfg.windows_per_room]
        for k in chosen:
            _, origin, u, n, length = walls[int(k)]
            width = min(rng.uniform(0.9, 1.6), length - 0.6)
            if width < 0.5:
                continue
            z0, z1 = 0.9, min(2.2, cfg.room_height - 0.25)
            s = rng.uniform(0.3 + width / 2, length - 0.3 - width / 2)
            centre = origin + s * u + 0.5 * (z0 + z1) * Z_AXIS
            b.add_rect_surface("window", {}, "window", f"room{room}.window{len(windows)}", centre + 0.002 * n, n, u,
                               width, z1 - z0)
            windows.append(Window(room, [float(x) for x in centre], [float(x) for x in n], [float(x) for x in u],
                                  [float(width / 2), float((z1 - z0) / 2)]))
    return windows


def build_world(cfg: SyntheticSceneConfig, rng: np.random.Generator,
                difficulty_rng: np.random.Generator | None = None) -> World:
    """Rooms, doors, furniture and the navigation grid for ``cfg`` (deterministic for ``rng``'s state).

    ``difficulty_rng`` draws the texture and layout difficulties of the config (plain walls, repeated
    furniture, windows) from a stream of its own, so that each of them changes nothing else."""
    rooms, doors = _layout_rooms(cfg, rng)
    b = _MeshBuilder()
    free_walls = _build_room_shell(b, cfg, rooms, doors, rng, difficulty_rng)
    grid = _NavGrid(rooms, doors, cfg.wall_thickness)
    if not _rooms_connected(grid, cfg.camera_clearance + 0.05, rooms, MIN_NAVIGABLE_FRACTION):
        raise WorldGenerationError("the empty rooms are not connected through their doors; increase door_width "
                                   f"({cfg.door_width}) relative to camera_clearance ({cfg.camera_clearance})")
    furniture = _place_furniture(b, cfg, rooms, grid, rng, difficulty_rng)
    # windows last: the surfaces before them (and their texture streams) are those of the scene without windows
    windows = _add_windows(b, cfg, free_walls, difficulty_rng) if cfg.windows_per_room > 0 else []
    V, T, sid, origin, u, v, uv0 = b.arrays()
    normal = np.cross(u, v)
    return World(rooms=rooms, doors=doors, surfaces=b.surfaces, furniture=furniture, vertices=V, triangles=T,
                 tri_surface=sid, tri_origin=origin, tri_u=u, tri_v=v, tri_uv0=uv0, tri_normal=normal,
                 room_height=cfg.room_height, nav_origin=grid.origin.copy(), nav_clearance=grid.clearance(),
                 nav_room=grid.room.copy(), windows=windows)


# ----------------------------------------------------------------------------------------------
# Objects moved between sessions (config moved_objects_per_session)
# ----------------------------------------------------------------------------------------------

MOVABLE_KINDS = ("chair", "boxes", "table")


def piece_triangles(world: World, name: str) -> np.ndarray:
    """Triangle ids (T,) of the furniture piece ``name`` (its surfaces are named ``<name>.<part>``)."""
    surfaces = np.array([s.name.startswith(name + ".") for s in world.surfaces])
    return np.flatnonzero(surfaces[world.tri_surface])


def moved_world(world: World, count: int, rng: np.random.Generator, camera_centres: np.ndarray,
                min_camera_distance: float = 0.3) -> tuple[World, list[str]]:
    """A copy of ``world`` with ``count`` free-standing pieces (chairs, boxes, tables) turned about their centre
    by 20-70 degrees and shifted by up to 0.3 m: a session in which someone moved the furniture.

    A move is kept only if the piece stays inside its room (5 cm from the walls), keeps 2 cm from every other
    piece and ``min_camera_distance`` from every camera centre (N, 3) of the session. Returns the world and the
    moved pieces' names (fewer than ``count`` if no valid move was found)."""
    from sldstar.scene.synthetic.render import Raycaster  # render imports this module

    candidates = [f for f in world.furniture if f["kind"] in MOVABLE_KINDS]
    order = rng.permutation(len(candidates))
    V, origin, u, v = world.vertices.copy(), world.tri_origin.copy(), world.tri_u.copy(), world.tri_v.copy()
    moved: list[str] = []
    floor = np.array([s.role == "floor" for s in world.surfaces])[world.tri_surface]
    for k in order:
        if len(moved) == count:
            break
        piece = candidates[int(k)]
        tris = piece_triangles(world, piece["name"])
        others = np.setdiff1d(np.flatnonzero(~floor), tris)
        rest = Raycaster(V, world.triangles[others])
        verts = np.unique(world.triangles[tris])
        room = world.rooms[piece["room"]]
        for _attempt in range(10):
            angle = np.radians(rng.uniform(20.0, 70.0)) * rng.choice([-1.0, 1.0])
            c, s_ = math.cos(angle), math.sin(angle)
            Rz = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]])
            shift = np.append(rng.uniform(-0.3, 0.3, 2), 0.0)
            pivot = np.append(piece["footprint"].centre, 0.0)
            new_verts = (V[verts] - pivot) @ Rz.T + pivot + shift
            if not np.all(room.contains(new_verts[:, :2], margin=0.05)):
                continue
            if np.min(rest.distance(new_verts)) < 0.02:
                continue
            moved_rc = Raycaster(np.asarray(new_verts), np.searchsorted(verts, world.triangles[tris]))
            if len(camera_centres) and np.min(moved_rc.distance(camera_centres)) < min_camera_distance:
                continue
            V[verts] = new_verts
            origin[tris] = (origin[tris] - pivot) @ Rz.T + pivot + shift
            u[tris], v[tris] = u[tris] @ Rz.T, v[tris] @ Rz.T
            moved.append(piece["name"])
            break
    return replace(world, vertices=V, tri_origin=origin, tri_u=u, tri_v=v, tri_normal=np.cross(u, v)), moved
