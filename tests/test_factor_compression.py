"""The compressed factor (n + 1 rows) is exactly the full one (one row per pixel): same linear
systems, same errors, same LM iterates; rank deficiency gives a zero factor; caching; stride."""
import gtsam
import numpy as np
import pytest

from factors import (CodePriorFactor, GeometricFactor, ImageView, PhotometricFactor,
                     ResidualConfig, SemanticFactor)
from factors.scene import two_views
from scenecode_graph.keys import D, S, X


def build(compress, scene):
    kf_a, kf_b, T_a, T_b = scene
    g, fs = gtsam.NonlinearFactorGraph(), []
    pc = ResidualConfig.default("photometric").with_(compress=compress, chunk_rows=200)
    gc = ResidualConfig.default("geometric").with_(compress=compress, chunk_rows=200)
    fs.append(PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), config=pc))
    fs.append(PhotometricFactor(kf_b, kf_a, X(1), X(0), D(1), config=pc))
    fs.append(GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), config=gc))
    for f in fs:
        g.add(f)  # the graph alone keeps the factor working; fs keeps the Python object
    for i in range(2):
        g.add(CodePriorFactor(D(i), 8, 1.0))
    g.add(gtsam.PriorFactorPose3(X(0), T_a, gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    return g, fs


def initial(scene):
    _, _, T_a, T_b = scene
    v = gtsam.Values()
    v.insert(X(0), T_a)
    v.insert(X(1), T_b.retract(np.array([0.01, -0.01, 0.005, 0.02, -0.01, 0.01])))
    rng = np.random.default_rng(7)
    v.insert(D(0), 0.3 * rng.normal(size=8))
    v.insert(D(1), 0.3 * rng.normal(size=8))
    return v


def normal_eq(factor, values):
    A, b = factor.linearize(values).jacobian()
    return A.T @ A, A.T @ b, 0.5 * b @ b


def test_identical_linear_systems_errors_and_lm_iterates():
    scene = two_views(4)
    (full, ffs), (comp, cfs) = build(False, scene), build(True, scene)
    v = initial(scene)
    # the error-only path first (LM's trial points), before any linearisation is cached: a
    # factor's error after its linearize at the same values would be the cached one
    errors = [(ff.error(v), fc.error(v)) for ff, fc in zip(ffs, cfs)]
    assert all(fc.residual._cache[1].blocks is None for fc in cfs)  # no Jacobians computed yet
    for (ff, fc), (eff, efc) in zip(zip(ffs, cfs), errors):
        assert fc.dim() == ff.residual.num_dof + 1 < ff.dim()
        Hf, gf, ef = normal_eq(ff, v)
        Hc, gc, ec = normal_eq(fc, v)
        scale = np.abs(Hf).max()
        np.testing.assert_allclose(Hc, Hf, rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(gc, gf, rtol=0, atol=1e-10 * scale)
        assert ec == pytest.approx(ef, rel=1e-12) and efc == pytest.approx(ec, rel=1e-12)
        assert eff == pytest.approx(ef, rel=1e-12)
    assert sum(efc for _, efc in errors) == pytest.approx(sum(eff for eff, _ in errors),
                                                          rel=1e-12)
    assert comp.error(v) == pytest.approx(full.error(v), rel=1e-12)
    params = gtsam.LevenbergMarquardtParams()
    opt_f = gtsam.LevenbergMarquardtOptimizer(full, v, params)
    opt_c = gtsam.LevenbergMarquardtOptimizer(comp, v, params)
    e0 = full.error(v)
    for _ in range(4):
        opt_f.iterate()
        opt_c.iterate()
        vf, vc = opt_f.values(), opt_c.values()
        for k in (X(0), X(1)):
            np.testing.assert_allclose(vc.atPose3(k).matrix(), vf.atPose3(k).matrix(),
                                       atol=1e-8)
        for k in (D(0), D(1)):
            np.testing.assert_allclose(vc.atVector(k), vf.atVector(k), atol=1e-8)
        assert opt_c.error() == pytest.approx(opt_f.error(), rel=1e-9)
    assert opt_c.error() < e0


def test_no_overlap_gives_zero_factor():
    kf_a, kf_b, T_a, _ = two_views(5)
    away = T_a.compose(gtsam.Pose3(gtsam.Rot3.Ry(np.pi), np.zeros(3)))  # looks the other way
    f = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0))
    v = gtsam.Values()
    v.insert(X(0), T_a)
    v.insert(X(1), away)
    v.insert(D(0), np.zeros(8))
    stats = f.evaluate(v)
    assert stats.num_valid == 0 and stats.cost == 0.0
    A, b = f.linearize(v).jacobian()
    assert A.shape == (f.dim(), 20) and not A.any() and not b.any()


def test_textureless_view_is_rank_deficient_but_exact():
    kf_a, kf_b, T_a, T_b = two_views(6)
    flat = ImageView(kf_b.camera, np.full(kf_b.camera.shape, 0.4))
    f = PhotometricFactor(kf_a, flat, X(0), X(1), D(0))
    c = np.zeros(8)
    H, g, E = f.normal_equations(T_a, T_b, c)
    assert np.allclose(H, 0) and np.allclose(g, 0) and E > 0
    e, blocks = f.compressed_arrays(T_a, T_b, c)
    assert len(e) == 21 and 0.5 * e @ e == pytest.approx(E, rel=1e-12)
    # partly textured: B is a horizontal ramp, so motion along v is invisible (H singular)
    ramp = ImageView(kf_b.camera, np.tile(np.linspace(0, 1, kf_b.camera.width),
                                          (kf_b.camera.height, 1)))
    f = PhotometricFactor(kf_a, ramp, X(0), X(1), D(0))
    H, g, E = f.normal_equations(T_a, T_b, c)
    e, blocks = f.compressed_arrays(T_a, T_b, c)
    R = np.hstack(blocks)
    assert np.linalg.matrix_rank(H, tol=1e-9 * np.abs(H).max()) < 20
    np.testing.assert_allclose(R.T @ R, H, atol=1e-9 * np.abs(H).max())
    np.testing.assert_allclose(R.T @ e, g, atol=1e-9 * np.abs(H).max())
    assert 0.5 * e @ e == pytest.approx(E, rel=1e-12)


def test_linearisation_is_cached_while_variables_are_unchanged():
    kf_a, kf_b, T_a, T_b = two_views(7)
    f = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0))
    calls = []
    orig = f.residual.prepare
    f.residual.prepare = lambda *a: calls.append(a[1]) or orig(*a)
    v = initial((kf_a, kf_b, T_a, T_b))
    f.linearize(v)
    f.linearize(v)
    f.error(v)
    assert calls == [True]
    v.update(D(0), v.atVector(D(0)) + 0.01)
    f.error(v)
    f.error(v)
    f.linearize(v)
    assert calls == [True, False, True]


def test_stride_subsamples_pixels():
    kf_a, kf_b, T_a, T_b = two_views(8, semantic_code=3, classes=4)
    for stride, n in ((1, 32 * 24), (2, 16 * 12), (3, 11 * 8)):
        cfg = ResidualConfig.default("semantic").with_(stride=stride)
        f = SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1), config=cfg)
        assert f.residual.num_points == n and f.residual.rows_per_point == 4


def test_pyramid_level_is_the_decoding_given():
    kf_a, kf_b, T_a, T_b = two_views(9)
    f0 = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0))
    f1 = PhotometricFactor(kf_a.downsampled(), kf_b.downsampled(), X(0), X(1), D(0))
    assert f1.residual.num_points * 4 == f0.residual.num_points
    H0, g0, E0 = f0.normal_equations(T_a, T_b, np.zeros(8))
    H1, g1, E1 = f1.normal_equations(T_a, T_b, np.zeros(8))
    assert H1.shape == H0.shape and 0 < E1 < E0  # same variables, a quarter of the pixels


def test_semantic_compressed_equals_full():
    """Several rows per point (one per class): the compressed form is still the full one."""
    kf_a, kf_b, T_a, T_b = two_views(11, semantic_code=5, classes=4)
    v = initial((kf_a, kf_b, T_a, T_b))
    rng = np.random.default_rng(12)
    v.insert(S(0), rng.normal(size=5))
    v.insert(S(1), rng.normal(size=5))
    forms = [SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1),
                            ResidualConfig.default("semantic").with_(compress=c, chunk_rows=150))
             for c in (False, True)]
    (Hf, gf, ef), (Hc, gc, ec) = (normal_eq(f, v) for f in forms)
    scale = np.abs(Hf).max()
    np.testing.assert_allclose(Hc, Hf, rtol=0, atol=1e-10 * scale)
    np.testing.assert_allclose(gc, gf, rtol=0, atol=1e-10 * scale)
    assert ec == pytest.approx(ef, rel=1e-12) and forms[1].dim() < forms[0].dim()
