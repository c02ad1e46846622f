"""Tracking on known truth: a keyframe with oracle decoders (true depth at its true code)."""
import gtsam
import numpy as np
import pytest

from factors import ImageView, PhotometricFactor, TrackingResidual
from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.geometry import image_pyramid, rotation_angle_deg
from scenecode_graph.keys import D, X
from scenecode_graph.oracle import oracle_decoding
from scenecode_graph.errors import ConfigError
from scenecode_graph.tracking import Tracker, TrackingConfig


@pytest.fixture(scope="module")
def scene():
    frames = list(SyntheticSequence(seed=11, num_frames=4, width=128, height=96, baseline="small"))
    rng = np.random.default_rng(0)
    code = 0.5 * rng.normal(size=8)
    return frames, oracle_decoding(frames[0], rng, code, levels=4), code


def test_tracking_residual_equals_the_photometric_factors_pose_block(scene):
    frames, levels, code = scene
    kf = levels[1]
    view = ImageView(kf.camera, image_pyramid(frames[1].gray, 2)[1])
    T_a = frames[0].pose
    T_b = frames[1].pose.retract(np.r_[0.01, 0.0, -0.01, 0.01, 0.02, 0.0])
    full = PhotometricFactor(kf, view, X(0), X(1), D(0)).residual
    H, g, E = full.normal_equations(T_a, T_b, code)
    track = TrackingResidual(kf, view, T_a, code)
    Ht, gt, Et = track.normal_equations(T_b)
    np.testing.assert_allclose(Ht, H[6:12, 6:12], rtol=1e-10, atol=1e-8)
    np.testing.assert_allclose(gt, g[6:12], rtol=1e-10, atol=1e-8)
    assert Et == pytest.approx(E, rel=1e-12)


def test_tracking_recovers_true_pose(scene):
    frames, levels, code = scene
    tracker = Tracker()
    for k in (1, 2, 3):
        start = frames[k - 1].pose  # the previous frame's pose, as SLAM's motion model gives
        result = tracker.track(levels, frames[0].pose, code, frames[k], start)
        assert result.ok, result.reason
        # the photometric optimum itself sits a few mm to ~1.5 cm from the rendered truth at
        # 128x96 (disocclusions pull on it; E(truth) > E(estimate) was checked by hand)
        err = result.pose.between(frames[k].pose)
        assert np.linalg.norm(err.translation()) < 0.02, k
        assert np.rad2deg(np.linalg.norm(gtsam.Rot3.Logmap(err.rotation()))) < 0.5, k
        assert result.inlier_ratio > 0.9


def _level0_residual(levels, frame, keyframe_pose, code, intensity=None):
    kf = levels[0]
    grey = frame.gray if intensity is None else intensity
    return TrackingResidual(kf, ImageView(kf.camera, grey), keyframe_pose, code)


def test_zncc_ignores_gain_and_offset_and_finds_no_relation_to_noise(scene):
    frames, levels, code = scene
    true = frames[1].pose
    plain = _level0_residual(levels, frames[1], frames[0].pose, code)
    zncc = plain.zncc(true)
    assert 0.9 < zncc <= 1.0  # exact depth at the true pose: nearly a perfect fit
    dimmer = _level0_residual(levels, frames[1], frames[0].pose, code,
                              0.5 * frames[1].gray + 0.2)
    assert dimmer.zncc(true) == pytest.approx(zncc, abs=1e-9)
    noise = np.random.default_rng(1).uniform(size=frames[1].gray.shape)
    unrelated = _level0_residual(levels, frames[1], frames[0].pose, code, noise)
    assert abs(unrelated.zncc(true)) < 0.1
    for grey in (0.5, 0.3, 0.123456789):  # no contrast: nothing to correlate, whatever grey
        flat = _level0_residual(levels, frames[1], frames[0].pose, code,
                                np.full(frames[1].gray.shape, grey))
        assert np.isnan(flat.zncc(true)), grey


def test_a_frame_without_contrast_is_refused_for_it(scene):
    frames, levels, code = scene
    grey = frames[1]
    flat = type(grey)(np.full_like(grey.rgb, 0.3), grey.camera, source="flat frame")
    tracker = Tracker(TrackingConfig(min_inlier_ratio=0.0))  # past the inlier test, to ZNCC
    result = tracker.track(levels, frames[0].pose, code, flat, frames[1].pose)
    assert not result.ok and np.isnan(result.zncc)
    assert "no contrast" in result.reason


def test_an_accepted_result_carries_its_zncc(scene):
    frames, levels, code = scene
    result = Tracker().track(levels, frames[0].pose, code, frames[1], frames[0].pose)
    assert result.ok, result.reason
    expected = _level0_residual(levels, frames[1], frames[0].pose, code).zncc(result.pose)
    assert result.zncc == pytest.approx(expected, abs=1e-12)
    assert result.zncc >= Tracker().config.min_zncc


def test_a_wrong_pose_that_passes_the_inlier_test_is_rejected_by_zncc():
    """A low-contrast room (grey std 0.06, below the Huber threshold of 0.1: nearly every
    residual is an inlier at any pose), large baseline. Started at the true pose, tracking
    slides 14 deg / 0.36 m away, pushing most of the keyframe out of view: the landing and
    inlier tests pass it (100 % inliers), the correlation of what is left (0.47) does not.
    (num_frames=4: a sequence's path depends on its length.)"""
    frames = list(SyntheticSequence(seed=0, num_frames=4, width=128, height=96,
                                    baseline="large"))
    rng = np.random.default_rng([0, 2])
    code = 0.5 * rng.normal(size=8)
    levels = oracle_decoding(frames[0], rng, code, levels=4)
    true = frames[1].pose
    lenient = Tracker(TrackingConfig(min_zncc=-1.0)).track(levels, frames[0].pose, code,
                                                           frames[1], true)
    err = lenient.pose.between(true)
    assert lenient.ok  # the landing and inlier tests alone accept it ...
    assert 13 < rotation_angle_deg(err.rotation()) < 16  # ... wrongly
    assert 0.3 < np.linalg.norm(err.translation()) < 0.4
    assert lenient.inlier_ratio > 0.995 and 0.4 < lenient.zncc < 0.55
    result = Tracker().track(levels, frames[0].pose, code, frames[1], true)
    assert not result.ok
    assert "ZNCC" in result.reason and result.zncc < TrackingConfig().min_zncc
    assert result.pose.equals(lenient.pose, 1e-12)  # the same optimisation, only refused


@pytest.mark.parametrize("value", [1.5, -2.0, float("nan"), "0.6", None])
def test_min_zncc_outside_the_correlation_range_is_refused(value):
    with pytest.raises(ConfigError,
                       match="TrackingConfig: min_zncc must be a number between -1 and 1"):
        TrackingConfig(min_zncc=value)


def test_black_frame_is_rejected_not_tracked(scene):
    frames, levels, code = scene
    black = frames[1]
    black = type(black)(np.zeros_like(black.rgb), black.camera, source="black frame")
    result = Tracker().track(levels, frames[0].pose, code, black, frames[0].pose)
    assert not result.ok
    assert "inliers" in result.reason or "lands" in result.reason


class _NearSingularResidual:
    """A stand-in residual of a near-singular system (e.g. a handful of valid points on a
    textureless wall) whose normal equations ask for a step of about ``size`` (inf: overflow);
    any other pose would lower its cost."""

    def __init__(self, size):
        self.size, self.start = size, None

    def normal_equations(self, pose):
        self.check_variables([pose])  # as the real residual: a non-finite pose raises
        if self.start is None:
            self.start = pose
        g = np.full(6, -1e300 if np.isinf(self.size) else -self.size / np.sqrt(6))
        H = np.full((6, 6), 1e-300) if np.isinf(self.size) else np.eye(6)
        return H, g, 1.0 if pose.equals(self.start, 1e-12) else 0.0

    def check_variables(self, variables):
        for v in variables:
            assert np.all(np.isfinite(v.matrix())), "a non-finite pose reached the residual"
        return variables

    def linearization(self, variables, jacobians):  # every point in view at every pose
        from factors.base import FactorStats
        return type("Lin", (), {"stats": FactorStats("stand-in", 0.0, 1, 1, 1.0)})()


@pytest.mark.parametrize("size", [np.inf, 1e100, 10.0])
def test_a_huge_or_non_finite_step_is_damped_not_taken(size):
    start = gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([0.1, 0.2, 0.3]))
    pose, _, _ = Tracker()._align(_NearSingularResidual(size), start)
    R = pose.rotation().matrix()
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)  # still a rotation
    # damped until the step is small enough, or given up: never a jump of `size`
    assert np.linalg.norm(gtsam.Pose3.Logmap(start.between(pose))) <= Tracker().config.max_step


def test_a_sane_step_is_still_taken():
    start = gtsam.Pose3(gtsam.Rot3.Rz(0.1), np.array([0.1, 0.2, 0.3]))
    pose, _, _ = Tracker()._align(_NearSingularResidual(0.1), start)
    assert not pose.equals(start, 1e-6)


@pytest.mark.parametrize("value", [-1.0, float("inf"), float("nan"), "2", None])
def test_out_of_view_cost_must_be_finite_and_not_negative(value):
    with pytest.raises(ConfigError,
                       match="TrackingConfig: out_of_view_cost must be finite and >= 0"):
        TrackingConfig(out_of_view_cost=value)


def test_keep_better_start_must_be_a_bool():
    with pytest.raises(ConfigError, match="keep_better_start must be True or False"):
        TrackingConfig(keep_better_start="no")


def test_points_pushed_out_of_view_are_not_free():
    """A turn at a plain wall and floor (room 500114, frames 73 -> 74, true depth), started at
    the true pose: when a point that leaves the frame costs nothing, LM walks away from the
    truth, pushing the few textured points out of view; charged as a residual at the Huber
    threshold, it stays."""
    from scenecode_graph.oracle import OracleDecoder
    seq = SyntheticSequence(seed=500114, num_frames=100, width=128, height=96, baseline="small")
    frames = [seq[73], seq[74]]  # (the trajectory depends on the sequence's length)
    levels = OracleDecoder(levels=4, code_std=0.0)(frames[0])  # true codes 0: true depth
    code = np.zeros(levels[0].depth_code_size)
    truth = frames[1].pose

    def error_deg(cost):
        tracker = Tracker(TrackingConfig(out_of_view_cost=cost))
        result = tracker.track(levels, frames[0].pose, code, frames[1], truth)
        assert result.ok  # accepted either way: the ZNCC test cannot tell (0.99)
        return rotation_angle_deg(truth.between(result.pose).rotation()), result
    free, _ = error_deg(0.0)
    charged, result = error_deg(2.0)
    assert free > 3.0 and charged < 1.0
    # the result's cost is what LM compared: the robust cost plus the charge per lost point
    residual = TrackingResidual(levels[0], ImageView(levels[0].camera, frames[1].gray),
                                frames[0].pose, code)
    stats = residual.linearization(residual.check_variables([result.pose]), False).stats
    assert result.cost == pytest.approx(stats.cost + 2.0 * (stats.num_points - stats.num_valid))
    assert stats.num_valid < stats.num_points  # some points do leave the frame


def test_the_charge_biases_the_optimum_against_motion_that_leaves_the_view():
    """Why out_of_view_cost is off by default: at the true pose of a pan, points really leave
    the view, so charging them pulls the optimum short. A 15 degree pan (held-out room 1, true
    depth) tracked from the 12 degree pose: free, within 0.5 degrees; charged 2.0, over 2 short."""
    from scenecode_graph.data.synthetic import held_out_seed
    from scenecode_graph.oracle import OracleDecoder
    seq = SyntheticSequence(seed=held_out_seed(1), num_frames=6, width=128, height=96,
                            baseline="small")
    p0 = seq.poses[0]
    seq.poses = [p0.compose(gtsam.Pose3(gtsam.Rot3.Pitch(np.deg2rad(3.0 * i)), np.zeros(3)))
                 for i in range(6)]
    frames = [seq[0], seq[5]]
    levels = OracleDecoder(levels=4, code_std=0.0)(frames[0])
    code = np.zeros(levels[0].depth_code_size)
    start = p0.compose(gtsam.Pose3(gtsam.Rot3.Pitch(np.deg2rad(12.0)), np.zeros(3)))

    def error_deg(cost, keep=False):
        result = Tracker(TrackingConfig(out_of_view_cost=cost, keep_better_start=keep)).track(
            levels, frames[0].pose, code, frames[1], start)
        return rotation_angle_deg(frames[1].pose.between(result.pose).rotation())
    assert error_deg(0.0) < 0.5 and error_deg(2.0) > 2.0
    assert error_deg(0.0, keep=True) < 0.5  # choosing each level's start leaves it in place


def test_point_costs_sum_to_the_cost_and_mark_the_points_that_take_part(scene):
    frames, levels, code = scene
    residual = _level0_residual(levels, frames[2], frames[0].pose, code)
    pose = frames[2].pose.retract(np.r_[0.0, 0.05, 0.0, 0.03, 0.0, 0.0])
    costs, valid = residual.point_costs([pose])
    stats = residual.linearization(residual.check_variables([pose]), False).stats
    assert costs.sum() == pytest.approx(stats.cost, rel=1e-12)
    assert valid.sum() == stats.num_valid < stats.num_points  # some leave at this pose
    assert np.all(costs[~valid] == 0) and np.all(costs >= 0)
    # a factor that gives Rows (not filled Jacobians), in small chunks: the same sums
    from factors import CodePriorFactor, ResidualConfig
    prior = CodePriorFactor(X(0), 5, 0.3).residual
    prior.config = ResidualConfig(sigma=1.0, huber=1.0, chunk_rows=2)
    code = np.array([0.1, -2.0, 0.4, 1.5, 0.0])
    costs, valid = prior.point_costs([code])
    stats = prior.linearization(prior.check_variables([code]), False).stats
    assert not prior.fills and costs.sum() == pytest.approx(stats.cost, rel=1e-12)
    assert valid.sum() == stats.num_valid


def _plain_wall_pair(k):
    """Room 500114's frames k -> k + 1 (a turn at a plain wall and floor for k in 69..77),
    with the keyframe's true depth (oracle codes 0)."""
    from scenecode_graph.oracle import OracleDecoder
    seq = SyntheticSequence(seed=500114, num_frames=100, width=128, height=96, baseline="small")
    frames = [seq[k], seq[k + 1]]  # (the trajectory depends on the sequence's length)
    levels = OracleDecoder(levels=4, code_std=0.0)(frames[0])
    return frames, levels, np.zeros(levels[0].depth_code_size)


@pytest.mark.parametrize("k", [72, 75])
def test_a_coarse_level_that_walks_off_a_plain_wall_is_not_followed(k, monkeypatch):
    """Started at the true pose, the coarse levels (16x12, 32x24) see a few textured points
    and walk off (7.6 and 27 degrees at these pairs), and the finer levels stay in the wrong
    basin; with keep_better_start each finer level starts where it costs less, and the
    track stays at the truth (levels 1 and 0 alone do too)."""
    frames, levels, code = _plain_wall_pair(k)
    truth = frames[1].pose

    def error_deg(**options):
        result = Tracker(TrackingConfig(**options)).track(levels, frames[0].pose, code,
                                                          frames[1], truth)
        assert result.ok  # accepted either way: the tests cannot tell
        return rotation_angle_deg(truth.between(result.pose).rotation())
    assert error_deg() > 5.0
    choices = []
    real = Tracker._lower_common_cost
    monkeypatch.setattr(Tracker, "_lower_common_cost", staticmethod(
        lambda *args: choices.append(real(*args)) or choices[-1]))
    assert error_deg(keep_better_start=True) < 1.0
    assert len(choices) == 3 and any(choices)  # a finer level started from the truth
    assert error_deg(levels=(1, 0)) < 2.0


def test_keep_better_start_still_follows_a_coarse_level_that_finds_the_basin(scene,
                                                                            monkeypatch):
    """From starts that need the coarse levels (a textured room, 6-8 degrees and 5-8 cm
    off), the coarser result costs less at the finer levels, so it is kept (the start is
    never chosen): the track reaches the truth as without the option."""
    frames, levels, code = scene
    choices = []
    real = Tracker._lower_common_cost

    def recorded(residual, pose, candidate):
        choices.append(real(residual, pose, candidate))
        return choices[-1]
    monkeypatch.setattr(Tracker, "_lower_common_cost", staticmethod(recorded))
    rng = np.random.default_rng(3)
    for k in (1, 3):
        true = frames[k].pose
        for deg, m in ((6.0, 0.05), (8.0, 0.08)):
            axis, direction = rng.normal(size=3), rng.normal(size=3)
            start = true.compose(gtsam.Pose3(
                gtsam.Rot3.Expmap(np.deg2rad(deg) * axis / np.linalg.norm(axis)),
                m * direction / np.linalg.norm(direction)))
            for keep in (False, True):
                result = Tracker(TrackingConfig(keep_better_start=keep)).track(
                    levels, frames[0].pose, code, frames[k], start)
                err = result.pose.between(true)
                assert result.ok, (k, deg, keep, result.reason)
                assert rotation_angle_deg(err.rotation()) < 0.5, (k, deg, keep)
                assert np.linalg.norm(err.translation()) < 0.02, (k, deg, keep)
    assert len(choices) == 4 * 3 and not any(choices)  # 3 finer levels for each of 4 tracks
