"""Semantic factors (paper eq. 8): r_s = softmax(S_A[u]) - softmax(S_B[w]) per pixel (C rows),
so |r_s|^2 is the squared Euclidean distance of the softmax probabilities.

* SemanticFactor on X(a), X(b), D(a), S(a), S(b): the correspondence w moves with pose and depth.
* FixedAssociationSemanticFactor on S(a), S(b): correspondences fixed once from given depths and
  poses (label fusion in any SLAM system): only the semantic codes are variables.

The Huber weight applies to each pixel's C-vector norm. Softmax Jacobian: J = diag(p) - p p^T,
applied without forming C x C matrices.
"""
from __future__ import annotations

from typing import Optional

import gtsam
import numpy as np

from scenecode_graph.geometry import bilinear, relative_pose
from scenecode_graph.linear_decoding import softmax

from .base import POSE, DenseFactor, DenseResidual, ResidualConfig, Rows
from .warp import (FrozenOccluder, bilinear_corners, gather_corners, occluder_depth,
                   occlusion_weight, strided_pixels, warp)


def softmax_jvp(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """(diag(p) - p p^T) x for p (k x C) and x (k x C x q): k x C x q."""
    px = p[:, :, None] * x
    return px - p[:, :, None] * px.sum(1, keepdims=True)


def softmax_jvp_into(sp: np.ndarray, p: np.ndarray, x: np.ndarray, out: np.ndarray,
                     tmp: Optional[np.ndarray] = None):
    """``out`` = s (diag(p) - p p^T) x = sp * (x - p^T x), sp = s p (k x C), x (k x C x q):
    one pass over ``out`` (typically a strided slice of the reduction buffer); ``out`` may be
    ``x``; ``tmp`` (like ``x``) a work array."""
    ptx = np.matmul(p[:, None, :], x)  # k x 1 x q
    d = np.subtract(x, ptx, out=tmp)
    return np.multiply(d, sp[:, :, None], out=out)


class _SemanticBase(DenseResidual):
    kind = "semantic"

    def _semantic_sizes(self, kf_a, kf_b):
        """(code size of A, of B, classes), read before the arrays are checked."""
        return (self.decoder_size(kf_a, "keyframe A", "logits_jacobian"),
                self.decoder_size(kf_b, "keyframe B", "logits_jacobian"),
                self.decoder_size(kf_a, "keyframe A", "logits0"))

    def _semantic_inputs(self, kf_a, kf_b, index):
        l0_a, js_a = self.check_semantic_decoding(kf_a, "keyframe A")
        l0_b, js_b = self.check_semantic_decoding(kf_b, "keyframe B")
        if l0_a.shape[-1] != l0_b.shape[-1]:
            raise self.fail(f"keyframes have {l0_a.shape[-1]} and {l0_b.shape[-1]} classes")
        h, w, c = l0_a.shape
        self.index = index
        self.l0_a = l0_a.reshape(h * w, c)[index]
        # gathered per chunk: no N x C x Cs copy (the fixed association's B side, whose
        # correspondences never change, is the one exception: FixedAssociationResidual)
        self.js_a = js_a.reshape(h * w, c, -1)
        self.l0_b, self.js_b = l0_b, js_b
        self._all_pixels = np.array_equal(index, np.arange(h * w))
        self._js_b_flat = np.ascontiguousarray(js_b).reshape(h * w, -1)
        self._corner_offsets = np.array([0, 1, w, w + 1])

    def js_a_at(self, sl: slice) -> np.ndarray:
        """Js_A at the sampled points ``sl`` (a view where every pixel is sampled)."""
        return self.js_a[sl] if self._all_pixels else self.js_a[self.index[sl]]


class SemanticResidual(FrozenOccluder, _SemanticBase):
    """Numpy core of :class:`SemanticFactor`. ``depth_b`` (optional H x W metres, e.g. B's
    current depth estimate) is the surface the occlusion down-weighting tests against, where
    ``config.occlusion_threshold`` turns it on, as in the photometric factor
    (:class:`~factors.warp.FrozenOccluder`)."""

    def __init__(self, kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a, key_sem_a, key_sem_b,
                 config: Optional[ResidualConfig] = None, depth_b: Optional[np.ndarray] = None):
        keys = [key_pose_a, key_pose_b, key_depth_a, key_sem_a, key_sem_b]
        config = self.begin(keys, config)
        cd = self.decoder_size(kf_a, "keyframe A", "prox_jacobian")
        cs_a, cs_b, c = self._semantic_sizes(kf_a, kf_b)
        index, self.rays = strided_pixels(kf_a.camera, config.stride)
        super().__init__(keys, [POSE, POSE, cd, cs_a, cs_b], len(index), c, config)
        self.camera = kf_a.camera
        self.check_cameras(kf_a.camera, kf_b.camera)
        self._semantic_inputs(kf_a, kf_b, index)
        self.decoder = self.depth_decoder(kf_a, "keyframe A", index)
        self.set_depth_b(depth_b)

    def prepare(self, variables, jacobians):
        T_a, T_b, code_d, code_a, code_b = variables
        depth, ok, ddp, slant = self.decoder.at_with_slant(code_d, jacobians,
                                                           self.config.slant_max_deg)
        w = warp(self.camera, self.rays, depth, relative_pose(T_a, T_b), self.config.min_depth,
                 jacobians)
        weight = (ok & w.valid) * slant * self.occluder_weight(w)
        logits_a = self._logits_a(code_a)
        logits_b = self.l0_b + self.js_b @ code_b
        T = w.column_map(sum(self.dofs[2:])) if jacobians else None
        return w, ddp, weight, logits_a, logits_b, T

    def _logits_a(self, code_a):
        out = self.l0_a.copy()
        step = max(1, self.config.chunk_rows)
        for s in range(0, len(self.index), step):
            out[s:s + step] += self.js_a_at(slice(s, s + step)) @ code_a
        return out

    def column_map(self, state):
        return state[5]

    def residuals(self, state, sl):
        w, weight, logits_a, logits_b = state[0], state[2], state[3], state[4]
        uv = w.uv[sl]
        p_a = softmax(logits_a[sl])
        lb, gu, gv = bilinear(logits_b, uv)
        p_b = softmax(lb)
        return p_a - p_b, weight[sl], (p_a, p_b, gu, gv, uv)

    def fill_jacobians(self, state, sl, ctx, scale, out):
        """The reduced rows [point terms (6), depth code, semantic codes A and B]."""
        w, ddp = state[:2]
        p_a, p_b, gu, gv, uv = ctx
        k, c = p_a.shape
        cd, cs_a, cs_b = self.dofs[2:]
        out = out.reshape(k, c, -1)
        sp_a = p_a * scale[:, None]  # the row scale, folded into the softmax Jacobians
        sp_b = p_b * scale[:, None]
        # dr/d(u, v) = -(diag(p_b) - p_b p_b^T) d logits_b / d(u, v)
        duv = np.stack([gu, gv], -1)
        duv = softmax_jvp_into(sp_b, p_b, duv, duv)
        np.negative(duv, out=duv)
        dr_dd = w.point_terms(duv[..., 0].copy(), duv[..., 1].copy(), None, sl, out[..., :6])
        dr_dd *= ddp[sl, None]
        np.multiply(dr_dd[:, :, None], self.decoder.jp[sl][:, None, :], out=out[..., 6:6 + cd])
        o = 6 + cd
        softmax_jvp_into(sp_a, p_a, self.js_a_at(sl), out[..., o:o + cs_a],
                         self.scratch("jvp", (k, c, cs_a)))
        dst = out[..., o + cs_a:]
        softmax_jvp_into(sp_b, p_b, self._js_b_at(uv, k, c, cs_b), dst,
                         self.scratch("jvp", (k, c, cs_b)))
        np.negative(dst, out=dst)

    def _js_b_at(self, uv, k, c, cs):
        """Bilinear Js_B at ``uv`` (k x C x Cs): the 4 corner rows gathered per block of
        points (kept in cache), one (1 x 4) (4 x C Cs) product per point."""
        h, wd = self.camera.shape
        idx, wts = bilinear_corners(uv, h, wd)
        out = self.scratch("js_b", (k, 1, c * cs))
        wts = wts[:, None, :]
        step = max(1, 2 ** 17 // (c * cs))  # ~1 MB of gathered rows
        for s in range(0, k, step):
            e = min(s + step, k)
            rows = np.take(self._js_b_flat, idx[s:e], axis=0,
                           out=self.scratch("js_b_corners", (e - s, 4, c * cs)))
            np.matmul(wts[s:e], rows, out=out[s:e])
        return out.reshape(k, c, cs)


class FixedAssociationResidual(_SemanticBase):
    kind = "semantic_fixed"

    def __init__(self, kf_a, kf_b, key_sem_a, key_sem_b, depth_a, pose_a, pose_b,
                 depth_b=None, config: Optional[ResidualConfig] = None):
        config = self.begin([key_sem_a, key_sem_b], config, "semantic")
        cs_a, cs_b, c = self._semantic_sizes(kf_a, kf_b)
        index, rays = strided_pixels(kf_a.camera, config.stride)
        super().__init__([key_sem_a, key_sem_b], [cs_a, cs_b], len(index), c, config)
        self.check_cameras(kf_a.camera, kf_b.camera)
        self._semantic_inputs(kf_a, kf_b, index)
        cam = kf_a.camera
        depth_a = self.check_array("depth_a", depth_a, cam.shape)
        for label, T in (("pose_a", pose_a), ("pose_b", pose_b)):
            if not isinstance(T, gtsam.Pose3) or not np.all(np.isfinite(T.matrix())):
                raise self.fail(f"{label} must be a finite gtsam.Pose3")
        # the association, once: points without a valid correspondence get weight 0
        w = warp(cam, rays, depth_a.reshape(-1)[index], relative_pose(pose_a, pose_b),
                 config.min_depth, jacobians=False)
        self.weight = w.valid.astype(float)
        if depth_b is not None:
            depth_b = self.check_array("depth_b", depth_b, cam.shape)
            # a hole (<= 0) hides the point whose nearest pixel it is, and no other
            db = occluder_depth(depth_b, w.uv)
            thr = 0.1 if config.occlusion_threshold is None else config.occlusion_threshold
            self.weight *= occlusion_weight(w.z, db, thr, 0.0)
        h, wd = cam.shape
        self.corners, self.corner_w = bilinear_corners(w.uv, h, wd)
        self.l0_b_w = gather_corners(self.l0_b.reshape(h * wd, c), self.corners, self.corner_w)
        # the association is fixed, so is B's Jacobian at it: gathered once, not at every
        # evaluation (a sixth of label fusion's time; row by row, so the same numbers). It
        # costs N x C x Cs floats per factor: 2.5 MB at SLAM's level 1 of 128x96 (stride 2)
        self.js_b_w = gather_corners(self.js_b.reshape(h * wd, c, -1), self.corners,
                                     self.corner_w)

    def prepare(self, variables, jacobians):
        code_a, code_b = variables
        logits_a = self.l0_a.copy()
        logits_b = self.l0_b_w.copy()
        step = max(1, self.config.chunk_rows)
        for s in range(0, self.num_points, step):
            sl = slice(s, s + step)
            logits_a[sl] += self.js_a_at(sl) @ code_a
            logits_b[sl] += self.js_b_w[sl] @ code_b
        return logits_a, logits_b

    def rows(self, state, sl, jacobians):
        logits_a, logits_b = state
        p_a, p_b = softmax(logits_a[sl]), softmax(logits_b[sl])
        weight = self.weight[sl]
        if not jacobians:
            return Rows(p_a - p_b, None, weight)
        j_sa = softmax_jvp(p_a, self.js_a_at(sl))
        j_sb = -softmax_jvp(p_b, self.js_b_w[sl])
        return Rows(p_a - p_b, [j_sa, j_sb], weight)


class SemanticFactor(DenseFactor):
    """gtsam.CustomFactor on (X(a), X(b), D(a), S(a), S(b)); ``depth_b`` (optional) down-weights
    points hidden in B, with ``config.occlusion_threshold`` / ``occlusion_weight``."""

    def __init__(self, kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a, key_sem_a, key_sem_b,
                 config: Optional[ResidualConfig] = None, depth_b: Optional[np.ndarray] = None):
        super().__init__(SemanticResidual(kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a,
                                          key_sem_a, key_sem_b, config, depth_b))


class FixedAssociationSemanticFactor(DenseFactor):
    """gtsam.CustomFactor on (S(a), S(b)); correspondences from ``depth_a`` (H x W metres) and
    the poses (T_world_cam), fixed at construction; ``depth_b`` drops points hidden in B, and
    those whose nearest pixel in it is a hole (<= 0; ``warp.occluder_depth``)."""

    def __init__(self, kf_a, kf_b, key_sem_a, key_sem_b, depth_a, pose_a, pose_b,
                 depth_b=None, config: Optional[ResidualConfig] = None):
        super().__init__(FixedAssociationResidual(kf_a, kf_b, key_sem_a, key_sem_b, depth_a,
                                                  pose_a, pose_b, depth_b, config))
