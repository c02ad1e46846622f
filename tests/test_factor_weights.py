"""The static per-point weights the factors hand the reduction, against known truth: B's
proximity leaving (MIN_PROXIMITY, 1) in the geometric factor, missing measurements in the
depth factor, the fixed-association factor's default occlusion threshold, and the geometric
factor's slant weight. A weight that should be 0 but is not still gives finite residuals and
exact Jacobians, so the Jacobian and residual tests pass without these."""
import dataclasses

import numpy as np
import pytest

from factors import (DepthMeasurementFactor, FixedAssociationSemanticFactor,
                     GeometricFactor, ResidualConfig)
from factors.scene import two_views
from factors.warp import DepthDecoder, strided_pixels
from scenecode_graph.geometry import bilinear, correspondences, relative_pose
from scenecode_graph.keys import D, S, X
from scenecode_graph.linear_decoding import MIN_PROXIMITY, depth_to_proximity, proximity_to_depth
from test_factor_checks import plane_seen_by_two_views
from test_factor_jacobians import solve_depth_code
from test_factor_robust import values_of

PLAIN = dict(huber=None, slant_max_deg=None, occlusion_threshold=None)


def test_geometric_drops_points_where_b_proximity_leaves_the_valid_range():
    """Where B's interpolated proximity is >= 1 (at or behind B's camera) or <= MIN_PROXIMITY
    (beyond ~2 km), D_B[w] is no depth: those points get weight 0, the others weight 1 (no
    Huber, slant or occlusion), and the error is the plain sum over the valid points only.
    Kept with weight 1, such a point's residual is finite (a negative depth, or ~4 km), so
    only the weight shows the difference."""
    kf_a, kf_b, T_a, T_b = two_views(31)
    h, w = kf_b.camera.shape
    prox0 = np.full((h, w), float(depth_to_proximity(2.5)))
    prox0[:, :8] = 1.3  # "in front of the camera": proximity_to_depth gives -0.46 m
    prox0[:, 22:] = 5e-4  # below MIN_PROXIMITY: 4000 m
    kf_b = dataclasses.replace(kf_b, prox0=prox0)
    cfg = ResidualConfig.default("geometric").with_(**PLAIN)
    f = GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), cfg)
    code_a = np.random.default_rng(31).normal(size=8)
    code_b = np.zeros(8)
    variables = [T_a, T_b, code_a, code_b]
    # the reference: the geometry module's correspondences, B's proximity interpolated there
    uv, z, valid = correspondences(kf_a.camera, kf_a.depth(code_a), relative_pose(T_a, T_b),
                                   kf_b.camera)
    uv, z, valid = uv.reshape(-1, 2), z.ravel(), valid.ravel()
    p = bilinear(kf_b.proximity(code_b), uv)[0]
    in_range = (p > MIN_PROXIMITY) & (p < 1.0)
    expected = valid & in_range
    assert (valid & (p >= 1.0)).sum() > 50 and (valid & (p <= MIN_PROXIMITY)).sum() > 50
    assert expected.sum() > 150
    weights = f.residual.point_weights(variables)
    np.testing.assert_array_equal(weights, expected.astype(float))
    r = proximity_to_depth(p[expected]) - z[expected]
    E = 0.5 * float(r @ r) / cfg.sigma ** 2
    v = values_of(f.keys(), variables)
    assert np.isfinite(f.error(v)) and f.error(v) == pytest.approx(E, rel=1e-10)
    H, g, cost = f.normal_equations(*variables)
    assert np.all(np.isfinite(H)) and np.all(np.isfinite(g)) and cost == pytest.approx(E)


def test_depth_measurement_drops_pixels_without_a_measurement():
    """A measured depth <= 0 means "no measurement": those pixels get weight exactly 0, every
    measured pixel weight 1 (at the true code the residual is 0, inside Huber). With 30 % of
    the pixels unmeasured, LM still recovers the code the measurements came from; counted as
    measurements of depth 0 (or -1 m), they would pull the code towards them."""
    kf_a, _, _, _ = two_views(3)
    rng = np.random.default_rng(52)
    truth = rng.normal(size=8)
    measured = kf_a.depth(truth)
    missing = rng.random(measured.shape) < 0.3
    measured[missing] = np.where(rng.random(missing.sum()) < 0.5, 0.0, -1.0)
    f = DepthMeasurementFactor(kf_a, D(0), measured)
    missing = missing.ravel()
    assert 0.25 < missing.mean() < 0.35
    weights = f.residual.point_weights([truth])
    np.testing.assert_array_equal(weights, (~missing).astype(float))
    # away from the truth too: the missing pixels stay at exactly 0, the others do not
    weights = f.residual.point_weights([np.zeros(8)])
    assert np.all(weights[missing] == 0.0) and np.all(weights[~missing] > 0.0)
    result = solve_depth_code(f)
    np.testing.assert_allclose(result.atVector(D(0)), truth, atol=1e-3)
    assert f.evaluate(result).cost < 1e-6
    assert f.evaluate(result).num_valid == (~missing).sum()


def test_fixed_association_default_occlusion_threshold_is_ten_percent():
    """With ``occlusion_threshold`` None the fixed-association factor drops points lying
    behind depth_b by more than 10 % (documented in ResidualConfig): a point 20 % behind B's
    surface (depth_b = z / 1.2) is dropped, one 5 % behind (z / 1.05) is kept. A plane seen by
    both views gives depth_b consistent with depth_a, then scaled by band."""
    kf_a, kf_b, T_a, T_b, depth_a, plane_b = plane_seen_by_two_views()
    cam = kf_a.camera
    h, w = cam.shape
    left = np.arange(w) < w // 2
    depth_b = plane_b / np.where(left, 1.2, 1.05)[None, :]
    uv, z, valid = correspondences(cam, depth_a, relative_pose(T_a, T_b), cam)
    uv, z, valid = uv.reshape(-1, 2), z.ravel(), valid.ravel()
    # the plane's own depth in B matches z (bilinear on a smooth plane: within 1 %)
    ratio = z[valid] / bilinear(plane_b, uv[valid])[0]
    assert np.abs(ratio - 1).max() < 0.01
    behind = valid & (uv[:, 0] < w // 2 - 2)  # in the z / 1.2 band, away from its border
    slightly = valid & (uv[:, 0] > w // 2 + 1)  # in the z / 1.05 band
    assert behind.sum() > 500 and slightly.sum() > 500

    def weight(threshold):
        cfg = ResidualConfig.default("semantic").with_(occlusion_threshold=threshold)
        return FixedAssociationSemanticFactor(kf_a, kf_b, S(0), S(1), depth_a, T_a, T_b,
                                              depth_b=depth_b, config=cfg).residual.weight

    assert ResidualConfig.default("semantic").occlusion_threshold is None
    default = weight(None)
    assert np.all(default[behind] == 0.0) and np.all(default[slightly] == 1.0)
    assert np.all(default[~valid] == 0.0)
    np.testing.assert_array_equal(default, weight(0.1))  # None means 0.1
    loose = weight(0.3)  # an explicit threshold above 20 % keeps both bands
    assert np.all(loose[behind] == 1.0) and np.all(loose[slightly] == 1.0)


def test_geometric_slant_weight():
    """A steep ramp in A's depth is strongly slanted: the geometric factor's point weights drop
    below 1, by exactly the depth decoder's slant weight (slant_max_deg 80, the default), as in
    the photometric factor; without slant_max_deg they are 1."""
    kf_a, kf_b, T_a, _ = two_views(13)
    h, w = kf_a.camera.shape
    kf_a = dataclasses.replace(kf_a, prox0=np.tile(np.linspace(0.4, 0.9, w), (h, 1)) ** 6)
    cfg = ResidualConfig.default("geometric").with_(huber=None, occlusion_threshold=None)
    assert cfg.slant_max_deg == 80.0
    flat = GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), cfg.with_(slant_max_deg=None))
    slanted = GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), cfg)
    code = np.zeros(8)
    same = [T_a, T_a, code, np.zeros(8)]
    w_flat, w_sl = flat.residual.point_weights(same), slanted.residual.point_weights(same)
    valid = w_flat > 0
    assert valid.sum() > 600 and np.all(w_flat[valid] == 1.0)
    index, _ = strided_pixels(kf_a.camera, 1)
    slant = DepthDecoder(kf_a.camera, kf_a.prox0, kf_a.prox_jacobian, index).slant_weight(
        code, 80.0)
    assert 0.1 < (slant[valid] < 1).mean() and slant[valid].min() < 0.7
    np.testing.assert_allclose(w_sl, w_flat * slant, rtol=0, atol=1e-12)
