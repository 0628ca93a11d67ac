"""View-independent procedural textures: colour = f(world hit point, surface).

Every function here maps world points [N, 3] (and the surface's own parameters) to albedo
[N, 3] in [0, 1], so a point has the same colour in every view. Detail spans ~4 cm to ~1 m:
the finest lattice is 4 cm, which a 320x240 camera at 3 m still resolves (1.2 cm per pixel),
and nothing finer is drawn, to keep the images free of aliasing shimmer.
"""

from __future__ import annotations

import numpy as np

from cokoslam.synth.scene import Surface

WALL_STYLES = ("plaster", "brick", "wallpaper", "panels")


_PX, _PY, _PZ = np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F)


def _to_float(h: np.ndarray) -> np.ndarray:
    """Finish a 32-bit hash (xor-shift-multiply mix) and map it to [0, 1)."""
    h ^= h >> np.uint32(16)
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h.astype(np.float32) * np.float32(1.0 / 4294967296.0)


def cell_random(cells: np.ndarray, seed: int) -> np.ndarray:
    """A random value in [0, 1) per integer cell [N, 2] or [N, 3] (e.g. per plank, per brick)."""
    c = cells.astype(np.int64).astype(np.uint32)  # wraps negatives: still one value per cell
    h = c[:, 0] * _PX ^ c[:, 1] * _PY ^ np.uint32(seed & 0xFFFFFFFF)
    if c.shape[1] > 2:
        h ^= c[:, 2] * _PZ
    return _to_float(h)


def value_noise(p: np.ndarray, seed: int) -> np.ndarray:
    """Smooth value noise in [0, 1] with unit lattice spacing, in 2D or 3D. p: [N, 2|3] -> [N].

    Each lattice point gets a hash of its integer coordinates; the hash terms of x, y and z are
    computed once per axis and combined with xor for the 4 (2D) or 8 (3D) cell corners."""
    i = np.floor(p)
    f = p - i
    w = f * f * f * (f * (f * 6 - 15) + 10)  # quintic fade: C2 across lattice cells
    i = i.astype(np.int64).astype(np.uint32)
    sd = np.uint32(seed & 0xFFFFFFFF)
    hx0 = i[:, 0] * _PX ^ sd
    hx1 = (i[:, 0] + np.uint32(1)) * _PX ^ sd
    hy0 = i[:, 1] * _PY
    hy1 = (i[:, 1] + np.uint32(1)) * _PY
    wx, wy = w[:, 0], w[:, 1]

    def plane(hz):  # bilinear interpolation in one z layer of the lattice
        a0, a1 = (hx0 ^ hy0, hx1 ^ hy0) if hz is None else (hx0 ^ hy0 ^ hz, hx1 ^ hy0 ^ hz)
        b0, b1 = (hx0 ^ hy1, hx1 ^ hy1) if hz is None else (hx0 ^ hy1 ^ hz, hx1 ^ hy1 ^ hz)
        a = _to_float(a0)
        a += (_to_float(a1) - a) * wx
        b = _to_float(b0)
        b += (_to_float(b1) - b) * wx
        return a + (b - a) * wy

    if p.shape[1] == 2:
        return plane(None)
    lo = plane(i[:, 2] * _PZ)
    return lo + (plane((i[:, 2] + np.uint32(1)) * _PZ) - lo) * w[:, 2]


def fbm(p: np.ndarray, seed: int, base: float, finest: float = 0.04, gain: float = 0.55) -> np.ndarray:
    """Multi-octave value noise in about [-0.8, 0.8] (std ~0.2): octaves from `base` metres down to
    `finest`. p: [N, 2|3] -> [N] float32."""
    p = p.astype(np.float32)
    out = np.zeros(len(p), np.float32)
    total, amp, scale, octave = 0.0, 1.0, base, 0
    while scale >= finest * 0.999:
        out += amp * (value_noise(p * np.float32(1.0 / scale), seed + 7919 * octave) - 0.5)
        total += amp
        amp *= gain
        scale *= 0.5
        octave += 1
    return out * np.float32(1.6 / total)


def _dot(p: np.ndarray, a) -> np.ndarray:
    """p [N, 3] . a [3] -> [N] without BLAS (its worker threads spin and waste shared cores)."""
    return p[:, 0] * a[0] + p[:, 1] * a[1] + p[:, 2] * a[2]


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """a, b: [3] or [N, 3]; t: [N] -> [N, 3]"""
    return a + (b - a) * t[:, None]


def _line(x: np.ndarray, period: float, width: float) -> np.ndarray:
    """1 on soft lines of `width` metres every `period` metres, 0 elsewhere. [N]"""
    d = np.abs((x / period + 0.5) % 1.0 - 0.5) * period
    return 1.0 - smoothstep(width * 0.3, width * 0.7, d)


# ----------------------------------------------------------------------------- materials


def _planks(p, s: Surface):
    pal = s.palette
    width, length = 0.19, 1.35
    row = np.floor(p[:, 1] / width)
    off = cell_random(np.stack([row, row], 1), s.seed) * length
    col = np.floor((p[:, 0] + off) / length)
    r = cell_random(np.stack([row, col], 1), s.seed + 1)
    tone = _mix(pal[0], pal[1], r)
    # Grain: noise stretched along the plank, shifted per plank so neighbours differ.
    grain = fbm(np.stack([p[:, 0] * 0.12 + r * 50, p[:, 1] * 2.5], 1), s.seed + 2, base=0.4, finest=0.05)
    streak = 0.5 + 0.5 * np.sin((p[:, 1] / width + r) * 9.0 + grain * 8.0)
    c = tone * (0.82 + 0.2 * streak + 0.5 * grain)[:, None]
    seam = np.maximum(_line(p[:, 1], width, 0.014), _line(p[:, 0] + off, length, 0.014))
    c = _mix(c, pal[2] * 0.5, seam * 0.7)
    wear = fbm(p[:, :2], s.seed + 3, base=1.2, finest=0.3)
    return c * (1.0 + 0.35 * wear)[:, None]


def _patch(p2: np.ndarray, patch, base: np.ndarray) -> np.ndarray:
    """Colour points p2 [N, 2] (surface coordinates) inside a poster or a rug; others keep `base`."""
    inside = (p2[:, 0] > patch.u0) & (p2[:, 0] < patch.u1) & (p2[:, 1] > patch.v0) & (p2[:, 1] < patch.v1)
    if not inside.any():
        return base
    q = p2[inside] - [patch.u0, patch.v0]  # [M, 2]
    pal, sd = patch.palette, patch.seed
    n = fbm(q, sd, base=0.4, finest=0.04)
    if patch.style == "abstract":
        t = np.clip(n * 1.6 + 0.5, 0, 1)
        c = np.where((t < 0.5)[:, None], _mix(pal[0], pal[1], t * 2), _mix(pal[1], pal[2], t * 2 - 1))
        blob = np.hypot(q[:, 0] - 0.3, q[:, 1] - 0.25) < 0.12 + 0.05 * n
        c[blob] = 1.0 - pal[2] * 0.6
    elif patch.style == "stripes":
        band = np.floor((q[:, 0] + q[:, 1]) / 0.09 + n * 0.8).astype(np.int64) % 3
        c = pal[band] * (0.9 + 0.25 * n)[:, None]
    elif patch.style == "grid":
        r = cell_random(np.floor(q / 0.12), sd)
        c = pal[(r * 3).astype(np.int64) % 3] * (0.8 + 0.4 * r)[:, None]
        c = _mix(c, np.array([0.95, 0.95, 0.92]), np.maximum(_line(q[:, 0], 0.12, 0.015), _line(q[:, 1], 0.12, 0.015)))
    elif patch.style == "landscape":
        h = (patch.v1 - patch.v0) * (0.45 + 0.25 * fbm(np.c_[q[:, 0], np.zeros(len(q))], sd + 1, base=0.5))
        sky = _mix(np.array([0.95, 0.9, 0.8]), pal[0], np.clip(q[:, 1] / (patch.v1 - patch.v0), 0, 1))
        ground = _mix(pal[1], pal[2], np.clip(0.5 + n * 2, 0, 1))
        c = np.where((q[:, 1] > h)[:, None], sky, ground)
    else:  # rug: concentric borders and a diamond lattice
        size = np.array([patch.u1 - patch.u0, patch.v1 - patch.v0])
        edge = np.minimum(q, size - q).min(1)
        diamond = (np.abs(((q[:, 0] - q[:, 1]) / 0.32) % 1 - 0.5) + np.abs(((q[:, 0] + q[:, 1]) / 0.32) % 1 - 0.5))
        c = np.where((diamond < 0.35)[:, None], pal[1], pal[0]) * (0.9 + 0.3 * n)[:, None]
        c = np.where(((edge > 0.08) & (edge < 0.2))[:, None], pal[2] * (1.0 + 0.3 * n)[:, None], c)
        c = np.where((edge < 0.08)[:, None], pal[1] * 0.7, c)
    frame = np.minimum(q, [patch.u1 - patch.u0, patch.v1 - patch.v0] - q).min(1) < 0.03
    if patch.style != "rug":
        c[frame] = [0.12, 0.1, 0.09]
    out = base.copy()
    out[inside] = np.clip(c, 0, 1)
    return out


def _wall(p, s: Surface):
    pal = s.palette
    u = _dot(p - s.origin, s.axis_u)  # along the wall, metres
    z = p[:, 2]
    uv = np.stack([u, z], 1)
    n1 = fbm(uv, s.seed, base=0.64, finest=0.04)
    if s.material == "brick":
        bh, bw = 0.125, 0.3
        row = np.floor(z / bh)
        col = np.floor(u / bw + 0.5 * (row % 2))
        r = cell_random(np.stack([row, col], 1), s.seed)
        c = _mix(pal[0], pal[1], r) * (0.85 + 0.3 * r + 0.4 * n1)[:, None]
        mortar = np.maximum(_line(z, bh, 0.016), _line(u + 0.5 * bw * (row % 2), bw, 0.016))
        c = _mix(c, pal[2] * (1 + 0.2 * n1)[:, None], mortar)
    elif s.material == "wallpaper":
        motif = np.sin(2 * np.pi * u / 0.32) * np.sin(2 * np.pi * z / 0.32) + 0.6 * n1
        c = np.where((motif > 0.35)[:, None], pal[1], pal[0]) * (0.92 + 0.3 * n1)[:, None]
        c = _mix(c, pal[2], _line(u, 0.64, 0.03) * 0.6)
    elif s.material == "panels":
        r = cell_random(np.stack([np.floor(u / 0.6), np.floor(z / 0.9)], 1), s.seed)
        c = _mix(pal[0], pal[1], r) * (0.9 + 0.45 * n1)[:, None]
        c = _mix(c, pal[2], np.maximum(_line(u, 0.6, 0.025), _line(z, 0.9, 0.025)))
    else:  # plaster: two colours in large patches with mid-scale blotches
        t = np.clip(0.5 + 1.5 * fbm(uv, s.seed + 5, base=0.6, finest=0.15), 0, 1)
        sponge = fbm(uv + 7.0, s.seed + 6, base=0.08, finest=0.04)
        c = _mix(pal[0], pal[1], t) * (0.88 + 0.5 * n1 + 0.5 * sponge)[:, None]
    # Wainscot band and skirting board, the same on every wall style.
    dado = z < 0.9
    c[dado] = _mix(pal[2], pal[0], 0.4 + 0.6 * _line(u[dado], 0.4, 0.3)) * (0.85 + 0.4 * n1[dado])[:, None]
    c[(z > 0.9) & (z < 0.95)] = pal[2] * 0.6
    c[z < 0.1] = pal[2] * 0.4
    for patch in s.patches:
        c = _patch(uv, patch, c)
    return c


def _ceiling(p, s: Surface):
    pal = s.palette
    tile = 0.6
    r = cell_random(np.floor(p[:, :2] / tile), s.seed)
    n = fbm(p[:, :2], s.seed, base=0.5, finest=0.04)
    c = _mix(pal[0], pal[1], r) * (0.9 + 0.35 * n)[:, None]
    c[r > 0.88] = [1.0, 0.98, 0.9]  # light panels
    groove = np.maximum(_line(p[:, 0], tile, 0.02), _line(p[:, 1], tile, 0.02))
    return _mix(c, pal[2] * 0.55, groove)


def _wood(p, s: Surface, origin, axis):
    q = p - origin
    along = _dot(q, axis)
    perp = np.linalg.norm(q - along[:, None] * axis, axis=1)
    # Noise squeezed along the grain axis gives long streaks; rings come from the distance to the axis.
    n = fbm(q - np.outer(along, axis) * 0.85, s.seed, base=0.3)
    rings = 0.5 + 0.5 * np.sin(2 * np.pi * (perp / 0.06 + 2.0 * n))
    return _mix(s.palette[0], s.palette[2], 0.55 * rings) * (0.9 + 0.4 * n)[:, None]


def _object(p, s: Surface):
    pal = s.palette
    q = p - s.origin
    n = fbm(q, s.seed, base=0.35, finest=0.04)
    m = s.material
    if m == "wood":
        return _wood(p, s, s.origin, s.axis_u)
    if m == "table":
        top = _wood(p, s, s.origin, s.axis_u)
        legs = np.array([0.18, 0.18, 0.2]) * (1 + 0.5 * n)[:, None]
        return np.where((p[:, 2] < s.origin[2] - 0.002)[:, None], legs, top)
    if m == "cardboard":
        c = pal[0] * (0.9 + 0.5 * n)[:, None]
        c = _mix(c, pal[1], _line(_dot(q, s.axis_u), 0.06, 0.02) * 0.25)
        tape = np.abs(_dot(q, np.cross(s.axis_u, [0, 0, 1.0]))) < 0.04
        c[tape] = pal[2] * (0.95 + 0.3 * n[tape])[:, None]
        return c
    if m == "books":
        # Which book a point is on: the first box containing it (a point on a shared side may
        # belong to either neighbour; argmax makes the choice deterministic).
        lo, hi = s.parts[:, :3] - 1e-3, s.parts[:, 3:] + 1e-3
        inside = ((p[:, None, :] >= lo) & (p[:, None, :] <= hi)).all(-1)  # [N, B]
        book = inside.argmax(1)
        base = s.part_colours[book]
        c = base * (0.85 + 0.5 * n)[:, None]
        rel = p[:, 2] - s.parts[book, 2]  # height above the book's bottom
        band = _line(rel - 0.05, 1.0, 0.035) + _line(rel - 0.15, 1.0, 0.02)
        return _mix(c, 1.0 - 0.6 * base, np.clip(band, 0, 1))
    if m == "painted":
        t = np.clip(0.5 + 1.4 * fbm(q, s.seed + 1, base=0.25, finest=0.05), 0, 1)
        c = _mix(pal[0], pal[1], t) * (0.9 + 0.35 * n)[:, None]
        return _mix(c, pal[2], _line(q[:, 2], 0.18, 0.03))
    if m == "concrete":
        c = _mix(pal[0], pal[1], np.clip(0.5 + 1.5 * n, 0, 1))
        spots = fbm(q + 11.0, s.seed + 2, base=0.08, finest=0.04) > 0.25
        c[spots] = _mix(c[spots], pal[2], np.full(int(spots.sum()), 0.6))
        return _mix(c, pal[2], _line(q[:, 2], 0.5, 0.02))
    if m == "ceramic":
        band = np.floor(q[:, 2] / 0.07).astype(np.int64) % 3
        return pal[band] * (0.9 + 0.35 * n)[:, None]
    if m == "foliage":
        leaves = fbm(q, s.seed + 3, base=0.12, finest=0.04)
        return _mix(np.array([0.12, 0.32, 0.1]), np.array([0.45, 0.7, 0.25]), np.clip(0.5 + 2.5 * leaves, 0, 1))
    if m == "metal":
        ang = np.arctan2(q[:, 1], q[:, 0])
        return pal[0] * (0.85 + 0.3 * np.sin(ang * 12) + 0.3 * n)[:, None]
    if m == "screen":
        c = pal[0] + 0.15 * n[:, None]
        glow = fbm(q * 3.0, s.seed + 4, base=0.3, finest=0.04) > 0.05
        c[glow] = _mix(pal[1], pal[2], np.clip(0.5 + 3 * n[glow], 0, 1))
        return c
    if m == "door":
        u = q[:, 1]
        c = _mix(pal[0], pal[1], 0.5 + 0.5 * np.sin(2 * np.pi * (u / 0.05 + 3 * n)))
        handle = (np.abs(u + 0.33) < 0.06) & (np.abs(p[:, 2] - 1.0) < 0.03)
        c[handle] = [0.8, 0.75, 0.55]
        return _mix(c, pal[2], np.maximum(_line(p[:, 2], 0.7, 0.03), _line(u, 0.45, 0.03)) * 0.6)
    raise ValueError(f"unknown material {m!r}")


def albedo(surface: Surface, p: np.ndarray) -> np.ndarray:
    """Albedo [N, 3] of points p [N, 3] on `surface`."""
    if surface.material == "planks":
        c = _planks(p, surface)
        for patch in surface.patches:
            c = _patch(p[:, :2], patch, c)
        return c
    if surface.material == "ceiling":
        return _ceiling(p, surface)
    if surface.material in WALL_STYLES:
        return _wall(p, surface)
    return _object(p, surface)
