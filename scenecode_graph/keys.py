"""GTSAM keys of a keyframe's variables: X(i) pose (Pose3), D(i) depth code, S(i) semantic code."""
import gtsam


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


def value_at(values: gtsam.Values, key: int):
    """The Pose3 or vector stored at ``key``."""
    return values.atPose3(key) if is_pose_key(key) else values.atVector(key)


def values_used_by(values: gtsam.Values, graph) -> gtsam.Values:
    """The entries of ``values`` whose keys ``graph`` (a NonlinearFactorGraph) uses."""
    used = set(graph.keyVector())
    out = gtsam.Values()
    for key in values.keys():
        if key in used:
            out.insert(key, value_at(values, key))
    return out


def prior_at(values: gtsam.Values, key: int, sigma: float):
    """An isotropic prior (sigma) holding the variable at ``key`` at its value in ``values``
    (PriorFactorPose3 or PriorFactorVector): the fixed, gauge and fallback priors."""
    value = value_at(values, key)
    if is_pose_key(key):
        return gtsam.PriorFactorPose3(key, value, gtsam.noiseModel.Isotropic.Sigma(6, sigma))
    return gtsam.PriorFactorVector(key, value, gtsam.noiseModel.Isotropic.Sigma(len(value), sigma))
