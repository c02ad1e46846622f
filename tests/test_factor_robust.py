"""Robust weighting inside the factor: the reported error is the robust cost E = sum s_i rho(r_i),
and GTSAM's linear model of the factor agrees with E in value and gradient at the point.

(The gradient check runs with slant and occlusion weights off: those are frozen weights, not
differentiated, so the gradient of E including their variation is not what the factor models.)
"""
import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative11

from factors import GeometricFactor, PhotometricFactor, ResidualConfig, SemanticFactor
from factors.robust import huber
from factors.scene import two_views
from scenecode_graph.keys import D, S, X


def values_of(keys, variables):
    v = gtsam.Values()
    for k, x in zip(keys, variables):
        v.insert(k, x)
    return v


def robust_cost(res, variables):
    """E from scratch: raw residuals, whitening, Huber, static weights (no factor code path)."""
    state = res.prepare(res.check_variables(variables), False)
    rows = res.rows(state, slice(0, res.num_points), False)
    r = rows.r.reshape(res.num_points, -1) / res.config.sigma
    rho, _ = huber(np.linalg.norm(r, axis=1), res.config.huber)
    return float(rows.weight @ rho)


def scene_factors():
    kf_a, kf_b, T_a, T_b = two_views(11, semantic_code=4, classes=5)
    rng = np.random.default_rng(3)
    off = dict(slant_max_deg=None, occlusion_threshold=None)
    pc = ResidualConfig.default("photometric").with_(sigma=0.01, **off)
    gc = ResidualConfig.default("geometric").with_(sigma=0.2, **off)
    sc = ResidualConfig.default("semantic").with_(sigma=0.3, **off)
    cd, ca, cb = rng.normal(size=8), rng.normal(size=4), rng.normal(size=4)
    return [
        (PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), config=pc), [T_a, T_b, cd]),
        (GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), config=gc),
         [T_a, T_b, cd, rng.normal(size=8)]),
        (SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1), config=sc),
         [T_a, T_b, cd, ca, cb]),
    ]


@pytest.mark.parametrize("index", [0, 1, 2])
def test_error_and_linearisation_agree(index):
    f, variables = scene_factors()[index]
    v = values_of(f.keys(), variables)
    stats = f.evaluate(v)
    assert 0.05 < stats.inlier_ratio < 0.95  # the Huber threshold bites
    E = robust_cost(f.residual, variables)
    assert f.error(v) == pytest.approx(E, rel=1e-12) and stats.cost == pytest.approx(E)
    # the weighted rows alone would under-report: the remainder row carries the difference
    r, _, _ = f.linearize_arrays(*variables)
    assert 0.5 * r @ r < 0.99 * E
    lin = f.linearize(v)
    A, b = lin.jacobian()
    assert lin.error(gtsam.VectorValues.Zero(lin_zero(v))) == pytest.approx(E, rel=1e-12)
    assert 0.5 * b @ b == pytest.approx(E, rel=1e-12)
    grad_model = -(A.T @ b)  # gradient of 0.5|A dx - b|^2 at dx = 0
    col = 0
    for key, x in zip(f.keys(), variables):
        def cost(y, key=key):
            vv = gtsam.Values(v)
            vv.update(key, y)
            return np.array([f.error(vv)])
        num = numericalDerivative11(cost, x, 1e-6)[0]
        dof = len(num)
        got = grad_model[col:col + dof]
        assert np.linalg.norm(got - num) <= 1e-5 * np.linalg.norm(num) + 1e-9, (key, got, num)
        col += dof


def lin_zero(v):
    vv = gtsam.VectorValues()
    for k in v.keys():
        vv.insert(k, np.zeros(v.atPose3(k).localCoordinates(v.atPose3(k)).size
                              if gtsam.Symbol(k).chr() == ord("x") else v.atVector(k).size))
    return vv


def test_one_bad_pixel_does_not_down_weight_the_others():
    kf_a, kf_b, T_a, T_b = two_views(12)
    cfg = ResidualConfig.default("photometric")
    f = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), config=cfg)
    c = np.zeros(8)
    w0 = f.residual.point_weights([T_a, T_b, c])
    kf_a.intensity = kf_a.intensity.copy()
    # one gross outlier, inside [0, 1] (the factor refuses other intensities)
    kf_a.intensity[12, 16] = 1.0 if kf_a.intensity[12, 16] < 0.5 else 0.0
    g = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), config=cfg)
    w1 = g.residual.point_weights([T_a, T_b, c])
    changed = np.flatnonzero(~np.isclose(w0, w1))
    assert list(changed) == [12 * 32 + 16] and w1[changed[0]] < 0.5


def test_slant_and_occlusion_down_weight():
    kf_a, kf_b, T_a, T_b = two_views(13)
    cfg = ResidualConfig.default("geometric").with_(huber=None, slant_max_deg=None)
    zero = [T_a, T_b, np.zeros(8), np.zeros(8)]
    kf_b.prox0 = np.full(kf_b.camera.shape, 2.0 / (2.0 + 10.0))  # B sees a wall 10 m away
    far = GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), config=cfg)
    w_far = far.residual.point_weights(zero)
    kf_b.prox0 = np.full(kf_b.camera.shape, 2.0 / (2.0 + 0.5))  # ... or 0.5 m away
    near = GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), config=cfg)
    w_near = near.residual.point_weights(zero)
    valid = w_far > 0
    assert valid.sum() > 300 and np.all(w_far[valid] == 1.0)
    assert np.all(w_near[valid] == cfg.occlusion_weight)  # A's points lie behind B's surface
    # a steep ramp in A's depth is strongly slanted: its weight drops below 1
    kf_a.prox0 = np.tile(np.linspace(0.4, 0.9, 32), (24, 1)) ** 6
    pc = ResidualConfig.default("photometric").with_(huber=None)
    flat = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), config=pc.with_(slant_max_deg=None))
    slanted = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), config=pc)
    same = [T_a, T_a, np.zeros(8)]
    w_flat, w_sl = flat.residual.point_weights(same), slanted.residual.point_weights(same)
    assert np.all(w_flat[w_flat > 0] == 1.0)
    assert w_sl[w_sl > 0].min() < 0.7 and np.all(w_sl <= w_flat)


def test_slant_weight_closed_form_matches_the_cross_product_of_neighbour_points():
    from factors.warp import DepthDecoder, cross, strided_pixels
    kf, _, _, _ = two_views(14)
    index, rays = strided_pixels(kf.camera, 1)
    dec = DepthDecoder(kf.camera, kf.prox0, kf.prox_jacobian, index)
    code = np.random.default_rng(0).normal(size=8)
    got = dec.slant_weight(code, 30.0)
    depth = dec.image(code).reshape(-1)
    pts = kf.camera.rays().reshape(-1, 3)[dec.neighbours] * depth[dec.neighbours][..., None]
    n = cross(pts[1] - pts[0], pts[3] - pts[2])
    cos = np.abs((n * rays).sum(1)) / (np.linalg.norm(n, axis=1) * np.linalg.norm(rays, axis=1))
    np.testing.assert_allclose(got, np.minimum(cos / np.cos(np.deg2rad(30.0)), 1.0), atol=1e-12)
    assert 0.1 < (got < 1).mean() < 0.99


def test_huber_matches_its_closed_form_and_is_continuous_at_the_threshold():
    # written out here, not through factors.robust (robust_cost above uses huber itself)
    k = 1.5
    s = np.array([0.0, 0.3, 1.0, k, 2.0, 10.0])
    rho, w = huber(s, k)
    inside = s <= k
    np.testing.assert_allclose(rho[inside], 0.5 * s[inside] ** 2, rtol=0, atol=1e-15)
    np.testing.assert_allclose(rho[~inside], k * s[~inside] - 0.5 * k * k, rtol=1e-15)
    np.testing.assert_allclose(w, np.minimum(1.0, k / np.maximum(s, 1e-300)), rtol=1e-15)
    eps = 1e-7  # rho and its slope meet at k: no jump for LM to step across
    below, above = huber(np.array([k - eps, k + eps]), k)[0]
    assert above - below == pytest.approx(2 * eps * k, rel=1e-6)
    quadratic, ones = huber(s, None)
    np.testing.assert_allclose(quadratic, 0.5 * s ** 2)
    assert np.all(ones == 1.0)


def test_points_closer_than_min_depth_in_front_of_b_are_invalid():
    # the rule that keeps 1/z (and the Jacobians, which grow like f / z^2) bounded
    from factors.warp import strided_pixels, warp
    kf_a, kf_b, _, _ = two_views(15)
    _, rays = strided_pixels(kf_a.camera, 1)
    # B where A is: every point lands on its own pixel, at z = its depth; half of them
    # 5 mm in front of the camera, half 5 cm
    depth = np.where(np.arange(len(rays)) % 2 == 0, 0.005, 0.05)
    loose = warp(kf_b.camera, rays, depth, gtsam.Pose3(), min_depth=0.001, jacobians=True)
    near = depth < 0.01
    assert loose.valid[near].mean() > 0.9  # in view, and beyond this min_depth: kept
    np.testing.assert_allclose(loose.z[loose.valid], depth[loose.valid])
    w = warp(kf_b.camera, rays, depth, gtsam.Pose3(), min_depth=0.01, jacobians=True)
    assert np.array_equal(w.valid, loose.valid & ~near)
    # the points refused hold warp's fixed stand-ins (uv 0, z 1), never 1 / (tiny z)
    assert np.all(w.uv[~w.valid] == 0.0) and np.all(w.z[~w.valid] == 1.0)
    assert np.all(w.iz[~w.valid] == 0.0)  # and their Jacobians are zero
