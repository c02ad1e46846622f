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
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import gtsam
import numpy as np

from scenecode_graph.geometry import PinholeCamera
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
    ``chain`` turns a residual's gradient with respect to the point p_B into its pose and depth
    Jacobians, per chunk of points (no N x 2 x 6 arrays are kept).
    """

    uv: np.ndarray  # N x 2 pixel coordinates in B
    z: np.ndarray  # N depth of the point in B
    valid: np.ndarray  # N bool
    camera: Optional[PinholeCamera] = None
    R: Optional[np.ndarray] = None  # R_BA
    q: Optional[np.ndarray] = None  # N x 3, R_BA p_A
    p_b: Optional[np.ndarray] = None  # N x 3
    ray_b: Optional[np.ndarray] = None  # N x 3, dp_B/dd
    iz: Optional[np.ndarray] = None  # N, 1 / z (0 where invalid)
    xn: Optional[np.ndarray] = None  # N, x / z
    yn: Optional[np.ndarray] = None  # N, y / z

    def point_gradient(self, gu: np.ndarray, gv: np.ndarray, sl: slice) -> np.ndarray:
        """d(.)/dp_B from d(.)/du, d(.)/dv (k or k x m each): k [x m] x 3, through pi."""
        iz, xn, yn = self.iz[sl], self.xn[sl], self.yn[sl]
        if gu.ndim == 2:
            iz, xn, yn = iz[:, None], xn[:, None], yn[:, None]
        a = gu * (self.camera.fx * iz)
        b = gv * (self.camera.fy * iz)
        return np.stack([a, b, -(a * xn + b * yn)], -1)

    def chain(self, dr_dp: np.ndarray, sl: slice):
        """(dr/dxi_A, dr/dxi_B (k [x m] x 6), dr/dd (k [x m])) from dr/dp_B (k [x m] x 3)."""
        q, p_b, ray = self.q[sl], self.p_b[sl], self.ray_b[sl]
        if dr_dp.ndim == 3:
            q, p_b, ray = q[:, None], p_b[:, None], ray[:, None]
        j_a = np.empty(dr_dp.shape[:-1] + (6,))
        j_b = np.empty(dr_dp.shape[:-1] + (6,))
        j_a[..., :3] = -(cross(dr_dp, q) @ self.R)
        j_a[..., 3:] = dr_dp @ self.R
        j_b[..., :3] = cross(dr_dp, p_b)
        j_b[..., 3:] = -dr_dp
        return j_a, j_b, (dr_dp * ray).sum(-1)


def warp(camera_b: PinholeCamera, rays_a: np.ndarray, depth_a: np.ndarray, T_ba: gtsam.Pose3,
         min_depth: float = 1e-2, jacobians: bool = True) -> Warp:
    """Warp points ``depth_a * rays_a`` (rays K_A^-1 [u; 1], N x 3) of camera A into camera B."""
    M = T_ba.matrix()
    R, t = M[:3, :3], M[:3, 3]
    valid = np.isfinite(depth_a) & (depth_a > 0)
    d = np.where(valid, depth_a, 1.0)
    ray_b = rays_a @ R.T  # dp_B/dd
    q = ray_b * d[:, None]  # R p_A
    p_b = q + t
    z = p_b[:, 2]
    valid &= z > min_depth
    iz = 1.0 / np.where(valid, z, 1.0)
    xn, yn = p_b[:, 0] * iz, p_b[:, 1] * iz
    uv = np.stack([camera_b.fx * xn + camera_b.cx, camera_b.fy * yn + camera_b.cy], -1)
    valid &= camera_b.in_image(uv)
    uv[~valid] = 0.0
    out = Warp(uv, np.where(valid, z, 1.0), valid)
    if jacobians:
        iz[~valid] = 0.0  # zero Jacobians at invalid points
        out.camera, out.R, out.q, out.p_b, out.ray_b = camera_b, R, q, p_b, ray_b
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


def gather_bilinear(array: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear values (no derivatives) of an H x W x ... array at N x 2 in-image coordinates.

    Used for Jacobian tensors (H x W x Cd, or H x W x C x Cs), where the derivatives that
    ``geometry.bilinear`` also forms would triple the cost.
    """
    h, w = array.shape[:2]
    idx, wts = bilinear_corners(uv, h, w)
    return gather_corners(array.reshape(h * w, *array.shape[2:]), idx, wts)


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

    def at(self, code: np.ndarray, jacobians: bool):
        """(depth N, valid N, dd/dp N or None); depth is 1 and dd/dp 0 where invalid.

        The code Jacobian is dd/dp[:, None] * self.jp: factors hand it to the base factored,
        as (dr/dd * dd/dp, self.jp[sl]), so the N x Cd product is formed once, in the buffer.
        """
        p = self.p0 + self.jp @ code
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
        cos(theta) / cos(max) < 1. A weight, not a residual term: it is frozen at the
        linearisation point (like the IRLS weights), not differentiated.
        """
        if max_angle_deg is None:
            return np.ones(len(self.index))
        d = self.image(code).reshape(-1)[self.neighbours]  # 4 x N
        o = self.offsets
        # X = d ray, rays of horizontal neighbours differ by (offset / fx) e_x (vertical: e_y), so
        # dX/du ~ a ray + b e_x and dX/dv ~ c ray + e e_y; their cross product in closed form:
        a, b = d[1] - d[0], (o[1] * d[1] + o[0] * d[0]) / self.camera.fx
        c, e = d[3] - d[2], (o[3] * d[3] + o[2] * d[2]) / self.camera.fy
        ae, bc, be = a * e, b * c, b * e
        n_norm = np.sqrt(ae * ae + bc * bc + (ae * self.ray_x + bc * self.ray_y + be) ** 2)
        nn = n_norm * self.ray_norm
        cos = np.where(nn > 0, np.abs(be) / np.where(nn > 0, nn, 1.0), 1.0)  # n . ray = b e
        return np.minimum(cos / np.cos(np.deg2rad(max_angle_deg)), 1.0)


def occlusion_weight(z_b: np.ndarray, depth_b_at_w: np.ndarray, threshold: Optional[float],
                     weight: float) -> np.ndarray:
    """``weight`` where the warped point lies behind B's surface by more than a relative
    ``threshold`` (it is likely hidden in B), else 1. Frozen at the linearisation point."""
    if threshold is None:
        return np.ones(len(z_b))
    return np.where(z_b > depth_b_at_w * (1.0 + threshold), weight, 1.0)
