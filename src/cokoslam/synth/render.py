"""CPU ray casting of the synthetic scene with Open3D: RGB, depth (camera z, metres) and surface ids.

Camera: OpenCV axes (x right, y down, z forward), pinhole with pixel centres at integer
coordinates, u = fx * x / z + cx. Pixel (u, v) casts the ray R @ [(u - cx) / fx, (v - cy) / fy, 1]
from the camera centre; that direction has camera z = 1, so Open3D's hit distance along it
is exactly the camera-space depth z (not the ray length).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cokoslam.synth.scene import Scene
from cokoslam.synth.texture import albedo

_LIGHT = np.array([0.35, -0.45, 0.82]) / np.linalg.norm([0.35, -0.45, 0.82])  # fixed "window" direction


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def for_size(cls, width: int, height: int) -> "Camera":
        """Square pixels with a ~64 degree horizontal field of view (fx = 0.8 * width)."""
        f = 0.8 * width
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:  # [3, 3]
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Hits:
    """Ray hits: `Renderer.cast` gives [H, W] images where marked, `Renderer.trace` flat [N]."""

    depth: np.ndarray  # [H, W] float32 camera z in metres, 0 where the ray hit nothing
    surface: np.ndarray  # [H, W] int64 surface id, -1 where the ray hit nothing
    primitive: np.ndarray  # [H*W] int64 triangle index within its surface's mesh
    points: np.ndarray  # [H*W, 3] float32 world hit points (undefined where missed)
    normals: np.ndarray  # [H*W, 3] float32 unit normals turned towards the camera
    cos_incidence: np.ndarray  # [H, W] |cos| of the angle between the ray and the surface normal


class Texturer:
    """Lit colours of ray hits from albedo maps baked once per face plane.

    The triangles of every surface are grouped by the plane they lie in (a wall, a box face, a
    cylinder facet). Each group gets an albedo image of `texel` metres in its own plane
    coordinates, evaluated from `albedo` the first time a ray hits the group; a hit then costs
    one bilinear lookup, for all pixels at once. The colour is still a function of the world
    point and the surface only: the group is the face the point lies on.
    """

    def __init__(self, scene: Scene, texel: float = 0.01):
        self.scene = scene
        self.texel = texel
        tri_group, axes, ranges, owner = [], [], [], []
        for surface, (vertices, triangles) in zip(scene.surfaces, scene.meshes):
            v = vertices.astype(np.float64)[triangles]  # [T, 3, 3]
            n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
            n /= np.linalg.norm(n, axis=1, keepdims=True)
            key = np.round(np.c_[n, (n * v[:, 0]).sum(1)], 4)  # plane: normal and offset
            _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
            tri_group.append(inverse.reshape(-1) + len(axes))
            for g, t in enumerate(first):
                normal = n[t]
                helper = np.eye(3)[int(np.argmin(np.abs(normal)))]
                a = np.cross(normal, helper)
                a /= np.linalg.norm(a)
                b = np.cross(normal, a)
                uv = np.stack([v[inverse.reshape(-1) == g] @ a, v[inverse.reshape(-1) == g] @ b], -1).reshape(-1, 2)
                lo = uv.min(0) - 2 * texel
                size = np.ceil((uv.max(0) + 2 * texel - lo) / texel).astype(int) + 1
                axes.append((a, b, normal * (normal @ v[t, 0])))
                ranges.append((lo[0], lo[1], size[0], size[1]))
                owner.append(surface.id)
        self._tri_offset = np.cumsum([0] + [len(t) for _, t in scene.meshes])[:-1]  # [S]
        self._tri_group = np.concatenate(tri_group)  # [total triangles] -> group
        self._a = np.array([a for a, _, _ in axes], np.float32)  # [G, 3]
        self._b = np.array([b for _, b, _ in axes], np.float32)
        self._origin = [o for _, _, o in axes]
        rng = np.array(ranges)
        self._u0, self._v0 = rng[:, 0].astype(np.float32), rng[:, 1].astype(np.float32)  # [G]
        self._U, self._V = rng[:, 2].astype(np.int64), rng[:, 3].astype(np.int64)
        self._owner = np.array(owner)
        self._offset = np.full(len(axes), -1, np.int64)  # start of each baked group in the atlas
        self._atlas = np.zeros((0, 3), np.float32)

    def _bake(self, groups: np.ndarray) -> None:
        """Evaluate the albedo images of `groups`, one `albedo` call per surface (a sphere has
        hundreds of tiny facets: per-group calls would cost more than the texels)."""
        images = [self._atlas]
        start = len(self._atlas)
        groups = np.asarray(groups)
        for sid in np.unique(self._owner[groups]):
            mine = groups[self._owner[groups] == sid]
            points = []
            for g in mine:
                gu, gv = np.meshgrid(self._u0[g] + np.arange(self._U[g]) * self.texel,
                                     self._v0[g] + np.arange(self._V[g]) * self.texel)  # [V, U]
                points.append(self._origin[g] + gu.reshape(-1, 1) * self._a[g] + gv.reshape(-1, 1) * self._b[g])
                self._offset[g] = start
                start += gu.size
            images.append(albedo(self.scene.surfaces[int(sid)], np.concatenate(points)).astype(np.float32))
        self._atlas = np.concatenate(images)

    def bake_all(self) -> tuple[np.ndarray, np.ndarray]:
        """Bake every face now; returns (offsets [G], atlas [T, 3]) for `load_baked` elsewhere
        (worker processes then skip the baking)."""
        self._bake(np.flatnonzero(self._offset < 0))
        return self._offset, self._atlas

    def load_baked(self, offsets: np.ndarray, atlas: np.ndarray) -> None:
        """Adopt the output of `bake_all` of a texturer of the same scene and texel."""
        if offsets.shape != self._offset.shape:
            raise ValueError("baked textures belong to another scene")
        self._offset, self._atlas = offsets, atlas

    def albedo_at(self, p: np.ndarray, ids: np.ndarray, prims: np.ndarray) -> np.ndarray:
        """Albedo [N, 3] of hit points p [N, 3] on surfaces ids [N], triangles prims [N]."""
        g = self._tri_group[self._tri_offset[ids] + prims]  # [N]
        new = np.unique(g[self._offset[g] < 0])
        if len(new):
            self._bake(new)
        p = p.astype(np.float32)
        a, b = self._a[g], self._b[g]
        u = (p[:, 0] * a[:, 0] + p[:, 1] * a[:, 1] + p[:, 2] * a[:, 2] - self._u0[g]) * np.float32(1 / self.texel)
        v = (p[:, 0] * b[:, 0] + p[:, 1] * b[:, 1] + p[:, 2] * b[:, 2] - self._v0[g]) * np.float32(1 / self.texel)
        U = self._U[g]
        u = np.clip(u, 0, U - 1.001)
        v = np.clip(v, 0, self._V[g] - 1.001)
        iu, iv = u.astype(np.int64), v.astype(np.int64)
        fu, fv = (u - iu)[:, None], (v - iv)[:, None]
        i00 = self._offset[g] + iv * U + iu
        atlas = self._atlas
        top = np.take(atlas, i00, axis=0)
        top += (np.take(atlas, i00 + 1, axis=0) - top) * fu
        bottom = np.take(atlas, i00 + U, axis=0)
        bottom += (np.take(atlas, i00 + U + 1, axis=0) - bottom) * fu
        top += (bottom - top) * fv
        return top

    def shade(self, p: np.ndarray, normals: np.ndarray, ids: np.ndarray, prims: np.ndarray) -> np.ndarray:
        """Lit colour [N, 3] uint8 of hit points p [N, 3] with shading normals [N, 3] on
        surfaces ids [N], triangles prims [N].

        Lambertian with a fixed light and a soft sky term, plus darkening in the room's corners
        (a function of position only), so the colour never depends on the viewer.
        """
        scene = self.scene
        out = self.albedo_at(p, ids, prims)
        lambert = normals[:, 0] * _LIGHT[0] + normals[:, 1] * _LIGHT[1] + normals[:, 2] * _LIGHT[2]
        light = 0.7 + 0.25 * np.clip(lambert, 0, 1) + 0.08 * normals[:, 2]
        corner = 1.0 - 0.25 * np.exp(-scene.boundary_distance(p[:, :2]) / 0.25) - 0.2 * np.exp(-p[:, 2] / 0.15)
        corner -= 0.15 * np.exp(-(scene.height - p[:, 2]) / 0.2)
        out *= (light * corner).astype(np.float32)[:, None]
        return (np.clip(out, 0, 1) * 255 + 0.5).astype(np.uint8)


class Renderer:
    """Holds the Open3D scene and the per-pixel ray directions of one camera."""

    def __init__(self, scene: Scene, camera: Camera):
        import open3d as o3d

        self._o3d = o3d
        self.scene = scene
        self.camera = camera
        self._rc = scene.raycasting_scene()
        # Texels no finer than a pixel at 1 m (1 cm from 100 px wide up, so the default
        # 320x240 uses 1 cm): tiny test images need not pay for detail they cannot show.
        self.texturer = Texturer(scene, texel=float(np.clip(1.0 / camera.fx, 0.01, 0.03)))
        self._round = [s for s in scene.surfaces if s.shape in ("cylinder", "sphere")]
        u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
        self._dirs = np.stack(
            [(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], -1
        ).reshape(-1, 3).astype(np.float32)  # [H*W, 3] camera frame, z = 1

    def cast(self, T_wc: np.ndarray) -> Hits:
        """Cast every pixel's ray from the camera-to-world pose T_wc [4, 4]."""
        R, t = T_wc[:3, :3].astype(np.float32), T_wc[:3, 3].astype(np.float32)
        d = self._dirs  # written out: a BLAS matmul would start spinning worker threads
        rays = np.empty((len(d), 6), np.float32)
        rays[:, :3] = t
        rays[:, 3:] = d[:, 0:1] * R[:, 0] + d[:, 1:2] * R[:, 1] + d[:, 2:3] * R[:, 2]  # [H*W, 3] world
        hits = self.trace(rays)
        H, W = self.camera.height, self.camera.width
        return Hits(hits.depth.reshape(H, W), hits.surface.reshape(H, W), hits.primitive, hits.points,
                    hits.normals, hits.cos_incidence.reshape(H, W))

    def trace(self, rays: np.ndarray) -> Hits:
        """Cast arbitrary rays [N, 6] (origin, direction; world frame). Fields of the result are
        flat [N]; `depth` is the hit distance in units of each direction's length (float32
        throughout: Open3D casts in float32 anyway)."""
        rays = np.ascontiguousarray(rays, np.float32)
        dirs = rays[:, 3:]
        out = self._rc.cast_rays(self._o3d.core.Tensor.from_numpy(rays))
        t_hit = out["t_hit"].numpy()
        ids = out["geometry_ids"].numpy().astype(np.int64)
        prims = out["primitive_ids"].numpy().astype(np.int64)
        miss = ~np.isfinite(t_hit) | (ids == self._rc.INVALID_ID)
        if miss.any():
            t_hit = np.where(miss, np.float32(0), t_hit)
            ids[miss] = -1
            prims[miss] = 0
        normals = out["primitive_normals"].numpy()
        dot = normals[:, 0] * dirs[:, 0] + normals[:, 1] * dirs[:, 1] + normals[:, 2] * dirs[:, 2]
        normals = normals * np.where(dot > 0, np.float32(-1), np.float32(1))[:, None]  # face the camera
        cos_inc = np.abs(dot) / np.linalg.norm(dirs, axis=1)
        points = rays[:, :3] + t_hit[:, None] * dirs
        return Hits(t_hit, ids, prims, points, normals, cos_inc)

    def colour(self, hits: Hits) -> np.ndarray:
        """Lit colours [N, 3] uint8 of flat hits (black where a ray missed)."""
        ids = hits.surface.reshape(-1)
        valid = ids >= 0
        if valid.all():  # the usual case inside the closed room: no copies
            return self.texturer.shade(hits.points, self.smooth_normals(hits.points, hits.normals, ids), ids,
                                       hits.primitive)
        rgb = np.zeros((len(ids), 3), np.uint8)
        p, n = hits.points[valid], hits.normals[valid]
        rgb[valid] = self.texturer.shade(p, self.smooth_normals(p, n, ids[valid]), ids[valid], hits.primitive[valid])
        return rgb

    def hit_points(self, poses: np.ndarray) -> np.ndarray:
        """World points [F, H*W, 3] seen by every pixel of poses [F, 4, 4] (NaN where a ray
        misses), in one batched cast: cheap with a tiny camera."""
        dirs_w = np.einsum("fij,pj->fpi", poses[:, :3, :3], self._dirs)  # [F, P, 3]
        origins = np.broadcast_to(poses[:, None, :3, 3], dirs_w.shape)
        rays = np.concatenate([origins, dirs_w], -1).reshape(-1, 6).astype(np.float32)
        t_hit = self._rc.cast_rays(self._o3d.core.Tensor(rays))["t_hit"].numpy().reshape(dirs_w.shape[:2])
        t_hit = np.where(np.isfinite(t_hit), t_hit, np.nan)
        return origins + t_hit[..., None] * dirs_w

    def render(self, T_wc: np.ndarray) -> tuple[np.ndarray, np.ndarray, Hits]:
        """RGB [H, W, 3] uint8, clean depth [H, W] float32 (metres, 0 = no hit) and the raw hits."""
        hits = self.cast(T_wc)
        rgb = self.colour(hits).reshape(self.camera.height, self.camera.width, 3)
        return rgb, hits.depth, hits

    def smooth_normals(self, p: np.ndarray, normals: np.ndarray, ids: np.ndarray) -> np.ndarray:
        """Shading normals [N, 3] of hits p [N, 3] with face normals [N, 3] on surfaces ids [N]:
        radial on cylinder and sphere sides (the meshes are faceted; lighting should not show
        the facets), the face normal elsewhere."""
        n = normals
        for s in self._round:
            m = np.flatnonzero(ids == s.id)
            if len(m) == 0:
                continue
            if n is normals:
                n = normals.copy()
            if s.shape == "cylinder":  # horizontal radial direction on the side; caps keep the face normal
                m = m[np.abs(n[m, 2]) < 0.5]
                radial = p[m] - s.origin
                radial[:, 2] = 0.0
            else:
                radial = p[m] - s.origin
            n[m] = radial / np.maximum(np.linalg.norm(radial, axis=1, keepdims=True), 1e-9)
        return n


def depth_noise(depth: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A Kinect-like corruption of a clean depth map [H, W] (metres, 0 = invalid).

    Gaussian noise with sigma = 0.0012 + 0.0019 (z - 0.4)^2 (Nguyen et al. 2012), dropout that
    grows at grazing incidence (|cos| < 0.25), and a few small random holes.
    """
    H, W = depth.shape
    z = depth.astype(np.float64)
    sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
    noisy = z + rng.standard_normal(z.shape) * sigma
    grazing = rng.uniform(size=z.shape) < np.clip((0.25 - cos_incidence) / 0.2, 0.0, 1.0)
    noisy[grazing | (z <= 0)] = 0.0
    yy, xx = np.mgrid[0:H, 0:W]
    for _ in range(rng.poisson(3)):
        cx, cy = rng.uniform(0, W), rng.uniform(0, H)
        rx, ry = rng.uniform(0.005, 0.02) * W, rng.uniform(0.005, 0.02) * W
        noisy[((xx - cx) / rx) ** 2 + ((yy - cy) / ry) ** 2 < 1.0] = 0.0
    return np.maximum(noisy, 0.0).astype(np.float32)
