"""Library configs refuse values out of range with a ConfigError naming the setting and value
(a ValueError too, so callers that catch ValueError keep working)."""
from dataclasses import replace

import pytest

from scenecode_graph.errors import ConfigError
from scenecode_graph.graph_builder import GraphConfig
from scenecode_graph.label_fusion import FusionConfig
from scenecode_graph.slam import SlamConfig
from scenecode_graph.solver import SolverConfig
from scenecode_graph.tracking import TrackingConfig


@pytest.mark.parametrize("field, value, expected", [
    ("window", 0, "an integer >= 1"),
    ("link_neighbours", 0, "an integer >= 1"),
    ("pyramid_levels", 2, "an integer >= 3"),
    ("window", 2.5, "an integer >= 1"),
    ("window", float("inf"), "an integer >= 1"),
    ("keyframe_translation", 0.0, "positive"),
    ("keyframe_rotation_deg", float("nan"), "positive"),
    ("keyframe_min_overlap", 1.5, r"in \[0, 1\]"),
    ("keyframe_min_overlap", -0.1, r"in \[0, 1\]"),
    ("keyframe_inlier_drop", -1.0, "finite and >= 0"),
    ("keyframe_min_zncc", 1.5, r"a number in \[0, 1\]"),
    ("keyframe_min_zncc", float("nan"), r"a number in \[0, 1\]"),
    ("keyframe_min_zncc", True, r"a number in \[0, 1\]"),
    ("backend", "batch", "'window' or 'isam2'"),
    ("isam2_relinearize_threshold", float("nan"), "finite and >= 0"),
    ("isam2_relinearize_window", 0, "None or an integer >= 1"),
    ("isam2_relinearize_window", 2.5, "None or an integer >= 1"),
    ("isam2_relinearize_window", True, "None or an integer >= 1"),
])
def test_slam_config_refuses_out_of_range_values(field, value, expected):
    with pytest.raises(ConfigError, match=f"SlamConfig: {field} must be {expected}, got"):
        SlamConfig(**{field: value})


def test_slam_config_checks_levels_against_the_pyramid():
    SlamConfig(pyramid_levels=3, tracking=TrackingConfig(levels=(2, 1, 0)),
               mapping=replace(SlamConfig().mapping,
                               graph=replace(SlamConfig().mapping.graph, level=2)))
    SlamConfig(keyframe_translation=float("inf"))  # a keyframe rule turned off
    with pytest.raises(ConfigError, match=r"tracking.levels must be pyramid levels in 0..2"):
        SlamConfig(pyramid_levels=3)  # the default tracking starts at level 3
    with pytest.raises(ConfigError, match="tracking.levels"):
        SlamConfig(tracking=TrackingConfig(levels=()))


@pytest.mark.parametrize("field, value, expected", [
    ("semantic_prior_sigma", 0.0, "finite and positive"),
    ("semantic_prior_sigma", -0.05, "finite and positive"),
    ("depth_prior_sigma", float("nan"), "finite and positive"),
    ("gauge_sigma", float("inf"), "finite and positive"),
    ("fixed_sigma", "1e-6", "finite and positive"),
    ("level", -1, "an integer >= 0"),
    ("level", 1.5, "an integer >= 0"),
    ("min_overlap", 1.5, r"in \[0, 1\]"),
])
def test_graph_config_refuses_out_of_range_values(field, value, expected):
    # refused where the setting is made, not at the first factor of a solve
    with pytest.raises(ConfigError, match=f"GraphConfig: {field} must be {expected}, got"):
        GraphConfig(**{field: value})
    GraphConfig(semantic_prior_sigma=1, min_overlap=0)  # an int sigma and a zero overlap are fine


@pytest.mark.parametrize("field, value", [
    ("method", "gauss-newton"), ("max_iterations", 0), ("max_iterations", 2.5),
    ("relative_tolerance", -1.0),
    ("lambda_initial", float("nan")), ("lambda_initial", 0.0), ("divergence_factor", 0.0),
    ("fallback_prior_sigma", -1.0),
])
def test_solver_config_refuses_out_of_range_values(field, value):
    with pytest.raises(ConfigError, match=f"SolverConfig: {field} must be"):
        SolverConfig(**{field: value})


def test_config_errors_are_value_errors():
    with pytest.raises(ValueError, match="FusionConfig: prior_sigma"):
        FusionConfig(prior_sigma=0.0)
    assert SlamConfig() == SlamConfig() and SolverConfig("isam2").method == "isam2"
