"""Every Jacobian block of every factor vs gtsam.utils.numerical_derivative central differences
on Values.retract, at random poses, codes and synthetic scenes (float64, rel. error <= 1e-5).

Robust weights are frozen at the linearisation point: the numerically differentiated function is
``residual.weighted_residual(variables, weights)`` with the weights s_i w_i from
``point_weights`` at that point (validity, slant, occlusion and Huber weights all fixed), which
is exactly the function whose Jacobian the factor hands GTSAM. Points whose warped coordinate
lies within 1e-3 px of a bilinear cell border get weight 0: the interpolant has a kink there and
central differences straddling it are not a derivative.
"""
import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from factors import (CodePriorFactor, DenseFactor, DepthMeasurementFactor,
                     FixedAssociationSemanticFactor, GeometricFactor, LabelPriorFactor,
                     PhotometricFactor, ResidualConfig, SemanticFactor, TrackingResidual)
from factors.scene import two_views
from scenecode_graph.keys import D, S, X


def frozen_weights(res, variables):
    w = res.point_weights(variables)
    state = res.prepare(res.check_variables(variables), False)
    warp = state[0] if isinstance(state, tuple) and hasattr(state[0], "uv") else None
    if warp is not None:
        frac = warp.uv - np.round(warp.uv)
        w = w * (np.abs(frac) > 1e-3).all(1)
    return w


def check_blocks(factor, variables, min_valid=50):
    res = factor.residual
    w = frozen_weights(res, variables)
    assert (w > 0).sum() >= min_valid
    r, blocks, _ = factor.linearize_arrays(*variables)
    np.testing.assert_allclose(r, res.weighted_residual(variables, res.point_weights(variables)),
                               rtol=1e-12, atol=1e-12)
    # the rows of kink points are left out of both sides of the comparison
    keep = np.repeat(w > 0, res.rows_per_point)
    for i, var in enumerate(variables):
        def h(x, i=i):
            v = list(variables)
            v[i] = x
            return res.weighted_residual(v, w)
        num = numericalDerivative11(h, var, 1e-5)
        ana = blocks[i][keep]
        num = num[keep]
        assert np.linalg.norm(num) > 0
        err = np.linalg.norm(ana - num) / np.linalg.norm(num)
        assert err <= 1e-5, f"{factor.kind} block {i}: relative error {err:.2e}"


@pytest.mark.parametrize("seed", [0, 1])
def test_photometric(seed):
    kf_a, kf_b, T_a, T_b = two_views(seed)
    rng = np.random.default_rng(10 + seed)
    f = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0))
    check_blocks(f, [T_a, T_b, rng.normal(size=8)])


@pytest.mark.parametrize("seed", [0, 1])
def test_geometric(seed):
    kf_a, kf_b, T_a, T_b = two_views(seed)
    rng = np.random.default_rng(20 + seed)
    # a small sigma makes the Huber threshold bite, so the frozen weights are not all 1
    f = GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1),
                        config=ResidualConfig.default("geometric").with_(sigma=0.01))
    check_blocks(f, [T_a, T_b, rng.normal(size=8), rng.normal(size=8)])


@pytest.mark.parametrize("seed", [0, 1])
def test_semantic(seed):
    kf_a, kf_b, T_a, T_b = two_views(seed, semantic_code=5, classes=4)
    rng = np.random.default_rng(30 + seed)
    f = SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1))
    check_blocks(f, [T_a, T_b, rng.normal(size=8), rng.normal(size=5), rng.normal(size=5)])


def test_fixed_association_semantic():
    kf_a, kf_b, T_a, T_b = two_views(2, semantic_code=5, classes=4)
    rng = np.random.default_rng(40)
    f = FixedAssociationSemanticFactor(kf_a, kf_b, S(0), S(1), kf_a.depth(np.zeros(8)), T_a, T_b)
    codes = [rng.normal(size=5), rng.normal(size=5)]
    check_blocks(f, codes)
    # with B's depth: the points hidden in B drop out, and the Jacobians of the rest stay exact
    depth_b = kf_b.depth(np.zeros(8))
    depth_b[:, : depth_b.shape[1] // 2] *= 0.5  # a surface in front over half of B
    hidden = FixedAssociationSemanticFactor(kf_a, kf_b, S(0), S(1), kf_a.depth(np.zeros(8)),
                                            T_a, T_b, depth_b=depth_b)
    w, w_all = hidden.residual.point_weights(codes), f.residual.point_weights(codes)
    assert 20 < ((w_all > 0) & (w == 0)).sum() and np.all(w <= w_all)
    check_blocks(hidden, codes)


def test_label_prior():
    kf_a, _, _, _ = two_views(4, semantic_code=5, classes=4)
    rng = np.random.default_rng(45)
    # a small sigma makes the Huber threshold bite, so the frozen weights are not all 1
    f = LabelPriorFactor(kf_a, S(0), ResidualConfig.default("semantic").with_(sigma=0.02))
    c = rng.normal(size=5)
    assert (f.residual.point_weights([c]) < 1).any()
    check_blocks(f, [c])
    values = gtsam.Values()
    values.insert(S(0), np.zeros(5))
    assert f.error(values) == pytest.approx(0.0, abs=1e-12)  # the zero code's own labels
    values.update(S(0), rng.normal(size=5))
    assert f.error(values) > 0


def test_depth_measurement_worked_example():
    kf_a, kf_b, _, _ = two_views(3)
    rng = np.random.default_rng(50)
    measured = kf_a.depth(rng.normal(size=8)) + 0.05 * rng.normal(size=kf_a.camera.shape)
    measured[:3] = 0.0  # no measurement
    f = DepthMeasurementFactor(kf_a, D(0), measured)
    check_blocks(f, [rng.normal(size=8)])


def test_code_prior_matches_gtsam_prior():
    rng = np.random.default_rng(60)
    c = rng.normal(size=7)
    f = CodePriorFactor(D(0), 7, 0.5)
    check_blocks(f, [c], min_valid=7)
    ref = gtsam.PriorFactorVector(D(0), np.zeros(7), gtsam.noiseModel.Isotropic.Sigma(7, 0.5))
    values = gtsam.Values()
    values.insert(D(0), c)
    assert f.error(values) == pytest.approx(ref.error(values), rel=1e-12)
    A1, b1 = f.linearize(values).jacobian()
    A2, b2 = ref.linearize(values).jacobian()
    np.testing.assert_allclose(A1.T @ A1, A2.T @ A2, rtol=1e-12)
    np.testing.assert_allclose(A1.T @ b1, A2.T @ b2, rtol=1e-12)


def test_depth_measurement_turns_lm_into_rgbd():
    """The worked example end to end: measured depth from a known code, LM recovers the code."""
    kf_a, _, _, _ = two_views(3)
    rng = np.random.default_rng(51)
    truth = rng.normal(size=8)
    f = DepthMeasurementFactor(kf_a, D(0), kf_a.depth(truth))
    result = solve_depth_code(f)
    np.testing.assert_allclose(result.atVector(D(0)), truth, atol=1e-3)
    assert f.evaluate(result).cost < 1e-6 and f.kind == "depth"


def solve_depth_code(depth_factor, code_size=8):
    """LM on D(0) from the zero code: ``depth_factor`` and a weak code prior (it only fixes
    what the data cannot)."""
    graph = gtsam.NonlinearFactorGraph()
    graph.add(depth_factor)
    graph.add(CodePriorFactor(D(0), code_size, 100.0))
    values = gtsam.Values()
    values.insert(D(0), np.zeros(code_size))
    return gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()


@pytest.mark.parametrize("stride", [2, 3])
def test_strided_factors(stride):
    """Every other (third) pixel: the strided branch of the slant weights and of the warp."""
    kf_a, kf_b, T_a, T_b = two_views(5, semantic_code=5, classes=4)
    rng = np.random.default_rng(70 + stride)
    cd, ca, sa, sb = (rng.normal(size=n) for n in (8, 8, 5, 5))
    cfg = {k: ResidualConfig.default(k).with_(stride=stride)
           for k in ("photometric", "geometric", "semantic")}
    check_blocks(PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), cfg["photometric"]),
                 [T_a, T_b, cd], min_valid=20)
    check_blocks(GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), cfg["geometric"]),
                 [T_a, T_b, cd, ca], min_valid=20)
    check_blocks(SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1), cfg["semantic"]),
                 [T_a, T_b, cd, sa, sb], min_valid=20)


def raw_rows(factor, variables):
    res = factor.residual
    return res.rows(res.prepare(res.check_variables(variables), False),
                    slice(0, res.num_points), False)


@pytest.mark.parametrize("stride", [2, 3])
def test_strided_fixed_association_and_unary_factors(stride):
    """The strided branches of the factors that implement ``rows``: Jacobians, and the
    residuals and weights being the stride-1 ones at every stride-th pixel."""
    kf_a, kf_b, T_a, T_b = two_views(5, semantic_code=5, classes=4)
    rng = np.random.default_rng(90 + stride)
    cd, sa, sb = (rng.normal(size=n) for n in (8, 5, 5))
    measured = kf_a.depth(rng.normal(size=8)) + 0.05 * rng.normal(size=kf_a.camera.shape)
    measured[:3] = 0.0  # no measurement
    depth_a = kf_a.depth(np.zeros(8))
    sem = ResidualConfig.default("semantic")
    depth = ResidualConfig.default("depth")
    cases = [
        (lambda c: FixedAssociationSemanticFactor(kf_a, kf_b, S(0), S(1), depth_a, T_a, T_b,
                                                  config=c), sem, [sa, sb]),
        (lambda c: LabelPriorFactor(kf_a, S(0), c), sem.with_(sigma=0.02), [sa]),
        (lambda c: DepthMeasurementFactor(kf_a, D(0), measured, c), depth, [cd]),
    ]
    h, w = kf_a.camera.shape
    index = (np.arange(0, h, stride)[:, None] * w + np.arange(0, w, stride)).ravel()
    for make, cfg, variables in cases:
        f = make(cfg.with_(stride=stride))
        check_blocks(f, variables, min_valid=20)
        one, strided = raw_rows(make(cfg), variables), raw_rows(f, variables)
        m = f.residual.rows_per_point
        assert f.residual.num_points == len(index)
        np.testing.assert_array_equal(strided.weight, one.weight[index])
        np.testing.assert_allclose(strided.r.reshape(-1, m), one.r.reshape(-1, m)[index],
                                   rtol=0, atol=1e-12)


def test_strided_tracking_pose_block():
    """Tracking's pose block is the full photometric factor's X(b) block, at stride 2 too."""
    kf_a, kf_b, T_a, T_b = two_views(5)
    code = np.random.default_rng(95).normal(size=8)
    cfg = ResidualConfig.default("photometric").with_(stride=2)
    full = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), cfg)
    track = DenseFactor(TrackingResidual(kf_a, kf_b, T_a, code, X(1), cfg))
    r_f, blocks_f, E_f = full.linearize_arrays(T_a, T_b, code)
    r_t, (block_t,), E_t = track.linearize_arrays(T_b)
    assert track.residual.num_points == 16 * 12 and E_t == pytest.approx(E_f, rel=1e-12)
    np.testing.assert_allclose(r_t, r_f, rtol=0, atol=1e-12)
    np.testing.assert_allclose(block_t, blocks_f[1], rtol=0,
                               atol=1e-12 * np.abs(blocks_f[1]).max())
    H_f, g_f, _ = full.normal_equations(T_a, T_b, code)
    H_t, g_t, _ = track.normal_equations(T_b)
    np.testing.assert_allclose(H_t, H_f[6:12, 6:12], rtol=1e-10, atol=1e-12 * np.abs(H_t).max())
    np.testing.assert_allclose(g_t, g_f[6:12], rtol=1e-10, atol=1e-12 * np.abs(g_t).max())
    check_blocks(track, [T_b], min_valid=20)


@pytest.mark.parametrize("kind", ["photometric", "semantic"])
def test_occlusion_depth(kind):
    """With B's depth given, occluded points get the occlusion weight, in the
    photometric and the full semantic factor alike; the Jacobians stay exact."""
    kf_a, kf_b, T_a, T_b = two_views(6, semantic_code=5, classes=4)
    rng = np.random.default_rng(80)
    code = rng.normal(size=8)
    depth_b = kf_b.depth(rng.normal(size=8))
    depth_b[:, : depth_b.shape[1] // 2] *= 0.5  # a surface in front over half of B
    cfg = ResidualConfig.default(kind).with_(occlusion_threshold=0.1, occlusion_weight=0.1)
    if kind == "photometric":
        def make(**kw):
            return PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), cfg, **kw)
        values = [T_a, T_b, code]
    else:
        def make(**kw):
            return SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1), cfg, **kw)
        values = [T_a, T_b, code, rng.normal(size=5), rng.normal(size=5)]
    f, plain = make(depth_b=depth_b), make()
    w, w_plain = f.residual.point_weights(values), plain.residual.point_weights(values)
    hidden = (w > 0) & (w < w_plain)
    assert hidden.sum() > 20  # some points are down-weighted ...
    np.testing.assert_allclose(w[hidden], 0.1 * w_plain[hidden], rtol=1e-9)  # ... by 0.1
    assert f.error(_values(f, values)) < plain.error(_values(plain, values))
    check_blocks(f, values)
    f.residual.set_depth_b(np.full_like(depth_b, 1e3))  # nothing in front: the plain weights
    np.testing.assert_allclose(f.residual.point_weights(values), w_plain)
    assert f.error(_values(f, values)) == pytest.approx(plain.error(_values(plain, values)))
    f.residual.set_depth_b(None)  # and off again
    np.testing.assert_allclose(f.residual.point_weights(values), w_plain)


def _values(factor, values) -> gtsam.Values:
    out = gtsam.Values()
    for key, v in zip(factor.keys(), values):
        if isinstance(v, gtsam.Pose3):
            out.insert(key, v)
        else:
            out.insert(key, np.asarray(v, float))
    return out
