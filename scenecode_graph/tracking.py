"""Tracking front-end (paper section 5): frame-to-last-keyframe SE(3) photometric alignment.

The keyframe's depth is its current code depth; the frame's pose is estimated alone (the
keyframe's pose and code stay fixed), coarse to fine over the pyramid levels of the keyframe's
precomputed outputs, by Levenberg-Marquardt on the photometric factor's own normal equations
(``factors.TrackingResidual``: the mapping graph's photometric residual, robust weights and
Jacobians, with the keyframe's pose and code held; its own normal equations, no GTSAM graph
per frame).

A frame is rejected (``TrackingResult.ok`` False, with the reason) when too few pixels land in
the frame, too few of those are inliers of the Huber threshold, or the keyframe and the frame
warped to it correlate too little (zero-mean normalised cross-correlation, ZNCC): the caller
skips it and tracks the next frame against the keyframe again, so a bad frame never enters the
map. The inlier test alone passes wrong poses in low-contrast rooms (where nearly every
residual is below the Huber threshold whatever the pose) and where most of the keyframe has
been pushed out of view; ZNCC does not depend on the image's contrast. It does not catch a
wrong pose that fits as well as the true one (benchmarks/README.md, the tracking section).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from numbers import Real
from typing import Sequence, Tuple

import gtsam
import numpy as np

from factors import ImageView, ResidualConfig, TrackingResidual

from .data.frame import Frame
from .errors import check_config
from .geometry import image_pyramid
from .linear_decoding import LinearDecoding


@dataclass
class TrackingConfig:
    # coarse to fine. Started 5 deg off the true pose (oracle depth, session 19), 1 in 5 of the
    # results that the landing and inlier tests accepted was still wrong (1 in 10 for motions a
    # keyframe rule allows), 10 deg off 1 in 3 (1 in 4); with the ZNCC test 1 in 6 (1 in 16)
    # and 1 in 4 (1 in 6): the motion model's guess matters (benchmarks.tracking_accept)
    levels: Tuple[int, ...] = (3, 2, 1, 0)
    iterations: int = 10  # per level
    photometric: ResidualConfig = field(
        default_factory=lambda: ResidualConfig.default("photometric"))
    min_valid_fraction: float = 0.25  # of keyframe pixels landing in the frame
    min_inlier_ratio: float = 0.5  # of those, inside the Huber threshold
    # ZNCC of the keyframe and the warped frame at the last of ``levels`` (chosen at level 0;
    # coarser levels are smoother and correlate more), -1 keeps only the refusal of a frame
    # without contrast (NaN). On 5760 oracle-depth tracks (benchmarks.tracking_accept) 0.6
    # rejected 55 % of the wrong poses that the landing and inlier tests accept, and none of the
    # right ones (0.7: 67 %, and one right one); see there for a wrong depth code. 0.6 leaves a
    # margin for real images' noise and blur
    min_zncc: float = 0.6
    step_tolerance: float = 1e-5
    # largest accepted LM step (tangent norm, rad and m): frame-to-keyframe motion is far smaller
    max_step: float = 0.5
    # what a keyframe point that does not land in the frame costs when LM compares two poses.
    # With 0 (the default) it costs nothing, and where the scene has little texture (a turn at
    # a plain wall and floor) pushing the few textured points out of view lowers the summed
    # cost: from the true pose with the true depth, 20 such tracks (room 500114, frames 60-80)
    # ended 4.2 degrees off on average, up to 27 (with 2.0, the robust cost of a residual at
    # the Huber threshold: 0.95, up to 6.9). Session 21 adopted 2.0 by a rule on 10 training
    # rooms per mode, then reverted it: the charge biases the optimum against motion that
    # really takes points out of view (a 15 degree pan tracked 3 degrees short; a low-contrast
    # room's exact start walked 6.6 degrees away), the rule's gain came from one room, and
    # most held-out sequences got slightly worse (benchmarks/README.md, the tracking section)
    out_of_view_cost: float = 0.0
    # at each level after the first, start LM from the coarser levels' result or from the
    # initial pose, whichever costs less at this level (summed over the points that land at
    # both; out_of_view_cost does not enter): a coarse level with few textured points (a
    # plain wall) can walk far, and the finer levels then stay in the wrong basin. The
    # objective is unchanged, only where LM starts. From the true pose with the true depth
    # (room 500114's plain-wall turn, benchmarks.tracking_plain_wall) 4.2 degrees off on
    # average and up to 27 without it, 0.18 and 0.69 with it. Off by default: on 10 training
    # rooms it mended RGB-D (SE3 ATE 4.61 -> 1.55 %, from one room) but made mono slightly
    # worse (6.72 -> 6.81 %), and on 10 fresh RGB-D rooms it mended one (6.8 -> 0.7 %) and
    # made 6 slightly worse: both rules failed (session 22, benchmarks/README.md)
    keep_better_start: bool = False

    def __post_init__(self):
        value = self.min_zncc
        check_config("TrackingConfig", "min_zncc", value,
                     isinstance(value, Real) and bool(np.isfinite(value) and -1 <= value <= 1),
                     "a number between -1 and 1")
        value = self.out_of_view_cost
        check_config("TrackingConfig", "out_of_view_cost", value,
                     isinstance(value, Real) and bool(np.isfinite(value) and value >= 0),
                     "finite and >= 0")
        check_config("TrackingConfig", "keep_better_start", self.keep_better_start,
                     isinstance(self.keep_better_start, bool), "True or False")


@dataclass
class TrackingResult:
    pose: gtsam.Pose3  # T_world_frame
    ok: bool
    valid_fraction: float
    inlier_ratio: float
    cost: float
    iterations: int
    reason: str = ""
    # ZNCC of the keyframe and the frame warped to it, at the last of TrackingConfig.levels
    # (NaN: nothing to correlate, or a pose already rejected by a test before it: not computed)
    zncc: float = float("nan")
    # tracker runs this frame took: 2 when SemanticSlam retried from the last good pose after
    # the first start was refused (the result is then the retry's if it was accepted or costs
    # less, else the first's)
    attempts: int = 1


class Tracker:
    def __init__(self, config: TrackingConfig = TrackingConfig()):
        self.config = config

    def track(self, keyframe: Sequence[LinearDecoding], keyframe_pose: gtsam.Pose3,
              depth_code: np.ndarray, frame: Frame, initial_pose: gtsam.Pose3) -> TrackingResult:
        """Align ``frame`` (at the keyframe's level-0 resolution) to the keyframe."""
        cfg = self.config
        levels = max(cfg.levels) + 1
        grey = image_pyramid(frame.gray, levels)
        pose = initial_pose
        total_it = 0
        stats = None
        for lv in cfg.levels:
            kf = keyframe[lv]
            view = ImageView(kf.camera, grey[lv])
            residual = TrackingResidual(kf, view, keyframe_pose, depth_code, config=cfg.photometric)
            if cfg.keep_better_start and stats is not None and self._lower_common_cost(
                    residual, pose, initial_pose):
                pose = initial_pose
            pose, it, stats = self._align(residual, pose)
            total_it += it
        valid_fraction = stats.num_valid / max(stats.num_points, 1)
        reason, zncc = "", float("nan")
        if valid_fraction < cfg.min_valid_fraction:
            reason = f"only {100 * valid_fraction:.0f}% of the keyframe lands in the frame"
        elif stats.inlier_ratio < cfg.min_inlier_ratio:
            reason = f"only {100 * stats.inlier_ratio:.0f}% photometric inliers"
        elif not np.all(np.isfinite(pose.matrix())):
            reason = "pose is not finite"
        else:
            zncc = residual.zncc(pose)  # the last level's residual (level 0 by default)
            if np.isnan(zncc):
                reason = "no contrast to correlate the frame with the keyframe (ZNCC undefined)"
            elif zncc < cfg.min_zncc:
                reason = (f"the frame warped to the keyframe correlates {zncc:.2f} with it "
                          f"(ZNCC; at least {cfg.min_zncc} needed)")
        # the cost LM compared (out_of_view_cost included): SemanticSlam compares a retry's
        # with the first try's by it
        return TrackingResult(pose, not reason, valid_fraction, stats.inlier_ratio,
                              stats.cost + self._charge(stats), total_it, reason, zncc)

    def _evaluate(self, residual, pose):
        """(H, g, cost) at ``pose``: the photometric normal equations, and the cost LM
        compares, with ``out_of_view_cost`` for each point that does not take part (those
        invalid at every pose, e.g. holes in the depth, add the same at every pose)."""
        H, g, cost = residual.normal_equations(pose)
        if self.config.out_of_view_cost:  # the same evaluation's counts (the residual caches it)
            cost += self._charge(residual.linearization(residual.check_variables([pose]),
                                                        False).stats)
        return H, g, cost

    def _charge(self, stats) -> float:
        """``out_of_view_cost`` per point that does not take part."""
        return self.config.out_of_view_cost * (stats.num_points - stats.num_valid)

    @staticmethod
    def _lower_common_cost(residual, pose, candidate) -> bool:
        """Whether ``candidate`` costs less than ``pose`` over the points valid at both."""
        c0, v0 = residual.point_costs([pose])
        c1, v1 = residual.point_costs([candidate])
        both = v0 & v1
        return bool(both.any()) and float(c1[both].sum()) < float(c0[both].sum())

    def _align(self, residual, pose):
        lam = 1e-4
        H, g, cost = self._evaluate(residual, pose)
        it = 0
        for it in range(1, self.config.iterations + 1):
            Hb, gb = H, g
            if not np.any(Hb):
                break
            step = np.linalg.solve(Hb + lam * (np.diag(np.diag(Hb)) + 1e-9 * np.eye(6)), -gb)
            # A near-singular system (few valid points, a textureless wall) can ask for a huge or
            # non-finite step, and the cost test alone does not refuse it (points pushed out of
            # view cost nothing unless out_of_view_cost charges them). Such a step is damped
            # instead of taken.
            sane = bool(np.all(np.isfinite(step))) and np.linalg.norm(step) <= self.config.max_step
            if sane:
                candidate = pose.retract(step)
                H2, g2, cost2 = self._evaluate(residual, candidate)
            if sane and cost2 < cost:
                pose, H, g, cost = candidate, H2, g2, cost2
                lam = max(lam / 10, 1e-7)
                if np.linalg.norm(step) < self.config.step_tolerance:
                    break
            else:
                lam *= 10
                if lam > 1e4:
                    break
        stats = residual.linearization(residual.check_variables([pose]), jacobians=False).stats
        return pose, it, stats
