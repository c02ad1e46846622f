"""Monocular dense semantic SLAM (paper section 5): tracking and mapping, alternating.

The map is a collection of keyframes, each with a pose and two codes. For every frame:

1. **Tracking** aligns the frame to the last keyframe photometrically (``tracking.Tracker``).
   A failed frame is skipped with a warning and the next one is tracked against the keyframe
   again, from the constant-velocity guess carried over the skipped frames (and, if that fails,
   from the last good pose, unless that is where the first try started); nothing of a failed
   frame enters the map.
2. **Keyframing**: a frame becomes a keyframe when its motion from the last keyframe passes a
   translation (relative to the keyframe's median depth) or rotation threshold, when its
   overlap with the keyframe drops below a threshold, or when its photometric inlier ratio
   falls below a fraction of that of the first frame tracked against the keyframe (tracking is
   getting weak: a new keyframe before it is lost; relative, so that noisy real images with
   lower ratios throughout do not make every frame a keyframe), or when its ZNCC with the
   keyframe falls below ``keyframe_min_zncc`` (before tracking's own ZNCC test refuses the
   frames after it).
   Its codes start at zero.
3. **Mapping** links every keyframe of the sliding window (the last ``window`` keyframes) to
   its ``link_neighbours`` predecessors where they overlap, in both directions, and optimises
   the window with the staged schedule (``mapping.optimise_map``); predecessors outside the
   window are held fixed, so the cost of an update stays bounded as the map grows. With
   ``backend="isam2"`` one iSAM2 holds the whole map instead (``incremental.IncrementalMap``):
   each keyframe adds its links to its ``link_neighbours`` predecessors, nothing is held, and
   iSAM2 relinearises only what moves.

At the end of a sequence ``refine`` can optimise all keyframes together, once (offline: its cost
grows with the map; ``process`` never does it, ``run_sequence`` does it after the last frame by
default, see benchmarks/README.md). The motion model then starts from the refined map.

Monocular initialisation needs no special case: the first keyframe's zero-code depth is a
metric depth prior, so the second frame is tracked against it like any other, pure rotation
included. In RGB-D mode a DepthMeasurementFactor ties each keyframe's code to its measured depth.
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, replace
from numbers import Real
from typing import Callable, Dict, List, Optional

import gtsam
import numpy as np

from factors import ResidualConfig

from .data.frame import Frame
from .errors import check_config
from .geometry import correspondences, relative_pose, rotation_angle_deg
from .graph_builder import GraphConfig, linked_groups, overlapping_pairs
from .keyframes import Keyframe, KeyframeMap
from .mapping import MappingConfig, StageReport, optimise_map
from .solver import SolverConfig
from .tracking import Tracker, TrackingConfig, TrackingResult


def _default_mapping() -> MappingConfig:
    # the full semantic factor has 13 rows per pixel: every 2nd pixel keeps mapping affordable
    semantic = ResidualConfig.default("semantic").with_(stride=2)
    # no determinacy check after each LM solve (one more linearisation: ~15 % of a window
    # update): every code has its prior, and a keyframe that overlaps no other is not linked
    return MappingConfig(graph=GraphConfig(level=1, semantic=semantic),
                         solver=SolverConfig(max_iterations=5, relative_tolerance=1e-3,
                                             check_determinacy=False))


@dataclass
class SlamConfig:
    pyramid_levels: int = 4
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    mapping: MappingConfig = field(default_factory=_default_mapping)
    window: int = 4  # keyframes optimised together
    link_neighbours: int = 2  # each keyframe is linked to up to this many previous keyframes
    keyframe_translation: float = 0.12  # x the keyframe's median depth
    keyframe_rotation_deg: float = 12.0
    keyframe_min_overlap: float = 0.6
    # a keyframe when the inlier ratio falls below this fraction of the ratio of the first frame
    # tracked against the current keyframe
    keyframe_inlier_drop: float = 0.8
    # a keyframe when the frame's accepted ZNCC (TrackingResult.zncc) falls below this, before
    # the tracker's own test (TrackingConfig.min_zncc, 0.6) refuses the frames after it; 0:
    # off. 0.7 (min_zncc + 0.1, not tuned) by a rule on 30 training-room runs (session 23,
    # benchmarks/README.md): it fired in one, RGB-D room 500112, which tracked 58 frames of 100
    # without it (lost twice right after accepting frames at ZNCC 0.63-0.64) and 100 with it
    # (SE3 ATE 1.56 -> 1.26 %); the other 29 runs were unchanged to the last digit
    keyframe_min_zncc: float = 0.7
    rgbd: bool = False
    # "window": the sliding window, solved afresh per keyframe (mapping.solver); "isam2": one
    # incremental iSAM2 over the whole map (incremental.IncrementalMap), relinearising a
    # variable when its step exceeds isam2_relinearize_threshold (rad, m or code units), and
    # only in the last isam2_relinearize_window keyframes if that is set (None: in all; the
    # cost of an update then grows with the map, see benchmarks/README.md)
    backend: str = "window"
    isam2_relinearize_threshold: float = 1e-3
    isam2_relinearize_window: Optional[int] = None

    def __post_init__(self):
        # the keyframe rule and the pairs' overlap test work at pyramid level 2
        for name, least in (("pyramid_levels", 3), ("window", 1), ("link_neighbours", 1)):
            value = getattr(self, name)
            check_config("SlamConfig", name, value,
                         isinstance(value, (int, np.integer)) and value >= least,
                         f"an integer >= {least}")
        for name in ("keyframe_translation", "keyframe_rotation_deg"):  # inf: rule off
            value = getattr(self, name)
            check_config("SlamConfig", name, value, bool(value > 0), "positive")
        # 0 turns either keyframe rule off; an inlier drop above 1 makes every frame a keyframe
        check_config("SlamConfig", "keyframe_min_overlap", self.keyframe_min_overlap,
                     bool(0 <= self.keyframe_min_overlap <= 1), "in [0, 1]")
        check_config("SlamConfig", "keyframe_min_zncc", self.keyframe_min_zncc,
                     isinstance(self.keyframe_min_zncc, Real)
                     and not isinstance(self.keyframe_min_zncc, bool)
                     and bool(0 <= self.keyframe_min_zncc <= 1), "a number in [0, 1]")
        check_config("SlamConfig", "keyframe_inlier_drop", self.keyframe_inlier_drop,
                     bool(np.isfinite(self.keyframe_inlier_drop)
                          and self.keyframe_inlier_drop >= 0), "finite and >= 0")
        check_config("SlamConfig", "backend", self.backend,
                     self.backend in ("window", "isam2"), "'window' or 'isam2'")
        from .incremental import check_relinearization
        check_relinearization("SlamConfig", "isam2_relinearize_threshold",
                              self.isam2_relinearize_threshold, "isam2_relinearize_window",
                              self.isam2_relinearize_window)
        levels = range(self.pyramid_levels)
        check_config("SlamConfig", "mapping.graph.level", self.mapping.graph.level,
                     self.mapping.graph.level in levels,
                     f"one of the pyramid levels 0..{self.pyramid_levels - 1}")
        check_config("SlamConfig", "tracking.levels", self.tracking.levels,
                     len(self.tracking.levels) > 0
                     and all(level in levels for level in self.tracking.levels),
                     f"pyramid levels in 0..{self.pyramid_levels - 1}")


# the keyframe rules, in the order SemanticSlam checks them (FrameReport.keyframe_reason)
KEYFRAME_REASONS = ("inlier_drop", "zncc", "translation", "rotation", "overlap")


@dataclass
class FrameReport:
    index: int
    pose: Optional[gtsam.Pose3]
    is_keyframe: bool
    tracking: Optional[TrackingResult]
    seconds: float
    mapping: List[StageReport] = field(default_factory=list)
    mapping_seconds: float = 0.0
    window_size: int = 0
    # why the frame became a keyframe (None: it did not): "first", or the rule that made it,
    # one of KEYFRAME_REASONS, checked in that order
    keyframe_reason: Optional[str] = None


MapCallback = Callable[["SemanticSlam", FrameReport], None]


class NetworkDecoder:
    """Keyframe outputs from the CVAE: ``decoder(frame) -> [LinearDecoding per pyramid level]``."""

    def __init__(self, model, levels: int):
        self.model, self.levels = model, levels

    def __call__(self, frame: Frame):
        from networks import precompute
        return precompute(self.model, [frame], levels=self.levels)[0]


class SemanticSlam:
    """Feed frames (at the model's resolution) to ``process``; read ``kmap`` and ``trajectory``.

    ``model`` is the CVAE, or any callable frame -> [LinearDecoding per level] (a "decoder",
    e.g. ``oracle.OracleDecoder`` for tests on known truth).
    """

    def __init__(self, model, config: SlamConfig = SlamConfig(),
                 on_frame: Optional[MapCallback] = None, stage_callback=None):
        import torch
        self.decoder = (NetworkDecoder(model, config.pyramid_levels)
                        if isinstance(model, torch.nn.Module) else model)
        self.config = config
        self.tracker = Tracker(config.tracking)
        self.kmap = KeyframeMap()
        # per tracked frame: (frame index, timestamp, pose as tracking gave it, keyframe it was
        # tracked against or became, its pose relative to that keyframe); see ``trajectory``
        self._frames: List[tuple] = []
        self.keyframe_frames: dict = {}  # keyframe index -> frame index
        # keyframe index -> the rule that made it ("first", or one of KEYFRAME_REASONS)
        self.keyframe_reasons: Dict[int, str] = {}
        self.on_frame = on_frame
        self.stage_callback = stage_callback
        self._last_pose: Optional[gtsam.Pose3] = None
        self._velocity = gtsam.Pose3()
        self._velocity_span = 1  # frames the velocity was measured over (1 + skipped ones)
        self._skipped = 0  # frames skipped since the last tracked one
        self._reference_inliers = None  # inlier ratio of the first frame tracked to the keyframe
        if config.rgbd and config.mapping.graph.depth_measurement is None:
            # a copy: the caller's config is not changed
            graph = replace(config.mapping.graph, depth_measurement=ResidualConfig.default("depth"))
            self.config = replace(config, mapping=replace(config.mapping, graph=graph))
        self.incremental = None
        if self.config.backend == "isam2":
            from .incremental import IncrementalMap
            self.incremental = IncrementalMap(self.kmap, self.config.mapping,
                                              self.config.isam2_relinearize_threshold,
                                              self.config.isam2_relinearize_window)

    @property
    def trajectory(self) -> List[tuple]:
        """(frame index, timestamp, pose) of every tracked frame, with the map's current
        estimate: each frame keeps its pose relative to the keyframe it was tracked against (or
        that it became), and follows that keyframe when mapping moves it, as keyframe systems
        (DSO, ORB-SLAM) report trajectories. ``tracked_trajectory`` has the poses as tracked.
        (Computed afresh from two rotations on each call, never fed back: no rounding growth.)"""
        return [(i, t, self.kmap.pose(k).compose(rel)) for i, t, _, k, rel in self._frames]

    @property
    def tracked_trajectory(self) -> List[tuple]:
        """(frame index, timestamp, pose) as tracking estimated it, when the frame came in (for
        a new keyframe: before its first mapping update)."""
        return [(i, t, pose) for i, t, pose, _, _ in self._frames]

    # -- the loop ------------------------------------------------------------------------
    def skip_frame(self) -> None:
        """A frame that never reaches ``process`` (e.g. unreadable): the motion model carries
        its guess over it, as over a frame that tracking lost, so that the next frame's guess
        and the velocity measured there are per frame."""
        if len(self.kmap):
            self._skipped += 1

    def process(self, frame: Frame) -> FrameReport:
        t0 = time.perf_counter()
        if len(self.kmap) == 0:
            self._add_keyframe(frame, gtsam.Pose3(), "first")
            report = FrameReport(frame.index, gtsam.Pose3(), True, None, 0.0,
                                 keyframe_reason="first")
            tracked = report.pose
        else:
            kf = self._last_keyframe()
            result = self._track(kf, frame)
            if not result.ok:
                self._skipped += 1
                warnings.warn(f"tracking failed at frame {frame.index} ({frame.source}): "
                              f"{result.reason}; frame skipped")
                report = FrameReport(frame.index, None, False, result, 0.0)
                report.seconds = time.perf_counter() - t0
                self._notify(report)
                return report
            pose = tracked = _orthonormal(result.pose)
            # per frame, also when frames were skipped since the last tracked one
            span = 1 + self._skipped
            velocity = _orthonormal(_power(self._last_pose.between(pose), 1.0 / span))
            report = FrameReport(frame.index, pose, False, result, 0.0)
            # the keyframe rule may take this frame's inlier ratio as its reference: undone too
            reference = self._reference_inliers
            try:
                reason = self._keyframe_reason(kf, pose, result)
                if reason is not None:
                    report.is_keyframe, report.keyframe_reason = True, reason
                    tm = time.perf_counter()
                    report.mapping, report.window_size = self._add_keyframe(frame, pose,
                                                                            reason)
                    report.mapping_seconds = time.perf_counter() - tm
                    report.pose = self.kmap.pose(self._last_keyframe().index)
            except BaseException:
                self._reference_inliers = reference
                raise
            # the motion model moves on only now: a keyframe step that raised left it as it was
            self._velocity_span, self._velocity, self._skipped = span, velocity, 0
        self._last_pose = report.pose
        anchor = self._last_keyframe().index
        self._frames.append((frame.index, frame.timestamp, tracked, anchor,
                             self.kmap.pose(anchor).between(report.pose)))
        report.seconds = time.perf_counter() - t0
        self._notify(report)
        return report

    def _track(self, kf: Keyframe, frame: Frame) -> TrackingResult:
        """Track against ``kf`` from the constant-velocity guess (over any skipped frames);
        if that fails, again from the last good pose (a stop or a reversal), unless the guess
        was that pose (no motion yet): the same start would only repeat the same result."""
        args = (kf.levels, self.kmap.pose(kf.index), self.kmap.depth_code(kf.index), frame)
        guess = self._last_pose.compose(_power(self._velocity, 1 + self._skipped))
        result = self.tracker.track(*args, guess)
        if not result.ok and not guess.equals(self._last_pose, 1e-12):
            retry = self.tracker.track(*args, self._last_pose)
            if retry.ok or retry.cost < result.cost:
                result = retry
            result = replace(result, attempts=2)
        return result

    def _notify(self, report):
        if self.on_frame is not None:
            self.on_frame(self, report)

    def _last_keyframe(self) -> Keyframe:
        return self.kmap[self.kmap.indices[-1]]

    def _keyframe_reason(self, kf: Keyframe, pose: gtsam.Pose3,
                         tracking: TrackingResult) -> Optional[str]:
        """The first keyframe rule (KEYFRAME_REASONS, in order) that the tracked frame meets,
        or None: it stays a frame."""
        cfg = self.config
        if self._reference_inliers is None:  # the first frame tracked against this keyframe
            self._reference_inliers = tracking.inlier_ratio
        if tracking.inlier_ratio < cfg.keyframe_inlier_drop * self._reference_inliers:
            return "inlier_drop"
        # 0 is off even where tracking accepts a negative ZNCC (TrackingConfig.min_zncc < 0);
        # NaN (not computed) never triggers it
        if cfg.keyframe_min_zncc > 0 and tracking.zncc < cfg.keyframe_min_zncc:
            return "zncc"
        rel = relative_pose(pose, self.kmap.pose(kf.index))  # frame -> keyframe
        depth = self.kmap.depth(kf.index, level=2)
        median = float(np.median(depth[depth > 0])) if np.any(depth > 0) else 1.0
        if np.linalg.norm(rel.translation()) > cfg.keyframe_translation * median:
            return "translation"
        angle = rotation_angle_deg(rel.rotation())
        if angle > cfg.keyframe_rotation_deg:
            return "rotation"
        cam = kf.level(2).camera
        _, _, valid = correspondences(cam, depth, relative_pose(self.kmap.pose(kf.index), pose),
                                      cam)
        return "overlap" if float(valid.mean()) < cfg.keyframe_min_overlap else None

    def _add_keyframe(self, frame: Frame, pose: gtsam.Pose3, reason: str):
        """Add ``frame`` as a keyframe at ``pose`` (made by the keyframe rule ``reason``) and
        map it. If decoding or mapping raises
        (a frame the decoder refuses, a raising stage callback, Ctrl-C), the map is put back
        as it was: the keyframe is removed and every estimate restored, and ``process`` leaves
        the motion model and the keyframe rule as they were, so that the caller may go on
        with the next frame (``skip_frame`` for this one). With the window backend that is
        exactly the run in which the frame never came; the incremental one rebuilds its iSAM2
        at the restored map (and keeps a switch to dogleg made by the failed step), so it
        differs by that relinearisation. (``on_frame`` runs after the frame is processed.)"""
        before = gtsam.Values(self.kmap.values)
        self._reference_inliers = None
        kf = None
        try:
            kf = self.kmap.add(frame, self.decoder(frame), pose)
            self.keyframe_frames[kf.index] = frame.index
            self.keyframe_reasons[kf.index] = reason
            return self._map(kf.index)
        except BaseException:
            if kf is not None:
                self.kmap.remove(kf.index)
                self.kmap.update(before)
                self.keyframe_frames.pop(kf.index, None)
                self.keyframe_reasons.pop(kf.index, None)
                if self.incremental is not None:
                    # it forgets a keyframe whose add() raised; rebuilt at the restored map
                    self.incremental.stale = True
            raise

    def refine(self) -> List[List[StageReport]]:
        """Optimise all keyframes together, once, with the mapping schedule: a global
        refinement for offline use, e.g. at the end of a sequence (``run_sequence`` does it
        after the last frame unless ``--no-final-refinement``). Each keyframe is linked as in
        mapping (to its ``link_neighbours`` predecessors where they overlap) and the first
        keyframe's pose is the gauge. Unlike a window update its cost grows with the map.
        It is a batch solve with either backend. The incremental one is rebuilt at its result
        before the next keyframe, but keeps its own factors (each keyframe's links as they were
        chosen when it was added, no semantics-only stage), so later updates pull the map back
        towards that graph's optimum.
        Frames follow their keyframes (``trajectory``). A map whose links fall apart into
        groups (no link crosses from one to the other) is refined group by group, each with its
        own gauge. Returns one list of stage reports per group, oldest group first ([] with no
        links). The motion model follows the map: a frame processed after it is tracked from
        the last frame's refined pose, and the velocity is that of the refined trajectory."""
        pairs = self._pairs(range(len(self.kmap)))
        if self.incremental is not None:
            self.incremental.stale = True
        reports = [optimise_map(self.kmap, group, self.config.mapping, fixed=[],
                                gauge=min(k for p in group for k in p),
                                callback=self.stage_callback)
                   for group in linked_groups(pairs)]
        self._follow_map()
        return reports

    def _follow_map(self):
        """Restart the motion model from the map's current estimate (after ``refine`` moved the
        keyframes): the last pose is the last tracked frame's keyframe composed with its pose
        relative to it, and the velocity is measured, over the same frames as when it was
        tracked, between the last two tracked frames as the map now places them; the
        keyframe rule's inlier reference is measured again."""
        # the inlier rule's reference was measured against the keyframe's code before it
        # moved: the next frame tracked measures it again
        self._reference_inliers = None
        trajectory = self.trajectory
        if not trajectory:
            return
        self._last_pose = _orthonormal(trajectory[-1][2])
        if len(trajectory) >= 2:
            self._velocity = _orthonormal(_power(trajectory[-2][2].between(trajectory[-1][2]),
                                                 1.0 / self._velocity_span))

    def _pairs(self, positions) -> list:
        """Overlapping (predecessor, keyframe) links, both directions, of the keyframes at
        ``positions`` in the map, each to its ``link_neighbours`` predecessors."""
        cfg = self.config
        indices = self.kmap.indices
        pairs = []
        for pos in positions:
            k = indices[pos]
            for j in indices[max(0, pos - cfg.link_neighbours):pos]:
                pairs += overlapping_pairs(self.kmap, [j, k], cfg.mapping.graph.min_overlap)
        return pairs

    def _map(self, new: int):
        """Optimise the sliding window around the new keyframe (with the incremental backend:
        add the keyframe and its links to the map's iSAM2)."""
        cfg = self.config
        indices = self.kmap.indices
        if self.incremental is not None:
            pairs = self._pairs([len(indices) - 1])
            if not pairs and len(indices) > 1:
                warnings.warn(f"keyframe {new} overlaps none of its {cfg.link_neighbours} "
                              f"predecessors; not linked (a weak prior holds its pose)")
            reports = self.incremental.add(new, pairs, callback=self.stage_callback)
            touched = {gtsam.Symbol(k).index() for r in reports for k in r.graph.keyVector()}
            return reports, len(touched)
        window = indices[-cfg.window:]
        pairs = self._pairs(range(max(0, len(indices) - cfg.window), len(indices)))
        if not pairs:
            if len(indices) > 1:
                warnings.warn(f"keyframe {new}: no keyframe of the window overlaps any of its "
                              f"{cfg.link_neighbours} predecessors; nothing linked or "
                              f"optimised")
            return [], len(window)
        if len(indices) > 1 and not any(new in p for p in pairs):
            warnings.warn(f"keyframe {new} overlaps none of the predecessors it is linked to "
                          f"(up to {cfg.link_neighbours}); not linked (the rest of the window is "
                          f"optimised)")
        linked = {k for p in pairs for k in p}
        fixed = sorted(linked - set(window))
        gauge = None if fixed else min(linked)
        reports = optimise_map(self.kmap, pairs, cfg.mapping, fixed=fixed, gauge=gauge,
                               callback=self.stage_callback)
        return reports, len(window)


def _orthonormal(T: gtsam.Pose3) -> gtsam.Pose3:
    """T with its rotation replaced by the closest rotation matrix. The motion model feeds each
    tracked pose back through ``between`` (a transpose taken as the inverse) and ``compose``,
    which multiplies the rounding error of the rotation by about 2.4 per frame: unchecked, 1e-16
    grew to 0.1 within 40 frames and the poses stopped being rotations."""
    return gtsam.Pose3(gtsam.Rot3.ClosestTo(T.rotation().matrix()), T.translation())


def _power(T: gtsam.Pose3, k: float) -> gtsam.Pose3:
    """T^k on SE(3) (k may be fractional): Expmap(k Logmap(T)); T itself, exactly, for k = 1."""
    return T if k == 1 else gtsam.Pose3.Expmap(k * gtsam.Pose3.Logmap(T))
