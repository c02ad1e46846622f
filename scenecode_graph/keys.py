"""GTSAM keys of a keyframe's variables: X(i) pose (Pose3), D(i) depth code, S(i) semantic code.

A user's own variables (other letters) may be of any GTSAM type: ``value_at`` finds it, and the
solver's fallback priors (``prior_at``) cover Pose3, Rot3, Pose2 and vectors (Point3 included).
"""
import gtsam
import numpy as np


def X(i: int) -> int:
    """Key of keyframe i's pose T_world_cam (gtsam.Pose3)."""
    return gtsam.symbol("x", i)


def D(i: int) -> int:
    """Key of keyframe i's depth code (vector)."""
    return gtsam.symbol("d", i)


def S(i: int) -> int:
    """Key of keyframe i's semantic code (vector)."""
    return gtsam.symbol("s", i)


def describe(key: int) -> str:
    """Human-readable name of a key, e.g. 'x3'."""
    sym = gtsam.Symbol(key)
    return f"{chr(sym.chr())}{sym.index()}"


def is_pose_key(key: int) -> bool:
    """True for a pose key X(i) (a gtsam.Pose3 value), False for a code key (a vector)."""
    return chr(gtsam.Symbol(key).chr()) == "x"


# how a value of each type is read back; a vector (and a Point3, which casts to one) first
_GETTERS = ("atVector", "atPose3", "atRot3", "atPose2", "atRot2")


def value_at(values: gtsam.Values, key: int):
    """The value stored at ``key``: a Pose3 at a pose key, a vector at a code key, and for a
    user's variable whatever GTSAM type it holds (KeyError naming it if none is known)."""
    if is_pose_key(key):
        return values.atPose3(key)
    for name in _GETTERS:
        try:
            return getattr(values, name)(key)
        except (RuntimeError, AttributeError):  # another type (or this gtsam lacks it)
            continue
    raise KeyError(f"{describe(key)}: no value, or one of a type this project cannot read")


def subset(values: gtsam.Values, keys) -> gtsam.Values:
    """A copy of the entries of ``values`` at ``keys``, whatever their types."""
    keep = set(keys)
    out = gtsam.Values(values)
    for key in list(out.keys()):
        if key not in keep:
            out.erase(key)
    return out


def values_used_by(values: gtsam.Values, graph) -> gtsam.Values:
    """The entries of ``values`` whose keys ``graph`` (a NonlinearFactorGraph) uses."""
    return subset(values, graph.keyVector())


def prior_at(values: gtsam.Values, key: int, sigma: float):
    """An isotropic prior (sigma) holding the variable at ``key`` at its value in ``values``:
    the fixed, gauge and fallback priors."""
    value = value_at(values, key)
    for kind, dim in ((gtsam.Pose3, 6), (gtsam.Rot3, 3), (gtsam.Pose2, 3)):
        if isinstance(value, kind):
            prior = getattr(gtsam, f"PriorFactor{kind.__name__}")
            return prior(key, value, gtsam.noiseModel.Isotropic.Sigma(dim, sigma))
    if isinstance(value, np.ndarray):
        return gtsam.PriorFactorVector(key, value,
                                       gtsam.noiseModel.Isotropic.Sigma(len(value), sigma))
    raise TypeError(f"{describe(key)}: no prior for a {type(value).__name__} variable")
