"""How the builders wire their inputs into the factors, on known truth: which depth masks the
semantic factors' occluded points (graph builder and code fusion), which tolerance the
element-wise fusion's depth test uses, which sigma the semantic code prior gets, that a fixed
keyframe's semantic code is held, at which code the depth std is taken, and that tracking
reports the fraction of the keyframe that lands in the frame."""
import gtsam
import numpy as np
import pytest

from factors import FixedAssociationSemanticFactor
from scenecode_graph import graph_builder, label_fusion
from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.geometry import correspondences, relative_pose
from scenecode_graph.graph_builder import GraphConfig, build_graph
from scenecode_graph.keyframes import KeyframeMap
from scenecode_graph.keys import D, S
from scenecode_graph.label_fusion import FusionConfig, FusionView, code_fusion, elementwise_fusion
from scenecode_graph.linear_decoding import proximity_to_depth, softmax
from scenecode_graph.mapping import MappingConfig, optimise_map
from scenecode_graph.oracle import oracle_decoding
from scenecode_graph.solver import SolverConfig
from scenecode_graph.tracking import Tracker
from scenecode_graph.uncertainty import update_uncertainty

W, H = 64, 48


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticSequence(seed=5, num_frames=2, width=W, height=H, baseline="small"))


def oracle_map(frames, rng, cs=4):
    """Two keyframes at their true poses whose zero depth code decodes the true depth."""
    kmap = KeyframeMap()
    for i, f in enumerate(frames[:2]):
        kmap.add(f, oracle_decoding(f, rng, np.zeros(4), rng.normal(size=cs)), f.pose, index=i)
    return kmap


def recording(monkeypatch, module):
    """Replace ``module``'s FixedAssociationSemanticFactor by a subclass that records each
    factor built (GTSAM hands back a bare CustomFactor, without its residual)."""
    made = []

    class Recorded(FixedAssociationSemanticFactor):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)
    monkeypatch.setattr(module, "FixedAssociationSemanticFactor", Recorded)
    return made


def landing(camera, depth_a, pose_a, pose_b):
    """Where A's pixels land in B (u, HxW) and which land in B's image, from A's true depth."""
    uv, _, valid = correspondences(camera, depth_a, relative_pose(pose_a, pose_b), camera)
    return uv[..., 0], valid


def test_the_semantic_stage_masks_the_points_keyframe_b_hides(frames, monkeypatch):
    """The semantics stage's fixed-association factor a -> b takes b's current depth as its
    occluder: with keyframe 1's surface twice as close in the left half of its image, A's
    points that land there lie behind it and get weight 0; those landing in the right half,
    where both depths are true, keep weight 1."""
    kmap = oracle_map(frames, np.random.default_rng(0))
    depth = kmap.depth

    def nearer(i, level=0, zero_code=False):  # keyframe 1: left half at half the depth
        d = depth(i, level, zero_code)
        if i == 1:
            d = d.copy()
            d[:, : d.shape[1] // 2] *= 0.5
        return d
    monkeypatch.setattr(kmap, "depth", nearer)
    made = recording(monkeypatch, graph_builder)
    L = 1
    graph = build_graph(kmap, [(0, 1)], "semantics", GraphConfig(level=L))
    assert list(graph.kinds).count("semantic_fixed") == 1 and len(made) == 1
    cam = kmap[0].level(L).camera
    u, valid = landing(cam, depth(0, L), kmap.pose(0), kmap.pose(1))
    half = cam.shape[1] / 2
    hidden = valid & (u < half - 1.5)  # clear of the edge of the nearer half (bilinear lookup)
    seen = valid & (u > half + 1.5)
    assert hidden.sum() > 0.2 * hidden.size and seen.sum() > 0.2 * seen.size
    weight = made[0].residual.weight.reshape(cam.shape)
    assert np.all(weight[hidden] == 0.0)
    assert np.all(weight[seen] == 1.0)
    assert np.all(weight[~valid] == 0.0)


def _views_with_a_nearer_half(frames, seed, factor):
    """Fusion views of ``frames`` from oracle decodings (seeded), with view 1's true depth
    scaled by ``factor`` in its left half: a surface nearer than the truth there."""
    rng = np.random.default_rng(seed)
    views = []
    for i, f in enumerate(frames):
        depth = f.depth.astype(float)
        if i == 1:
            depth[:, : W // 2] *= factor
        views.append(FusionView(oracle_decoding(f, rng, np.zeros(4), rng.normal(size=4)),
                                depth, f.pose))
    return views


def test_code_fusion_masks_the_points_a_nearer_surface_hides_in_the_other_view(
        frames, monkeypatch):
    """Code fusion's factor 0 -> 1 takes view 1's depth (at the factors' level) as its
    occluder: where view 1 sees a surface at half the true depth (its left half), the
    reference's points that land there get weight 0; where it sees the true surface, 1."""
    views = _views_with_a_nearer_half(frames, 1, 0.5)
    made = recording(monkeypatch, label_fusion)
    config = FusionConfig(level=1)
    code_fusion(views, config)
    assert len(made) == 2  # 0 -> 1 and 1 -> 0
    cam = views[0].levels[1].camera
    u, valid = landing(cam, config.level_depth(views[0].depth), views[0].pose, views[1].pose)
    half = cam.shape[1] / 2
    hidden = valid & (u < half - 1.5)
    seen = valid & (u > half + 1.5)
    assert hidden.sum() > 0.2 * hidden.size and seen.sum() > 0.2 * seen.size
    weight = made[0].residual.weight.reshape(cam.shape)
    assert np.all(weight[hidden] == 0.0)
    # block-mean depths leave holes at depth edges (they hide the points nearest them): most
    # of the points on the true surface are kept
    assert weight[seen].mean() > 0.9


def test_elementwise_fusion_uses_its_occlusion_tolerance(frames):
    """A surface in view 1 only 10 % nearer than the truth (its left half) fails the depth test
    at a tolerance of 0.05 (those reference pixels keep their own probabilities) and passes
    it at 0.2 (they are multiplied by view 1's); where view 1 sees the true surface both
    tolerances fuse."""
    views = _views_with_a_nearer_half(frames, 2, 0.9)
    single = softmax(views[0].levels[0].logits0)
    # the reference pixels that land on the surface view 1 truly sees there (within 2 %: clear
    # of depth edges, where the nearest pixel may see another surface)
    uv, _, valid = correspondences(views[0].levels[0].camera, views[0].depth,
                                   relative_pose(views[0].pose, views[1].pose),
                                   views[1].levels[0].camera, frames[1].depth.astype(float),
                                   occlusion_tolerance=0.02)
    u = uv[..., 0]
    nearer = valid & (u < W / 2 - 1)  # the nearest pixel is in the nearer half
    true = valid & (u > W / 2 + 1)
    assert nearer.sum() > 0.2 * nearer.size and true.sum() > 0.2 * true.size

    def fused_pixels(tol):  # which reference pixels the fusion changed
        fused = elementwise_fusion(views, "multiplication", tol)
        return np.abs(fused - single).sum(-1) > 1e-9
    strict, loose = fused_pixels(0.05), fused_pixels(0.2)
    assert not strict[nearer].any()
    assert loose[nearer].mean() > 0.95
    assert strict[true].mean() > 0.9 and loose[true].mean() > 0.9


@pytest.mark.parametrize("stage", ["semantics", "joint"])
def test_the_semantic_code_prior_has_the_semantic_prior_sigma(frames, stage):
    """The zero-code prior on S(i) is 0.5 |c|^2 / semantic_prior_sigma^2 at a code c, and the
    one on D(i) the same with depth_prior_sigma: set apart here, so that one sigma standing in
    for the other shows."""
    rng = np.random.default_rng(3)
    kmap = oracle_map(frames, rng)
    config = GraphConfig(level=2, depth_prior_sigma=0.3, semantic_prior_sigma=0.05)
    graph = build_graph(kmap, [(0, 1), (1, 0)], stage, config, gauge=0)
    values = gtsam.Values(kmap.values)
    codes = {}
    for i in (0, 1):
        codes[S(i)], codes[D(i)] = rng.normal(size=4), rng.normal(size=4)
        values.update(S(i), codes[S(i)])
        values.update(D(i), codes[D(i)])
    sigma = {S(0): 0.05, S(1): 0.05, D(0): 0.3, D(1): 0.3}
    priors = {}
    for k, kind in enumerate(graph.kinds):
        if kind == "code_prior":
            [key] = graph.at(k).keys()
            priors[key] = graph.at(k)
    expected_keys = {S(0), S(1)} | ({D(0), D(1)} if stage == "joint" else set())
    assert set(priors) == expected_keys
    for key, factor in priors.items():
        c = codes[key]
        assert factor.error(values) == pytest.approx(0.5 * c @ c / sigma[key] ** 2, rel=1e-12)


def test_a_fixed_keyframes_semantic_code_is_held(frames):
    """A keyframe listed in ``fixed`` gets a 'fixed' prior on its semantic code in the
    semantics stage, and the stage leaves that code where it was (its zero-code prior and
    the semantic factors would pull it), while the other keyframe's code moves."""
    rng = np.random.default_rng(4)
    kmap = oracle_map(frames, rng)
    start = 0.5 * rng.normal(size=4)
    kmap.values.update(S(0), start)  # away from zero: the code prior pulls it too
    pairs = [(0, 1), (1, 0)]
    graph = build_graph(kmap, pairs, "semantics", GraphConfig(level=2), fixed=[0])
    assert graph.held == [0]
    held = [list(graph.at(k).keys()) for k, kind in enumerate(graph.kinds) if kind == "fixed"]
    assert held == [[S(0)]]  # only the semantic code varies in this stage
    before = kmap.semantic_code(1).copy()
    config = MappingConfig(stages=("semantics",), graph=GraphConfig(level=2),
                           solver=SolverConfig(max_iterations=5))
    [report] = optimise_map(kmap, pairs, config, fixed=[0])
    assert report.final_error < report.errors[0]
    np.testing.assert_allclose(kmap.semantic_code(0), start, rtol=0, atol=1e-9)
    assert np.linalg.norm(kmap.semantic_code(1) - before) > 1e-2


def test_the_depth_std_is_taken_at_the_current_depth_code(frames):
    """With the depth code away from zero, the depth std map is |dd/dp| sigma |Jp(u)| at the
    proximity of the current code (dd/dp by central differences), not at the zero code's:
    here the two differ by more than 5 % at most pixels."""
    rng = np.random.default_rng(5)
    kmap = oracle_map(frames, rng)
    kf, sigma = kmap[1], 0.3
    code = 3.0 * rng.normal(size=kf.depth_code_size)
    kmap.values.update(D(1), code)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorVector(kf.depth_key, np.zeros(kf.depth_code_size),
                                      gtsam.noiseModel.Isotropic.Sigma(kf.depth_code_size,
                                                                       sigma)))
    assert update_uncertainty(kmap, graph, [1]) == {1: True}
    dec = kf.level(0)
    spread = sigma * np.linalg.norm(dec.prox_jacobian, axis=-1)  # std of the proximity

    def closed_form(prox):
        h = 1e-7
        slope = (proximity_to_depth(prox + h) - proximity_to_depth(prox - h)) / (2 * h)
        return np.abs(slope) * spread
    prox = dec.prox0 + dec.prox_jacobian @ code
    assert 0.05 < prox.min() and prox.max() < 0.95  # inside the decodable range: no clipping
    np.testing.assert_allclose(kf.depth_std, closed_form(prox), rtol=1e-6)
    at_zero = closed_form(dec.prox0)
    assert np.mean(np.abs(kf.depth_std / at_zero - 1) > 0.05) > 0.5


def test_tracking_rejects_a_start_that_leaves_most_points_outside_the_frame():
    """Started 50 degrees of yaw away from the true pose, most of the keyframe lands outside
    the frame: the frame is rejected for it, and ``valid_fraction`` is the fraction of the
    keyframe's pixels (at its code depth) that land in the frame at the returned pose."""
    frames = list(SyntheticSequence(seed=11, num_frames=2, width=W, height=H, baseline="small"))
    rng = np.random.default_rng(0)
    code = 0.5 * rng.normal(size=8)
    levels = oracle_decoding(frames[0], rng, code, levels=4)
    start = frames[1].pose.compose(gtsam.Pose3(gtsam.Rot3.Ry(np.deg2rad(50)), np.zeros(3)))
    tracker = Tracker()
    result = tracker.track(levels, frames[0].pose, code, frames[1], start)
    cam = levels[0].camera
    _, valid = landing(cam, levels[0].depth(code), frames[0].pose, result.pose)
    assert 0 < valid.mean() < tracker.config.min_valid_fraction
    assert not result.ok
    assert "lands in the frame" in result.reason
    assert result.valid_fraction == pytest.approx(valid.mean(), abs=1e-12)
