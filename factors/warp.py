"""The dense correspondence shared by every two-view factor, and its Jacobians (paper eq. 5):

    w(u, c_d, T_BA) = pi(T_BA pi^-1(u, D_A[u])),   T_BA = T_wB^-1 T_wA.

Jacobians are with respect to GTSAM's Pose3 chart (T -> T Exp(xi), xi = [omega, v]) of each pose,
and with respect to the scalar depth D_A[u]; a factor chains the latter with
dD/dc = dd/dp * Jp[u] itself, so the (N x Cd) code block is formed once, by one outer product.

First order, with p_A = D_A[u] K^-1 [u; 1] and p_B = R_BA p_A + t_BA:
    T_wA Exp(xi_A):  p_B -> T_BA Exp(xi_A) p_A   => dp_B/dxi_A = R_BA [-[p_A]x, I]
                                                                  = [-[q]x R_BA, R_BA]
                      with q = R_BA p_A (since R [p]x = [R p]x R)
    T_wB Exp(xi_B):  p_B -> Exp(-xi_B) p_B       => dp_B/dxi_B = [[p_B]x, -I]
    depth d:                                      dp_B/dd    = R_BA K^-1 [u; 1]

So for a residual row with gradient g = dr/dp_B, both pose blocks are one constant map of six
numbers per row (row vectors; g x p_B = g x q + g [t]x):
    [dr/dxi_A, dr/dxi_B] = [g x q, g] [[-R_BA, 0, I, 0], [0, R_BA, [t_BA]x, -I]]
which is what lets a factor reduce 6 pose columns per row instead of 12 (``pose_map``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import gtsam
import numpy as np

from scenecode_graph.geometry import PinholeCamera, bilinear, nearest_lookup
from scenecode_graph.linear_decoding import (MIN_PROXIMITY, depth_derivative,
                                             proximity_to_depth)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis (broadcasting), cheaper than np.cross for small arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


@dataclass
class Warp:
    """Correspondences of N pixels of A in B.

    Invalid points (behind B, invalid depth, outside B's image) have ``valid`` False and finite
    placeholder values (uv = 0, z = 1), so no NaN travels further. With Jacobians requested,
    ``point_terms`` turns a residual's pixel gradient into the 6 numbers per row that both
    pose Jacobians are a constant linear map of (``pose_map``), and its depth Jacobian, per
    chunk of points (no N x 2 x 6 arrays are kept).
    """

    uv: np.ndarray  # N x 2 pixel coordinates in B
    z: np.ndarray  # N depth of the point in B
    valid: np.ndarray  # N bool
    camera: Optional[PinholeCamera] = None
    R: Optional[np.ndarray] = None  # R_BA
    t: Optional[np.ndarray] = None  # t_BA
    q3: Optional[np.ndarray] = None  # 3 x N, R_BA p_A (component rows: contiguous slices)
    ray3: Optional[np.ndarray] = None  # 3 x N, dp_B/dd
    iz: Optional[np.ndarray] = None  # N, 1 / z (0 where invalid)
    xn: Optional[np.ndarray] = None  # N, x / z
    yn: Optional[np.ndarray] = None  # N, y / z

    def pose_map(self, pose_a: bool = True, pose_b: bool = True) -> np.ndarray:
        """6 x (6 [+ 6]) constant B with [dr/dxi_A, dr/dxi_B] = [dr/dp_B x q, dr/dp_B] B
        (the chain above: both pose blocks are linear in these 6 numbers per point)."""
        R, t = self.R, self.t
        B = np.zeros((6, 6 * (pose_a + pose_b)))
        if pose_a:
            B[:3, :3], B[3:, 3:6] = -R, R
        if pose_b:
            o = 6 if pose_a else 0
            B[[0, 1, 2], [o, o + 1, o + 2]] = 1.0
            B[[3, 4, 5], [o + 3, o + 4, o + 5]] = -1.0
            B[3:, o:o + 3] = [[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]]  # [t]x
        return B

    def column_map(self, codes: int, pose_a: bool = True, pose_b: bool = True) -> np.ndarray:
        """T with [pose blocks, code blocks] = [point terms (6), code columns] T: the pose map
        and the identity on ``codes`` code columns (see ``DenseResidual.column_map``)."""
        B = self.pose_map(pose_a, pose_b)
        T = np.zeros((6 + codes, B.shape[1] + codes))
        T[:6, :B.shape[1]] = B
        T[6:, B.shape[1]:] = np.eye(codes)
        return T

    def point_terms(self, gu: np.ndarray, gv: np.ndarray, gz, sl: slice, out: np.ndarray):
        """Fill ``out`` (gu.shape x 6) with [dr/dp_B x q, dr/dp_B] for residual rows whose
        gradient is (gu, gv) (k or k x m) in pixels plus ``gz`` (None, a number or like gu)
        along z_B; returns dr/dd (like gu). One pass per column, no x 3 temporaries.
        ``gu`` and ``gv`` are overwritten."""
        cam = self.camera
        per_point = (slice(None), None) if gu.ndim == 2 else slice(None)
        iz = self.iz[sl][per_point]
        a = np.multiply(gu, iz, out=out[..., 3])
        a *= cam.fx
        b = np.multiply(gv, iz, out=out[..., 4])
        b *= cam.fy
        c = np.multiply(a, self.xn[sl][per_point], out=out[..., 5])
        c += np.multiply(b, self.yn[sl][per_point], out=gu)
        np.negative(c, out=c)
        if gz is not None:
            c += gz
        q0, q1, q2 = (self.q3[i, sl][per_point] for i in range(3))
        tmp = gu
        np.multiply(b, q2, out=out[..., 0])
        out[..., 0] -= np.multiply(c, q1, out=tmp)
        np.multiply(c, q0, out=out[..., 1])
        out[..., 1] -= np.multiply(a, q2, out=tmp)
        np.multiply(a, q1, out=out[..., 2])
        out[..., 2] -= np.multiply(b, q0, out=tmp)
        r0, r1, r2 = (self.ray3[i, sl][per_point] for i in range(3))
        dd = np.multiply(a, r0, out=gv)
        dd += np.multiply(b, r1, out=tmp)
        dd += np.multiply(c, r2, out=tmp)
        return dd


def warp(camera_b: PinholeCamera, rays_a: np.ndarray, depth_a: np.ndarray, T_ba: gtsam.Pose3,
         min_depth: float = 1e-2, jacobians: bool = True) -> Warp:
    """Warp points ``depth_a * rays_a`` (rays K_A^-1 [u; 1], N x 3) of camera A into camera B."""
    M = T_ba.matrix()
    R, t = M[:3, :3], M[:3, 3]
    valid = np.isfinite(depth_a) & (depth_a > 0)
    d = np.where(valid, depth_a, 1.0)
    ray3 = R @ rays_a.T  # 3 x N, dp_B/dd
    q3 = ray3 * d  # R p_A
    z = q3[2] + t[2]
    valid &= z > min_depth
    iz = 1.0 / np.where(valid, z, 1.0)
    xn = q3[0] + t[0]
    xn *= iz
    yn = q3[1] + t[1]
    yn *= iz
    uv = np.empty((len(d), 2))
    np.multiply(xn, camera_b.fx, out=uv[:, 0])
    uv[:, 0] += camera_b.cx
    np.multiply(yn, camera_b.fy, out=uv[:, 1])
    uv[:, 1] += camera_b.cy
    valid &= camera_b.in_image(uv)
    uv[~valid] = 0.0
    out = Warp(uv, np.where(valid, z, 1.0), valid)
    if jacobians:
        iz[~valid] = 0.0  # zero Jacobians at invalid points
        out.camera, out.R, out.t, out.q3, out.ray3 = camera_b, R, t, q3, ray3
        out.iz, out.xn, out.yn = iz, xn, yn
    return out


def bilinear_corners(uv: np.ndarray, h: int, w: int):
    """Flat indices (N x 4) and weights (N x 4) of the bilinear interpolant at N x 2 in-image
    coordinates: the same interpolant as ``geometry.bilinear`` (same cell choice at borders)."""
    u = np.clip(uv[:, 0], 0, w - 1)
    v = np.clip(uv[:, 1], 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), w - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), h - 2)
    au, av = u - u0, v - v0
    i00 = v0 * w + u0
    idx = np.stack([i00, i00 + 1, i00 + w, i00 + w + 1], -1)
    wts = np.stack([(1 - au) * (1 - av), au * (1 - av), (1 - au) * av, au * av], -1)
    return idx, wts


def bilinear_grad(flat: np.ndarray, h: int, w: int, uv: np.ndarray):
    """``geometry.bilinear`` of a flat (H*W) image at N x 2 in-image coordinates, by flat
    indices: (values, d/du, d/dv, flat index of the top-left corner, au, av)."""
    u = np.clip(uv[:, 0], 0, w - 1)
    v = np.clip(uv[:, 1], 0, h - 1)
    u0 = np.minimum(np.floor(u).astype(np.int64), w - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), h - 2)
    au, av = u - u0, v - v0
    i00 = v0 * w
    i00 += u0
    f00 = np.take(flat, i00)
    d_top = np.take(flat, i00 + 1)
    d_top -= f00  # i01 - i00
    i10 = i00 + w
    f10 = np.take(flat, i10)
    i10 += 1
    d_bot = np.take(flat, i10)
    d_bot -= f10  # i11 - i10
    top = au * d_top
    top += f00
    bot = au * d_bot
    bot += f10
    dv = bot - top
    val = av * dv
    val += top
    du = d_bot - d_top
    du *= av
    du += d_top  # (1 - av) d_top + av d_bot
    return val, du, dv, i00, au, av


def gather_corners(flat: np.ndarray, idx: np.ndarray, wts: np.ndarray) -> np.ndarray:
    """Interpolate rows of ``flat`` ((H*W) x ...) with corners from :func:`bilinear_corners`."""
    shape = (-1,) + (1,) * (flat.ndim - 1)
    out = np.take(flat, idx[:, 0], axis=0)
    out *= wts[:, 0].reshape(shape)
    for k in range(1, 4):  # in place: no full-size temporaries
        tmp = np.take(flat, idx[:, k], axis=0)
        tmp *= wts[:, k].reshape(shape)
        out += tmp
    return out


def strided_pixels(camera: PinholeCamera, stride: int):
    """(flat indices N, rays K^-1 [u; 1] N x 3) of every stride-th pixel in u and v."""
    h, w = camera.shape
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    index = (v * w + u).ravel()
    rays = camera.rays().reshape(-1, 3)[index]
    return index, rays


class DepthDecoder:
    """Depth of a keyframe at sampled pixels from its linear proximity decoder:
    p = P0[u] + Jp[u] c, d = a (1 - p) / p, valid for MIN_PROXIMITY < p < 1."""

    def __init__(self, camera: PinholeCamera, prox0: np.ndarray, prox_jacobian: np.ndarray,
                 index: np.ndarray):
        self.camera = camera
        self.prox0 = prox0
        self.prox_jacobian = prox_jacobian
        self.index = index
        self.p0 = prox0.reshape(-1)[index]
        self.jp = prox_jacobian.reshape(-1, prox_jacobian.shape[-1])[index]
        # the 4 neighbours (u-1, u+1, v-1, v+1; clamped at the border) for surface normals,
        # and their pixel offsets (1, or 0 where clamped)
        h, w = camera.shape
        v, u = np.divmod(index, w)
        um, up = np.maximum(u - 1, 0), np.minimum(u + 1, w - 1)
        vm, vp = np.maximum(v - 1, 0), np.minimum(v + 1, h - 1)
        self.neighbours = np.stack([v * w + um, v * w + up, vm * w + u, vp * w + u])
        self.offsets = np.stack([u - um, up - u, v - vm, vp - v]).astype(np.float64)
        rays = camera.rays().reshape(-1, 3)[index]
        self.ray_x, self.ray_y = rays[:, 0], rays[:, 1]
        self.ray_norm = np.linalg.norm(rays, axis=1)
        # the pixels that depth and slant need together, so one product Jp c serves both
        needed = np.unique(np.concatenate([index, self.neighbours.ravel()]))
        if np.array_equal(needed, index):  # stride 1: the sampled pixels are all of them
            self._pos_index, self._p0_n, self._jp_n = None, self.p0, self.jp
        else:
            self._pos_index = np.searchsorted(needed, index)
            self._p0_n = prox0.reshape(-1)[needed]
            self._jp_n = prox_jacobian.reshape(-1, prox_jacobian.shape[-1])[needed]
        self._pos_neighbours = np.searchsorted(needed, self.neighbours)

    def at(self, code: np.ndarray, jacobians: bool):
        """(depth N, valid N, dd/dp N or None); depth is 1 and dd/dp 0 where invalid.

        The code Jacobian is dd/dp[:, None] * self.jp: factors hand it to the base factored,
        as (dr/dd * dd/dp, self.jp[sl]), so the N x Cd product is formed once, in the buffer.
        """
        return self._depth(self.p0 + self.jp @ code, jacobians)

    def at_with_slant(self, code: np.ndarray, jacobians: bool, max_angle_deg: Optional[float]):
        """(depth, valid, dd/dp, slant weight): ``at`` and ``slant_weight`` from one product."""
        if max_angle_deg is None:
            return self.at(code, jacobians) + (np.ones(len(self.index)),)
        pn = self._p0_n + self._jp_n @ code
        p = pn if self._pos_index is None else pn[self._pos_index]
        d = proximity_to_depth(np.clip(pn, MIN_PROXIMITY, 1.0))[self._pos_neighbours]
        return self._depth(p, jacobians) + (self._slant(d, max_angle_deg),)

    @staticmethod
    def _depth(p: np.ndarray, jacobians: bool):
        valid = (p > MIN_PROXIMITY) & (p < 1.0)
        ps = np.where(valid, p, 0.5)
        depth = np.where(valid, proximity_to_depth(ps), 1.0)
        ddp = np.where(valid, depth_derivative(ps), 0.0) if jacobians else None
        return depth, valid, ddp

    def image(self, code: np.ndarray) -> np.ndarray:
        """H x W depth, clipped to valid proximities."""
        p = self.prox0 + self.prox_jacobian @ code
        return proximity_to_depth(np.clip(p, MIN_PROXIMITY, 1.0))

    def slant_weight(self, code: np.ndarray, max_angle_deg: Optional[float]) -> np.ndarray:
        """Down-weight of strongly slanted surfaces at the sampled pixels.

        cos(theta) between the surface normal (central differences of back-projected
        neighbours) and the viewing ray; beyond ``max_angle_deg`` the weight is
        cos(theta) / cos(max) < 1. A weight, not a residual term: like the IRLS weights it is
        recomputed at each evaluation, not differentiated.
        """
        if max_angle_deg is None:
            return np.ones(len(self.index))
        return self._slant(self.image(code).reshape(-1)[self.neighbours], max_angle_deg)

    def _slant(self, d: np.ndarray, max_angle_deg: float) -> np.ndarray:
        """The slant weight from the 4 x N neighbour depths."""
        o = self.offsets
        # X = d ray, rays of horizontal neighbours differ by (offset / fx) e_x (vertical: e_y), so
        # dX/du ~ a ray + b e_x and dX/dv ~ c ray + e e_y; their cross product in closed form:
        # (in place: this runs on every linearisation)
        ae = d[1] - d[0]  # a
        b = o[1] * d[1]
        b += o[0] * d[0]
        b /= self.camera.fx
        bc = d[3] - d[2]  # c
        e = o[3] * d[3]
        e += o[2] * d[2]
        e /= self.camera.fy
        ae *= e
        bc *= b
        be = np.multiply(b, e, out=b)
        n = ae * self.ray_x  # the normal's z component (ae, bc, n) . e_z
        n += bc * self.ray_y
        n += be
        n *= n
        nn = np.multiply(ae, ae, out=e)
        nn += bc * bc
        nn += n
        np.sqrt(nn, out=nn)
        nn *= self.ray_norm
        cos = np.abs(be, out=be)  # n . ray = b e
        pos = nn > 0
        np.divide(cos, nn, out=cos, where=pos)
        cos[~pos] = 1.0
        cos /= np.cos(np.deg2rad(max_angle_deg))
        return np.minimum(cos, 1.0, out=cos)


def occlusion_weight(z_b: np.ndarray, depth_b_at_w: np.ndarray, threshold: Optional[float],
                     weight: float) -> np.ndarray:
    """``weight`` where the warped point lies behind B's surface by more than a relative
    ``threshold`` (it is likely hidden in B), else 1. A static weight: recomputed at each
    evaluation (at the current warp), not differentiated. ``depth_b_at_w`` <= 0 (a hole)
    counts as a surface in front."""
    if threshold is None:
        return np.ones(len(z_b))
    return np.where(z_b > depth_b_at_w * (1.0 + threshold), weight, 1.0)


def occluder_depth(depth_b: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """B's depth at N x 2 in-image points, for an occlusion test: bilinear where all four
    corners are surfaces; where some are holes (<= 0, e.g. the edge blocks of
    ``geometry.downsample_depth``), the bilinear mean of the others, and 0 (the point counts
    as hidden) where the nearest pixel itself is a hole, the rule of the element-wise label
    fusion (``geometry.correspondences``). So a hole hides only the points it is nearest to;
    plain bilinear sampling (before session 15) let it pull the depth down, and so hide the
    points, all around it: on label fusion's level-2 depths 13 % of the points against 5 %,
    most of them on small objects, whose edges are where ``downsample_depth`` puts its holes."""
    plain, _, _ = bilinear(depth_b, uv)
    if depth_b.min() > 0:  # no hole (decoded depths): nothing more per evaluation
        return plain
    h, w = depth_b.shape
    idx, wts = bilinear_corners(uv, h, w)
    corners = depth_b.reshape(-1)[idx]  # N x 4
    solid = corners > 0
    kept = wts * solid
    total = kept.sum(1)
    mean = (kept * corners).sum(1) / np.where(total > 0, total, 1.0)
    out = np.where(solid.all(1), plain, mean)
    # the nearest pixel (a corner of the same cell), looked up as correspondences does
    return np.where(nearest_lookup(depth_b, uv) > 0, out, 0.0)


class FrozenOccluder:
    """Mixin of a residual with no variable for view B's depth (photometric, full semantic):
    an optional H x W depth map of B (metres, e.g. B's estimate when the graph is built) for the
    occlusion down-weighting (paper sec. 5). The map is fixed (it goes stale as the estimate
    moves; refresh it with :meth:`set_depth_b`); the weight is recomputed from it at each
    evaluation, at the current warp, and not differentiated. Without it every weight is 1; a
    map given with ``config.occlusion_threshold`` None (the test off) is refused, since it
    would do nothing.

    Needs ``self.camera``, ``self.config`` and ``check_array`` (a DenseResidual)."""

    depth_b = None

    def set_depth_b(self, depth_b: Optional[np.ndarray]):
        """B's depth for the occlusion test (None: off); call it once ``self.camera`` is set."""
        if depth_b is not None and getattr(self, "camera", None) is None:
            raise self.fail("set_depth_b needs self.camera (set it first: the depth map is "
                            "checked against the camera's image size)")
        if depth_b is not None and self.config.occlusion_threshold is None:
            # accepting it would be a silent no-op (occlusion_weight is 1 without a threshold)
            raise self.fail("depth_b given, but config.occlusion_threshold is None (the "
                            "occlusion test is off): set a threshold, or pass no depth_b")
        self.depth_b = (None if depth_b is None
                        else self.check_array("depth_b", depth_b, self.camera.shape))
        self._cache = None  # the weights change: a cached linearisation is stale

    def occluder_weight(self, w: "Warp"):
        """Per-point weight at the warp ``w``: ``config.occlusion_weight`` where the point lies
        behind ``depth_b`` by more than ``config.occlusion_threshold`` (relative), else 1;
        ``depth_b`` sampled by ``occluder_depth`` (a hole hides the points it is nearest to)."""
        if self.depth_b is None:
            return 1.0
        db = occluder_depth(self.depth_b, w.uv)
        return occlusion_weight(w.z, db, self.config.occlusion_threshold,
                                self.config.occlusion_weight)
