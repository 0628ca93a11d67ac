"""The procedural indoor scene of the synthetic generator: an L-shaped room with furniture.

World frame: z up, floor at z = 0, metres. The room is the L-shaped polygon
(0,0) (W,0) (W,D-b) (W-a,D-b) (W-a,D) (0,D): a W x D rectangle with its north-east corner
(a x b) cut away, so no symmetry of the room maps onto itself. Every surface is its own
triangle mesh, and its index in `Scene.surfaces` is the geometry id Open3D gives it, so a ray
hit's geometry id says which material and palette colour the hit point.

Objects sit either in a band along the walls (less than ~0.65 m deep) or in the interior of the
left arm (more than ~2 m from every wall), which leaves a free corridor 1.1-1.6 m from the walls
for the cameras (see paths.py).
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Patch:
    """A rectangle of its own texture on a surface (a poster on a wall, a rug on the floor).

    (u0, u1) x (v0, v1) in the surface's (u, v) coordinates: along the wall and height for walls,
    world x and y for the floor.
    """

    u0: float
    u1: float
    v0: float
    v1: float
    style: str  # "abstract" | "stripes" | "grid" | "landscape" | "rug"
    palette: np.ndarray  # [3, 3] RGB in [0, 1]
    seed: int


@dataclass(frozen=True)
class Surface:
    """One textured mesh. `origin` and `axis_u` anchor texture coordinates (wall start and
    direction for walls, grain direction for wood); `palette` rows are the base colours."""

    id: int
    name: str
    material: str
    palette: np.ndarray  # [3, 3] RGB in [0, 1]
    seed: int
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # [3]
    axis_u: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))  # [3]
    shape: str = "mesh"  # "cylinder" (vertical axis through origin) | "sphere" (centred on origin) | "mesh"
    patches: tuple[Patch, ...] = ()
    # A surface merged from many small boxes (the books) colours each by the box a point is in:
    parts: np.ndarray | None = None  # [B, 6] axis-aligned boxes x0, y0, z0, x1, y1, z1
    part_colours: np.ndarray | None = None  # [B, 3]


@dataclass(frozen=True)
class SceneObject:
    """A piece of furniture, for the manifest and the top view (its meshes are in `Scene.meshes`)."""

    name: str
    kind: str  # "box" | "cylinder" | "sphere"
    center: tuple[float, float, float]  # centre of the bounding box
    size: tuple[float, float, float]  # extent along the object's own x, y and world z
    yaw_deg: float

    def footprint(self) -> np.ndarray:  # [K, 2] closed outline in the xy plane
        cx, cy, _ = self.center
        if self.kind == "box":
            hx, hy = self.size[0] / 2, self.size[1] / 2
            local = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        else:
            ang = np.linspace(0, 2 * np.pi, 33)[:-1]
            local = np.stack([np.cos(ang), np.sin(ang)], 1) * (self.size[0] / 2)
        c, s = np.cos(np.radians(self.yaw_deg)), np.sin(np.radians(self.yaw_deg))
        return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


@dataclass(frozen=True)
class Scene:
    seed: int
    polygon: np.ndarray  # [6, 2] room outline, counter-clockwise
    height: float
    surfaces: tuple[Surface, ...]
    meshes: tuple[tuple[np.ndarray, np.ndarray], ...]  # per surface: vertices [V, 3] f32, triangles [T, 3] u32
    objects: tuple[SceneObject, ...]

    def raycasting_scene(self):
        """A fresh Open3D RaycastingScene holding every surface, geometry id = surface index."""
        import open3d as o3d

        rc = o3d.t.geometry.RaycastingScene()
        for surface, (vertices, triangles) in zip(self.surfaces, self.meshes):
            gid = rc.add_triangles(o3d.core.Tensor(vertices), o3d.core.Tensor(triangles))
            assert gid == surface.id, "geometry ids must follow the surface order"
        return rc

    def boundary_distance(self, xy: np.ndarray) -> np.ndarray:
        """Distance [N] of points xy [N, 2] to the room outline (inside or out)."""
        return _polygon_edge_distance(self.polygon, xy)

    def contains(self, xy: np.ndarray) -> np.ndarray:
        """[N] bool: points xy [N, 2] strictly inside the room outline (even-odd rule)."""
        x, y = xy[:, 0:1], xy[:, 1:2]
        a, b = self.polygon, np.roll(self.polygon, -1, axis=0)
        crosses = ((a[:, 1] > y) != (b[:, 1] > y)) & (
            x < (b[:, 0] - a[:, 0]) * (y - a[:, 1]) / (b[:, 1] - a[:, 1] + 1e-12) + a[:, 0]
        )
        return crosses.sum(1) % 2 == 1

    def describe(self) -> dict:
        """The short scene description of the manifest."""
        xs, ys = self.polygon[:, 0], self.polygon[:, 1]
        W, D = float(xs.max()), float(ys.max())
        notch = [float(W - self.polygon[3, 0]), float(D - self.polygon[2, 1])]
        return {
            "room": {
                "shape": "L (rectangle W x D with its north-east corner a x b removed)",
                "size_m": [round(W, 3), round(D, 3), round(self.height, 3)],
                "notch_m": [round(v, 3) for v in notch],
                "outline_xy": np.round(self.polygon, 3).tolist(),
            },
            "objects": [
                {"name": o.name, "kind": o.kind, "center": [round(v, 3) for v in o.center],
                 "size": [round(v, 3) for v in o.size], "yaw_deg": round(o.yaw_deg, 1)}
                for o in self.objects
            ],
            "surfaces": len(self.surfaces),
        }


def _polygon_edge_distance(polygon: np.ndarray, xy: np.ndarray) -> np.ndarray:
    x, y = xy[:, 0].astype(np.float32), xy[:, 1].astype(np.float32)
    best = np.full(len(xy), np.inf, np.float32)
    for a, b in zip(polygon, np.roll(polygon, -1, axis=0)):  # one edge at a time: few, long arrays
        e = (b - a).astype(np.float32)
        dx, dy = x - np.float32(a[0]), y - np.float32(a[1])
        t = np.clip((dx * e[0] + dy * e[1]) * np.float32(1.0 / (e @ e)), 0.0, 1.0)
        dx -= t * e[0]
        dy -= t * e[1]
        np.minimum(best, dx * dx + dy * dy, out=best)
    return np.sqrt(best)

# ----------------------------------------------------------------------------- mesh primitives

# Box corner k has offsets (k & 1, k >> 1 & 1, k >> 2 & 1); quads wound counter-clockwise seen from outside.
_BOX_QUADS = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]


def _rot_z(yaw_deg: float) -> np.ndarray:  # [3, 3]
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_mesh(center, size, yaw_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    k = np.arange(8)
    unit = np.stack([k & 1, (k >> 1) & 1, (k >> 2) & 1], 1) - 0.5  # [8, 3]
    vertices = (unit * np.asarray(size)) @ _rot_z(yaw_deg).T + np.asarray(center)
    triangles = [t for a, b, c, d in _BOX_QUADS for t in ((a, b, c), (a, c, d))]
    return vertices, np.array(triangles)


def cylinder_mesh(center, radius: float, height: float, segments: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """Closed cylinder around a vertical axis; `center` is the centre of its bounding box."""
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(ang) * radius, np.sin(ang) * radius, np.zeros(segments)], 1)
    bottom = ring + [0, 0, -height / 2]
    top = ring + [0, 0, height / 2]
    vertices = np.concatenate([bottom, top, [[0, 0, -height / 2], [0, 0, height / 2]]]) + np.asarray(center)
    i = np.arange(segments)
    j = (i + 1) % segments
    cb, ct = 2 * segments, 2 * segments + 1
    side = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
    caps = np.concatenate([np.stack([np.full_like(i, ct), i + segments, j + segments], 1),
                           np.stack([np.full_like(i, cb), j, i], 1)])
    return vertices, np.concatenate([side, caps])


def sphere_mesh(center, radius: float, rings: int = 16, segments: int = 32) -> tuple[np.ndarray, np.ndarray]:
    theta = np.linspace(0, np.pi, rings + 1)[1:-1]
    phi = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    t, p = np.meshgrid(theta, phi, indexing="ij")
    body = np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], -1).reshape(-1, 3)
    vertices = np.concatenate([body, [[0, 0, 1], [0, 0, -1]]]) * radius + np.asarray(center)
    north, south = len(body), len(body) + 1
    tris = []
    for r in range(rings - 1):
        for s in range(segments):
            a, b = r * segments + s, r * segments + (s + 1) % segments
            if r == 0:
                tris.append((north, a, b))
            if r == rings - 2:
                tris.append((south, b, a))
            else:
                c, d = a + segments, b + segments
                tris += [(a, c, d), (a, d, b)]
    return vertices, np.array(tris)


def _merge(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    vertices, triangles, offset = [], [], 0
    for v, t in parts:
        vertices.append(v)
        triangles.append(t + offset)
        offset += len(v)
    return np.concatenate(vertices), np.concatenate(triangles)


# ----------------------------------------------------------------------------- palettes


def _hsv(h: float, s: float, v: float) -> list[float]:
    return list(colorsys.hsv_to_rgb(h % 1.0, float(np.clip(s, 0, 1)), float(np.clip(v, 0, 1))))


def _palette(rng: np.random.Generator, sat: tuple[float, float], val: tuple[float, float]) -> np.ndarray:
    """Three related colours: a base, a hue-shifted partner and a darker accent. [3, 3]"""
    h = rng.uniform()
    s = rng.uniform(*sat)
    v = rng.uniform(*val)
    return np.array([
        _hsv(h, s, v),
        _hsv(h + rng.uniform(0.05, 0.2), s * rng.uniform(0.7, 1.3), v * rng.uniform(0.8, 1.0)),
        _hsv(h + rng.uniform(0.3, 0.7), min(1.0, s + 0.25), v * rng.uniform(0.45, 0.7)),
    ])


# ----------------------------------------------------------------------------- the room


class _Builder:
    def __init__(self, seed: int):
        self.rng = np.random.default_rng([seed, 1])
        self.surfaces: list[Surface] = []
        self.meshes: list[tuple[np.ndarray, np.ndarray]] = []
        self.objects: list[SceneObject] = []

    def add(self, name: str, material: str, mesh, palette: np.ndarray, **kwargs) -> None:
        vertices, triangles = mesh
        self.surfaces.append(Surface(id=len(self.surfaces), name=name, material=material, palette=palette,
                                     seed=int(self.rng.integers(1 << 31)), **kwargs))
        self.meshes.append((np.ascontiguousarray(vertices, np.float32), np.ascontiguousarray(triangles, np.uint32)))

    def add_box(self, name, material, center, size, yaw=0.0, palette=None, record=True, **kwargs) -> None:
        if palette is None:
            palette = _palette(self.rng, (0.3, 0.75), (0.45, 0.85))
        axis = _rot_z(yaw)[:, int(np.argmax(size[:2]))]  # grain along the longer side
        self.add(name, material, box_mesh(center, size, yaw), palette, origin=np.asarray(center, float),
                 axis_u=axis, **kwargs)
        if record:
            self.objects.append(SceneObject(name, "box", tuple(map(float, center)), tuple(map(float, size)),
                                            float(yaw)))

    def add_cylinder(self, name, material, center, radius, height, palette, record=True) -> None:
        """A vertical cylinder; its texture and shading origin is the centre of its base."""
        base = np.array([center[0], center[1], center[2] - height / 2])
        self.add(name, material, cylinder_mesh(center, radius, height), palette, origin=base, shape="cylinder")
        if record:
            self.objects.append(SceneObject(name, "cylinder", tuple(map(float, center)),
                                            (2 * radius, 2 * radius, height), 0.0))

    def wall_patches(self, length: float, avoid: tuple[float, float] | None) -> tuple[Patch, ...]:
        """Posters at eye height along a wall, never overlapping each other or `avoid` (a u range)."""
        patches: list[Patch] = []
        u = self.rng.uniform(0.4, 1.0)
        while u < length - 1.0:
            w, h = self.rng.uniform(0.5, 1.1), self.rng.uniform(0.45, 0.9)
            if u + w > length - 0.3:
                break
            if avoid is None or u + w < avoid[0] or u > avoid[1]:
                v0 = self.rng.uniform(1.15, 2.05 - h * 0.5)
                style = ["abstract", "stripes", "grid", "landscape"][int(self.rng.integers(4))]
                patches.append(Patch(u, u + w, v0, v0 + h, style, _palette(self.rng, (0.5, 0.95), (0.6, 0.95)),
                                     int(self.rng.integers(1 << 31))))
            u += w + self.rng.uniform(0.6, 1.8)
        return tuple(patches)


def build_scene(seed: int = 0) -> Scene:
    """The room and furniture for `seed` (the same seed always gives the same scene).
    Over 80 lines: the furniture is placed piece by piece, each a few lines, as a list to read."""
    b = _Builder(seed)
    rng = b.rng
    W, D = rng.uniform(8.4, 9.0), rng.uniform(6.8, 7.4)
    na, nb = rng.uniform(2.6, 3.0), rng.uniform(2.2, 2.7)  # the missing north-east corner
    H = rng.uniform(2.6, 2.85)
    poly = np.array([[0, 0], [W, 0], [W, D - nb], [W - na, D - nb], [W - na, D], [0, D]], float)

    # Floor and ceiling: a fan from the reflex corner (vertex 3) covers the L exactly.
    fan = np.array([[3, 4, 5], [3, 5, 0], [3, 0, 1], [3, 1, 2]])
    floor_rugs = tuple(
        Patch(u0, u1, v0, v1, "rug", _palette(rng, (0.45, 0.8), (0.35, 0.7)), int(rng.integers(1 << 31)))
        for u0, u1, v0, v1 in [(0.9, W - na - 0.9, D - 3.9, D - 1.1), (W - na + 0.2, W - 0.9, 1.2, D - nb - 1.2)]
    )
    hue = rng.uniform(0.05, 0.1)  # wood: orange-brown hues only
    wood_floor = np.array([_hsv(hue, rng.uniform(0.45, 0.6), rng.uniform(0.55, 0.7)),
                           _hsv(hue + rng.uniform(-0.03, 0.03), rng.uniform(0.3, 0.5), rng.uniform(0.35, 0.5)),
                           _hsv(hue, 0.5, 0.25)])
    b.add("floor", "planks", (np.c_[poly, np.zeros(6)], fan), wood_floor, patches=floor_rugs)
    b.add("ceiling", "ceiling", (np.c_[poly, np.full(6, H)], fan[:, ::-1]), _palette(rng, (0.03, 0.1), (0.85, 0.95)))

    # Walls, counter-clockwise; quads reach 5 cm past the floor, the ceiling and the room's convex
    # corners so that no ray slips through a seam between two meshes.
    styles = ["plaster", "brick", "wallpaper", "panels", "plaster", "wallpaper"]
    rng.shuffle(styles)
    convex = [True, True, True, False, True, True]  # vertex 3 is the reflex corner
    door_u = None
    for k in range(6):
        p0, p1 = poly[k], poly[(k + 1) % 6]
        length = float(np.linalg.norm(p1 - p0))
        e = (p1 - p0) / length
        q0 = p0 - 0.05 * e * convex[k]
        q1 = p1 + 0.05 * e * convex[(k + 1) % 6]
        quad = np.array([[*q0, -0.05], [*q1, -0.05], [*q1, H + 0.05], [*q0, H + 0.05]])
        if k == 1:  # the door is on the east wall
            door_u = (rng.uniform(1.7, D - nb - 1.6), 0.9)
        avoid = (door_u[0] - 0.8, door_u[0] + 0.8) if k == 1 else None
        palette = _palette(rng, (0.12, 0.4), (0.6, 0.88)) if styles[k] != "brick" else np.array(
            [_hsv(rng.uniform(0.0, 0.06), 0.55, 0.6), _hsv(0.05, 0.45, 0.5), _hsv(0.1, 0.1, 0.75)])
        b.add(f"wall_{k}", styles[k], (quad, np.array([[0, 3, 2], [0, 2, 1]])), palette,
              origin=np.array([*p0, 0.0]), axis_u=np.array([*e, 0.0]), patches=b.wall_patches(length, avoid))

    # Wall band: a bookshelf on the west wall.
    shelf_y = rng.uniform(0.45, 0.6) * D
    sw, sd, sh = 1.15, 0.36, 1.92
    boards = [0.04, 0.5, 0.95, 1.42, sh - 0.02]
    parts = [box_mesh((0.02 + sd / 2, shelf_y + s * (sw / 2 - 0.01), sh / 2), (sd, 0.02, sh)) for s in (-1, 1)]
    parts += [box_mesh((0.02 + sd / 2, shelf_y, z), (sd, sw, 0.03)) for z in boards]
    parts.append(box_mesh((0.025, shelf_y, sh / 2), (0.01, sw, sh)))
    b.add("shelf", "wood", _merge(parts), _palette(rng, (0.35, 0.6), (0.35, 0.6)),
          origin=np.array([0.2, shelf_y, 0.0]), axis_u=np.array([0.0, 1.0, 0.0]))
    b.objects.append(SceneObject("shelf", "box", (0.02 + sd / 2, shelf_y, sh / 2), (sd, sw, sh), 0.0))
    books, book_boxes, book_colours = [], [], []
    for level, z in enumerate(boards[:4]):
        y = shelf_y - sw / 2 + 0.03 + rng.uniform(0.0, 0.1)
        while True:
            if rng.uniform() < 0.12 and level > 0:  # a small box instead of a book
                w, h, d = rng.uniform(0.14, 0.24), rng.uniform(0.1, 0.2), rng.uniform(0.2, 0.3)
                kind = "painted"
            else:
                w, h, d = rng.uniform(0.04, 0.08), rng.uniform(0.2, 0.34), rng.uniform(0.18, 0.26)
                kind = "book"
            if y + w > shelf_y + sw / 2 - 0.03:
                break
            if rng.uniform() > 0.08:  # leave some gaps
                center, size = (0.04 + d / 2, y + w / 2, z + 0.015 + h / 2), (d, w, h)
                colour = _palette(rng, (0.35, 0.9), (0.3, 0.85))
                if kind == "book":
                    books.append(box_mesh(center, size))
                    half = np.divide(size, 2)
                    book_boxes.append(np.r_[np.subtract(center, half), np.add(center, half)])
                    book_colours.append(colour[0])
                else:
                    b.add_box(f"box_{len(b.surfaces)}", kind, center, size, palette=colour, record=False)
            y += w + rng.uniform(0.0, 0.01)
    b.add("books", "books", _merge(books), _palette(rng, (0.3, 0.6), (0.5, 0.8)),
          parts=np.array(book_boxes), part_colours=np.array(book_colours))

    # South wall: a sideboard with a monitor and a vase on it.
    sx = rng.uniform(0.32, 0.45) * W
    b.add_box("sideboard", "wood", (sx, 0.25, 0.4), (1.7, 0.46, 0.8))
    b.add_box("monitor", "screen", (sx - 0.25, 0.22, 0.8 + 0.08 + 0.22), (0.72, 0.05, 0.44),
              palette=np.array([[0.08, 0.08, 0.1], [0.2, 0.35, 0.6], [0.9, 0.6, 0.3]]))
    b.add_box("monitor_stand", "metal", (sx - 0.25, 0.22, 0.84), (0.22, 0.16, 0.08),
              palette=np.array([[0.3, 0.3, 0.32], [0.5, 0.5, 0.52], [0.15, 0.15, 0.15]]))
    b.add_cylinder("vase", "ceramic", (sx + 0.5, 0.25, 0.8 + 0.15), 0.09, 0.3, _palette(rng, (0.5, 0.9), (0.5, 0.9)))

    # South-east corner: a stack of cardboard boxes, slightly turned.
    b.add_box("box_large", "cardboard", (W - 0.42, 0.4, 0.27), (0.62, 0.56, 0.54), yaw=rng.uniform(-6, 6),
              palette=np.array([[0.62, 0.45, 0.28], [0.52, 0.37, 0.22], [0.8, 0.75, 0.6]]))
    b.add_box("box_top", "cardboard", (W - 0.4, 0.38, 0.54 + 0.17), (0.44, 0.36, 0.34), yaw=rng.uniform(8, 20),
              palette=np.array([[0.7, 0.55, 0.35], [0.55, 0.42, 0.25], [0.25, 0.3, 0.5]]))
    b.add_box("crate", "painted", (W - 1.08, 0.3, 0.33), (0.5, 0.48, 0.66), yaw=rng.uniform(-10, 10))

    # East wall: a door, 2 cm proud of the wall.
    b.add_box("door", "door", (W - 0.02, door_u[0], 1.03), (0.04, door_u[1], 2.06),
              palette=_palette(rng, (0.2, 0.5), (0.4, 0.8)))

    # North wall: a tall cabinet and a bin; notch walls: a plant and a stool.
    b.add_box("cabinet", "painted", (rng.uniform(0.7, 1.4), D - 0.27, 0.72), (0.9, 0.5, 1.44))
    b.add_cylinder("bin", "metal", (W - na - 0.3, D - 0.3, 0.24), 0.18, 0.48, _palette(rng, (0.1, 0.5), (0.4, 0.7)))
    px = W - na + rng.uniform(0.45, 0.65) * na
    b.add_cylinder("pot", "ceramic", (px, D - nb - 0.3, 0.23), 0.22, 0.46, _palette(rng, (0.5, 0.8), (0.45, 0.75)),
                   record=False)
    b.add("plant", "foliage", sphere_mesh((px, D - nb - 0.3, 0.72), 0.3), _palette(rng, (0.5, 0.8), (0.3, 0.6)),
          origin=np.array([px, D - nb - 0.3, 0.72]), shape="sphere")
    b.objects.append(SceneObject("plant", "cylinder", (px, D - nb - 0.3, 0.5), (0.6, 0.6, 1.0), 0.0))  # pot and plant
    b.add_cylinder("stool", "painted", (W - na - 0.32, D - nb + 0.5, 0.24), 0.19, 0.48,
                   _palette(rng, (0.5, 0.9), (0.4, 0.8)))

    # Interior of the left arm: a table (top and legs are one surface) and a structural pillar.
    tx, ty = (W - na) / 2 + rng.uniform(-0.1, 0.1), D - 2.1 - 0.7 + rng.uniform(-0.15, 0.1)
    tw, tl, th = 0.85, 1.4, 0.76
    legs = [box_mesh((tx + sx_ * (tw / 2 - 0.06), ty + sy_ * (tl / 2 - 0.06), (th - 0.04) / 2), (0.05, 0.05, th - 0.04))
            for sx_ in (-1, 1) for sy_ in (-1, 1)]
    b.add("table", "table", _merge([box_mesh((tx, ty, th - 0.02), (tw, tl, 0.04))] + legs),
          _palette(rng, (0.35, 0.6), (0.45, 0.7)), origin=np.array([tx, ty, th - 0.04]),
          axis_u=np.array([0.0, 1.0, 0.0]))
    b.objects.append(SceneObject("table", "box", (tx, ty, th / 2), (tw, tl, th), 0.0))
    b.add_box("laptop", "screen", (tx + 0.05, ty - 0.2, th + 0.012), (0.34, 0.24, 0.024), yaw=rng.uniform(-25, 25),
              palette=np.array([[0.55, 0.56, 0.6], [0.3, 0.3, 0.35], [0.1, 0.1, 0.12]]), record=False)
    b.add_box("book_pile", "painted", (tx - 0.15, ty + 0.35, th + 0.05), (0.3, 0.22, 0.1), yaw=rng.uniform(0, 40),
              record=False)
    pillar_xy = ((W - na) / 2 + rng.uniform(-0.15, 0.15), rng.uniform(2.3, 2.45))
    b.add_box("pillar", "concrete", (*pillar_xy, H / 2), (0.42, 0.42, H + 0.1),
              palette=np.array([[0.72, 0.7, 0.66], [0.48, 0.48, 0.5], [0.3, 0.29, 0.28]]))

    return Scene(seed=seed, polygon=poly, height=float(H), surfaces=tuple(b.surfaces), meshes=tuple(b.meshes),
                 objects=tuple(b.objects))
