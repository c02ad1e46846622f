"""Photometric factor (paper eq. 6): r = I_A[u] - I_B[w(u, c_A, T_BA)] on X(a), X(b), D(a)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np

import gtsam

from scenecode_graph.geometry import PinholeCamera, relative_pose
from scenecode_graph.keys import X

from .base import POSE, DenseFactor, DenseResidual, ResidualConfig
from .warp import FrozenOccluder, bilinear_grad, strided_pixels, warp


@dataclass
class ImageView:
    """What the photometric factor needs of view B: a grey image and its camera (a plain frame
    being tracked has no network outputs)."""

    camera: PinholeCamera
    intensity: np.ndarray  # H x W float64


class PhotometricResidual(FrozenOccluder, DenseResidual):
    """Numpy core of :class:`PhotometricFactor`.

    ``depth_b`` (optional H x W metres, e.g. B's current depth estimate) is the surface that
    the occlusion down-weighting tests against, where ``config.occlusion_threshold`` turns it
    on (:class:`~factors.warp.FrozenOccluder`; a depth_b with it off is refused).
    """

    kind = "photometric"

    def __init__(self, kf_a, kf_b, key_pose_a: int, key_pose_b: int, key_depth_a: int,
                 config: Optional[ResidualConfig] = None, depth_b: Optional[np.ndarray] = None):
        keys = [key_pose_a, key_pose_b, key_depth_a]
        config = self.begin(keys, config)
        cd = self.decoder_size(kf_a, "keyframe A", "prox_jacobian")
        index, self.rays = strided_pixels(kf_a.camera, config.stride)
        super().__init__(keys, [POSE, POSE, cd], len(index), 1, config)
        self._views(kf_a, kf_b, index)
        self.set_depth_b(depth_b)

    def _views(self, kf_a, kf_b, index):
        """The checked images and A's depth decoder at the sampled pixels ``index``."""
        self.camera = kf_a.camera
        i_a = self.check_image(kf_a, "keyframe A")
        self.i_b = self.check_image(kf_b, "view B")
        self.check_cameras(kf_a.camera, kf_b.camera)
        self.decoder = self.depth_decoder(kf_a, "keyframe A", index)
        self.i_a = i_a.reshape(-1)[index]
        self._i_b_flat = np.ascontiguousarray(self.i_b).reshape(-1)

    def prepare(self, variables, jacobians):
        T_a, T_b, code = variables
        depth, ok, ddp, slant = self.decoder.at_with_slant(code, jacobians,
                                                           self.config.slant_max_deg)
        w = warp(self.camera, self.rays, depth, relative_pose(T_a, T_b), self.config.min_depth,
                 jacobians)
        weight = (ok & w.valid) * slant * self.occluder_weight(w)
        return w, ddp, weight, (w.column_map(self.dofs[2]) if jacobians else None)

    def column_map(self, state):
        return state[3]

    def residuals(self, state, sl):
        w, weight = state[0], state[2]
        h, wd = self.camera.shape
        val, gu, gv = bilinear_grad(self._i_b_flat, h, wd, w.uv[sl])[:3]
        r = np.subtract(self.i_a[sl], val, out=val)[:, None]
        return r, weight[sl], (gu, gv)

    def fill_jacobians(self, state, sl, ctx, scale, out):
        """The reduced rows [point terms (6), depth code]: dr/d(u, v) = -grad I_B."""
        gu, gv = ctx
        np.multiply(gu, scale, out=gu)
        np.negative(gu, out=gu)
        np.multiply(gv, scale, out=gv)
        np.negative(gv, out=gv)
        dr_dd = state[0].point_terms(gu, gv, None, sl, out[:, :6])
        if out.shape[1] > 6:
            dr_dd *= state[1][sl]
            np.multiply(self.decoder.jp[sl], dr_dd[:, None], out=out[:, 6:])


class PhotometricFactor(DenseFactor):
    """gtsam.CustomFactor on (X(a), X(b), D(a)); ``kf_b`` needs only ``.camera``/``.intensity``."""

    def __init__(self, kf_a, kf_b, key_pose_a: int, key_pose_b: int, key_depth_a: int,
                 config: Optional[ResidualConfig] = None, depth_b: Optional[np.ndarray] = None):
        super().__init__(PhotometricResidual(kf_a, kf_b, key_pose_a, key_pose_b, key_depth_a,
                                             config, depth_b))


class TrackingResidual(PhotometricResidual):
    """The photometric residual with the keyframe's pose and depth code held fixed: only the
    frame's pose X(b) varies (6 dof). Tracking (frame to keyframe) solves this many times per
    frame, so the keyframe's depth and slant weights (which depend only on the held code) are
    computed once, and the reduction is 7 columns wide instead of 6 + 6 + Cd + 1. It has no
    occlusion test (a tracked frame has no depth of its own): ``set_depth_b`` refuses a map.
    """

    label = "tracking"

    def set_depth_b(self, depth_b):
        if depth_b is not None:  # accepting it would be a silent no-op
            raise self.fail("has no occlusion test: tracking does not use the frame's depth")

    def __init__(self, kf_a, kf_b, keyframe_pose: gtsam.Pose3, depth_code: np.ndarray,
                 key_pose_b: int = X(1), config: Optional[ResidualConfig] = None):
        config = self.begin([key_pose_b], config)
        cd = self.decoder_size(kf_a, "keyframe A", "prox_jacobian")
        index, self.rays = strided_pixels(kf_a.camera, config.stride)
        # the base on X(b) alone: the held pose and code are no variables (and have no keys)
        DenseResidual.__init__(self, [key_pose_b], [POSE], len(index), 1, config)
        self._views(kf_a, kf_b, index)
        self.keyframe_pose = self.check_value(keyframe_pose, POSE, "held keyframe pose")
        self.depth_code = self.check_value(depth_code, cd, "held depth code")
        self._depth = self.decoder.at(self.depth_code, True)
        self._slant = self.decoder.slant_weight(self.depth_code, self.config.slant_max_deg)

    def prepare(self, variables, jacobians):
        (T_b,) = variables
        depth, ok, ddp = self._depth
        w = warp(self.camera, self.rays, depth, relative_pose(self.keyframe_pose, T_b),
                 self.config.min_depth, jacobians)
        return w, ddp, (ok & w.valid) * self._slant, (w.pose_map(False) if jacobians else None)

    def zncc(self, T_b: gtsam.Pose3) -> float:
        """Zero-mean normalised cross-correlation, over the points that count (weight > 0), of
        the keyframe's intensities and the frame's where they land at ``T_b``: 1 for a fit
        perfect up to the frame's gain and offset, about 0 for an unrelated image. NaN with
        fewer than two such points, or where either side has no contrast (a standard deviation
        below 1e-6 of the 0-1 intensity range): nothing to correlate."""
        w, _, weight, _ = self.prepare(self.check_variables([T_b]), False)
        valid = weight > 0
        if valid.sum() < 2:
            return float("nan")
        h, wd = self.camera.shape
        a = self.i_a[valid]
        b = bilinear_grad(self._i_b_flat, h, wd, w.uv[valid])[0]  # the frame's, as residuals()
        a, b = a - a.mean(), b - b.mean()
        n = len(a)
        if min(a @ a, b @ b) < n * 1e-12:
            return float("nan")
        return float(a @ b / np.sqrt((a @ a) * (b @ b)))
