"""Geometric factor (paper eq. 7): r_z = D_B[w] - [T_BA pi^-1(u, D_A[u])]_Z
on X(a), X(b), D(a), D(b).

D_B[w] is depth(P_B[w]) with the proximity P_B = P0_B + Jp_B c_B interpolated bilinearly
(the decoder is linear in proximity, so dP_B[w]/dc_B is the interpolated Jp_B).
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from scenecode_graph.geometry import bilinear, relative_pose
from scenecode_graph.linear_decoding import MIN_PROXIMITY, depth_derivative, proximity_to_depth

from .base import POSE, DenseFactor, DenseResidual, ResidualConfig, Rows
from .warp import gather_bilinear, occlusion_weight, strided_pixels, warp


class GeometricResidual(DenseResidual):
    kind = "geometric"

    def __init__(self, kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a, key_depth_b,
                 config: Optional[ResidualConfig] = None):
        config = config or ResidualConfig.default(self.kind)
        cd_a = int(np.shape(kf_a.prox_jacobian)[-1])
        cd_b = int(np.shape(kf_b.prox_jacobian)[-1])
        index, self.rays = strided_pixels(kf_a.camera, config.stride)
        super().__init__([key_pose_a, key_pose_b, key_depth_a, key_depth_b],
                         [POSE, POSE, cd_a, cd_b], len(index), 1, config)
        self.camera = kf_a.camera
        self.check_cameras(kf_a.camera, kf_b.camera)
        self.decoder = self.depth_decoder(kf_a, "keyframe A", index)
        self.p0_b, self.jp_b = self.check_depth_decoding(kf_b, "keyframe B")

    def prepare(self, variables, jacobians):
        T_a, T_b, code_a, code_b = variables
        depth, ok, ddp_a = self.decoder.at(code_a, jacobians)
        w = warp(self.camera, self.rays, depth, relative_pose(T_a, T_b), self.config.min_depth,
                 jacobians)
        weight = (ok & w.valid) * self.decoder.slant_weight(code_a, self.config.slant_max_deg)
        prox_b = self.p0_b + self.jp_b @ code_b
        return w, ddp_a, weight, prox_b

    def rows(self, state, sl, jacobians):
        w, ddp_a, weight, prox_b = state
        uv, z = w.uv[sl], w.z[sl]
        p, pu, pv = bilinear(prox_b, uv)
        ok = (p > MIN_PROXIMITY) & (p < 1.0)
        p = np.where(ok, p, 0.5)
        d_b = proximity_to_depth(p)
        cfg = self.config
        weight = weight[sl] * ok * occlusion_weight(z, d_b, cfg.occlusion_threshold,
                                                    cfg.occlusion_weight)
        r = (d_b - z)[:, None]
        if not jacobians:
            return Rows(r, None, weight)
        ddp = depth_derivative(p)
        dr_dp = w.point_gradient(ddp * pu, ddp * pv, sl)
        dr_dp[:, 2] -= 1.0  # - z_B
        j_a, j_b, dr_dd = w.chain(dr_dp, sl)
        j_da = (dr_dd * ddp_a[sl], self.decoder.jp[sl])
        return Rows(r, [j_a, j_b, j_da, (ddp, gather_bilinear(self.jp_b, uv))], weight)


class GeometricFactor(DenseFactor):
    """gtsam.CustomFactor on (X(a), X(b), D(a), D(b))."""

    def __init__(self, kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a, key_depth_b,
                 config: Optional[ResidualConfig] = None):
        super().__init__(GeometricResidual(kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a,
                                           key_depth_b, config))
