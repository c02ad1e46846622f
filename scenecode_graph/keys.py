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
