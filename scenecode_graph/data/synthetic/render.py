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

from ...geometry import PinholeCamera
from ..frame import Frame
from .scene import Room
from .textures import TILE, texture_tiles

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


def _texture(pattern, uv):
    """Bilinear, wrapping lookup of per-pixel pattern ids at texel coordinates uv (P x 2)."""
    tiles = texture_tiles()
    x, y = uv[:, 0], uv[:, 1]
    x0, y0 = np.floor(x), np.floor(y)
    ax, ay = (x - x0).astype(np.float32), (y - y0).astype(np.float32)
    x0 = x0.astype(np.int64) % TILE
    y0 = y0.astype(np.int64) % TILE
    x1, y1 = (x0 + 1) % TILE, (y0 + 1) % TILE
    base = pattern * (TILE * TILE)
    flat = tiles.reshape(-1)
    t00 = flat[base + y0 * TILE + x0]
    t01 = flat[base + y0 * TILE + x1]
    t10 = flat[base + y1 * TILE + x0]
    t11 = flat[base + y1 * TILE + x1]
    top = t00 + ax * (t01 - t00)
    return top + ay * (t10 + ax * (t11 - t10) - top)


def shade(room: Room, depth, sid, rays_w, t_wc):
    """RGB (HxWx3 float32), labels and instances of the surfaces hit."""
    H, W = depth.shape
    N = room.num_boxes
    X = (t_wc + rays_w * depth[..., None]).reshape(-1, 3)
    sid = sid.reshape(-1)
    is_box = sid < N
    b = np.where(is_box, sid, 0)
    # Box-frame coordinates (the shell is a box with identity rotation centred in the room).
    centre = np.where(is_box[:, None], room.centres[b], room.size / 2)
    half = np.where(is_box[:, None], room.half[b], room.size / 2)
    rot = room.rot[b]
    p = X - centre
    p_box = np.einsum("pji,pj->pi", rot, p)
    p = np.where(is_box[:, None], p_box, p)
    k = np.abs(p / half).argmax(1)
    pk = np.take_along_axis(p, k[:, None], 1)[:, 0]
    face = 2 * k + (pk > 0)
    shell_face = np.where(is_box, 0, sid - N)
    sign = np.where(is_box, np.sign(pk), -np.sign(pk))   # shell normals point into the room
    normal = np.where(is_box[:, None], rot[np.arange(len(k)), :, k], np.eye(3)[k]) * sign[:, None]
    mat = np.where(is_box, room.material[b], room.shell_material[shell_face])
    labels = np.where(is_box, room.labels[b], room.shell_labels[shell_face]).astype(np.uint8)
    inst = np.where(is_box, room.instances[b], room.shell_instances[shell_face]).astype(np.int32)
    del face
    # Texture coordinates: the two in-face axes, from the box corner, in tiles.
    q = p + half
    a = np.take_along_axis(q, _FACE_A[k][:, None], 1)[:, 0]
    c = np.take_along_axis(q, _FACE_B[k][:, None], 1)[:, 0]
    m = room.materials
    scale = m["scale"][mat]
    uv = (np.stack([a, c], 1) / scale[:, None] + m["offset"][mat]) * TILE
    tex = _texture(m["pattern"][mat], uv)[:, None]
    albedo = m["colour_a"][mat] * (1 - tex) + m["colour_b"][mat] * tex
    # Lambertian shading from fixed point lights, with soft distance fall-off.
    light = np.full(len(X), room.ambient)
    for lp, power in zip(room.light_pos, room.light_power):
        L = lp - X
        r = np.linalg.norm(L, axis=1)
        cos = np.maximum((normal * L).sum(1) / r, 0)
        light += power * cos / (1 + (r / 3.0) ** 2)
    rgb = albedo * (light + m["emissive"][mat])[:, None].astype(np.float32)
    return (np.clip(rgb, 0, 1).reshape(H, W, 3).astype(np.float32), labels.reshape(H, W),
            inst.reshape(H, W))


def render_frame(room: Room, pose: gtsam.Pose3, camera: PinholeCamera, index: int = 0,
                 source: str = None) -> Frame:
    """Render any view of ``room``: a Frame with rgb, depth (z, metres), labels, instances, pose."""
    depth, sid, rays_w, t_wc = cast(room, pose, camera)
    rgb, labels, inst = shade(room, depth, sid, rays_w, t_wc)
    return Frame(rgb=rgb, camera=camera, depth=depth.astype(np.float32), labels=labels,
                 pose=pose, instances=inst, timestamp=float(index), index=index,
                 source=source or f"synthetic(seed={room.seed})")
