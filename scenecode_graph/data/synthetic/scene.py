"""Procedural furnished rooms built from boxes.

A ``Room`` is an axis-aligned shell [0, W] x [0, L] x [0, H] (4 walls, floor, ceiling; z up)
holding oriented boxes (rotated about z only). Every object of the 13 NYUv2 classes is a few
boxes with its typical shape, size and placement: tables and chairs with legs, chairs with backs,
beds with headboards and pillows, sofas with arms and cushions, shelves filled with books, TVs
on stands, small objects on tables, shelves and the floor, paintings and windows on the walls,
rugs on the floor. Wall-face ids: 0 x=0, 1 x=W, 2 y=0, 3 y=L, 4 floor, 5 ceiling.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import List

import numpy as np

from ...classes import CLASS_ID
from .textures import MaterialTable


def rot_z(yaw) -> np.ndarray:
    """(..., 3, 3) rotations about z."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    z, o = np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1),
                     np.stack([z, z, o], -1)], -2)


@dataclass
class Room:
    """Scene description: everything ``render_frame`` and the trajectory generator need."""

    seed: int
    size: np.ndarray            # (3,) W, L, H metres
    centres: np.ndarray         # (N, 3) box centres, world
    half: np.ndarray            # (N, 3) half extents, box frame
    yaw: np.ndarray             # (N,) rotation about z
    labels: np.ndarray          # (N,) uint8 NYU13 ids
    instances: np.ndarray       # (N,) int32
    material: np.ndarray        # (N,) material ids
    shell_labels: np.ndarray    # (6,) labels of the wall faces
    shell_instances: np.ndarray  # (6,)
    shell_material: np.ndarray  # (6,)
    materials: dict             # arrays of textures.MaterialTable
    light_pos: np.ndarray       # (L, 3)
    light_power: np.ndarray     # (L,)
    ambient: float
    interest: np.ndarray        # (K, 3) points cameras like to look at (furniture centres)
    interest_weight: np.ndarray  # (K,)
    rot: np.ndarray = field(init=False)

    def __post_init__(self):
        self.rot = rot_z(self.yaw)

    @cached_property
    def surfaces(self) -> dict:
        """Per-surface tables for the renderer: boxes 0..N-1, then the 6 shell faces N + f."""
        n6 = np.ones(6)
        f32 = np.float32
        return dict(
            centre=np.concatenate([self.centres, np.tile(self.size / 2, (6, 1))]).astype(f32),
            half=np.concatenate([self.half, np.tile(self.size / 2, (6, 1))]).astype(f32),
            cos=np.concatenate([np.cos(self.yaw), n6]).astype(f32),
            sin=np.concatenate([np.sin(self.yaw), 0 * n6]).astype(f32),
            sign=np.concatenate([np.ones(self.num_boxes), -n6]).astype(f32),
            material=np.concatenate([self.material, self.shell_material]).astype(np.int64),
            labels=np.concatenate([self.labels, self.shell_labels]).astype(np.uint8),
            instances=np.concatenate([self.instances, self.shell_instances]).astype(np.int32))

    @property
    def num_boxes(self) -> int:
        return len(self.centres)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """Distance of each of the P x 3 points to the nearest surface (box or shell)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        shell = np.minimum(points, self.size[None] - points).min(1)
        if self.num_boxes == 0:
            return shell
        q = np.einsum("nji,pnj->pni", self.rot, points[:, None, :] - self.centres[None])
        d = np.linalg.norm(np.maximum(np.abs(q) - self.half[None], 0), axis=-1)
        return np.minimum(shell, d.min(1))


@dataclass
class _Part:
    centre: tuple   # object frame, metres (origin at the footprint centre on the support)
    size: tuple     # full extents
    label: str
    material: int
    group: int = 0  # parts of one object with the same group share an instance id


class _Builder:
    """Collects boxes, materials and free floor space while a room is furnished."""

    def __init__(self, rng, size):
        self.rng = rng
        self.size = size
        self.mats = MaterialTable(rng)
        self.boxes = []        # (centre, half, yaw, label, instance, material)
        self.footprints = []   # (xmin, ymin, xmax, ymax) of floor-standing objects
        self.supports = []     # (centre xy, half xy, z top, yaw) surfaces for small objects
        self.interest = []     # (point, weight)
        self.next_instance = 1

    def new_instance(self) -> int:
        self.next_instance += 1
        return self.next_instance - 1

    def place(self, parts: List[_Part], pos, yaw, interest=1.0):
        """Place parts given in an object frame at ``pos`` (x, y, z of the frame origin)."""
        R = rot_z(yaw)
        groups = {}
        pts = []
        for p in parts:
            if p.group not in groups:
                groups[p.group] = self.new_instance()
            c = np.asarray(pos, float) + R @ np.asarray(p.centre, float)
            self.boxes.append((c, np.asarray(p.size, float) / 2, float(yaw), CLASS_ID[p.label],
                               groups[p.group], p.material))
            pts.append(c)
        if interest:
            self.interest.append((np.mean(pts, 0), interest))

    def footprint(self, pos, half_xy, yaw):
        """World AABB of a rotated rectangle footprint."""
        R = rot_z(yaw)[:2, :2]
        ext = np.abs(R) @ np.asarray(half_xy, float)
        return (pos[0] - ext[0], pos[1] - ext[1], pos[0] + ext[0], pos[1] + ext[1])

    def free(self, fp, margin=0.05) -> bool:
        W, L = self.size[:2]
        if fp[0] < 0 or fp[1] < 0 or fp[2] > W or fp[3] > L:
            return False
        for o in self.footprints:
            if fp[0] < o[2] + margin and o[0] < fp[2] + margin and \
               fp[1] < o[3] + margin and o[1] < fp[3] + margin:
                return False
        return True

    def add_support(self, pos, yaw, centre_xy, half_xy, z):
        R = rot_z(yaw)
        c = np.asarray(pos, float) + R @ np.array([centre_xy[0], centre_xy[1], 0.0])
        self.supports.append((c[:2], np.asarray(half_xy, float), float(z), float(yaw)))


# -- object recipes: (parts, footprint half-size, supports in the object frame) -------------------
# Object frame: origin at the footprint centre on the floor, front towards -y, back at +y.

def _legs(w, d, h, t, label, mat, inset=0.03, group=0):
    xs, ys = w / 2 - inset - t / 2, d / 2 - inset - t / 2
    return [_Part((sx * xs, sy * ys, h / 2), (t, t, h), label, mat, group)
            for sx in (-1, 1) for sy in (-1, 1)]


def table(b: _Builder, w=None, d=None, h=None, label="table"):
    r = b.rng
    w = w or r.uniform(0.8, 1.8)
    d = d or r.uniform(0.6, min(1.0, w))
    h = h or r.uniform(0.7, 0.78)
    m = b.mats.for_class(label)
    parts = [_Part((0, 0, h - 0.02), (w, d, 0.04), label, m)] + _legs(w, d, h - 0.04, 0.05,
                                                                     label, m)
    return parts, (w / 2, d / 2), [((0, 0), (w / 2 - 0.05, d / 2 - 0.05), h)]


def chair(b: _Builder):
    r = b.rng
    w, h = r.uniform(0.4, 0.5), r.uniform(0.43, 0.48)
    m = b.mats.for_class("chair")
    m2 = b.mats.for_class("chair") if r.random() < 0.4 else m
    parts = [_Part((0, 0, h - 0.025), (w, w, 0.05), "chair", m2)]
    parts += _legs(w, w, h - 0.05, 0.04, "chair", m, inset=0.01)
    bh = r.uniform(0.35, 0.5)
    parts.append(_Part((0, w / 2 - 0.025, h + bh / 2), (w, 0.05, bh), "chair", m2))
    return parts, (w / 2, w / 2), []


def bed(b: _Builder):
    r = b.rng
    w, length = r.uniform(1.0, 1.8), r.uniform(1.9, 2.1)
    base_h, mat_h = r.uniform(0.25, 0.35), r.uniform(0.15, 0.25)
    frame = b.mats.for_class("bed") if r.random() < 0.5 else b.mats.add("wood")
    sheet = b.mats.for_class("bed")
    parts = [_Part((0, 0, base_h / 2), (w, length, base_h), "bed", frame),
             _Part((0, -0.03, base_h + mat_h / 2), (w - 0.04, length - 0.1, mat_h), "bed", sheet),
             _Part((0, length / 2 - 0.04, 0.5), (w + 0.04, 0.08, 1.0), "bed", frame)]
    top = base_h + mat_h
    if r.random() < 0.7:  # a blanket over the lower part
        parts.append(_Part((0, -0.35, top + 0.02), (w - 0.02, length * 0.6, 0.04), "bed",
                           b.mats.for_class("bed")))
    pillow = b.mats.for_class("objects") if r.random() < 0.5 else sheet
    n = 2 if w > 1.3 else 1
    for i in range(n):
        x = 0 if n == 1 else (i - 0.5) * w / 2
        parts.append(_Part((x, length / 2 - 0.3, top + 0.07), (min(0.6, w / n - 0.1), 0.35, 0.14),
                           "objects", pillow, group=1 + i))
    return parts, (w / 2, length / 2), []


def sofa(b: _Builder):
    r = b.rng
    w, d = r.uniform(1.4, 2.4), r.uniform(0.8, 0.95)
    m = b.mats.for_class("sofa")
    cush = m if r.random() < 0.6 else b.mats.for_class("sofa")
    seat_h, arm = r.uniform(0.38, 0.45), r.uniform(0.15, 0.25)
    parts = [_Part((0, 0, 0.12), (w, d, 0.24), "sofa", m),
             _Part((0, d / 2 - 0.1, 0.45), (w, 0.2, 0.9), "sofa", m)]
    for sx in (-1, 1):
        parts.append(_Part((sx * (w / 2 - arm / 2), 0, 0.3), (arm, d, 0.6), "sofa", m))
    n = 2 if w < 1.9 else 3
    cw = (w - 2 * arm) / n
    for i in range(n):
        x = -w / 2 + arm + cw * (i + 0.5)
        parts.append(_Part((x, -0.1, (0.24 + seat_h) / 2), (cw - 0.01, d - 0.25, seat_h - 0.24),
                           "sofa", cush))
    if r.random() < 0.6:  # a throw pillow
        parts.append(_Part((-w / 2 + arm + 0.25, d / 2 - 0.28, seat_h + 0.18), (0.4, 0.12, 0.36),
                           "objects", b.mats.for_class("objects"), group=1))
    return parts, (w / 2, d / 2), []


def bookshelf(b: _Builder):
    r = b.rng
    w, d, h = r.uniform(0.6, 1.4), r.uniform(0.28, 0.4), r.uniform(1.0, 2.1)
    m = b.mats.for_class("furniture")
    t = 0.025
    parts = [_Part((sx * (w / 2 - t / 2), 0, h / 2), (t, d, h), "furniture", m) for sx in (-1, 1)]
    parts.append(_Part((0, d / 2 - t / 2, h / 2), (w - 2 * t, t, h), "furniture", m))
    n = max(2, int(h / r.uniform(0.3, 0.42)))
    gap = (h - t) / n
    supports = []
    for i in range(n + 1):
        z = i * gap + t / 2
        parts.append(_Part((0, 0, z), (w - 2 * t, d - t, t), "furniture", m))
        if i == n:
            supports.append(((0, 0), (w / 2 - 0.05, d / 2 - 0.05), z + t / 2))
            break
        # books: runs of thin boxes standing on the shelf, with gaps and the odd object
        x = -w / 2 + t + r.uniform(0, 0.1)
        g = 1
        while x < w / 2 - t - 0.05:
            if r.random() < 0.12:
                x += r.uniform(0.05, 0.2)
                continue
            bw = r.uniform(0.02, 0.06)
            bh = min(gap - t - 0.02, r.uniform(0.15, 0.32))
            bd = min(d - t - 0.02, r.uniform(0.14, 0.24))
            if x + bw > w / 2 - t:
                break
            parts.append(_Part((x + bw / 2, -d / 2 + bd / 2 + 0.01, z + t / 2 + bh / 2),
                               (bw, bd, bh), "books", b.mats.for_class("books"), group=10 + i))
            x += bw + (0.002 if r.random() < 0.8 else r.uniform(0.01, 0.04))
            g += 1
    return parts, (w / 2, d / 2), supports


def cabinet(b: _Builder, h=None, w=None, d=None):
    """Dresser / cabinet / nightstand / tv stand: a body with drawer or door fronts."""
    r = b.rng
    w = w or r.uniform(0.5, 1.6)
    d = d or r.uniform(0.4, 0.55)
    h = h or r.uniform(0.45, 1.0)
    m = b.mats.for_class("furniture")
    fronts = m if r.random() < 0.5 else b.mats.for_class("furniture")
    parts = [_Part((0, 0, h / 2), (w, d, h), "furniture", m),
             _Part((0, 0, h + 0.015), (w + 0.02, d + 0.02, 0.03), "furniture", m)]
    n = max(1, int(h / 0.25))
    for i in range(n):
        z = (i + 0.5) * (h - 0.05) / n + 0.025
        parts.append(_Part((0, -d / 2 - 0.01, z), (w - 0.06, 0.02, (h - 0.05) / n - 0.03),
                           "furniture", fronts))
        parts.append(_Part((0, -d / 2 - 0.03, z), (0.12, 0.03, 0.025), "furniture",
                           b.mats.add("plastic")))
    return parts, (w / 2 + 0.01, d / 2 + 0.04), [((0, 0), (w / 2 - 0.04, d / 2 - 0.04), h + 0.03)]


def wardrobe(b: _Builder):
    r = b.rng
    return cabinet(b, h=r.uniform(1.7, 2.2), w=r.uniform(0.8, 1.6), d=r.uniform(0.5, 0.65))


def tv_on_stand(b: _Builder):
    r = b.rng
    parts, half, sup = cabinet(b, h=r.uniform(0.4, 0.6), w=r.uniform(1.0, 1.8),
                               d=r.uniform(0.4, 0.5))
    top = sup[0][2]
    tw = min(half[0] * 2 - 0.1, r.uniform(0.8, 1.4))
    th = tw * 9 / 16
    frame = b.mats.for_class("tv")
    screen = b.mats.add("dark")
    parts += [_Part((0, 0.05, top + 0.02), (0.3, 0.2, 0.04), "tv", frame, group=1),
              _Part((0, 0.08, top + 0.1), (0.06, 0.04, 0.12), "tv", frame, group=1),
              _Part((0, 0.08, top + 0.12 + th / 2), (tw, 0.05, th), "tv", frame, group=1),
              _Part((0, 0.05, top + 0.12 + th / 2), (tw - 0.04, 0.012, th - 0.04), "tv", screen,
                    group=1)]
    side = half[0] - tw / 2
    sup = [((sgn * (half[0] - side / 2), 0), (max(side / 2 - 0.04, 0.02), half[1] - 0.05), top)
           for sgn in (-1, 1) if side > 0.15]
    return parts, half, sup


def small_object(b: _Builder, max_h=0.35):
    """A box-like object (bottle, box, vase, lamp, bowl ...) standing at z = 0."""
    r = b.rng
    kind = r.random()
    m = b.mats.for_class("objects")
    if kind < 0.3:     # tall thin (bottle, vase)
        s = r.uniform(0.05, 0.12)
        h = r.uniform(0.15, max_h)
        return [_Part((0, 0, h / 2), (s, s, h), "objects", m)]
    if kind < 0.5:     # lamp: base, stem and shade
        h = min(max_h + 0.2, r.uniform(0.35, 0.6))
        shade = b.mats.for_class("objects")
        return [_Part((0, 0, 0.015), (0.15, 0.15, 0.03), "objects", m),
                _Part((0, 0, h / 2), (0.03, 0.03, h), "objects", m),
                _Part((0, 0, h), (0.28, 0.28, 0.2), "objects", shade)]
    if kind < 0.6:     # a pile of books on a table
        parts, z = [], 0.0
        for _ in range(int(r.integers(1, 4))):
            t = r.uniform(0.02, 0.05)
            parts.append(_Part((r.uniform(-0.02, 0.02), r.uniform(-0.02, 0.02), z + t / 2),
                               (r.uniform(0.15, 0.25), r.uniform(0.2, 0.3), t), "books",
                               b.mats.for_class("books")))
            z += t
        return parts
    sx, sy = r.uniform(0.06, 0.35, 2)
    h = r.uniform(0.04, max_h)
    return [_Part((0, 0, h / 2), (sx, sy, h), "objects", m)]


# -- layout ----------------------------------------------------------------------------------------

def _wall_frame(b, wall, s, depth_half):
    """Position and yaw of an object with its back to ``wall`` at distance s along it."""
    W, L = b.size[:2]
    normal = [(1, 0), (-1, 0), (0, 1), (0, -1)][wall]
    start = [(0, 0), (W, 0), (0, 0), (0, L)][wall]
    along = np.array([0.0, 1.0]) if wall < 2 else np.array([1.0, 0.0])
    p = np.asarray(start, float) + along * s + np.asarray(normal, float) * (depth_half + 0.01)
    yaw = np.arctan2(normal[0], -normal[1])
    return np.array([p[0], p[1], 0.0]), yaw


def _place_against_wall(b, recipe, tries=40, interest=1.0):
    W, L = b.size[:2]
    for _ in range(tries):
        parts, half, supports = recipe(b)
        wall = int(b.rng.integers(4))
        length = L if wall < 2 else W
        if 2 * half[0] + 0.1 > length:
            continue
        s = b.rng.uniform(half[0] + 0.05, length - half[0] - 0.05)
        pos, yaw = _wall_frame(b, wall, s, half[1])
        fp = b.footprint(pos, half, yaw)
        if b.free(fp):
            b.footprints.append(fp)
            b.place(parts, pos, yaw, interest)
            for c, h, z in supports:
                b.add_support(pos, yaw, c, h, z)
            return pos, yaw, half
    return None


def _place_free(b, parts, half, supports, region, yaw, tries=40, interest=1.0):
    for _ in range(tries):
        pos = np.array([b.rng.uniform(region[0], region[2]), b.rng.uniform(region[1], region[3]),
                        0.0])
        fp = b.footprint(pos, half, yaw)
        if b.free(fp):
            b.footprints.append(fp)
            b.place(parts, pos, yaw, interest)
            for c, h, z in supports:
                b.add_support(pos, yaw, c, h, z)
            return pos
    return None


def _dining_set(b):
    """A table with chairs pulled up to it, somewhere off the walls."""
    W, L = b.size[:2]
    parts, half, supports = table(b)
    yaw = b.rng.uniform(-0.4, 0.4) + (np.pi / 2 if b.rng.random() < 0.5 else 0.0)
    region = (0.9, 0.9, W - 0.9, L - 0.9)
    if region[0] >= region[2] or region[1] >= region[3]:
        return
    pos = _place_free(b, parts, half, supports, region, yaw, interest=2.0)
    if pos is None:
        return
    table_fp = b.footprints[-1]
    R = rot_z(yaw)
    for side in range(4):
        if b.rng.random() < 0.3:
            continue
        n = np.array([[0, -1], [0, 1], [-1, 0], [1, 0]][side], float)
        dist = (half[1] if side < 2 else half[0]) + b.rng.uniform(0.05, 0.3)
        off = np.array([n[0] * dist, n[1] * dist, 0])
        cpos = pos + R @ off
        cparts, chalf, _ = chair(b)
        # the chair faces the table: its front (-y) points towards the table centre
        cyaw = yaw + [0.0, np.pi, -np.pi / 2, np.pi / 2][side] + np.pi + b.rng.uniform(-0.3, 0.3)
        fp = b.footprint(cpos, chalf, cyaw)
        # chairs may slide under their own table, not into anything else
        others, b.footprints = b.footprints, [f for f in b.footprints if f is not table_fp]
        ok = b.free(fp, margin=0.02)
        b.footprints = others
        if ok:
            b.footprints.append(fp)
            b.place(cparts, cpos, cyaw)


def _shell_items(b, rng):
    """Windows and paintings: thin boxes on the walls."""
    W, L, H = b.size
    for _ in range(int(rng.integers(1, 3))):           # windows
        wall = int(rng.integers(4))
        length = L if wall < 2 else W
        ww = rng.uniform(0.8, min(2.0, length - 0.6))
        wh = rng.uniform(1.0, min(1.6, H - 1.1))
        s = rng.uniform(ww / 2 + 0.2, length - ww / 2 - 0.2)
        z0 = rng.uniform(0.8, H - wh - 0.2)
        pos, yaw = _wall_frame(b, wall, s, 0.0)
        glass = b.mats.add("sky")
        frame = b.mats.for_class("window")
        t = 0.05
        parts = [_Part((0, -0.005, z0 + wh / 2), (ww, 0.03, wh), "window", glass),
                 _Part((0, -0.02, z0 + t / 2), (ww + 2 * t, 0.06, t), "window", frame),
                 _Part((0, -0.02, z0 + wh - t / 2), (ww + 2 * t, 0.06, t), "window", frame),
                 _Part((-ww / 2, -0.02, z0 + wh / 2), (t, 0.06, wh), "window", frame),
                 _Part((ww / 2, -0.02, z0 + wh / 2), (t, 0.06, wh), "window", frame),
                 _Part((0, -0.02, z0 + wh / 2), (0.03, 0.05, wh), "window", frame)]
        b.place(parts, pos, yaw, interest=0.5)
    for _ in range(int(rng.integers(1, 4))):           # paintings
        wall = int(rng.integers(4))
        length = L if wall < 2 else W
        pw = rng.uniform(0.3, min(1.4, length - 0.4))
        ph = rng.uniform(0.3, 1.0)
        s = rng.uniform(pw / 2 + 0.1, length - pw / 2 - 0.1)
        zc = rng.uniform(1.1 + ph / 2, H - ph / 2 - 0.2) if H - ph / 2 - 0.2 > 1.1 + ph / 2 \
            else H / 2
        pos, yaw = _wall_frame(b, wall, s, 0.0)
        parts = [_Part((0, -0.015, zc), (pw, 0.03, ph), "painting", b.mats.for_class("painting"))]
        if rng.random() < 0.6:
            parts.append(_Part((0, -0.01, zc), (pw + 0.06, 0.02, ph + 0.06), "painting",
                               b.mats.for_class("painting")))
        b.place(parts, pos, yaw, interest=0.7)


def _scatter_objects(b, rng):
    """Small objects on the support surfaces and a few on the floor (clutter)."""
    for c, h, z, yaw in b.supports:
        n = int(rng.poisson(1.0 + 4 * h[0] * h[1] / 0.25))
        for _ in range(n):
            parts = small_object(b)
            off = rng.uniform(-1, 1, 2) * np.maximum(h - 0.05, 0)
            R = rot_z(yaw)[:2, :2]
            p = np.array([*(c + R @ off), z])
            b.place(parts, p, yaw + rng.uniform(-0.5, 0.5), interest=0.3)
    W, L = b.size[:2]
    for _ in range(int(rng.integers(0, 4))):
        parts = small_object(b, max_h=0.5)
        _place_free(b, parts, (0.15, 0.15), [], (0.3, 0.3, W - 0.3, L - 0.3),
                    rng.uniform(0, np.pi), tries=10, interest=0.3)


def make_room(seed: int) -> Room:
    """A furnished room, deterministic per ``seed``."""
    rng = np.random.default_rng([int(seed), 0x5CE4E])
    size = np.array([rng.uniform(4.0, 7.0), rng.uniform(4.0, 7.0), rng.uniform(2.6, 3.0)])
    b = _Builder(rng, size)
    shell_material = np.array([b.mats.for_class("wall")] * 2 +
                              [b.mats.for_class("wall") if rng.random() < 0.3 else 0] * 2 +
                              [b.mats.for_class("floor"), b.mats.for_class("ceiling")])
    if shell_material[2] == 0:
        shell_material[2:4] = shell_material[0]
    shell_labels = np.array([CLASS_ID["wall"]] * 4 + [CLASS_ID["floor"], CLASS_ID["ceiling"]],
                            np.uint8)
    shell_instances = np.array([b.new_instance() for _ in range(6)], np.int32)

    # Rugs first (they lie under other furniture): floor-labelled, fabric-looking.
    if rng.random() < 0.5:
        rw, rl = rng.uniform(1.2, 2.5, 2)
        pos = np.array([rng.uniform(rw / 2 + 0.3, size[0] - rw / 2 - 0.3),
                        rng.uniform(rl / 2 + 0.3, size[1] - rl / 2 - 0.3), 0.0])
        b.place([_Part((0, 0, 0.005), (rw, rl, 0.01), "floor", b.mats.add(
            "fabric" if rng.random() < 0.7 else "print"))], pos, rng.uniform(-0.3, 0.3),
            interest=0)
    _shell_items(b, rng)
    # Wall furniture: each room gets a random subset, big items first.
    menu = [(bed, 0.5, 2.0), (sofa, 0.6, 2.0), (bookshelf, 0.8, 1.5), (tv_on_stand, 0.7, 1.5),
            (wardrobe, 0.35, 1.0), (cabinet, 0.7, 1.0), (bookshelf, 0.3, 1.0),
            (cabinet, 0.4, 1.0)]
    for recipe, prob, weight in menu:
        if rng.random() < prob:
            _place_against_wall(b, recipe, interest=weight)
    if rng.random() < 0.85:
        _dining_set(b)
    if rng.random() < 0.5:  # a coffee table or a second small table
        parts, half, sup = table(b, w=rng.uniform(0.5, 1.1), d=rng.uniform(0.4, 0.6),
                                 h=rng.uniform(0.35, 0.5))
        _place_free(b, parts, half, sup, (0.6, 0.6, size[0] - 0.6, size[1] - 0.6),
                    rng.uniform(0, np.pi), interest=1.0)
    for _ in range(int(rng.integers(0, 3))):  # lone chairs
        parts, half, _ = chair(b)
        _place_free(b, parts, half, [], (0.4, 0.4, size[0] - 0.4, size[1] - 0.4),
                    rng.uniform(0, 2 * np.pi), tries=10)
    _scatter_objects(b, rng)

    # Fixed lights near the ceiling: shading depends on the surface point only.
    nl = int(rng.integers(1, 4))
    light_pos = np.stack([rng.uniform(0.2, 0.8, nl) * size[0], rng.uniform(0.2, 0.8, nl) * size[1],
                          np.full(nl, size[2] - 0.3)], 1)
    light_power = rng.uniform(0.5, 0.9, nl) * (1.3 / np.sqrt(nl))
    for lp in light_pos:  # now and then the camera looks up at a light (and sees the ceiling)
        b.interest.append((lp, 0.4))
    c, h, yaw, lab, inst, mat = zip(*b.boxes)
    ip, iw = zip(*b.interest)
    return Room(seed=int(seed), size=size, centres=np.array(c), half=np.array(h),
                yaw=np.array(yaw), labels=np.array(lab, np.uint8),
                instances=np.array(inst, np.int32), material=np.array(mat, np.int64),
                shell_labels=shell_labels, shell_instances=shell_instances,
                shell_material=shell_material.astype(np.int64), materials=b.mats.arrays(),
                light_pos=light_pos, light_power=light_power,
                ambient=float(rng.uniform(0.3, 0.45)),
                interest=np.array(ip), interest_weight=np.array(iw, float))
