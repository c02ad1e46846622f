"""The incremental backend (one iSAM2 over the whole map) on known truth: oracle decoders."""
import warnings
from collections import Counter

import gtsam
import numpy as np
import pytest

from factors import ResidualConfig
from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.graph_builder import GraphConfig, build_graph
from scenecode_graph.incremental import IncrementalMap
from scenecode_graph.keyframes import KeyframeMap
from scenecode_graph.keys import X, value_at
from scenecode_graph.mapping import MappingConfig
from scenecode_graph.oracle import oracle_decoding
from scenecode_graph.solver import SolverConfig, solve
from scenecode_graph.uncertainty import update_uncertainty

W, H = 64, 48
PAIRS = {1: [(0, 1), (1, 0)], 2: [(0, 2), (2, 0), (1, 2), (2, 1)]}
# oracle codes are drawn from N(0, I) and oracle depths agree exactly between views (as in
# test_backend): loose code priors and a sensor-like geometric sigma
GRAPH = GraphConfig(level=2, depth_prior_sigma=10.0, semantic_prior_sigma=10.0,
                    geometric=ResidualConfig.default("geometric").with_(sigma=0.05))


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticSequence(seed=5, num_frames=3, width=W, height=H, baseline="small"))


def three_view_map(frames, seed=0, cs=4):
    rng = np.random.default_rng(seed)
    kmap = KeyframeMap()
    for i, f in enumerate(frames[:3]):
        kmap.add(f, oracle_decoding(f, rng, rng.normal(size=8), rng.normal(size=cs)), f.pose,
                 index=i)
    for i, d in ((1, [0.01, -0.01, 0.01, 0.02, -0.02, 0.01]),
                 (2, [-0.01, 0.01, 0.0, -0.02, 0.01, 0.02])):
        kmap.values.update(X(i), frames[i].pose.retract(np.array(d)))  # start off the truth
    return kmap


def grow(kmap, iterations=30, **kwargs):
    config = MappingConfig(graph=GRAPH, solver=SolverConfig(max_iterations=iterations,
                                                            relative_tolerance=1e-9))
    inc = IncrementalMap(kmap, config, relinearize_threshold=kwargs.pop("threshold", 0.0),
                         **kwargs)
    reports = [inc.add(k, PAIRS.get(k, [])) for k in (0, 1, 2)]
    return inc, reports


def test_incremental_graph_is_the_batch_graph_and_reaches_its_optimum(frames):
    batch_map, inc_map = three_view_map(frames), three_view_map(frames)
    pairs = PAIRS[1] + PAIRS[2]
    graph = build_graph(batch_map, pairs, "joint", GRAPH, gauge=0)
    lm = solve(graph, batch_map.values, SolverConfig("lm", max_iterations=40,
                                                     relative_tolerance=1e-9))
    inc, reports = grow(inc_map)
    # the same factors as the batch joint stage (kinds and keys), added a keyframe at a time
    def factors(g):
        return Counter((g.kinds[i], tuple(g.at(i).keys())) for i in range(g.size()))
    assert factors(inc.factors) == factors(graph)
    assert [r.stage for r in reports[2]] == ["geometry", "joint"]
    for step in reports[1] + reports[2]:
        assert step.errors[-1] < step.errors[0], step.stage
        assert step.faults == []
    # the map holds iSAM2's estimate
    estimate = inc.isam.calculateEstimate()
    for key in inc_map.values.keys():
        a, b = value_at(inc_map.values, key), value_at(estimate, key)
        assert (a.equals(b, 1e-12) if isinstance(a, gtsam.Pose3)
                else np.allclose(a, b, atol=1e-12))
    # both end at the optimum of the whole graph. The dense cost is only piecewise smooth
    # (bilinear cells, pixels entering the view) and flat along the valley the random oracle
    # semantics leave: within 1 % in cost and 6 mm / 0.2 deg in pose (measured: 0.2 %, 5 mm),
    # and as near the truth as LM, to 3 mm (both 2-3 cm: the semantic terms pull)
    e_lm, e_inc = graph.error(lm.values), graph.error(inc_map.values)
    assert e_lm < 0.15 * lm.errors[0]
    assert e_inc == pytest.approx(e_lm, rel=0.01)
    for i in (1, 2):
        d = lm.values.atPose3(X(i)).localCoordinates(inc_map.pose(i))
        assert np.abs(d[:3]).max() < np.deg2rad(0.2) and np.abs(d[3:]).max() < 6e-3
        off_inc = np.linalg.norm(frames[i].pose.localCoordinates(inc_map.pose(i))[3:])
        off_lm = np.linalg.norm(frames[i].pose.localCoordinates(lm.values.atPose3(X(i)))[3:])
        assert off_inc < off_lm + 3e-3


@pytest.mark.parametrize("window", [1, None])
def test_a_relinearisation_window_bounds_what_is_relinearised(frames, window):
    kmap = three_view_map(frames)
    inc, _ = grow(kmap, iterations=3, relinearize_window=window)
    before = inc.isam.calculateEstimate()
    result = inc._update()
    # threshold 0: every variable is due; the window keeps keyframes 0 and 1 (3 variables
    # each) at their linearisation point ...
    assert result.getVariablesRelinearized() == (3 if window == 1 else 9)
    # ... and they still move, through the linear system
    d = before.atPose3(X(1)).localCoordinates(inc.isam.calculateEstimate().atPose3(X(1)))
    assert np.abs(d).max() > 1e-6  # a real step (~7e-5 here), not rounding


def test_a_relinearisation_threshold_limits_what_is_relinearised(frames):
    inc, _ = grow(three_view_map(frames), iterations=3, threshold=1e9)
    assert inc._update().getVariablesRelinearized() == 0  # no step comes near it
    # (with threshold 0 all 9 are, test above); SLAM hands its settings to the backend it
    # builds, which gives them to every iSAM2 it makes (``_new_isam``)
    from scenecode_graph.oracle import OracleDecoder
    from scenecode_graph.slam import SemanticSlam, SlamConfig
    slam = SemanticSlam(OracleDecoder(), SlamConfig(backend="isam2",
                                                    isam2_relinearize_threshold=0.05,
                                                    isam2_relinearize_window=2))
    assert (slam.incremental.relinearize_threshold, slam.incremental.relinearize_window) == (
        0.05, 2)


def test_refused_links_and_keyframes(frames):
    kmap = three_view_map(frames)
    inc = IncrementalMap(kmap, MappingConfig(graph=GRAPH))
    inc.add(0, [])
    with pytest.raises(ValueError, match="keyframe 0 was already added"):
        inc.add(0, [])
    with pytest.raises(ValueError, match=r"missing: \[1\]"):
        inc.add(2, [(1, 2), (2, 1)])
    with pytest.raises(ValueError, match="must each involve 1"):
        inc.add(1, [(0, 2)])
    with pytest.raises(Exception, match="relinearize_threshold"):
        IncrementalMap(kmap, relinearize_threshold=-1.0)
    with pytest.raises(Exception, match="relinearize_window must be None or an integer"):
        IncrementalMap(kmap, relinearize_window=True)
    # the same check as SlamConfig's (one helper): a numpy integer is an integer for both
    assert IncrementalMap(kmap, relinearize_window=np.int64(2)).relinearize_window == 2


def test_an_unlinked_keyframe_gets_a_weak_pose_prior_and_stays_determined(frames):
    kmap = three_view_map(frames)
    inc = IncrementalMap(kmap, MappingConfig(graph=GRAPH))
    inc.add(0, [])
    reports = inc.add(1, [])  # no links: only its own priors, and a weak one on its pose
    assert inc.factors.kinds.count("prior_pose") == 1 and inc.factors.kinds.count("gauge") == 1
    assert all(r.faults == [] for r in reports)
    before = kmap.pose(1)
    assert before.equals(frames[1].pose.retract(
        np.array([0.01, -0.01, 0.01, 0.02, -0.02, 0.01])), 1e-9)
    reports = inc.add(2, PAIRS[2])  # later links still reach it: the weak prior yields
    assert all(r.faults == [] for r in reports)
    assert np.linalg.norm(before.localCoordinates(kmap.pose(1))) > 1e-3


def test_an_indeterminate_update_is_retried_with_weak_priors_then_without_links(frames,
                                                                                monkeypatch):
    kmap = three_view_map(frames)
    inc = IncrementalMap(kmap, MappingConfig(graph=GRAPH))
    inc.add(0, [])
    real_update, real_rebuild = IncrementalMap._update, IncrementalMap._rebuild
    raised = {"update": set(), "rebuild": 0}

    def indeterminate(name):
        return RuntimeError(f"\nIndeterminant linear system detected while working near "
                            f"variable\n8646911284551352321 (Symbol: {name}).\n")

    def update(self, new=None, values=None):  # each keyframe's first update fails, once
        k = self.keyframes[-1]
        if new is not None and new.size() and k not in raised["update"]:
            raised["update"].add(k)
            raise indeterminate(f"x{k}")
        return real_update(self, new, values)
    monkeypatch.setattr(IncrementalMap, "_update", update)
    with pytest.warns(UserWarning, match="indeterminate system near x1: retried with weak"):
        reports = inc.add(1, PAIRS[1])
    assert len(reports[0].faults) == 1 and "retried with weak priors" in reports[0].faults[0]
    assert inc.factors.kinds.count("fallback_prior") == 2  # pose and depth code of keyframe 1
    assert reports[0].errors[-1] < reports[0].errors[0]

    def rebuild(self, extra):  # the weak priors do not help either, the first time
        if raised["rebuild"] == 0:
            raised["rebuild"] += 1
            raise indeterminate("x2")
        return real_rebuild(self, extra)
    monkeypatch.setattr(IncrementalMap, "_rebuild", rebuild)
    links = inc.factors.kinds.count("photometric")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reports = inc.add(2, PAIRS[2])
    said = [str(w.message) for w in caught]
    assert any("x2: retried with weak priors" in m for m in said)
    assert any(m.endswith("dropped keyframe 2's links") for m in said)
    assert reports[0].faults[-1].endswith("dropped keyframe 2's links")
    # none of keyframe 2's links, in either step
    assert inc.factors.kinds.count("photometric") == links
    assert not any(2 in {gtsam.Symbol(k).index() for k in inc.factors.at(i).keys()}
                   and len(inc.factors.at(i).keys()) > 1 for i in range(inc.factors.size()))
    assert np.isfinite(reports[0].errors).all() and np.isfinite(reports[1].errors).all()


def test_a_keyframe_whose_every_fallback_fails_is_not_left_half_added(frames, monkeypatch):
    kmap = three_view_map(frames)
    inc = IncrementalMap(kmap, MappingConfig(graph=GRAPH))
    inc.add(0, [])
    held = inc.factors.size()
    real_update, real_rebuild = IncrementalMap._update, IncrementalMap._rebuild

    def indeterminate(*_, **__):
        raise RuntimeError("Indeterminant linear system detected (Symbol: x1).")
    monkeypatch.setattr(IncrementalMap, "_update", indeterminate)
    monkeypatch.setattr(IncrementalMap, "_rebuild", indeterminate)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(RuntimeError, match="keyframe 1: .*even with weak priors"):
            inc.add(1, PAIRS[1])
    assert inc.keyframes == [0] and inc.factors.size() == held and inc.stale
    # the fault passed: keyframe 1 can be added again, from iSAM2 rebuilt at the map
    monkeypatch.setattr(IncrementalMap, "_update", real_update)
    monkeypatch.setattr(IncrementalMap, "_rebuild", real_rebuild)
    reports = inc.add(1, PAIRS[1])
    assert inc.keyframes == [0, 1] and not inc.stale
    assert reports[0].faults == [] and reports[0].errors[-1] < reports[0].errors[0]


class Stop(Exception):
    pass


def test_an_add_stopped_after_its_factors_went_in_is_undone(frames, monkeypatch):
    """A callback that raises (or a Ctrl-C) after the geometry step appended keyframe 1's
    factors, and a joint step whose every fallback fails: both leave the backend as before
    the add, so that the same add succeeds next time."""
    kmap = three_view_map(frames)
    inc = IncrementalMap(kmap, MappingConfig(graph=GRAPH))
    inc.add(0, [])
    held, on_0 = inc.factors.size(), list(inc._on[0])

    def stop(*_):
        raise Stop()
    with pytest.raises(Stop):
        inc.add(1, PAIRS[1], callback=stop)
    assert (inc.keyframes, inc.factors.size(), inc._on[0], inc.stale) == ([0], held, on_0, True)
    assert len(inc.factors.kinds) == held
    real_update, real_rebuild = IncrementalMap._update, IncrementalMap._rebuild

    def semantic_fails(real):
        def call(self, new=None, *args):
            if new is not None and any(gtsam.Symbol(key).chr() == ord("s")
                                       and gtsam.Symbol(key).index() == 1
                                       for key in new.keyVector()):
                raise RuntimeError("Indeterminant linear system detected (Symbol: s1).")
            return real(self, new, *args)
        return call
    monkeypatch.setattr(IncrementalMap, "_update", semantic_fails(real_update))
    monkeypatch.setattr(IncrementalMap, "_rebuild", semantic_fails(real_rebuild))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(RuntimeError, match="keyframe 1: .*even with weak priors"):
            inc.add(1, PAIRS[1])
    assert (inc.keyframes, inc.factors.size(), inc._on[0], inc.stale) == ([0], held, on_0, True)
    monkeypatch.setattr(IncrementalMap, "_update", real_update)
    monkeypatch.setattr(IncrementalMap, "_rebuild", real_rebuild)
    reports = inc.add(1, PAIRS[1])
    assert [r.stage for r in reports] == ["geometry", "joint"] and inc.keyframes == [0, 1]
    assert all(r.faults == [] for r in reports) and not inc.stale
    assert inc.factors.kinds.count("photometric") == 2  # added once, not twice


def test_a_diverging_update_keeps_the_last_good_estimate_and_rebuilds(frames, monkeypatch):
    kmap = three_view_map(frames, cs=0)  # no semantic step after the geometry one
    inc = IncrementalMap(kmap, MappingConfig(graph=GRAPH, solver=SolverConfig(max_iterations=5)))
    inc.add(0, [])
    seen = []
    real_error = IncrementalMap._error

    def explodes_at_the_second_iterate(graph, values):
        seen.append(values)
        return np.inf if len(seen) == 3 else real_error(graph, values)
    monkeypatch.setattr(IncrementalMap, "_error", staticmethod(explodes_at_the_second_iterate))
    with pytest.warns(UserWarning, match="diverged at iteration 2"):
        report = inc.add(1, PAIRS[1])[0]
    assert report.stage == "geometry"
    assert report.faults[0].startswith("keyframe 1, geometry: diverged at iteration 2")
    assert np.isfinite(report.errors).all()
    if len(report.errors) == 2:  # the first iterate, kept (the rebuild's step was worse)
        assert kmap.pose(1).equals(seen[1].atPose3(X(1)), 1e-12) and inc.stale
    else:  # the rebuild's trust-region step from it lowered the error: taken
        assert len(report.errors) == 3 and report.errors[2] <= report.errors[1]
    assert inc.dogleg  # a trust region from now on
    # the map holds iSAM2's estimate, or says that it does not
    estimate = inc.isam.calculateEstimate()
    assert inc.stale or kmap.pose(1).equals(estimate.atPose3(X(1)), 1e-12)
    monkeypatch.setattr(IncrementalMap, "_error", staticmethod(real_error))
    reports = inc.add(2, PAIRS[2])  # the rebuilt iSAM2 goes on
    assert reports[0].faults == [] and reports[0].errors[-1] < reports[0].errors[0]
    assert not inc.stale
    estimate = inc.isam.calculateEstimate()
    for k in (0, 1, 2):
        assert kmap.pose(k).equals(estimate.atPose3(X(k)), 1e-12)


def test_a_factor_refusing_the_start_drops_the_new_keyframes_links(frames, monkeypatch):
    from scenecode_graph.errors import FactorError
    kmap = three_view_map(frames)
    inc = IncrementalMap(kmap, MappingConfig(graph=GRAPH))
    inc.add(0, [])
    real_update, real_rebuild = IncrementalMap._update, IncrementalMap._rebuild

    def refuses(self, new=None, values=None):
        if new is not None and new.size() > 2:  # the links' factors are in it
            raise FactorError("photometric factor x1->x0: the cost is not finite")
        return real_update(self, new, values)

    def rebuild(self, extra):
        if any(kind == "photometric" for kind in getattr(extra, "kinds", ())):
            raise FactorError("photometric factor x1->x0: the cost is not finite")
        return real_rebuild(self, extra)
    monkeypatch.setattr(IncrementalMap, "_update", refuses)
    monkeypatch.setattr(IncrementalMap, "_rebuild", rebuild)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reports = inc.add(1, PAIRS[1])
    assert [f.split(": ", 1)[1] for f in reports[0].faults] == [
        "a factor refused the start (photometric factor x1->x0: the cost is not finite): "
        "retried with weak priors on keyframe 1's new variables (sigma 1.0)",
        "a factor refused the start (photometric factor x1->x0: the cost is not finite): "
        "dropped keyframe 1's links"]
    assert len(caught) >= 2
    assert not any(len(inc.factors.at(i).keys()) > 1 for i in range(inc.factors.size()))
    assert np.isfinite(reports[0].errors).all() and len(reports) == 2


def test_uncertainty_from_isam2_matches_the_whole_graphs_marginals(frames):
    kmap = three_view_map(frames)
    inc, reports = grow(kmap)
    last = reports[-1][-1]
    assert last.marginals is inc.isam
    ok = update_uncertainty(kmap, last.graph, [0, 1, 2], level=2, marginals=last.marginals)
    assert all(ok.values())
    from_isam = [kmap[i].depth_std.copy() for i in (0, 1, 2)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert all(update_uncertainty(kmap, inc.factors, [0, 1, 2], level=2).values())
    # iSAM2's marginals are at its linearisation point, one Gauss-Newton step from the
    # estimate that gtsam.Marginals linearises at: 0.2 % apart (measured)
    for i, std in enumerate(from_isam):
        np.testing.assert_allclose(std, kmap[i].depth_std, rtol=5e-3, atol=1e-6)


def test_slam_refine_then_more_frames_rebuilds_isam2_at_the_refined_map(monkeypatch):
    from scenecode_graph.data.synthetic import held_out_seed
    from scenecode_graph.oracle import OracleDecoder
    from scenecode_graph.slam import SemanticSlam, SlamConfig
    seq = list(SyntheticSequence(seed=held_out_seed(1), num_frames=16, width=128, height=96,
                                 baseline="small"))
    slam = SemanticSlam(OracleDecoder(), SlamConfig(backend="isam2"))
    for f in seq[:9]:
        slam.process(f)
    assert len(slam.kmap) >= 2 and slam.incremental.keyframes == slam.kmap.indices
    slam.refine()
    assert slam.incremental.stale
    refined = gtsam.Values(slam.kmap.values)
    rebuilt_at = []
    real_rebuild = IncrementalMap._rebuild

    def spy(self, extra):
        rebuilt_at.append(gtsam.Values(self.kmap.values))
        return real_rebuild(self, extra)
    monkeypatch.setattr(IncrementalMap, "_rebuild", spy)
    reports = [slam.process(f) for f in seq[9:]]
    assert any(r.is_keyframe for r in reports) and not slam.incremental.stale
    assert slam.incremental.keyframes == slam.kmap.indices
    # rebuilt once, at the refined map (not at iSAM2's own older estimate)
    assert len(rebuilt_at) == 1
    for key in refined.keys():
        a, b = value_at(refined, key), value_at(rebuilt_at[0], key)
        assert (a.equals(b, 0) if isinstance(a, gtsam.Pose3) else np.array_equal(a, b))
    estimate = slam.incremental.isam.calculateEstimate()
    for k in slam.kmap.indices:
        assert slam.kmap.pose(k).equals(estimate.atPose3(X(k)), 1e-12)


@pytest.mark.parametrize("rgbd, semantic_code", [(True, 8), (False, 0)])
def test_slam_incremental_backend_in_rgbd_mode_and_without_semantics(rgbd, semantic_code):
    from scenecode_graph.data.synthetic import held_out_seed
    from scenecode_graph.evaluation import evaluate_run
    from scenecode_graph.oracle import OracleDecoder
    from scenecode_graph.slam import SemanticSlam, SlamConfig
    seq = list(SyntheticSequence(seed=held_out_seed(1), num_frames=12, width=128, height=96,
                                 baseline="small"))
    slam = SemanticSlam(OracleDecoder(semantic_code=semantic_code),
                        SlamConfig(backend="isam2", rgbd=rgbd))
    reports = [slam.process(f) for f in seq]
    kinds = Counter(slam.incremental.factors.kinds)
    n = len(slam.kmap)
    assert n >= 2
    assert kinds["depth"] == (n if rgbd else 0)
    assert kinds["semantic"] == 0 if not semantic_code else kinds["semantic"] > 0
    for r in reports:
        assert [s.stage for s in r.mapping] in ([], ["geometry"] if not semantic_code
                                                else ["geometry", "joint"])
        assert all(s.faults == [] for s in r.mapping)
    m = evaluate_run(slam.kmap, slam.trajectory, {f.index: f for f in seq}, 1.0, len(seq))
    assert m["depth_abs_rel_optimised"] < 0.5 * m["depth_abs_rel_zero_code"]
    # without a semantic code the labels are the oracle network's S0: fused = zero code
    assert m["miou_fused"] is not None
    if not semantic_code:
        assert m["miou_fused"] == m["miou_zero_code"]
    else:  # the oracle's true codes explain every view: fusing finds them (1.0 against 0.91)
        assert m["miou_fused"] > m["miou_zero_code"] + 0.05


def test_a_marginal_the_solver_cannot_give_leaves_that_keyframes_maps(frames):
    kmap = three_view_map(frames)
    inc, reports = grow(kmap, iterations=2)
    kmap[1].depth_std = np.full((2, 2), 7.0)  # a map from before

    class Missing:
        def marginalCovariance(self, key):
            if gtsam.Symbol(key).index() == 1:
                raise RuntimeError("Requested variable 'd1' is not in this iSAM2")
            return inc.isam.marginalCovariance(key)
    with pytest.warns(UserWarning, match="keyframe 1: marginal unavailable"):
        ok = update_uncertainty(kmap, inc.factors, [0, 1, 2], level=2, marginals=Missing())
    assert ok == {0: True, 1: False, 2: True}
    assert (kmap[1].depth_std == 7.0).all()


def test_an_update_that_ends_above_its_start_is_reported(frames, monkeypatch):
    """Within the divergence limit (10x) an iterate is kept, as iSAM2 continues from it; one
    that leaves the stage worse than it started is a fault, not a silent result."""
    kmap = three_view_map(frames, cs=0)
    inc = IncrementalMap(kmap, MappingConfig(graph=GRAPH, solver=SolverConfig(max_iterations=3)))
    inc.add(0, [])
    errors = iter([1.0, 5.0, 5.0, 5.0])  # the start, then a five-fold rise that stays
    monkeypatch.setattr(IncrementalMap, "_error", staticmethod(lambda g, v: next(errors)))
    with pytest.warns(UserWarning, match="ended above its start"):
        report = inc.add(1, PAIRS[1])[0]
    assert report.errors == [1.0, 5.0, 5.0]
    assert report.faults == ["keyframe 1, geometry: ended above its start (error 5, start 1)"]
