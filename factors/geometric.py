"""Geometric factor (paper eq. 7): r_z = D_B[w] - [T_BA pi^-1(u, D_A[u])]_Z
on X(a), X(b), D(a), D(b).

D_B[w] is depth(P_B[w]) with the proximity P_B = P0_B + Jp_B c_B interpolated bilinearly
(the decoder is linear in proximity, so dP_B[w]/dc_B is the interpolated Jp_B).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from scenecode_graph.geometry import relative_pose
from scenecode_graph.linear_decoding import MIN_PROXIMITY, depth_derivative, proximity_to_depth

from .base import POSE, DenseFactor, DenseResidual, ResidualConfig
from .warp import bilinear_grad, occlusion_weight, strided_pixels, warp


CORNER_ROWS = 1024  # points per gather of Jp_B's corner rows (4 x 1024 x Cd: ~1 MB at Cd 32)


class GeometricResidual(DenseResidual):
    kind = "geometric"

    def __init__(self, kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a, key_depth_b,
                 config: Optional[ResidualConfig] = None):
        keys = [key_pose_a, key_pose_b, key_depth_a, key_depth_b]
        config = self.begin(keys, config)
        cd_a = self.decoder_size(kf_a, "keyframe A", "prox_jacobian")
        cd_b = self.decoder_size(kf_b, "keyframe B", "prox_jacobian")
        index, self.rays = strided_pixels(kf_a.camera, config.stride)
        super().__init__(keys, [POSE, POSE, cd_a, cd_b], len(index), 1, config)
        self.camera = kf_a.camera
        self.check_cameras(kf_a.camera, kf_b.camera)
        self.decoder = self.depth_decoder(kf_a, "keyframe A", index)
        self.p0_b, self.jp_b = self.check_depth_decoding(kf_b, "keyframe B")
        h, w = self.camera.shape
        self._jp_b_flat = np.ascontiguousarray(self.jp_b).reshape(h * w, cd_b)
        self._p0_b_flat = self.p0_b.reshape(-1)
        self._corner_offsets = np.array([0, 1, w, w + 1])

    def prepare(self, variables, jacobians):
        T_a, T_b, code_a, code_b = variables
        depth, ok, ddp_a, slant = self.decoder.at_with_slant(code_a, jacobians,
                                                             self.config.slant_max_deg)
        w = warp(self.camera, self.rays, depth, relative_pose(T_a, T_b), self.config.min_depth,
                 jacobians)
        weight = (ok & w.valid) * slant
        prox_b = self._p0_b_flat + self._jp_b_flat @ code_b
        T = w.column_map(sum(self.dofs[2:])) if jacobians else None
        return w, ddp_a, weight, prox_b, T

    def column_map(self, state):
        return state[4]

    def residuals(self, state, sl):
        w, _, weight, prox_b, _ = state
        h, wd = self.camera.shape
        z = w.z[sl]
        p, pu, pv, i00, au, av = bilinear_grad(prox_b, h, wd, w.uv[sl])
        ok = (p > MIN_PROXIMITY) & (p < 1.0)
        p = np.where(ok, p, 0.5)
        d_b = proximity_to_depth(p)
        cfg = self.config
        weight = weight[sl] * ok * occlusion_weight(z, d_b, cfg.occlusion_threshold,
                                                    cfg.occlusion_weight)
        r = np.subtract(d_b, z, out=d_b)[:, None]
        return r, weight, (p, pu, pv, i00, au, av)

    def fill_jacobians(self, state, sl, ctx, scale, out):
        w, ddp_a = state[:2]
        p, pu, pv, i00, au, av = ctx
        k, (cd_a, cd_b) = len(scale), self.dofs[2:]
        ddp = depth_derivative(p)
        ddp *= scale  # the scaled dr/dP_B[w]
        # the reduced rows [point terms (6), code A, code B]
        dr_dd = w.point_terms(np.multiply(ddp, pu, out=pu), np.multiply(ddp, pv, out=pv),
                              -scale, sl, out[:, :6])  # - z_B
        dr_dd *= ddp_a[sl]
        np.multiply(self.decoder.jp[sl], dr_dd[:, None], out=out[:, 6:6 + cd_a])
        # dr/dc_B = dr/dP_B[w] * (bilinear Jp_B at w): the 4 corner rows gathered per block
        # of points, then one (1 x 4) (4 x Cd) product per point
        idx = np.add(i00[:, None], self._corner_offsets, out=self.scratch_int("corners", (k, 4)))
        wts = self.scratch("corner_weights", (k, 1, 4))
        bu = np.subtract(1.0, au)
        bv = np.subtract(1.0, av)
        bv *= ddp
        av = av * ddp
        np.multiply(bu, bv, out=wts[:, 0, 0])
        np.multiply(au, bv, out=wts[:, 0, 1])
        np.multiply(bu, av, out=wts[:, 0, 2])
        np.multiply(au, av, out=wts[:, 0, 3])
        dst = out[:, None, 6 + cd_a:]
        step = CORNER_ROWS  # the gathered rows stay in cache until the product reads them
        for s in range(0, k, step):
            e = min(s + step, k)
            corners = np.take(self._jp_b_flat, idx[s:e], axis=0,
                              out=self.scratch("corner_rows", (e - s, 4, cd_b)))
            np.matmul(wts[s:e], corners, out=dst[s:e])


class GeometricFactor(DenseFactor):
    """gtsam.CustomFactor on (X(a), X(b), D(a), D(b))."""

    def __init__(self, kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a, key_depth_b,
                 config: Optional[ResidualConfig] = None):
        super().__init__(GeometricResidual(kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a,
                                           key_depth_b, config))
