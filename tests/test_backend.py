"""Backend on known truth: oracle decoders reproduce the truth at known codes
(scenecode_graph.oracle)."""
import warnings
from dataclasses import replace

import gtsam
import numpy as np
import pytest

from factors import ResidualConfig
from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.graph_builder import (GraphConfig, build_graph, errors_by_kind,
                                          overlapping_pairs)
from scenecode_graph.keyframes import KeyframeMap
from scenecode_graph.keys import D, S, X
from scenecode_graph.label_fusion import FusionConfig, FusionView, fit_code, fuse_all
from scenecode_graph.linear_decoding import softmax
from scenecode_graph.mapping import MappingConfig, optimise_map
from scenecode_graph.metrics import SemanticAccumulator, depth_metrics
from scenecode_graph.oracle import oracle_decoding
from scenecode_graph.solver import SolverConfig, solve

W, H = 64, 48
# oracle depths agree exactly between views: the geometric residual gets a sensor-like sigma
# here (the default is loose because two network predictions share their errors)
ORACLE_GEOMETRIC = ResidualConfig.default("geometric").with_(sigma=0.05)


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticSequence(seed=5, num_frames=4, width=W, height=H, baseline="small"))


def two_view_map(frames, rng, cd=8, cs=4, true_scale=1.0, perturb=True):
    kmap = KeyframeMap()
    truths = []
    for i, f in enumerate(frames[:2]):
        c_d = true_scale * rng.normal(size=cd)
        c_s = true_scale * rng.normal(size=cs)
        kmap.add(f, oracle_decoding(f, rng, c_d, c_s), f.pose, index=i)
        truths.append((c_d, c_s))
    if perturb:  # start keyframe 1 away from the truth
        kmap.values.update(X(1),
                           frames[1].pose.retract(np.r_[0.01, -0.01, 0.01, 0.02, -0.02, 0.01]))
    return kmap, truths


def test_staged_schedule_lowers_each_stage_and_recovers_truth(frames):
    rng = np.random.default_rng(0)
    kmap, truths = two_view_map(frames, rng)
    f1 = frames[1]
    zero = depth_metrics(kmap.depth(1, zero_code=True), f1.depth)["abs_rel"]
    pairs = overlapping_pairs(kmap)
    assert set(pairs) == {(0, 1), (1, 0)}
    config = MappingConfig(graph=GraphConfig(level=1, depth_prior_sigma=10.0,
                                             semantic_prior_sigma=10.0, geometric=ORACLE_GEOMETRIC),
                           solver=SolverConfig(max_iterations=20))
    reports = optimise_map(kmap, pairs, config, gauge=0)
    assert [r.stage for r in reports] == ["geometry", "semantics", "joint"]
    for r in reports:
        assert r.errors[-1] < r.errors[0], r.stage
    # the start was 3 cm / 1 deg off; bilinear sampling of a 32x24 level across depth edges
    # keeps the optimum a few mm from the rendered truth
    err = kmap.pose(1).between(f1.pose)
    assert np.linalg.norm(err.translation()) < 0.015
    assert np.rad2deg(np.linalg.norm(gtsam.Rot3.Logmap(err.rotation()))) < 0.5
    assert list(reports[0].graph.kinds).count("photometric") == 2
    optimised = depth_metrics(kmap.depth(1), f1.depth)["abs_rel"]
    assert optimised < 0.5 * zero
    # the error by factor type sums to the graph's (what run_sequence logs per iteration)
    for r in reports:
        parts = errors_by_kind(r.graph, kmap.values)
        # every kind the stage built contributes (a kind left out would sum to less)
        assert set(parts) == set(r.graph.kinds) and all(e > 0 for e in parts.values())
        assert sum(parts.values()) == pytest.approx(r.graph.error(kmap.values), rel=1e-12)
    graph = reports[0].graph  # a factor pushed past KeyframeGraph.add still counts
    graph.push_back(gtsam.PriorFactorPose3(X(1), frames[1].pose,
                                           gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    parts = errors_by_kind(graph, kmap.values)
    assert parts["PriorFactorPose3"] > 0
    assert sum(parts.values()) == pytest.approx(graph.error(kmap.values), rel=1e-12)
    # ... and a factor added by add() after it keeps its own type, not the pushed one's
    n = graph.size()
    graph.add(gtsam.PriorFactorVector(D(1), np.zeros(8), gtsam.noiseModel.Isotropic.Sigma(8, 1)),
              "my_prior")
    assert (graph.kind(n - 1), graph.kind(n)) == ("PriorFactorPose3", "my_prior")
    after = errors_by_kind(graph, kmap.values)
    assert after["PriorFactorPose3"] == pytest.approx(parts["PriorFactorPose3"])
    assert after["my_prior"] == pytest.approx(graph.at(n).error(kmap.values))


def test_the_semantic_stage_moves_only_the_semantic_codes(frames):
    kmap, _ = two_view_map(frames, np.random.default_rng(3))
    before = gtsam.Values(kmap.values)
    config = MappingConfig(stages=("semantics",),
                           graph=GraphConfig(level=2, semantic_prior_sigma=10.0),
                           solver=SolverConfig(max_iterations=5))
    [report] = optimise_map(kmap, overlapping_pairs(kmap), config, gauge=0)
    assert report.final_error < report.errors[0]
    for i in (0, 1):  # the association is frozen at the current poses and depths
        assert kmap.pose(i).equals(before.atPose3(X(i)), 0)
        np.testing.assert_array_equal(kmap.depth_code(i), before.atVector(D(i)))
    assert any(not np.array_equal(kmap.values.atVector(S(i)), before.atVector(S(i)))
               for i in (0, 1))


def test_isam2_and_lm_reach_the_same_optimum(frames):
    rng = np.random.default_rng(1)
    kmap, _ = two_view_map(frames, rng)
    graph = build_graph(kmap, [(0, 1), (1, 0)], "geometry",
                        GraphConfig(level=2, depth_prior_sigma=10.0, geometric=ORACLE_GEOMETRIC),
                        gauge=0)
    lm = solve(graph, kmap.values, SolverConfig("lm", max_iterations=30, relative_tolerance=1e-9))
    isam = solve(graph, kmap.values, SolverConfig("isam2", max_iterations=30,
                                                  relative_tolerance=1e-9))
    assert lm.errors[-1] < 0.05 * lm.errors[0]
    # the dense cost is only piecewise smooth (bilinear cells, pixels entering the view), so
    # the two optimisers stop a little apart: within 5% in cost and 3 mm / 0.2 deg in pose
    assert isam.final_error == pytest.approx(lm.final_error, rel=0.05)
    d = lm.values.atPose3(X(1)).localCoordinates(isam.values.atPose3(X(1)))
    assert np.abs(d[:3]).max() < np.deg2rad(0.2) and np.abs(d[3:]).max() < 3e-3
    for i in (0, 1):  # and the depths their codes decode to: within 1 cm at every pixel
        depth_lm = kmap[i].level(2).depth(lm.values.atVector(D(i)))
        depth_isam = kmap[i].level(2).depth(isam.values.atVector(D(i)))
        assert np.abs(depth_lm - depth_isam).max() < 0.01


def test_isam2_and_lm_agree_exactly_on_the_smooth_semantic_stage(frames):
    rng = np.random.default_rng(4)
    kmap, _ = two_view_map(frames, rng, perturb=False)
    # oracle codes are drawn from N(0, I): the unit prior is the right one for them
    graph = build_graph(kmap, [(0, 1), (1, 0)], "semantics",
                        GraphConfig(level=2, semantic_prior_sigma=1.0))
    lm = solve(graph, kmap.values, SolverConfig("lm", max_iterations=50, relative_tolerance=1e-12))
    isam = solve(graph, kmap.values, SolverConfig("isam2", max_iterations=50,
                                                  relative_tolerance=1e-12))
    assert lm.errors[-1] < 0.5 * lm.errors[0]
    assert isam.final_error == pytest.approx(lm.final_error, rel=1e-4)
    for i in (0, 1):
        np.testing.assert_allclose(isam.values.atVector(S(i)), lm.values.atVector(S(i)), atol=1e-3)


def _corrupted_pair(frames, rng, cs=6):
    """View 0's zero code is wrong in a smooth region that view 1 predicts correctly."""
    views = []
    for i, f in enumerate(frames[:2]):
        c_s = rng.normal(size=cs) if i == 0 else np.zeros(cs)
        levels = oracle_decoding(f, rng, np.zeros(4), c_s, logit_scale=1.5)
        views.append(FusionView(levels, f.depth.astype(float), f.pose))
    return views


def test_code_fusion_raises_miou_over_single_view(frames):
    rng = np.random.default_rng(2)
    views = _corrupted_pair(frames, rng)
    fused = fuse_all(views, FusionConfig(level=1, prior_sigma=3.0))
    gt = frames[0].labels
    scores = {}
    for m, prob in fused.items():
        acc = SemanticAccumulator().update(gt, (prob.argmax(-1) + 1).astype(np.uint8))
        scores[m] = acc.scores()["miou"]
    assert scores["code"] > scores["single"] + 0.02, scores
    # the element-wise baselines only see the other view where it is visible
    assert scores["multiplication"] >= scores["single"] - 1e-9


def test_label_prior_keeps_unseen_pixels_and_still_fuses_the_overlap(frames):
    from scenecode_graph.label_fusion import reference_correspondences
    rng = np.random.default_rng(2)
    views = _corrupted_pair(frames, rng)
    single = softmax(views[0].levels[0].logits0)
    seen = reference_correspondences(views, 0.05)[0][1]
    assert 0.05 < (~seen).mean() < 0.95  # both regions exist
    config = FusionConfig(level=1, prior_sigma=3.0, label_prior_sigma=0.2)
    fused = fuse_all(views, config, ("single", "code", "code_label_prior"))
    gt = frames[0].labels

    def changed_unseen(prob):  # how much the unseen pixels' probabilities moved
        return np.abs(prob - single)[~seen].sum(-1).mean()

    # (here view 0's code is wrong everywhere, so some change there is right: only less of it)
    assert changed_unseen(fused["code_label_prior"]) < 0.8 * changed_unseen(fused["code"])
    miou = {m: SemanticAccumulator().update(gt, (p.argmax(-1) + 1).astype(np.uint8), seen)
            .scores()["miou"] for m, p in fused.items()}
    assert miou["code_label_prior"] > miou["single"] + 0.02, miou


def test_graph_config_label_prior_adds_one_factor_per_keyframe_in_semantic_stages(frames):
    rng = np.random.default_rng(6)
    kmap, _ = two_view_map(frames, rng, perturb=False)
    config = GraphConfig(level=2, label_prior=ResidualConfig.default("semantic"))
    for stage, count in (("geometry", 0), ("semantics", 2), ("joint", 2)):
        graph = build_graph(kmap, [(0, 1), (1, 0)], stage, config, gauge=0)
        assert list(graph.kinds).count("label_prior") == count, stage
    # at the zero code the labels are the zero-code ones: the factor adds no error there
    values = gtsam.Values(kmap.values)
    for i in (0, 1):
        values.update(S(i), np.zeros(4))
    graph = build_graph(kmap, [(0, 1), (1, 0)], "semantics", config)
    priors = [graph.at(k) for k, kind in enumerate(graph.kinds) if kind == "label_prior"]
    assert all(f.error(values) == pytest.approx(0.0, abs=1e-12) for f in priors)


@pytest.mark.parametrize("name", ["prior_sigma", "label_prior_sigma"])
def test_fusion_config_refuses_a_non_positive_sigma(name):
    with pytest.raises(ValueError, match=f"FusionConfig: {name} must be positive"):
        FusionConfig(**{name: 0.0})


def test_fusion_config_association_depth_chooses_the_level_depth():
    from scenecode_graph.geometry import downsample_depth, median_downsample_depth
    depth = np.full((8, 8), 2.0)
    depth[:, :3] = 1.0  # an edge inside the second column of 2x2 blocks
    np.testing.assert_array_equal(FusionConfig(level=1).level_depth(depth),
                                  downsample_depth(depth, 1))
    np.testing.assert_array_equal(
        FusionConfig(level=1, association_depth="block_median").level_depth(depth),
        median_downsample_depth(depth, 1))
    with pytest.raises(ValueError, match="FusionConfig: association_depth must be one of"):
        FusionConfig(association_depth="nearest")


def test_fit_code_recovers_the_code_of_known_probabilities(frames):
    # oracle decoding: the truth is the softmax at a known code; fitting to it finds that code
    rng = np.random.default_rng(5)
    c_true = rng.normal(size=6)
    dec = oracle_decoding(frames[0], rng, np.zeros(4), c_true)[1]
    target = softmax(dec.logits(c_true))
    c = fit_code(dec, target, prior_sigma=1e3)
    np.testing.assert_allclose(c, c_true, atol=1e-3)
    # a strong prior holds the fit near zero; a mask restricts the pixels used
    assert np.linalg.norm(fit_code(dec, target, prior_sigma=1e-3)) < 1e-2
    mask = np.zeros(target.shape[:2], bool)
    mask[: target.shape[0] // 2] = True
    np.testing.assert_allclose(fit_code(dec, target, mask, prior_sigma=1e3), c_true, atol=1e-3)


def test_pairs_without_overlap_are_not_linked(frames):
    rng = np.random.default_rng(3)
    kmap, _ = two_view_map(frames, rng, perturb=False)
    turned = kmap.pose(1).compose(gtsam.Pose3(gtsam.Rot3.Ry(np.pi), np.zeros(3)))
    kmap.values.update(X(1), turned)
    assert overlapping_pairs(kmap) == []


def undetermined_graph():
    """s0 is constrained by no factor (a factor with zero information), s1 by a unit prior."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    values.insert(S(0), np.zeros(3))
    values.insert(S(1), np.ones(3))

    def zero_information(this, v, Hs):
        if Hs is not None:
            Hs[0] = np.zeros((1, 3))
        return np.zeros(1)
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [S(0)], zero_information))
    graph.add(gtsam.PriorFactorVector(S(1), np.zeros(3), gtsam.noiseModel.Unit.Create(3)))
    return graph, values


def test_indeterminate_system_falls_back_and_reports():
    # iSAM2 raises "Indeterminate linear system" for s0
    graph, values = undetermined_graph()
    with pytest.warns(UserWarning, match="indeterminate system near s0"):
        result = solve(graph, values, SolverConfig("isam2", max_iterations=3))
    assert result.faults and "indeterminate system near s0" in result.faults[0]
    # the fallback anchors every variable weakly at its start: s1 moves half way to its prior
    np.testing.assert_allclose(result.values.atVector(S(1)), 0.5, atol=1e-6)
    np.testing.assert_allclose(result.values.atVector(S(0)), 0.0, atol=1e-9)
    assert result.errors[-1] < result.errors[0]
    # the errors are the graph's as given, not those of the graph with the anchor priors
    assert result.errors[0] == pytest.approx(graph.error(values))
    assert result.final_error == pytest.approx(graph.error(result.values))


@pytest.mark.parametrize("method", ["lm", "isam2"])
def test_the_callback_may_keep_each_iterations_estimate(method):
    """GTSAM's LM frees its previous state at each iteration: the callback gets a copy."""
    k = S(0)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorVector(k, np.ones(2), gtsam.noiseModel.Isotropic.Sigma(2, 1.0)))
    values = gtsam.Values()
    values.insert(k, np.zeros(2))
    kept = []
    result = solve(graph, values, SolverConfig(method, lambda_initial=10.0, relative_tolerance=0),
                   lambda it, v, e: kept.append((v, e)))
    assert len(kept) >= (3 if method == "lm" else 1)  # iSAM2: one Gauss-Newton step
    read = [v.atVector(k) for v, _ in kept]  # read after the solve: freed memory would crash
    assert all(np.all(np.isfinite(x)) for x in read)
    for x, (_, e) in zip(read, kept):  # each estimate is the one its error was computed at
        assert e == pytest.approx(0.5 * np.sum((x - 1) ** 2), abs=1e-12)
    np.testing.assert_allclose(read[-1], result.values.atVector(k))


def test_lm_reports_an_undetermined_variable_that_its_damping_kept_in_place():
    # GTSAM's LM does not raise: its damping gives s0 no step; the final check names it
    graph, values = undetermined_graph()
    with pytest.warns(UserWarning, match="indeterminate system near s0"):
        result = solve(graph, values, SolverConfig("lm", max_iterations=5))
    assert result.faults == ["indeterminate system near s0: Levenberg-Marquardt's damping gave "
                             "it no step in the undetermined direction, which kept its "
                             "starting value"]
    np.testing.assert_allclose(result.values.atVector(S(0)), 0.0, atol=1e-12)
    np.testing.assert_allclose(result.values.atVector(S(1)), 0.0, atol=1e-4)  # solved
    # a determined graph gets no fault, and the check can be switched off
    determined = gtsam.NonlinearFactorGraph()
    determined.add(graph.at(1))
    assert solve(determined, values, SolverConfig("lm")).faults == []
    assert solve(graph, values, SolverConfig("lm", check_determinacy=False)).faults == []


def scalar_problem(x0, residual):
    """(graph, values) of one factor on a scalar code S(0) from ``x0``: ``residual(x)`` gives
    (r, dr/dx as the factor reports it, which may be wrong on purpose)."""
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    values.insert(S(0), np.array([x0]))

    def error(this, v, Hs):
        r, slope = residual(v.atVector(S(0))[0])
        if Hs is not None:
            Hs[0] = np.array([[slope]])
        return np.array([r])
    graph.add(gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [S(0)], error))
    return graph, values


@pytest.mark.parametrize("method", ["lm", "isam2"])
def test_a_trial_point_the_factors_refuse_is_divergence_not_a_crash(method):
    # a DenseFactor raises FactorError at a non-finite point; here a factor refuses the
    # optimiser's first trial point: the solver returns the last good estimate with a warning
    from scenecode_graph.errors import FactorError

    def refuses_far_points(x):
        if abs(x) > 10:
            raise FactorError("test factor: the cost is not finite")
        return x - 100.0, 1.0  # its minimum, x = 100, lies where it refuses
    graph, values = scalar_problem(0.0, refuses_far_points)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = solve(graph, values, SolverConfig(method, max_iterations=3,
                                                   isam2_dogleg=False))
    said = [str(w.message) for w in caught]
    assert any("test factor: the cost is not finite" in m for m in said)
    assert any("diverged at iteration 1" in m for m in said)
    assert result.faults == ["diverged at iteration 1"]
    assert result.values.atVector(S(0))[0] == 0.0 and result.errors == [5000.0]


def test_divergence_returns_the_best_estimate_so_far():
    # a factor whose error explodes away from the start: the solver must not return NaN/inf;
    # its wrong slope makes the step overshoot wildly
    graph, values = scalar_problem(1.0, lambda x: (np.exp(min(50 * abs(x - 1), 700)) - 0.5, 1.0))
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        result = solve(graph, values, SolverConfig("isam2", max_iterations=5, isam2_dogleg=False))
    assert any("diverged" in f for f in result.faults)
    assert result.values.atVector(S(0))[0] == pytest.approx(1.0)


def test_isam2_returns_its_best_iterate_and_says_which_after_its_error_rises():
    # Gauss-Newton iSAM2 on r = x - 1 with a slope that is right (2, near enough) below 0.25
    # and wrong above: one good step to 0.5, then two rises, and the run stops
    graph, values = scalar_problem(0.0, lambda x: (x - 1.0, 2.0 if x < 0.25 else -3.0))
    result = solve(graph, values, SolverConfig("isam2", max_iterations=6, isam2_dogleg=False))
    np.testing.assert_allclose(result.errors, [0.5, 0.125, 2 / 9, 32 / 81])
    assert result.best_iteration == 1 and result.values.atVector(S(0))[0] == pytest.approx(0.5)
    assert result.final_error == pytest.approx(graph.error(result.values)) == 0.125
    # LM never takes the worse steps: its best is its last
    lm = solve(graph, values, SolverConfig("lm", max_iterations=6, check_determinacy=False))
    assert lm.final_error == lm.errors[-1] == pytest.approx(graph.error(lm.values))
    # a stage report says the same of the estimate it kept
    from scenecode_graph.mapping import StageReport
    report = StageReport("semantics", result.errors, [], graph,
                         best_iteration=result.best_iteration)
    assert report.final_error == 0.125 and report.improved


def test_a_late_indeterminate_isam2_update_keeps_what_the_earlier_iterations_reached():
    # the slope vanishes past 0.25: iteration 1 reaches 0.5, the next update is indeterminate.
    # The run stops there with 0.5, not restarting from the start (which lost that progress
    # and told the callback iteration 1 twice)
    graph, values = scalar_problem(0.0, lambda x: (x - 1.0, 2.0 if x < 0.25 else 0.0))
    seen = []
    with pytest.warns(UserWarning, match="indeterminate system near s0 at iteration 2"):
        result = solve(graph, values, SolverConfig("isam2", max_iterations=5,
                                                   isam2_dogleg=False),
                       callback=lambda it, v, e: seen.append((it, v.atVector(S(0))[0])))
    assert result.values.atVector(S(0))[0] == pytest.approx(0.5)
    assert result.errors == pytest.approx([0.5, 0.125]) and result.final_error == 0.125
    assert result.faults == ["indeterminate system near s0 at iteration 2; returning the best "
                             "estimate so far"]
    assert seen == [(1, pytest.approx(0.5))]


def test_a_pose_that_is_no_longer_a_rotation_counts_as_divergence():
    from scenecode_graph.solver import all_valid
    good = gtsam.Values()
    good.insert(X(0), gtsam.Pose3(gtsam.Rot3.Rz(0.3), np.array([1.0, 2.0, 3.0])))
    good.insert(S(0), np.zeros(3))
    assert all_valid(good)
    bad = gtsam.Values()
    bad.insert(X(0), gtsam.Pose3(np.diag([1e17, 1e17, 1e17, 1.0])))  # as a huge Expmap step gives
    assert not all_valid(bad)


def test_fusion_pairings_link_the_views_they_name():
    assert FusionConfig().pairs(3) == [(0, 1), (1, 0), (0, 2), (2, 0)]
    assert FusionConfig(pairing="all").pairs(3) == [(0, 1), (1, 0), (0, 2), (2, 0), (1, 2),
                                                    (2, 1)]
    assert len(FusionConfig(pairing="all").pairs(4)) == 12 and len(FusionConfig().pairs(4)) == 6
    assert FusionConfig(pairing="all").pairs(2) == FusionConfig().pairs(2)
    with pytest.raises(ValueError, match="FusionConfig: pairing must be one of"):
        FusionConfig(pairing="chain")


def test_all_pairs_code_fusion_links_later_views_that_the_reference_does_not_see(frames):
    """View 0 faces away from views 1 and 2, whose zero codes disagree: linked only to view 0
    they stay where they are; linked to each other (all pairs) they come to agree. With two
    views all pairs is code fusion."""
    from scenecode_graph.geometry import downsample_depth
    from scenecode_graph.label_fusion import code_fusion
    from factors import FixedAssociationSemanticFactor
    rng = np.random.default_rng(4)
    views = [FusionView(oracle_decoding(f, rng, np.zeros(4), rng.normal(size=6),
                                        logit_scale=1.5), f.depth.astype(float), f.pose)
             for f in frames[:3]]
    two = fuse_all(views[:2], FusionConfig(level=1), ("code", "code_all_pairs"))
    assert two["code_all_pairs"] is two["code"]  # the same factors: not solved twice
    turned = views[0].pose.compose(gtsam.Pose3(gtsam.Rot3.Ry(np.pi), np.zeros(3)))
    views[0] = replace(views[0], pose=turned)
    between = FixedAssociationSemanticFactor(  # the semantic error of view 1 against view 2
        views[1].levels[1], views[2].levels[1], S(1), S(2), downsample_depth(views[1].depth, 1),
        views[1].pose, views[2].pose, depth_b=downsample_depth(views[2].depth, 1))
    errors = {}
    for pairing in ("reference", "all"):
        _, codes, _ = code_fusion(views, FusionConfig(level=1, prior_sigma=3.0, pairing=pairing))
        values = gtsam.Values()
        for i in (1, 2):
            values.insert(S(i), codes[i])
        errors[pairing] = between.error(values)
    zero = gtsam.Values()
    for i in (1, 2):
        zero.insert(S(i), np.zeros(6))
    assert errors["reference"] == pytest.approx(between.error(zero), rel=1e-6)  # unmoved
    assert errors["all"] < 0.01 * errors["reference"], errors


def test_depth_only_keyframes_run_every_stage_and_codeless_ones_are_refused(frames):
    from scenecode_graph.errors import SceneCodeError
    rng = np.random.default_rng(4)
    kmap = KeyframeMap()
    for i, f in enumerate(frames[:2]):  # no semantic code: decodings without semantics
        kmap.add(f, oracle_decoding(f, rng, rng.normal(size=4)), f.pose, index=i)
    config = MappingConfig(graph=GraphConfig(level=2), solver=SolverConfig(max_iterations=2))
    reports = optimise_map(kmap, overlapping_pairs(kmap), config, gauge=0)
    assert [r.stage for r in reports] == ["geometry", "joint"]  # semantics has no factor
    assert "semantic" not in reports[-1].graph.kinds
    assert reports[0].errors[-1] < reports[0].errors[0]
    with pytest.raises(SceneCodeError, match="keyframe 2: its decoding has no depth code"):
        kmap.add(frames[2], oracle_decoding(frames[2], rng, np.zeros(0)), frames[2].pose)


@pytest.mark.parametrize("kind", ["photometric", "semantic"])
def test_occlusion_weighting_uses_the_other_keyframes_depth(frames, monkeypatch, kind):
    """The photometric and the full semantic factor take B's depth from the map when their
    config turns the occlusion test on."""
    rng = np.random.default_rng(6)
    kmap, truths = two_view_map(frames, rng)
    for i, (c_d, _) in enumerate(truths):  # the true depths; zero semantic codes disagree
        kmap.values.update(D(i), c_d)
    occluding = ResidualConfig.default(kind).with_(occlusion_threshold=0.1, occlusion_weight=0.1)

    def error(residual):  # that residual's error only
        only = dict(geometric=None, photometric=None, semantic=None, depth_prior_sigma=1e6,
                    semantic_prior_sigma=1e6)
        only[kind] = residual
        stage = "geometry" if kind == "photometric" else "joint"
        return build_graph(kmap, [(0, 1)], stage, GraphConfig(level=2, **only)).error(
            kmap.values)
    plain = error(ResidualConfig.default(kind))
    assert plain > 0
    assert error(occluding) == pytest.approx(plain, rel=0.05)  # true depths: few hidden
    depth = kmap.depth  # keyframe 1's surface twice as close: A's points all lie behind it
    monkeypatch.setattr(kmap, "depth", lambda i, level=0, zero_code=False:
                        depth(i, level, zero_code) * (0.5 if i == 1 else 1.0))
    assert error(ResidualConfig.default(kind)) == pytest.approx(plain)
    assert error(occluding) < 0.2 * plain


def _indeterminate_while(graph_has):
    """A stand-in for solver._run that raises iSAM2's indeterminate error naming s0 while
    ``graph_has(graph)``, and records the graphs it was asked to solve."""
    from scenecode_graph import solver as solver_module
    real, seen = solver_module._run, []

    def run(graph, values, config, callback, **kw):
        seen.append(graph.size())
        if graph_has(graph):
            raise RuntimeError("Indeterminate linear system detected ... Symbol: s0")
        return real(graph, values, config, callback, **kw)
    return run, seen


def test_the_fallback_drops_the_named_variable_and_solves_the_rest(monkeypatch):
    from scenecode_graph import solver as solver_module
    graph, values = undetermined_graph()
    run, seen = _indeterminate_while(lambda g: S(0) in g.keyVector())
    monkeypatch.setattr(solver_module, "_run", run)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        result = solve(graph, values, SolverConfig("isam2", max_iterations=3))
    assert result.faults[:2] == [
        "indeterminate system near s0: retried with weak priors on every variable (sigma 1.0)",
        "indeterminate system near s0: dropped its factors"]
    # as given; with a weak prior per variable; without s0's factors (its prior with them)
    assert seen == [2, 4, 2]
    # solved: half way from its start to its prior, as the weak anchor stays in the graph
    np.testing.assert_allclose(result.values.atVector(S(1)), 0.5, atol=1e-6)
    np.testing.assert_allclose(result.values.atVector(S(0)), 0.0)  # kept at its start


def test_errors_after_a_drop_are_those_of_the_graph_without_the_dropped_factors(monkeypatch):
    """The recorded errors leave out the dropped variable's factors, which cannot be evaluated
    without it (a prior on s0 here, where the zero-information factor above would not care)."""
    from scenecode_graph import solver as solver_module
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorVector(S(0), np.ones(3), gtsam.noiseModel.Unit.Create(3)))
    graph.add(gtsam.PriorFactorVector(S(1), np.zeros(3), gtsam.noiseModel.Unit.Create(3)))
    values = gtsam.Values()
    values.insert(S(0), np.zeros(3))
    values.insert(S(1), np.ones(3))
    run, seen = _indeterminate_while(lambda g: S(0) in g.keyVector())
    monkeypatch.setattr(solver_module, "_run", run)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        result = solve(graph, values, SolverConfig("isam2", max_iterations=3))
    assert result.faults[1] == "indeterminate system near s0: dropped its factors"
    np.testing.assert_allclose(result.values.atVector(S(0)), 0.0)  # kept at its start
    np.testing.assert_allclose(result.values.atVector(S(1)), 0.5, atol=1e-6)  # weak anchor
    assert result.errors[0] == pytest.approx(1.5)  # s1's prior alone, at the start
    assert result.errors[-1] == pytest.approx(0.5 * 3 * 0.25, rel=1e-6)


def test_a_fallback_that_never_succeeds_reports_only_what_it_tried(monkeypatch):
    from scenecode_graph import solver as solver_module
    graph, values = undetermined_graph()
    run, seen = _indeterminate_while(lambda g: True)
    monkeypatch.setattr(solver_module, "_run", run)
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        result = solve(graph, values, SolverConfig("isam2", max_iterations=3))
    # s0's factors once dropped, the same name again ends the fallback: every fault listed
    # was followed by a solve
    assert seen == [2, 4, 2] and len(result.faults) == 3
    assert result.faults[-1] == "optimisation failed; initial estimate returned"
    assert set(result.values.keys()) == {S(0), S(1)}  # the whole start, s0 included
    np.testing.assert_allclose(result.values.atVector(S(1)), 1.0)


def test_a_start_that_is_not_finite_is_refused_by_name():
    from scenecode_graph.errors import DataError
    graph, values = undetermined_graph()
    values.update(S(1), np.array([0.0, np.nan, 0.0]))
    for method in ("lm", "isam2"):
        with pytest.raises(DataError, match="starting value of s1 is not finite"):
            solve(graph, values, SolverConfig(method))


def test_divergence_after_a_good_iteration_returns_that_iteration():
    # Gauss-Newton's first step halves the residual; the second, on a Jacobian that is far too
    # small there, overshoots by hundreds: the estimate of iteration 1 comes back
    graph, values = scalar_problem(0.0, lambda x: (x - 1.0, 2.0 if x < 0.25 else 1e-3))
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        result = solve(graph, values, SolverConfig("isam2", max_iterations=5,
                                                   isam2_dogleg=False))
    assert result.faults == ["diverged at iteration 2"]
    assert result.errors == pytest.approx([0.5, 0.125])
    assert result.values.atVector(S(0))[0] == pytest.approx(0.5)


def test_elementwise_fusion_by_hand():
    """Three views from one camera pose (every pixel lands on itself): multiplication is the
    renormalised product and averaging the mean of the views that see a pixel; where the
    third view has a surface in front, it is left out."""
    from scenecode_graph.geometry import PinholeCamera
    from scenecode_graph.linear_decoding import LinearDecoding
    cam = PinholeCamera.from_fov(4, 3, 60.0)
    rng = np.random.default_rng(9)
    logits = [rng.normal(size=(3, 4, 3)) for _ in range(3)]
    depths = [np.full((3, 4), 2.0), np.full((3, 4), 2.0), np.full((3, 4), 2.0)]
    depths[2][:, :2] = 1.0  # the left half of view 2 is occluded from the reference
    views = [FusionView([LinearDecoding(cam, np.zeros((3, 4)), np.full((3, 4), 0.5),
                                        np.zeros((3, 4, 1)), logit)], depth, gtsam.Pose3())
             for logit, depth in zip(logits, depths)]
    p = [softmax(logit) for logit in logits]
    fused = fuse_all(views, FusionConfig(), ["single", "multiplication", "average"])
    product = np.where(depths[2][..., None] == 2.0, p[0] * p[1] * p[2], p[0] * p[1])
    np.testing.assert_allclose(fused["multiplication"],
                               product / product.sum(-1, keepdims=True), atol=1e-12)
    mean = np.where(depths[2][..., None] == 2.0, (p[0] + p[1] + p[2]) / 3, (p[0] + p[1]) / 2)
    np.testing.assert_allclose(fused["average"], mean, atol=1e-12)
    np.testing.assert_allclose(fused["single"], p[0], atol=1e-12)
    for m in ("multiplication", "average"):
        np.testing.assert_allclose(fused[m].sum(-1), 1.0, atol=1e-12)


def test_each_group_of_linked_keyframes_without_a_fixed_one_gets_a_gauge(frames):
    rng = np.random.default_rng(8)
    kmap = KeyframeMap()
    for i, f in enumerate(frames):
        kmap.add(f, oracle_decoding(f, rng, rng.normal(size=4), rng.normal(size=3)), f.pose,
                 index=i)
    pairs = [(0, 1), (1, 0), (2, 3), (3, 2)]  # two groups that no link joins

    def gauges(**options):
        g = build_graph(kmap, pairs, "geometry", GraphConfig(level=2), **options)
        return sorted(gtsam.Symbol(g.at(i).keys()[0]).index()
                      for i, kind in enumerate(g.kinds) if kind == "gauge")
    assert gauges() == [0, 2]  # the oldest of each group
    assert gauges(gauge=3) == [0, 3]  # the given gauge in its group
    assert gauges(fixed=[0]) == [2]  # a group held by a fixed keyframe needs none
    assert gauges(fixed=[0, 3]) == []
    linked = [(0, 1), (1, 0), (1, 2), (2, 1)]  # one group: one gauge, as before
    assert sorted(gtsam.Symbol(g.at(i).keys()[0]).index()
                  for g in [build_graph(kmap, linked, "geometry", GraphConfig(level=2))]
                  for i, kind in enumerate(g.kinds) if kind == "gauge") == [0]


@pytest.mark.parametrize("method", ["lm", "isam2"])
def test_a_users_own_variables_of_other_types_are_solved_and_anchored(method):
    """Variables under other letters, of types other than Pose3 and vectors, go through solve,
    its validity checks and its weak-prior fallback (iSAM2: y0 is undetermined at first)."""
    r, y, p = gtsam.symbol("r", 0), gtsam.symbol("y", 0), gtsam.symbol("p", 0)
    target = gtsam.Rot3.Rz(0.3)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorRot3(r, target, gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    graph.add(gtsam.PriorFactorPoint3(p, np.ones(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    # y0 only in a between factor with itself undetermined: iSAM2 raises, LM reports
    graph.add(gtsam.BetweenFactorPose2(y, gtsam.symbol("y", 1), gtsam.Pose2(1, 0, 0),
                                       gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    values = gtsam.Values()
    values.insert(r, gtsam.Rot3())
    values.insert(p, np.zeros(3))
    values.insert(y, gtsam.Pose2())
    values.insert(gtsam.symbol("y", 1), gtsam.Pose2(0.5, 0, 0))
    with warnings.catch_warnings(record=True):
        warnings.simplefilter("always")
        result = solve(graph, values, SolverConfig(method, max_iterations=10))
    # (iSAM2's fallback anchors every variable at its start with sigma 1: a 1 % pull)
    angle = np.linalg.norm(gtsam.Rot3.Logmap(target.between(result.values.atRot3(r))))
    assert angle < 0.01
    np.testing.assert_allclose(result.values.atPoint3(p), 1.0, atol=0.02)
    assert result.errors[-1] < 0.05 * result.errors[0]
    assert any("indeterminate" in f for f in result.faults)


def test_elementwise_fusion_warps_the_other_view_where_it_really_lands():
    from scenecode_graph.label_fusion import FusionView, warped_probabilities
    from scenecode_graph.linear_decoding import softmax
    from scenecode_graph.oracle import oracle_decoding
    frames = list(SyntheticSequence(seed=5, num_frames=3, width=64, height=48, baseline="small"))
    rng = np.random.default_rng(0)
    views = [FusionView(oracle_decoding(f, rng, np.zeros(4), np.zeros(6)), f.depth.astype(float),
                        f.pose) for f in (frames[0], frames[2])]  # zero code = the truth
    probs = [softmax(v.levels[0].logits0) for v in views]
    (warped, seen), = warped_probabilities(views, probs, 0.05)
    gt = frames[0].labels
    ok = seen & (gt > 0)
    assert ok.mean() > 0.3
    assert ((warped.argmax(-1) + 1) == gt)[ok].mean() > 0.9


def test_a_one_sided_overlap_is_no_link(monkeypatch):
    from scenecode_graph import graph_builder
    kmap = type("K", (), {"indices": [0, 1]})()
    monkeypatch.setattr(graph_builder, "overlap", lambda k, a, b: 0.9 if a < b else 0.1)
    assert graph_builder.overlapping_pairs(kmap, min_overlap=0.25) == []
