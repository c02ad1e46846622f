"""Bad input gives a FactorError naming the factor and its keys, never NaN in the optimiser."""
import dataclasses

import gtsam
import numpy as np
import pytest

from factors import (CodePriorFactor, DepthMeasurementFactor, FixedAssociationSemanticFactor,
                     GeometricFactor, LabelPriorFactor, PhotometricFactor, ResidualConfig,
                     SemanticFactor)
from factors.scene import two_views
from scenecode_graph.errors import FactorError
from scenecode_graph.keys import D, S, X


@pytest.fixture
def scene():
    return two_views(21, semantic_code=3, classes=4)


def test_different_image_sizes(scene):
    kf_a, kf_b, _, _ = scene
    small = dataclasses.replace(kf_b, camera=kf_b.camera.level(1),
                                intensity=kf_b.intensity[::2, ::2])
    with pytest.raises(FactorError, match=r"photometric factor \(x0, x1, d0\).*image sizes"):
        PhotometricFactor(kf_a, small, X(0), X(1), D(0))


def test_different_intrinsics(scene):
    kf_a, kf_b, _, _ = scene
    cam = dataclasses.replace(kf_b.camera, fx=kf_b.camera.fx * 1.1)
    other = dataclasses.replace(kf_b, camera=cam)
    with pytest.raises(FactorError, match=r"geometric factor \(x0, x1, d0, d1\).*intrinsics"):
        GeometricFactor(kf_a, other, X(0), X(1), D(0), D(1))


@pytest.mark.parametrize("field", ["intensity", "prox0", "prox_jacobian", "logits0",
                                   "logits_jacobian"])
def test_nan_in_network_outputs_or_images(scene, field):
    kf_a, kf_b, _, _ = scene
    bad = getattr(kf_b, field).copy()
    bad.reshape(-1)[5] = np.nan
    kf_b = dataclasses.replace(kf_b, **{field: bad})
    with pytest.raises(FactorError, match=rf"x0, x1, d0.*{field}.*NaN"):
        if field in ("intensity",):
            PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0))
        elif field.startswith("prox"):
            GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1))
        else:
            SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1))


def values(T_a, T_b, code):
    v = gtsam.Values()
    v.insert(X(0), T_a)
    v.insert(X(1), T_b)
    v.insert(D(0), code)
    return v


def test_nan_code_at_evaluation_reaches_the_user_not_the_optimiser(scene):
    kf_a, kf_b, T_a, T_b = scene
    f = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0))
    code = np.zeros(8)
    code[2] = np.inf
    v = values(T_a, T_b, code)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(f)
    with pytest.raises(FactorError, match=r"photometric factor \(x0, x1, d0\): code d0.*NaN"):
        gtsam.LevenbergMarquardtOptimizer(graph, v).optimize()
    with pytest.raises(FactorError, match="code d0"):
        f.normal_equations(T_a, T_b, code)


def test_nan_pose_and_wrong_code_size(scene):
    kf_a, kf_b, T_a, T_b = scene
    f = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0))
    bad = gtsam.Pose3(gtsam.Rot3(), np.array([np.nan, 0, 0]))
    with pytest.raises(FactorError, match=r"\(x0, x1, d0\): pose x1 contains NaN"):
        f.error(values(T_a, bad, np.zeros(8)))
    with pytest.raises(FactorError, match=r"code d0 has size 5, expected 8"):
        f.error(values(T_a, T_b, np.zeros(5)))
    v = gtsam.Values()
    v.insert(X(0), T_a)
    with pytest.raises(FactorError, match="no value for key x1"):
        f.error(v)


def test_depth_image_of_the_wrong_shape(scene):
    kf_a, kf_b, T_a, T_b = scene
    with pytest.raises(FactorError, match=r"depth factor \(d0\): measured depth has shape"):
        DepthMeasurementFactor(kf_a, D(0), np.ones((10, 10)))
    with pytest.raises(FactorError, match=r"measured depth contains NaN"):
        DepthMeasurementFactor(kf_a, D(0), np.full(kf_a.camera.shape, np.nan))
    with pytest.raises(FactorError, match=r"semantic_fixed factor \(s0, s1\): depth_a has shape"):
        FixedAssociationSemanticFactor(kf_a, kf_b, S(0), S(1), np.ones((3, 4)), T_a, T_b)
    with pytest.raises(FactorError, match=r"\(s0, s1\): depth_b has shape"):
        FixedAssociationSemanticFactor(kf_a, kf_b, S(0), S(1), kf_a.depth(np.zeros(8)), T_a,
                                       T_b, depth_b=np.ones(5))


def test_bad_configuration_and_keys(scene):
    kf_a, kf_b, _, _ = scene
    with pytest.raises(FactorError, match="sigma"):
        ResidualConfig(sigma=0.0)
    with pytest.raises(FactorError, match="stride"):
        ResidualConfig(stride=0)
    with pytest.raises(FactorError, match="same key appears twice"):
        PhotometricFactor(kf_a, kf_b, X(0), X(0), D(0))
    with pytest.raises(FactorError, match="no semantic decoder"):
        SemanticFactor(kf_a, dataclasses.replace(kf_b, logits0=None), X(0), X(1), D(0), S(0),
                       S(1))
    with pytest.raises(FactorError, match=r"label_prior factor \(s0\): keyframe has no semantic"):
        LabelPriorFactor(dataclasses.replace(kf_a, logits_jacobian=None), S(0))
    with pytest.raises(FactorError, match=r"label_prior factor \(s0\): .*logits0 contains NaN"):
        LabelPriorFactor(dataclasses.replace(kf_a, logits0=np.full_like(kf_a.logits0, np.nan)),
                         S(0))
    with pytest.raises(FactorError, match=r"code_prior factor \(d0\): dim"):
        CodePriorFactor(D(0), 0, 1.0)


@pytest.mark.parametrize("field, value, named", [
    ("stride", 2.0, "stride must be an integer"),
    ("stride", True, "stride must be an integer"),
    ("chunk_rows", 0, "chunk_rows must be an integer >= 1"),
    ("min_depth", -1.0, "min_depth must be positive"),
    ("min_depth", float("nan"), "min_depth must be positive"),
    ("slant_max_deg", 120.0, r"slant_max_deg must lie in \(0, 90\)"),
    ("slant_max_deg", 0.0, r"slant_max_deg must lie in \(0, 90\)"),
    ("occlusion_threshold", -0.1, "occlusion_threshold must be positive"),
    ("occlusion_weight", -1.0, r"occlusion_weight must lie in \[0, 1\]"),
    ("occlusion_weight", 2.0, r"occlusion_weight must lie in \[0, 1\]"),
    ("rank_tol", -1e-3, r"rank_tol must lie in \[0, 1\)"),
])
def test_residual_config_values_out_of_range_are_refused(field, value, named):
    # e.g. a slant limit above 90 degrees made negative weights and a NaN error
    with pytest.raises(FactorError, match=named):
        ResidualConfig.default("photometric").with_(**{field: value})
