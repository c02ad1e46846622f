"""The SLAM front end's motion model and keyframe rules, one at a time, and what evaluation and
the benchmark report where a metric is undefined: oracle decoders on short synthetic sequences
whose motion the tests choose."""
import warnings
from dataclasses import replace
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

from scenecode_graph.data.synthetic import SyntheticSequence, held_out_seed
from scenecode_graph.evaluation import evaluate_run, evaluate_run_explained
from scenecode_graph.geometry import correspondences, relative_pose
from scenecode_graph.keyframes import KeyframeMap
from scenecode_graph.metrics import trajectory_length
from scenecode_graph.oracle import OracleDecoder
from scenecode_graph.slam import SemanticSlam, SlamConfig

# every keyframe rule off; a test turns one back on
NO_RULE = dict(keyframe_translation=1e9, keyframe_rotation_deg=1e9, keyframe_min_overlap=0.0,
               keyframe_inlier_drop=0.0, keyframe_min_zncc=0.0)


def sequence(seed, motions):
    """Frames of held-out room ``seed`` whose camera moves by ``motions`` (Pose3 relative to
    the room's first pose, one per frame)."""
    seq = SyntheticSequence(seed=held_out_seed(seed), num_frames=len(motions), width=128,
                            height=96, baseline="small")
    p0 = seq.poses[0]
    seq.poses = [p0.compose(m) for m in motions]
    return list(seq)


def roll(deg):
    """A turn about the optical axis (camera z)."""
    return gtsam.Pose3(gtsam.Rot3.Yaw(np.deg2rad(deg)), np.zeros(3))


def pan(deg):
    """A turn about the camera's vertical axis (camera y)."""
    return gtsam.Pose3(gtsam.Rot3.Pitch(np.deg2rad(deg)), np.zeros(3))


def black(frame):
    return replace(frame, rgb=np.zeros_like(frame.rgb), source="black")


def spy_on_tracker(slam):
    """Record (frame index, initial pose, result) of every tracker call."""
    calls = []
    track = slam.tracker.track

    def spy(keyframe, keyframe_pose, depth_code, frame, initial_pose):
        result = track(keyframe, keyframe_pose, depth_code, frame, initial_pose)
        calls.append((frame.index, initial_pose, result))
        return result
    slam.tracker.track = spy
    return calls


def run(slam, frames):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [slam.process(f) for f in frames]


def rotation_error_deg(pose, truth):
    return np.rad2deg(np.linalg.norm(gtsam.Rot3.Logmap(pose.between(truth).rotation())))


def oracle_depth(frame, level=2):
    """The zero-code depth that SLAM's keyframe rules see for a new keyframe of ``frame`` (its
    codes start at zero), and the camera of that level."""
    decoding = OracleDecoder()(frame)[level]
    return decoding.depth(np.zeros(decoding.depth_code_size)), decoding.camera


# -- the motion model ----------------------------------------------------------------------
def test_a_failed_first_try_is_not_repeated_from_the_same_start():
    """Before the camera has moved the constant-velocity guess is the last pose: a frame lost
    there (a black frame just after the first keyframe) is tracked once, not twice from one
    start; once there is a velocity, a lost frame still gets its retry from the last pose."""
    frames = sequence(1, [roll(2 * i) for i in range(5)])
    frames[1], frames[4] = black(frames[1]), black(frames[4])
    slam = SemanticSlam(OracleDecoder(), SlamConfig())
    calls = spy_on_tracker(slam)
    reports = run(slam, frames)
    per_frame = [sum(i == k for i, _, _ in calls) for k in range(5)]
    assert per_frame == [0, 1, 1, 1, 2]
    assert reports[1].pose is None and reports[4].pose is None
    assert all(reports[k].tracking.ok for k in (2, 3))
    # the reports say how many starts each frame took: frame 4's retry is counted
    assert [r.tracking.attempts for r in reports[1:]] == [1, 1, 1, 2]


def test_the_retry_from_the_last_good_pose_recovers_a_camera_that_stopped():
    """The camera rolls 8 degrees a frame, then stops while eight frames are lost: the
    constant-velocity guess carried over them is 72 degrees off and fails; the retry from the
    last good pose tracks the frame, at its true pose."""
    frames = sequence(1, [roll(a) for a in (0, 8, 16)] + [roll(16)] * 9)
    for k in range(3, 11):
        frames[k] = black(frames[k])
    slam = SemanticSlam(OracleDecoder(), SlamConfig())
    calls = spy_on_tracker(slam)
    reports = run(slam, frames)
    last = [(start, result) for i, start, result in calls if i == 11]
    assert len(last) == 2
    (guess, first), (start, retry) = last
    assert not first.ok and retry.ok and reports[11].tracking.ok
    assert reports[11].tracking.attempts == 2 and reports[2].tracking.attempts == 1
    assert rotation_error_deg(guess, start) > 60  # the guess ran on over the lost frames
    true = frames[0].pose.between(frames[11].pose)
    assert rotation_error_deg(dict((i, p) for i, _, p in slam.trajectory)[11], true) < 0.5


def test_the_motion_model_counts_frames_that_never_reached_it():
    """The camera rolls 3 degrees a frame and frame 6 cannot be read (``skip_frame``): frame
    7's guess runs on over two frames, and the velocity measured at 7 is per frame, so frame
    8's guess is right too. (Counting only the frames processed put both 3 degrees off.)"""
    frames = sequence(1, [roll(3 * i) for i in range(9)])
    slam = SemanticSlam(OracleDecoder(), SlamConfig())
    calls = spy_on_tracker(slam)
    run(slam, frames[:6])
    slam.skip_frame()
    run(slam, frames[7:])
    guesses = {i: start for i, start, _ in calls}
    for k in (7, 8):
        true = frames[0].pose.between(frames[k].pose)
        assert rotation_error_deg(guesses[k], true) < 1.0, k  # tracking noise: ~0.5 deg


def test_refine_restarts_the_motion_model_from_the_refined_map():
    """After ``refine`` moved the keyframes, the next frame is tracked from the last frame's
    refined pose and the velocity of the refined trajectory, not from the stale online one."""
    frames = list(SyntheticSequence(seed=held_out_seed(1), num_frames=14, width=128,
                                    height=96, baseline="small"))
    slam = SemanticSlam(OracleDecoder(), SlamConfig(window=2))
    run(slam, frames[:13])
    assert len(slam.kmap) > slam.config.window  # the refinement reaches beyond the window
    online = slam.trajectory[-1][2]
    slam.refine()
    (_, _, before), (_, _, last) = slam.trajectory[-2:]
    assert not last.equals(online, 1e-4), "the refinement moved the last frame"
    calls = spy_on_tracker(slam)
    run(slam, frames[13:])
    velocity = before.between(last)
    assert calls[0][1].equals(last.compose(velocity), 1e-9)


def test_refine_makes_the_next_frame_the_inlier_rules_reference():
    """The inlier rule compares each frame with the first frame tracked against the keyframe;
    ``refine`` moves the keyframe's code, so the next frame tracked becomes the reference."""
    frames = list(SyntheticSequence(seed=held_out_seed(1), num_frames=14, width=128,
                                    height=96, baseline="small"))
    slam = SemanticSlam(OracleDecoder(), SlamConfig(window=2))
    run(slam, frames[:10])
    assert slam._reference_inliers is not None
    slam.refine()
    [report] = run(slam, frames[10:11])
    assert not report.is_keyframe  # (frame 10 of this room is tracked, not a keyframe)
    assert slam._reference_inliers == report.tracking.inlier_ratio


class _Refused(Exception):
    pass


def _failing_slam(where, bad, backend, **config):
    """SLAM whose keyframe step at frame ``bad`` raises ``_Refused`` in the decoder or in
    mapping (a stage callback, at the joint stage). Returns it and the function that feeds it
    one frame, going on with ``skip_frame`` after the failure, as run_sequence does for an
    unreadable frame."""
    decoder, current = OracleDecoder(), [None]

    def decode(frame):
        if where == "decoder" and frame.index == bad:
            raise _Refused
        return decoder(frame)

    def stage_callback(stage, iteration, values, error, graph):
        # at the last stage: the earlier stages have already moved the map's estimates
        if where == "mapping" and current[0] == bad and stage == "joint":
            raise _Refused

    slam = SemanticSlam(decode, SlamConfig(backend=backend, **config),
                        stage_callback=stage_callback)

    def feed(frame):
        current[0] = frame.index
        try:
            run(slam, [frame])
        except _Refused:
            assert frame.index == bad
            slam.skip_frame()
    return slam, feed


def _motion_model(slam):
    return (slam._last_pose, slam._velocity, slam._velocity_span, slam._skipped,
            slam._reference_inliers)


@pytest.mark.parametrize("where", ["decoder", "mapping"])
def test_a_keyframe_step_that_raises_leaves_the_slam_state_as_it_was(where):
    """A keyframe whose decoding or mapping raises is undone whole: the map, the motion model
    and the keyframe rule are as before the frame came, so going on with ``skip_frame`` gives
    exactly the run in which the frame never reached ``process``, frame by frame. (The motion
    model used to move on before mapping, and the keyframe stayed in the map, unmapped.)"""
    frames = list(SyntheticSequence(seed=held_out_seed(2), num_frames=12, width=128, height=96,
                                    baseline="small"))
    plain = SemanticSlam(OracleDecoder(), SlamConfig())
    run(plain, frames)
    bad = sorted(plain.keyframe_frames.values())[2]  # the third keyframe
    failed, feed = _failing_slam(where, bad, "window")
    skipped = SemanticSlam(OracleDecoder(), SlamConfig())
    for frame in frames:
        feed(frame)
        if frame.index == bad:
            skipped.skip_frame()
        else:
            run(skipped, [frame])
        a, b = _motion_model(failed), _motion_model(skipped)
        assert a[0].equals(b[0], 1e-12) and a[1].equals(b[1], 1e-12), frame.index
        assert a[2:] == b[2:], frame.index
        assert failed.keyframe_frames == skipped.keyframe_frames, frame.index
        assert failed.keyframe_reasons == skipped.keyframe_reasons, frame.index
        assert failed.kmap.values.equals(skipped.kmap.values, 1e-12), frame.index
    assert bad not in failed.keyframe_frames.values()
    assert len(failed.kmap) >= 3
    assert [i for i, _, _ in failed.trajectory] == [i for i, _, _ in skipped.trajectory]
    for (_, _, a), (_, _, b) in zip(failed.trajectory, skipped.trajectory):
        assert a.equals(b, 1e-12)


def test_a_failed_keyframe_that_was_its_keyframes_first_frame_is_not_the_rules_reference():
    """Every frame a keyframe (a 2 degree roll per frame, the rotation rule at 1): the frame
    whose keyframe step raised was the first tracked against its keyframe, and the inlier
    rule's reference it had set goes with it."""
    frames = sequence(1, [roll(2 * i) for i in range(6)])
    rules = dict(NO_RULE, keyframe_rotation_deg=1.0)
    failed, feed = _failing_slam("decoder", 3, "window", **rules)
    skipped = SemanticSlam(OracleDecoder(), SlamConfig(**rules))
    for frame in frames:
        feed(frame)
        if frame.index == 3:
            skipped.skip_frame()
        else:
            run(skipped, [frame])
        assert failed._reference_inliers == skipped._reference_inliers, frame.index
    assert failed.keyframe_frames == skipped.keyframe_frames
    assert 3 not in failed.keyframe_frames.values() and len(failed.kmap) == 5


def test_a_keyframe_whose_incremental_mapping_raises_leaves_no_trace():
    """The incremental backend: the failed keyframe is forgotten by the map and by iSAM2,
    which is rebuilt at the restored estimate, and the run goes on linking the next keyframes
    to the ones before it."""
    frames = list(SyntheticSequence(seed=held_out_seed(2), num_frames=12, width=128, height=96,
                                    baseline="small"))
    plain = SemanticSlam(OracleDecoder(), SlamConfig(backend="isam2"))
    run(plain, frames)
    bad = sorted(plain.keyframe_frames.values())[1]  # the second keyframe
    failed, feed = _failing_slam("mapping", bad, "isam2")
    for frame in frames:
        feed(frame)
    assert bad not in failed.keyframe_frames.values()
    assert sorted(failed.keyframe_frames) == failed.kmap.indices
    assert set(failed.incremental.keyframes) == set(failed.kmap.indices)
    assert max(failed.keyframe_frames.values()) > bad  # later keyframes were added ...
    held = {gtsam.Symbol(k).index() for i in range(failed.incremental.factors.size())
            for k in failed.incremental.factors.at(i).keys()}
    assert held == set(failed.kmap.indices)  # ... and linked


# -- the keyframe rules, one at a time -----------------------------------------------------
def test_the_translation_rule_alone_makes_a_keyframe_where_the_motion_passes_it():
    """The camera slides sideways 4 cm a frame; the threshold is 2.5 steps of the first
    keyframe's median depth: the first new keyframe is the first frame more than 2.5 steps
    (10 cm) from it, frame 3."""
    step = 0.04
    frames = sequence(1, [gtsam.Pose3(gtsam.Rot3(), np.array([step * i, 0, 0]))
                          for i in range(5)])
    depth, _ = oracle_depth(frames[0])
    median = float(np.median(depth[depth > 0]))
    threshold = 2.5 * step
    slam = SemanticSlam(OracleDecoder(), SlamConfig(**{**NO_RULE,
                                                       "keyframe_translation": threshold / median}))
    reports = run(slam, frames)
    moved = [np.linalg.norm(frames[0].pose.between(f.pose).translation()) for f in frames]
    expected = next(i for i, d in enumerate(moved) if d > threshold)
    assert expected == 3
    assert [i for i, r in enumerate(reports) if r.is_keyframe] == [0, expected]
    assert all(r.tracking.ok for r in reports[1:])


def test_the_overlap_rule_alone_makes_a_keyframe_where_the_overlap_drops_below_it():
    """The camera pans 3 degrees a frame; the overlap of the first keyframe with each frame
    (the share of its pixels that land in the frame, from its depth and the true motion) falls
    by some 6 % a frame, and the threshold lies between frame 2's and frame 3's: the new
    keyframe is frame 3, and the later frames overlap it by more than the threshold."""
    frames = sequence(1, [pan(3 * i) for i in range(6)])
    depth, cam = oracle_depth(frames[0])
    overlap = [float(correspondences(cam, depth, relative_pose(frames[0].pose, f.pose),
                                     cam)[2].mean()) for f in frames]
    assert all(a > b + 0.04 for a, b in zip(overlap[:4], overlap[1:4]))  # clear steps
    threshold = (overlap[2] + overlap[3]) / 2
    slam = SemanticSlam(OracleDecoder(), SlamConfig(**{**NO_RULE,
                                                       "keyframe_min_overlap": threshold}))
    reports = run(slam, frames)
    assert [i for i, r in enumerate(reports) if r.is_keyframe] == [0, 3]
    assert all(r.tracking.ok for r in reports[1:])


# -- metrics that are undefined on a run ---------------------------------------------------
def test_a_camera_that_never_moved_has_no_sim3_ate_and_says_why():
    pose = gtsam.Pose3(gtsam.Rot3.Yaw(0.3), np.array([1.0, 2.0, 0.5]))
    frames = {i: SimpleNamespace(pose=pose) for i in range(4)}
    trajectory = [(i, 0.0, gtsam.Pose3()) for i in range(4)]
    metrics, reasons = evaluate_run_explained(KeyframeMap(), trajectory, frames, 2.0, 4)
    assert metrics["ate_rmse_m"] == pytest.approx(0.0, abs=1e-12)
    assert metrics["ate_rmse_sim3_m"] is None
    assert "two distinct estimated positions" in reasons["ate_rmse_sim3_m"]
    assert metrics["depth_abs_rel_optimised"] is None  # no keyframe at all here
    assert reasons["depth_abs_rel_optimised"] == "no keyframe has ground-truth depth"
    assert metrics["frames_per_second"] == 2.0 and "frames_per_second" not in reasons
    assert evaluate_run(KeyframeMap(), trajectory, frames, 2.0, 4) == metrics


def test_the_benchmark_gives_no_percentage_of_a_path_without_length():
    from benchmarks import slam as bench
    m = {"ate_rmse_m": 0.0, "ate_rmse_sim3_m": None, "trajectory_length_m": 0.0}
    bench.add_percentages(m)  # was a ZeroDivisionError
    assert m["ate_percent_of_length"] is None and m["ate_sim3_percent_of_length"] is None
    m = {"ate_rmse_m": 0.1, "ate_rmse_sim3_m": 0.05, "trajectory_length_m": 2.0}
    bench.add_percentages(m)
    assert (m["ate_percent_of_length"], m["ate_sim3_percent_of_length"]) == (5.0, 2.5)


class _OracleModel(OracleDecoder):
    """The oracle with the model's input size, as the benchmark's loop reads it."""
    config = SimpleNamespace(width=128, height=96)


def test_the_benchmark_measures_the_path_over_the_frames_its_ate_covers(monkeypatch):
    """A lost frame is in neither the ATE nor the path length the percentage divides by."""
    from benchmarks import slam as bench

    class LastFrameBlack(SyntheticSequence):
        def _load(self, i):
            frame = super()._load(i)
            return black(frame) if i == len(self) - 1 else frame
    monkeypatch.setattr(bench, "SyntheticSequence", LastFrameBlack)
    seed = held_out_seed(bench.SCENE_OFFSET)
    m = bench.run_sequence(_OracleModel(), seed, 6, "small", rgbd=False)
    poses = [f.pose for f in SyntheticSequence(seed=seed, num_frames=6, width=128, height=96,
                                               baseline="small")]
    assert m["tracked_frames"] == 5
    assert m["trajectory_length_m"] == pytest.approx(trajectory_length(poses[:5]))
    assert m["trajectory_length_m"] < trajectory_length(poses) - 1e-3
    assert m["ate_percent_of_length"] == pytest.approx(
        100 * m["ate_rmse_m"] / m["trajectory_length_m"])

