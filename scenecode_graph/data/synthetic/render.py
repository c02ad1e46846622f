"""Vectorised ray casting of a ``Room``: RGB, metric depth, labels and instances of any view.

Rays are K^-1 [u, v, 1] rotated into the world, so the ray parameter of a hit is the depth z.
The shell (walls, floor, ceiling) is hit where the ray leaves the room box; each oriented box
is slab-tested only on the pixels of its projected bounding rectangle, so the cost grows with
the boxes' screen area rather than with (pixels x boxes). Colour = texture albedo x Lambertian
shading from fixed point lights (+ emission for windows): it depends on the surface point and
its normal only, never on the viewpoint, so brightness constancy holds between views.
"""
from __future__ import annotations

from functools import lru_cache

import gtsam
import numpy as np

from ...errors import DataError
from ...geometry import PinholeCamera
from ..frame import Frame
from .scene import Room
from .textures import TILE, texture_mips

NEAR = 0.05  # metres; clipping plane for projecting box corners (trajectories keep >= 0.3 m)

# Box corners (unit signs) and the 12 edges between them.
_SIGNS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
_EDGES = np.array([(i, j) for i in range(8) for j in range(i + 1, 8)
                   if np.abs(_SIGNS[i] - _SIGNS[j]).sum() == 2])
# The two in-face axes used as texture coordinates on a face whose normal is axis k.
_FACE_A = np.array([1, 0, 0])
_FACE_B = np.array([2, 2, 1])


@lru_cache(maxsize=8)
def _camera_rays(camera: PinholeCamera) -> np.ndarray:
    return camera.rays()


def _screen_rects(room: Room, R_wc: np.ndarray, t_wc: np.ndarray, camera: PinholeCamera):
    """Pixel rectangles (u0, u1, v0, v1), exclusive ends, bounding each box's projection.

    Boxes are clipped against the near plane first (corners behind it are replaced by the
    points where the edges cross it), so boxes beside the camera get a tight rectangle.
    """
    corners = room.centres[:, None] + np.einsum("nij,nkj->nki", room.rot,
                                                _SIGNS[None] * room.half[:, None])
    cam = (corners - t_wc) @ R_wc                               # (N, 8, 3) camera frame
    z = cam[..., 2]
    a, b = cam[:, _EDGES[:, 0]], cam[:, _EDGES[:, 1]]           # (N, 12, 3)
    za, zb = a[..., 2], b[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (NEAR - za) / (zb - za)
    cross = ((za - NEAR) * (zb - NEAR) < 0)[..., None]
    xing = np.where(cross, a + s[..., None] * (b - a), np.nan)
    pts = np.concatenate([np.where((z >= NEAR)[..., None], cam, np.nan), xing], 1)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.fx * pts[..., 0] / pts[..., 2] + camera.cx
        v = camera.fy * pts[..., 1] / pts[..., 2] + camera.cy
    valid = ~np.isnan(u).all(1)
    W, H = camera.width, camera.height
    with np.errstate(invalid="ignore"):
        u0 = np.clip(np.floor(np.nanmin(np.where(valid[:, None], u, 0), 1)), 0, W)
        u1 = np.clip(np.ceil(np.nanmax(np.where(valid[:, None], u, 0), 1)) + 1, 0, W)
        v0 = np.clip(np.floor(np.nanmin(np.where(valid[:, None], v, 0), 1)), 0, H)
        v1 = np.clip(np.ceil(np.nanmax(np.where(valid[:, None], v, 0), 1)) + 1, 0, H)
    valid &= (u1 > u0) & (v1 > v0)
    return valid, u0.astype(int), u1.astype(int), v0.astype(int), v1.astype(int)


def cast(room: Room, pose: gtsam.Pose3, camera: PinholeCamera):
    """Ray cast: (depth HxW float64, surface id HxW int64); ids >= N are shell faces N + f."""
    M = pose.matrix()
    R_wc, t_wc = M[:3, :3], M[:3, 3]
    rays_c = _camera_rays(camera)
    rays_w = rays_c @ R_wc.T
    # Shell: the ray leaves the room box through the face with the smallest exit parameter.
    with np.errstate(divide="ignore"):
        inv = 1.0 / rays_w
    exit_t = np.where(inv > 0, (room.size - t_wc) * inv, -t_wc * inv)
    exit_t = np.where(np.isfinite(exit_t), exit_t, np.inf)
    axis = exit_t.argmin(-1)
    depth = np.take_along_axis(exit_t, axis[..., None], -1)[..., 0]
    positive = np.take_along_axis(rays_w, axis[..., None], -1)[..., 0] > 0
    N = room.num_boxes
    sid = N + 2 * axis + positive
    # Boxes, each on its screen rectangle; writes go through views into depth/sid.
    valid, u0, u1, v0, v1 = _screen_rects(room, R_wc, t_wc, camera)
    o_local = np.einsum("nji,nj->ni", room.rot, t_wc - room.centres)   # R_b^T (o - c_b)
    M_local = np.einsum("nji,jk->nik", room.rot, R_wc)                 # R_b^T R_wc
    for n in np.flatnonzero(valid):
        sub = rays_c[v0[n]:v1[n], u0[n]:u1[n]]
        d = sub @ M_local[n].T
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / d
            t1 = (-room.half[n] - o_local[n]) * inv
            t2 = (room.half[n] - o_local[n]) * inv
        tn = np.fmax(np.fmax(np.fmin(t1[..., 0], t2[..., 0]), np.fmin(t1[..., 1], t2[..., 1])),
                     np.fmin(t1[..., 2], t2[..., 2]))
        tf = np.fmin(np.fmin(np.fmax(t1[..., 0], t2[..., 0]), np.fmax(t1[..., 1], t2[..., 1])),
                     np.fmax(t1[..., 2], t2[..., 2]))
        dsub = depth[v0[n]:v1[n], u0[n]:u1[n]]
        hit = (tn <= tf) & (tn > 0) & (tn < dsub)
        dsub[hit] = tn[hit]
        sid[v0[n]:v1[n], u0[n]:u1[n]][hit] = n
    return depth, sid, rays_w, t_wc


def _texture(pattern, uv, level):
    """Trilinear (mip-mapped), wrapping lookup of pattern ids at level-0 texel coordinates uv.

    ``level`` is log2 of the pixel footprint in texels: filtering by it removes the aliasing
    that would otherwise make a surface point's colour change from view to view.
    """
    flat, offsets, sizes = texture_mips()
    level = np.clip(level, 0, len(sizes) - 1.001)
    l0 = np.floor(level).astype(np.int64)
    out = []
    for lv in (l0, l0 + 1):
        n = sizes[lv]
        x = uv[:, 0] / (TILE / n) - 0.5    # texel centres of the coarser level
        y = uv[:, 1] / (TILE / n) - 0.5
        x0, y0 = np.floor(x), np.floor(y)
        ax, ay = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
        x0 = x0.astype(np.int64) % n
        y0 = y0.astype(np.int64) % n
        x1, y1 = (x0 + 1) % n, (y0 + 1) % n
        row0 = offsets[lv] + (pattern * n + y0) * n
        row1 = offsets[lv] + (pattern * n + y1) * n
        t00, t01 = flat[row0 + x0], flat[row0 + x1]
        t10, t11 = flat[row1 + x0], flat[row1 + x1]
        top = t00 + ax * (t01 - t00)
        out.append(top + ay * (t10 + ax * (t11 - t10) - top))
    a = (level - l0).astype(np.float32)
    return out[0] + a * (out[1] - out[0])


def shade(room: Room, depth, sid, rays_w, t_wc, focal: float):
    """RGB (HxWx3 float32), labels and instances of the surfaces hit."""
    H, W = depth.shape
    S = room.surfaces
    sid = sid.reshape(-1)
    ray = rays_w.reshape(-1, 3).astype(np.float32)
    X = (t_wc + rays_w * depth[..., None]).reshape(-1, 3).astype(np.float32)
    # Surface-frame coordinates: boxes rotate about z only; the shell is the room box itself.
    d = X - S["centre"][sid]
    c, s_ = S["cos"][sid], S["sin"][sid]
    p = np.stack([c * d[:, 0] + s_ * d[:, 1], c * d[:, 1] - s_ * d[:, 0], d[:, 2]], 1)
    half = S["half"][sid]
    k = np.abs(p / half).argmax(1)
    rows = np.arange(len(k))
    pk = p[rows, k]
    sign = np.where(pk > 0, 1, -1).astype(np.float32) * S["sign"][sid]  # shell normals point in
    # world normal: local axis k rotated by the surface's yaw
    nx = np.where(k == 0, c, np.where(k == 1, -s_, 0))
    ny = np.where(k == 0, s_, np.where(k == 1, c, 0))
    normal = np.stack([nx, ny, (k == 2).astype(np.float32)], 1) * sign[:, None]
    mat = S["material"][sid]
    # Texture coordinates: the two in-face axes, from the box corner, in level-0 texels.
    q = p + half
    m = room.materials
    scale = m["scale"][mat].astype(np.float32)
    uv = (np.stack([q[rows, _FACE_A[k]], q[rows, _FACE_B[k]]], 1) / scale[:, None] +
          m["offset"][mat].astype(np.float32)) * TILE
    # pixel footprint on the surface (metres), widened on slanted surfaces, in level-0 texels
    rnorm = np.sqrt((ray * ray).sum(1))
    cos = np.abs((normal * ray).sum(1)) / rnorm
    footprint = depth.reshape(-1).astype(np.float32) / focal / np.sqrt(np.maximum(cos, 0.05))
    level = np.log2(np.maximum(footprint * TILE / scale, 1e-6))
    tex = _texture(m["pattern"][mat], uv, level)[:, None]
    albedo = m["colour_a"][mat] * (1 - tex) + m["colour_b"][mat] * tex
    # Lambertian shading from fixed point lights, with soft distance fall-off.
    light = np.full(len(X), room.ambient, np.float32)
    for lp, power in zip(room.light_pos.astype(np.float32), room.light_power):
        L = lp - X
        r2 = (L * L).sum(1)
        cosl = np.maximum((normal * L).sum(1), 0) / np.sqrt(r2)
        light += np.float32(power) * cosl / (1 + r2 / np.float32(9.0))
    rgb = albedo * (light + m["emissive"][mat])[:, None]
    return (np.clip(rgb, 0, 1).reshape(H, W, 3).astype(np.float32),
            S["labels"][sid].reshape(H, W), S["instances"][sid].reshape(H, W))


def render_frame(room: Room, pose: gtsam.Pose3, camera: PinholeCamera, index: int = 0,
                 source: str = None) -> Frame:
    """Render any view of ``room``: a Frame with rgb, depth (z, metres), labels, instances, pose.

    The camera must be inside the room (a box that contains the camera is not seen).
    """
    t = pose.translation()
    if not (np.all(t > 0) and np.all(t < room.size)):
        raise DataError(f"camera at {np.round(t, 3).tolist()} is outside the room of seed "
                        f"{room.seed} (size {np.round(room.size, 3).tolist()})")
    depth, sid, rays_w, t_wc = cast(room, pose, camera)
    rgb, labels, inst = shade(room, depth, sid, rays_w, t_wc, np.sqrt(camera.fx * camera.fy))
    return Frame(rgb=rgb, camera=camera, depth=depth.astype(np.float32), labels=labels,
                 pose=pose, instances=inst, timestamp=float(index), index=index,
                 source=source or f"synthetic(seed={room.seed})")
