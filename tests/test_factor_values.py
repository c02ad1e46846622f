"""The two-view factors' residuals against an independent computation from the geometry module
(``correspondences`` + ``bilinear``): a wrong sign or a swapped relative pose would pass the
Jacobian tests, which differentiate the factor's own residual, but not these. Also the
``rows(jacobians=True)`` path that fast-path factors inherit, and its agreement with the
linearisation GTSAM gets."""
import numpy as np
import pytest

from factors import GeometricFactor, PhotometricFactor, ResidualConfig, SemanticFactor
from factors.scene import two_views
from scenecode_graph.geometry import bilinear, correspondences, relative_pose
from scenecode_graph.keys import D, S, X
from scenecode_graph.linear_decoding import proximity_to_depth, softmax

PLAIN = dict(huber=None, slant_max_deg=None, occlusion_threshold=None)


def scene(seed):
    kf_a, kf_b, T_a, T_b = two_views(seed, semantic_code=5, classes=4)
    rng = np.random.default_rng(100 + seed)
    codes = [0.5 * rng.normal(size=n) for n in (8, 8, 5, 5)]
    uv, z, valid = correspondences(kf_a.camera, kf_a.depth(codes[0]), relative_pose(T_a, T_b),
                                   kf_b.camera)
    return (kf_a, kf_b, T_a, T_b, codes), (uv.reshape(-1, 2), z.ravel(), valid.ravel())


def raw_rows(factor, variables, jacobians=False):
    res = factor.residual
    state = res.prepare(res.check_variables(variables), jacobians)
    return res.rows(state, slice(0, res.num_points), jacobians)


def factors_and_references(setup, geometry):
    (kf_a, kf_b, T_a, T_b, (ca, cb, sa, sb)), (uv, z, _) = setup, geometry
    cfg = {k: ResidualConfig.default(k).with_(**PLAIN)
           for k in ("photometric", "geometric", "semantic")}
    return [
        (PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), cfg["photometric"]), [T_a, T_b, ca],
         # paper eq. 6: I_A[u] - I_B[w]
         (kf_a.intensity.ravel() - bilinear(kf_b.intensity, uv)[0])[:, None]),
        (GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1), cfg["geometric"]),
         [T_a, T_b, ca, cb],
         # eq. 7: D_B[w] - z_B, B's proximity interpolated, then turned into depth
         (proximity_to_depth(bilinear(kf_b.proximity(cb), uv)[0]) - z)[:, None]),
        (SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1), cfg["semantic"]),
         [T_a, T_b, ca, sa, sb],
         # eq. 8: softmax(S_A[u]) - softmax(S_B[w]), B's logits interpolated
         softmax(kf_a.logits(sa)).reshape(-1, 4) - softmax(bilinear(kf_b.logits(sb), uv)[0])),
    ]


@pytest.mark.parametrize("seed", [0, 1])
def test_residuals_match_the_geometry_module(seed):
    setup, geometry = scene(seed)
    valid = geometry[2]
    for factor, variables, reference in factors_and_references(setup, geometry):
        rows = raw_rows(factor, variables)
        used = rows.weight > 0
        # the factor uses the points the geometry module finds valid (the geometric factor
        # also drops points where B's proximity leaves (0, 1), which none does here)
        assert used.sum() > 100 and np.array_equal(used, valid), factor.kind
        r = rows.r.reshape(len(used), -1)
        np.testing.assert_allclose(r[used], reference[used], rtol=0, atol=1e-10,
                                   err_msg=factor.kind)


def test_inherited_rows_with_jacobians_match_the_linearisation():
    """Fast-path factors get rows(jacobians=True) from the base; with unit weights (no Huber)
    its blocks, scaled by the validity weight and 1 / sigma, are the full form's."""
    setup, geometry = scene(2)
    for factor, variables, _ in factors_and_references(setup, geometry):
        res = factor.residual
        rows = raw_rows(factor, variables, jacobians=True)
        r_full, blocks_full, _ = factor.linearize_arrays(*variables)
        scale = np.repeat(np.sqrt(rows.weight), res.rows_per_point) / res.config.sigma
        np.testing.assert_allclose(rows.r.ravel() * scale, r_full, rtol=0, atol=1e-10)
        for b, full in zip(rows.blocks, blocks_full):
            b = np.asarray(b).reshape(len(r_full), -1)
            np.testing.assert_allclose(b * scale[:, None], full, rtol=1e-9,
                                       atol=1e-9 * np.abs(full).max(), err_msg=factor.kind)
