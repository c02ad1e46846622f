"""GTSAM factors of SceneCode (paper section 4), all built on one extension base.

Every factor IS a ``gtsam.CustomFactor`` (``graph.add(f)`` works directly) and has ``.kind``,
``.evaluate(values) -> FactorStats``, and the numpy API ``normal_equations``,
``linearize_arrays``, ``compressed_arrays`` (see :mod:`factors.base`).
"""
from .base import DenseFactor, DenseResidual, FactorStats, ResidualConfig, Rows
from .code_prior import CodePriorFactor
from .depth_measurement import DepthMeasurementFactor
from .geometric import GeometricFactor
from .label_prior import LabelPriorFactor
from .photometric import ImageView, PhotometricFactor, TrackingResidual
from .semantic import FixedAssociationSemanticFactor, SemanticFactor

__all__ = ["CodePriorFactor", "DenseFactor", "DenseResidual", "DepthMeasurementFactor",
           "FactorStats", "FixedAssociationSemanticFactor", "GeometricFactor", "ImageView",
           "LabelPriorFactor",
           "PhotometricFactor", "ResidualConfig", "Rows", "SemanticFactor", "TrackingResidual"]
