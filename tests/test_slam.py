"""SLAM end to end on known truth: oracle decoders (true depth and labels at known codes)."""
import warnings

import numpy as np
import pytest

from scenecode_graph.data.frame import Frame
from scenecode_graph.data.synthetic import SyntheticSequence, held_out_seed
from scenecode_graph.evaluation import evaluate_run
from scenecode_graph.metrics import trajectory_length
from scenecode_graph.oracle import OracleDecoder
from scenecode_graph.slam import KEYFRAME_REASONS, SemanticSlam, SlamConfig


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticSequence(seed=held_out_seed(1), num_frames=16, width=128, height=96,
                                  baseline="small"))


@pytest.mark.parametrize("method, backend", [("lm", "window"), ("isam2", "window"),
                                             ("lm", "isam2")])
def test_slam_tracks_maps_and_fuses(frames, method, backend):
    from dataclasses import replace
    config = SlamConfig(backend=backend)
    config = replace(config, mapping=replace(
        config.mapping, solver=replace(config.mapping.solver, method=method)))
    slam = SemanticSlam(OracleDecoder(), config)
    reports = [slam.process(f) for f in frames]
    assert sum(r.is_keyframe for r in reports) >= 3
    assert all(r.tracking.ok for r in reports[1:])
    m = evaluate_run(slam.kmap, slam.trajectory, {f.index: f for f in frames}, 1.0, len(frames))
    length = trajectory_length([f.pose for f in frames])
    assert m["ate_rmse_m"] < 0.05 * length  # the target: ATE under 5% of the length
    assert m["depth_abs_rel_optimised"] < 0.5 * m["depth_abs_rel_zero_code"]
    assert m["miou_fused"] > m["miou_zero_code"] + 0.1
    for r in reports:
        for stage in r.mapping:
            assert stage.errors[-1] <= stage.errors[0]
    # every pose stays a rotation to rounding (the motion model once amplified rounding 2.4x
    # per frame, and these 16 frames ended near 1e-10)
    poses = ([p for _, _, p in slam.tracked_trajectory]
             + [slam.kmap.pose(i) for i in slam.kmap.indices])
    for p in poses:
        R = p.rotation().matrix()
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-13


def test_trajectory_follows_the_keyframes_that_mapping_moves(frames):
    import gtsam
    from scenecode_graph.keys import X
    slam = SemanticSlam(OracleDecoder(), SlamConfig())
    for f in frames[:8]:
        slam.process(f)
    kf_frames = {slam.keyframe_frames[k]: k for k in slam.kmap.indices}
    assert len(kf_frames) >= 2
    before = {i: p for i, _, p in slam.trajectory}
    tracked_before = {i: p for i, _, p in slam.tracked_trajectory}
    # move the second keyframe as a later mapping update would
    k = slam.kmap.indices[1]
    shift = gtsam.Pose3(gtsam.Rot3.Yaw(0.05), np.array([0.1, 0.0, -0.05]))
    moved = slam.kmap.pose(k).compose(shift)
    values = gtsam.Values()
    values.insert(X(k), moved)
    slam.kmap.update(values)
    after = {i: p for i, _, p in slam.trajectory}
    tracked = {i: p for i, _, p in slam.tracked_trajectory}
    first_of_k = slam.keyframe_frames[k]
    next_kf = min([f for f in kf_frames if f > first_of_k], default=len(frames))
    for i in after:
        assert tracked[i].equals(tracked_before[i], 1e-12)  # the poses as tracked are kept
        if first_of_k <= i < next_kf:  # tracked against (or became) keyframe k: moves with it
            rel = before[slam.keyframe_frames[k]].between(before[i])
            assert after[i].equals(moved.compose(rel), 1e-9)
        else:
            assert after[i].equals(before[i], 1e-9)


def test_refine_optimises_every_keyframe_together(frames):
    """A global refinement reaches the same optimum from perturbed keyframes as from SLAM's
    own (so it reaches beyond the window); run to convergence with the oracle's weights it ends
    closer to the truth than SLAM's window updates got; the first keyframe holds the gauge
    and frames follow their keyframes. Oracle decoder (true depth and labels at known codes)
    with the weights that are right for it (as in test_backend: weak code priors, the 0.05 m
    geometric sigma of depths that agree exactly) and LM run to convergence."""
    import gtsam
    from dataclasses import replace
    from factors import ResidualConfig
    from scenecode_graph.graph_builder import GraphConfig
    from scenecode_graph.keys import X
    from scenecode_graph.mapping import MappingConfig
    from scenecode_graph.solver import SolverConfig
    oracle_mapping = MappingConfig(
        graph=GraphConfig(level=1, depth_prior_sigma=10.0, semantic_prior_sigma=10.0,
                          geometric=ResidualConfig.default("geometric").with_(sigma=0.05)),
        solver=SolverConfig(max_iterations=20))
    by_index = {f.index: f for f in frames}

    def run(shift_std):
        slam = SemanticSlam(OracleDecoder(), SlamConfig(window=2))
        for f in frames:
            slam.process(f)
        indices = slam.kmap.indices

        def error(k):  # SLAM starts at the identity: against the true motion since frame 0
            truth = frames[0].pose.between(by_index[slam.keyframe_frames[k]].pose)
            return np.linalg.norm(slam.kmap.pose(k).between(truth).translation())

        slam_errors = [error(k) for k in indices[1:]]
        rng = np.random.default_rng(3)
        values = gtsam.Values()
        for k in indices[1:]:
            xi = np.r_[rng.normal(0, shift_std / 3, 3), rng.normal(0, shift_std, 3)]
            values.insert(X(k), slam.kmap.pose(k).compose(gtsam.Pose3.Expmap(xi)))
        slam.kmap.update(values)
        first = slam.kmap.pose(indices[0])
        frames_before = {i: p for i, _, p in slam.trajectory}
        slam.config = replace(slam.config, mapping=oracle_mapping)
        groups = slam.refine()
        assert len(groups) == 1  # every keyframe overlaps its predecessor
        reports = groups[0]
        assert {r.stage for r in reports} == {"geometry", "semantics", "joint"}
        assert all(r.errors[-1] <= r.errors[0] for r in reports)
        assert slam.kmap.pose(indices[0]).equals(first, 1e-5)  # the gauge
        # the last frame was tracked against the last keyframe: it follows it
        last, i = indices[-1], max(frames_before)
        rel = values.atPose3(X(last)).between(frames_before[i])
        assert dict((j, p) for j, _, p in slam.trajectory)[i].equals(
            slam.kmap.pose(last).compose(rel), 1e-9)
        return slam, slam_errors, [error(k) for k in indices[1:]]

    slam, slam_errors, own = run(0.0)
    assert len(slam.kmap) > slam.config.window  # more keyframes than a window update reaches
    assert np.mean(own) < 0.8 * np.mean(slam_errors), (slam_errors, own)
    _, _, perturbed = run(0.03)  # 3 cm and ~0.6 deg per axis
    np.testing.assert_allclose(perturbed, own, atol=0.005)


def test_linked_groups_split_links_that_fall_apart():
    from scenecode_graph.graph_builder import linked_groups
    pairs = [(3, 4), (4, 3), (0, 1), (1, 0), (1, 2), (2, 1)]
    assert linked_groups(pairs) == [[(0, 1), (1, 0), (1, 2), (2, 1)], [(3, 4), (4, 3)]]
    assert linked_groups([]) == []
    # two groups of two, then a link that joins them
    assert linked_groups([(0, 1), (2, 3), (1, 2)]) == [[(0, 1), (2, 3), (1, 2)]]


def test_refine_with_a_single_keyframe_does_nothing(frames):
    slam = SemanticSlam(OracleDecoder(), SlamConfig())
    slam.process(frames[0])
    pose = slam.kmap.pose(slam.kmap.indices[0])
    assert slam.refine() == []
    assert slam.kmap.pose(slam.kmap.indices[0]).equals(pose, 0.0)


def run_with_black_frames(frames, black, n):
    """SLAM on the first ``n`` frames with ``black`` ones blacked out: (reports, warnings,
    {frame index: pose})."""
    seq = list(frames[:n])
    for i in black:
        seq[i] = Frame(np.zeros_like(seq[i].rgb), seq[i].camera, index=seq[i].index,
                       source="black")
    slam = SemanticSlam(OracleDecoder(), SlamConfig())
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reports = [slam.process(f) for f in seq]
    return reports, [str(w.message) for w in caught], {i: p for i, _, p in slam.trajectory}


def error_since_start(frames, poses, i):
    """Translation error of frame i's pose (SLAM starts at the identity: compared with the
    true motion since frame 0)."""
    true_motion = frames[0].pose.between(frames[i].pose)
    return np.linalg.norm(poses[i].between(true_motion).translation())


def test_black_frame_mid_sequence_is_skipped(frames):
    reports, messages, poses = run_with_black_frames(frames, (4,), 8)
    assert reports[4].pose is None and not reports[4].tracking.ok
    assert any("tracking failed at frame 4" in m for m in messages)
    assert all(r.tracking.ok for r in reports[5:])  # re-tracked against the keyframe
    assert 4 not in poses
    # the skipped frame leaves no mark: the error is that of an unbroken run
    _, _, clean = run_with_black_frames(frames, (), 8)
    assert error_since_start(frames, poses, 7) < error_since_start(frames, clean, 7) + 0.01
    assert error_since_start(frames, poses, 7) < 0.08


def test_motion_is_extrapolated_over_skipped_frames():
    from scenecode_graph.slam import _power
    import gtsam
    T = gtsam.Pose3(gtsam.Rot3.Rodrigues(0.02, -0.05, 0.1), np.array([0.1, -0.02, 0.05]))
    assert _power(T, 2).equals(T.compose(T), 1e-9)
    assert _power(T.compose(T).compose(T), 1 / 3).equals(T, 1e-9)
    assert _power(T, 0).equals(gtsam.Pose3(), 1e-12)


def test_weak_tracking_makes_a_keyframe(frames):
    # motion and overlap thresholds out of reach: only the inlier-ratio rule can add keyframes
    never = dict(keyframe_translation=1e9, keyframe_rotation_deg=1e9, keyframe_min_overlap=0.0,
                 keyframe_min_zncc=0.0)
    counts = {}
    for ratio in (0.0, 1.01):
        slam = SemanticSlam(OracleDecoder(), SlamConfig(keyframe_inlier_drop=ratio, **never))
        reports = [slam.process(f) for f in frames[:4]]
        counts[ratio] = sum(r.is_keyframe for r in reports)
        assert all(r.is_keyframe == (r.keyframe_reason is not None) for r in reports)
    assert counts == {0.0: 1, 1.01: 4}
    assert [r.keyframe_reason for r in reports] == ["first"] + ["inlier_drop"] * 3


def test_a_frame_whose_correlation_falls_below_keyframe_min_zncc_becomes_a_keyframe(frames):
    # only the ZNCC rule can add keyframes: with it off, frames 1-3 are all tracked against
    # the first keyframe, correlating less as the camera moves away
    never = dict(keyframe_translation=1e9, keyframe_rotation_deg=1e9, keyframe_min_overlap=0.0,
                 keyframe_inlier_drop=0.0)
    off = SemanticSlam(OracleDecoder(), SlamConfig(keyframe_min_zncc=0.0, **never))
    reports = [off.process(f) for f in frames[:5]]
    assert [r.is_keyframe for r in reports] == [True] + [False] * 4
    z = [r.tracking.zncc for r in reports[1:]]  # frames 1-4
    threshold = (z[2] + z[3]) / 2
    assert min(z[:3]) > threshold > z[3] > 0.6
    # frames 1-3 stay frames, frame 4 (the first below the threshold) becomes a keyframe
    on = SemanticSlam(OracleDecoder(), SlamConfig(keyframe_min_zncc=threshold, **never))
    assert [on.process(f).keyframe_reason for f in frames[:5]] == ["first", None, None, None,
                                                                    "zncc"]
    assert on.kmap.indices == [0, 1] and on.keyframe_frames[1] == 4


# each keyframe rule alone, the others out of reach: (the setting that makes it fire at once)
RULE_ALONE = {"inlier_drop": ("keyframe_inlier_drop", 1.01), "zncc": ("keyframe_min_zncc", 1.0),
              "translation": ("keyframe_translation", 1e-9),
              "rotation": ("keyframe_rotation_deg", 1e-9),
              "overlap": ("keyframe_min_overlap", 1.0)}
UNREACHABLE = {"keyframe_inlier_drop": 0.0, "keyframe_min_zncc": 0.0, "keyframe_translation": 1e9,
               "keyframe_rotation_deg": 1e9, "keyframe_min_overlap": 0.0}


@pytest.mark.parametrize("reason", KEYFRAME_REASONS)
def test_each_keyframe_rule_alone_makes_a_keyframe_and_names_itself(frames, reason):
    # KEYFRAME_REASONS lists every rule SemanticSlam checks, by the name its reports give
    assert set(RULE_ALONE) == set(KEYFRAME_REASONS)
    name, value = RULE_ALONE[reason]
    slam = SemanticSlam(OracleDecoder(), SlamConfig(**{**UNREACHABLE, name: value}))
    assert [slam.process(f).keyframe_reason for f in frames[:3]] == ["first", reason, reason]
    assert slam.keyframe_reasons == {0: "first", 1: reason, 2: reason}  # kept, per keyframe
    off = SemanticSlam(OracleDecoder(), SlamConfig(**UNREACHABLE))
    assert [off.process(f).keyframe_reason for f in frames[:3]] == ["first", None, None]


def test_keyframe_min_zncc_0_is_off_even_for_an_accepted_negative_correlation(frames):
    # TrackingConfig.min_zncc may go down to -1, accepting frames that anticorrelate: 0 must
    # still mean off, and the rule must still fire when on (the default, documented, is 0.7)
    from dataclasses import replace
    assert SlamConfig().keyframe_min_zncc == 0.7
    never = dict(keyframe_translation=1e9, keyframe_rotation_deg=1e9, keyframe_min_overlap=0.0,
                 keyframe_inlier_drop=0.0)
    reasons = {}
    for threshold in (0.0, 0.5):
        slam = SemanticSlam(OracleDecoder(), SlamConfig(keyframe_min_zncc=threshold, **never))
        report = [slam.process(f) for f in frames[:2]][1]
        assert report.keyframe_reason is None and report.tracking.zncc > 0.5
        anticorrelated = replace(report.tracking, zncc=-0.3)
        reasons[threshold] = slam._keyframe_reason(slam._last_keyframe(), report.pose,
                                                   anticorrelated)
    assert reasons == {0.0: None, 0.5: "zncc"}


def test_uniformly_noisy_images_do_not_make_every_frame_a_keyframe(frames):
    # sensor noise lowers the inlier ratio of every frame (to ~0.6 here): the keyframe rule is
    # relative to the first frame tracked against the keyframe, so only a drop counts
    from dataclasses import replace
    rng = np.random.default_rng(0)
    noisy = [replace(f, rgb=np.clip(f.rgb + rng.normal(0, 0.15, f.rgb.shape), 0, 1
                                    ).astype(f.rgb.dtype)) for f in frames[:6]]
    never = {"keyframe_translation": 1e9, "keyframe_rotation_deg": 1e9,
             "keyframe_min_overlap": 0.0, "keyframe_min_zncc": 0.0}
    slam = SemanticSlam(OracleDecoder(), SlamConfig(**never))
    reports = [slam.process(f) for f in noisy]
    assert all(r.tracking.ok and r.tracking.inlier_ratio < 0.75 for r in reports[1:])
    assert sum(r.is_keyframe for r in reports) == 1


def test_two_black_frames_in_a_row_are_skipped_and_tracking_resumes(frames):
    reports, _, poses = run_with_black_frames(frames, (4, 5), 10)
    assert reports[4].pose is None and reports[5].pose is None
    assert all(r.tracking.ok for r in reports[6:])
    # the velocity carried over the gap: after it, the error stays that of an unbroken run
    _, _, clean = run_with_black_frames(frames, (), 10)
    for i in range(6, 10):
        assert error_since_start(frames, poses, i) < error_since_start(frames, clean, i) + 0.02
        assert error_since_start(frames, poses, i) < 0.08


@pytest.mark.parametrize("decoder", ["oracle", "shipped model"])
def test_monocular_initialisation_under_pure_rotation(decoder):
    # the paper's claim: the depth prior lets a monocular map start from the first two frames,
    # even when the camera only turns (no baseline to triangulate from)
    import gtsam
    from networks import load_model
    seq = SyntheticSequence(seed=held_out_seed(2), num_frames=8, width=128, height=96)
    p0 = seq.poses[0]
    seq.poses = [p0.compose(gtsam.Pose3(gtsam.Rot3.Yaw(np.deg2rad(2.0 * i)), np.zeros(3)))
                 for i in range(8)]
    slam = SemanticSlam(OracleDecoder() if decoder == "oracle" else load_model(), SlamConfig())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reports = [slam.process(f) for f in seq]
    assert all(r.tracking.ok for r in reports[1:])
    assert sum(r.is_keyframe for r in reports) >= 2  # 14 degrees of turn make a second keyframe
    for i, _, pose in slam.trajectory:
        true = p0.between(seq.poses[i])
        err = pose.between(true)
        assert np.rad2deg(np.linalg.norm(gtsam.Rot3.Logmap(err.rotation()))) < 1.0
        assert np.linalg.norm(pose.translation()) < 0.05


def test_a_window_update_holds_the_predecessors_outside_it_and_moves_the_window(frames,
                                                                                 monkeypatch):
    """window=2, link_neighbours=2: from the third keyframe on, a window update links the
    oldest window keyframe to a predecessor outside the window; that one is held (pose, depth
    code and semantic code exactly as they were) and is the gauge's stand-in, while the
    window's keyframes move."""
    import gtsam
    from scenecode_graph import slam as slam_module
    seen = []
    real = slam_module.optimise_map

    def spy(kmap, pairs, config, fixed=(), gauge=None, callback=None):
        before = gtsam.Values(kmap.values)
        reports = real(kmap, pairs, config, fixed=fixed, gauge=gauge, callback=callback)
        seen.append((list(fixed), gauge, {k for p in pairs for k in p}, before,
                     gtsam.Values(kmap.values)))
        return reports
    monkeypatch.setattr(slam_module, "optimise_map", spy)
    slam = SemanticSlam(OracleDecoder(), SlamConfig(window=2, link_neighbours=2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for f in frames:
            slam.process(f)
    held_updates = [s for s in seen if s[0]]
    assert held_updates, "no window update held a predecessor"
    for fixed, gauge, linked, before, after in held_updates:
        assert gauge is None  # the held keyframes anchor the window: no extra gauge
        window = linked - set(fixed)
        assert len(window) <= 2 and set(fixed) <= linked
        for k in fixed:
            kf = slam.kmap[k]
            assert after.atPose3(kf.pose_key).equals(before.atPose3(kf.pose_key), 1e-9)
            for key in (kf.depth_key, kf.semantic_key):
                np.testing.assert_allclose(after.atVector(key), before.atVector(key), atol=1e-9)
        moved = [k for k in window
                 if not after.atPose3(slam.kmap[k].pose_key).equals(
                     before.atPose3(slam.kmap[k].pose_key), 1e-9)]
        assert moved, f"no keyframe of the window {sorted(window)} moved"
