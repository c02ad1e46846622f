"""The extension base: turns "a residual and its analytic Jacobians over numpy arrays" into a
GTSAM factor with per-pixel robust weighting, whitening, exact compression and caching.

A factor type is two small classes (see docs/adding_a_factor.md):

* a :class:`DenseResidual` subclass, the numpy core: it declares its keys and variable kinds,
  ``prepare(variables, jacobians)`` does the whole-image work once per evaluation, and
  ``rows(state, sl, jacobians)`` returns the raw residuals, Jacobian blocks and static weights of
  the points ``sl`` (the base walks the points in chunks, so no N x n matrix is ever formed);
* a :class:`DenseFactor` subclass (a ``gtsam.CustomFactor``) that builds the core.

Optional fast path (the photometric, geometric and full semantic factors use it; the
fixed-association semantic factor and the priors implement ``rows``): instead of ``rows``, implement
``residuals`` and ``fill_jacobians``, which writes the robustly scaled Jacobian rows straight
into the reduction buffer, and optionally ``column_map`` (J = J_red T with fewer columns in
J_red, so the per-chunk reduction is narrower; H and g follow as T^T (J_red^T [J_red r])).

The core, not the factor, is what GTSAM's callback holds: the Python factor object may die
after ``graph.add(f)`` without harm, and no reference cycle keeps a removed factor alive.

Cost and linearisation (per point i with whitened residual block r_i = raw_i / sigma, static
weight s_i (validity, slant, occlusion) and Huber rho, IRLS weight w_i = rho'(|r_i|)/|r_i|):

    cost   E  = sum_i s_i rho(|r_i|)                      (what ``error`` reports, GTSAM's 0.5|e|^2)
    rows      = sqrt(s_i w_i) [r_i, J_i]                   H = J^T J, g = J^T r (one BLAS call
                                                           on [J r] per chunk, accumulated)
    g is the exact gradient of E for fixed s_i (the static weights are recomputed at each
    evaluation, not differentiated), H its Gauss-Newton/IRLS approximation.

Since 2 rho(s) >= w(s) s^2 (equality inside the Huber threshold), the weighted rows alone would
under-report the cost. The remainder row carries the difference, with a zero Jacobian:

    compressed: e = [R^-T g ; sqrt(2E - |R^-T g|^2)],  blocks [R ; 0],  R^T R = H   (dim n + 1)
    full:       e = [weighted rows ; sqrt(2E - sum_i s_i w_i |r_i|^2)], blocks [J ; 0]

so 0.5|e|^2 = E exactly, GTSAM forms the same system (H, g) in both forms, and the linear model
GTSAM builds agrees with E in value at the linearisation point, and in gradient up to the
static weights' own derivative (zero, except where a slant weight is below 1 and moves with the
depth code: there LM iterates on the frozen-weight model and its gain ratio is biased).
R comes from a Cholesky factor of H, or where H is (near) singular from its eigen-decomposition:
directions with eigenvalue <= rank_tol * max eigenvalue are dropped
(zero rows), so no overlap or a textureless view gives a zero factor, not an exception.

Error-only calls (LM's trial points) skip the Jacobians: the compressed vector is then
[0, ..., 0, sqrt(2E)], which has the right norm (all GTSAM's error() uses); a linearisation at
the same values is cached and its vector returned instead.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import List, NamedTuple, Optional, Sequence, Tuple

import gtsam
import numpy as np

from scenecode_graph.errors import FactorError
from scenecode_graph.geometry import PinholeCamera
from scenecode_graph.keys import describe

from .robust import huber
from .warp import DepthDecoder

POSE = "pose"  # variable kind of a gtsam.Pose3 key; an int kind is a vector of that size

# decoder arrays whose last axis a constructor reads: (rank, what a keyframe without it lacks)
_DECODER_ARRAYS = {"prox_jacobian": (3, "depth decoding"), "logits0": (3, "semantic decoder"),
                   "logits_jacobian": (4, "semantic decoder")}


def _is_int(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _is_number(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


# ResidualConfig's real-valued fields (True: None allowed), checked before any comparison so
# that sigma="1" is refused by name rather than by a numpy TypeError
_NUMBER_FIELDS = {"sigma": False, "huber": True, "min_depth": False, "slant_max_deg": True,
                  "occlusion_threshold": True, "occlusion_weight": False, "rank_tol": False}


@dataclass(frozen=True)
class ResidualConfig:
    """How one residual type is weighted and sampled.

    sigma: residual units per whitened unit (relative weight of the residual type).
    huber: Huber threshold on the whitened per-point residual norm; None = quadratic.
    stride: use every stride-th pixel in u and v (the pyramid level is the LinearDecoding given).
    min_depth: points closer than this (metres) in the target camera are dropped ("behind").
    slant_max_deg: surfaces more slanted than this (0-90 degrees) w.r.t. the viewing ray are
        down-weighted (photometric, geometric, full semantic factor).
    occlusion_threshold / occlusion_weight: weight (0-1) of points lying behind the target
        view's surface by more than this relative depth, where that depth is given: the
        geometric factor (B's decoded depth), the photometric and full semantic factors (their
        ``depth_b``, a fixed map, off by default) and the fixed-association semantic factor (its
        ``depth_b``; it drops such points, weight 0, threshold 0.1 when None, and takes no slant
        weight). Like every static weight it is recomputed at each evaluation (at the current
        warp), not differentiated. ``depth_b`` is sampled by ``warp.occluder_depth``: a point
        whose nearest pixel in it is a hole (depth <= 0, e.g. in a measured depth map or at the
        edge blocks of ``geometry.downsample_depth``) counts as hidden, as in the element-wise
        label fusion (``geometry.correspondences``); elsewhere the depth is bilinear over the
        corners that are surfaces, so a hole hides no point around it.
    compress: hand GTSAM the exact compressed form (n + 1 rows) instead of one row per pixel.
    chunk_rows: rows reduced per BLAS call (4096: the chunk buffer stays near the cache,
        measured faster than 8192 and 2048 on 256x192 and 128x96). rank_tol: relative
        eigenvalue cut-off of H.
    """

    sigma: float = 1.0
    huber: Optional[float] = None
    stride: int = 1
    min_depth: float = 1e-2
    slant_max_deg: Optional[float] = None
    occlusion_threshold: Optional[float] = None
    occlusion_weight: float = 0.1
    compress: bool = True
    chunk_rows: int = 4096
    rank_tol: float = 1e-12

    def __post_init__(self):
        for name, optional in _NUMBER_FIELDS.items():
            value = getattr(self, name)
            if not (_is_number(value) or (optional and value is None)):
                raise FactorError(f"ResidualConfig: {name} must be a number"
                                  f"{' or None' if optional else ''}, got {value!r} "
                                  f"({type(value).__name__})")
        if not isinstance(self.compress, (bool, np.bool_)):
            raise FactorError(f"ResidualConfig: compress must be True or False, got "
                              f"{self.compress!r}")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise FactorError(f"ResidualConfig: sigma must be positive and finite, "
                              f"got {self.sigma}")
        if self.huber is not None and not (np.isfinite(self.huber) and self.huber > 0):
            raise FactorError(f"ResidualConfig: huber must be positive or None, got {self.huber}")
        if not _is_int(self.stride) or self.stride < 1:
            raise FactorError(f"ResidualConfig: stride must be an integer >= 1, got "
                              f"{self.stride!r}")
        if not _is_int(self.chunk_rows) or self.chunk_rows < 1:
            raise FactorError(f"ResidualConfig: chunk_rows must be an integer >= 1, got "
                              f"{self.chunk_rows!r}")
        if not (np.isfinite(self.min_depth) and self.min_depth > 0):
            raise FactorError(f"ResidualConfig: min_depth must be positive (metres), got "
                              f"{self.min_depth}")
        if self.slant_max_deg is not None and not 0 < self.slant_max_deg < 90:
            raise FactorError(f"ResidualConfig: slant_max_deg must lie in (0, 90) degrees or be "
                              f"None, got {self.slant_max_deg}")
        if self.occlusion_threshold is not None and not (
                np.isfinite(self.occlusion_threshold) and self.occlusion_threshold > 0):
            raise FactorError(f"ResidualConfig: occlusion_threshold must be positive or None, "
                              f"got {self.occlusion_threshold}")
        if not 0 <= self.occlusion_weight <= 1:
            raise FactorError(f"ResidualConfig: occlusion_weight must lie in [0, 1], got "
                              f"{self.occlusion_weight}")
        if not 0 <= self.rank_tol < 1:
            raise FactorError(f"ResidualConfig: rank_tol must lie in [0, 1), got "
                              f"{self.rank_tol}")

    def with_(self, **changes) -> "ResidualConfig":
        return replace(self, **changes)

    @staticmethod
    def default(kind: str) -> "ResidualConfig":
        """The defaults of a residual type: 'photometric', 'geometric', 'semantic', 'depth'."""
        if kind not in DEFAULTS:
            raise FactorError(f"ResidualConfig: no defaults for residual type {kind!r}")
        return DEFAULTS[kind]


DEFAULTS = {
    # intensity in [0, 1]; Huber at 2 sigma = 0.1 (about 25 of 255 grey levels)
    "photometric": ResidualConfig(sigma=0.05, huber=2.0, slant_max_deg=80.0),
    # metres. Both sides are *predicted* depths whose errors are correlated over the image and
    # between views (one network), so thousands of pixels are far from independent evidence:
    # a sensor-like 0.05 m let this term override the photometric one (mono SLAM on training
    # rooms: ATE 10.7 / 11.0 % of length, depth abs-rel 0.19 -> 0.27 / 0.16 -> 0.38; with 0.5 m:
    # 4.1 / 6.1 %, 0.19 -> 0.11 / 0.16 -> 0.17; two views at true poses: 0.217 -> 0.212 vs 0.147)
    "geometric": ResidualConfig(sigma=0.5, huber=2.0, slant_max_deg=80.0,
                                occlusion_threshold=0.1, occlusion_weight=0.1),
    # difference of softmax probabilities (norm <= sqrt 2)
    "semantic": ResidualConfig(sigma=0.2, huber=2.0, slant_max_deg=80.0),
    "depth": ResidualConfig(sigma=0.05, huber=3.0),
}


class Rows(NamedTuple):
    """What ``DenseResidual.rows`` returns for k points with m residual rows each."""

    r: np.ndarray  # k x m raw (unwhitened) residuals, finite everywhere
    # per key: k x m x dof (or k x dof when m == 1), or a factored block (coeff, matrix)
    # meaning coeff[..., None] * matrix, coeff k or k x m, matrix k x dof or k x m x dof
    # (e.g. (dr/dd, Jp[u]) for a depth code: saves forming the product)
    blocks: Optional[List]
    weight: np.ndarray  # k static weights >= 0 (0 = invalid point, dropped)


@dataclass
class FactorStats:
    """What ``evaluate`` reports: the robust cost E and how many points took part."""

    kind: str
    cost: float
    num_valid: int
    num_points: int
    inlier_ratio: float  # valid points inside the Huber threshold / valid points


@dataclass
class Linearization:
    cost: float
    stats: FactorStats
    H: Optional[np.ndarray] = None  # n x n
    g: Optional[np.ndarray] = None  # n
    error: Optional[np.ndarray] = None  # the vector handed to GTSAM
    blocks: Optional[List[np.ndarray]] = None  # its Jacobian blocks


class DenseResidual:
    """The numpy core of a factor. Subclasses set ``kind`` and call ``super().__init__``, and
    implement ``prepare`` and ``rows``; everything else (robust weights, whitening, chunked
    reduction, compression, caching, input checks, the GTSAM callback) lives here."""

    kind = "dense"

    def __init__(self, keys: Sequence[int], var_kinds: Sequence, num_points: int,
                 rows_per_point: int, config: ResidualConfig):
        self.keys = [int(k) for k in keys]
        self.var_kinds = list(var_kinds)
        self.config = config
        self.num_points = int(num_points)
        self.rows_per_point = int(rows_per_point)
        self.name = self.factor_name(self.keys)
        if len(set(self.keys)) != len(self.keys):
            raise FactorError(f"{self.name}: the same key appears twice")
        if not isinstance(config, ResidualConfig):  # begin() gives the same message earlier
            raise self.fail(f"config must be a ResidualConfig, got {type(config).__name__}")
        self.dofs = [6 if k == POSE else int(k) for k in self.var_kinds]
        self.num_dof = sum(self.dofs)
        full = self.num_points * self.rows_per_point + 1
        self.dim = self.num_dof + 1 if config.compress else full
        self._cache = None  # (variables key, Linearization)

    # -- to implement ------------------------------------------------------------------
    def prepare(self, variables: list, jacobians: bool):
        """Whole-image work at ``variables`` (poses as gtsam.Pose3, codes as arrays)."""
        raise NotImplementedError(f"{type(self).__name__} must implement prepare()")

    def rows(self, state, sl: slice, jacobians: bool) -> Rows:
        """Residuals (and Jacobian blocks, in key order) of points ``sl``.

        A residual with the fast path (``residuals`` + ``fill_jacobians``) gets this for free."""
        if not self.fills:
            raise NotImplementedError(f"{type(self).__name__} must implement rows(), or "
                                      f"residuals() and fill_jacobians()")
        r, weight, ctx = self.residuals(state, sl)
        if not jacobians:
            return Rows(r, None, weight)
        k, m = len(weight), self.rows_per_point
        T = self.column_map(state)
        J = np.zeros((k * m, self.num_dof if T is None else T.shape[0]))
        self.fill_jacobians(state, sl, ctx, np.ones(k), J)
        if T is not None:
            J = J @ T
        shape = (k, m) if m > 1 else (k,)
        return Rows(r, [b.reshape(shape + (b.shape[-1],)) for b in self._split(J)], weight)

    # -- optional fast path: Jacobians written straight into the reduction buffer ----------
    def residuals(self, state, sl: slice):
        """(raw residuals k x m, static weights k, context for ``fill_jacobians``) of ``sl``."""
        raise NotImplementedError(f"{type(self).__name__}: residuals() is not implemented")

    def fill_jacobians(self, state, sl: slice, ctx, scale: np.ndarray, out: np.ndarray):
        """Write every column of ``out`` (k*m x num_dof, key order; a reused buffer, not
        zeroed): the Jacobian rows of points ``sl`` times their ``scale`` (k), the robust
        row scale. Saves the per-block temporaries and the separate scaling pass.
        With a ``column_map`` T, write the reduced rows J_red (k*m x T.shape[0]) instead."""
        raise NotImplementedError(f"{type(self).__name__}: fill_jacobians() is not implemented")

    def column_map(self, state) -> Optional[np.ndarray]:
        """Optional constant (at ``state``) T with J = J_red T, fewer columns in J_red than in
        J: the chunks are reduced over J_red (the cost of a reduction grows with the columns
        squared) and H, g recovered exactly as T^T (J_red^T J_red) T. E.g. both pose blocks of
        a two-view residual are linear in 6 numbers per row (see ``Warp.pose_map``)."""
        return None

    @property
    def fills(self) -> bool:
        return type(self).fill_jacobians is not DenseResidual.fill_jacobians

    def scratch(self, name: str, shape: Tuple, dtype=np.float64) -> np.ndarray:
        """A reused work array of ``shape`` (contents undefined): the factor is linearised
        many times with the same shapes, and fresh large arrays cost page faults each time."""
        store = self.__dict__.setdefault("_scratch_arrays", {})
        size = int(np.prod(shape))
        a = store.get(name)
        if a is None or a.size < size or a.dtype != dtype:
            a = store[name] = np.empty(size, dtype)
        return a[:size].reshape(shape)

    def scratch_int(self, name: str, shape: Tuple) -> np.ndarray:
        return self.scratch(name, shape, np.int64)

    # -- input checks --------------------------------------------------------------------
    label = ""  # a word between kind and "factor" in messages ("tracking")

    def factor_name(self, keys: Sequence[int]) -> str:
        """What messages call the factor, e.g. 'photometric factor (x0, x1, d0)'."""
        kind = f"{self.kind} {self.label}" if self.label else self.kind
        return f"{kind} factor ({', '.join(describe(int(k)) for k in keys)})"

    def fail(self, message: str) -> FactorError:
        return FactorError(f"{self.name}: {message}")

    def begin(self, keys: Sequence[int], config, default: Optional[str] = None
              ) -> ResidualConfig:
        """First step of a constructor, before it reads anything: names the factor (so the
        checks that run before ``super().__init__`` can name it too) and returns ``config``,
        checked, or ``ResidualConfig.default(default or kind)`` when it is None."""
        self.name = self.factor_name(keys)
        if config is None:
            kind = default or self.kind
            if kind not in DEFAULTS:
                raise self.fail(f"no config given, and residual type {kind!r} has no defaults "
                                f"(pass config=ResidualConfig(...), or begin(..., default=) "
                                f"with one of {sorted(DEFAULTS)})")
            return ResidualConfig.default(kind)
        if not isinstance(config, ResidualConfig):
            raise self.fail(f"config must be a ResidualConfig, got {type(config).__name__}")
        return config

    def decoder_size(self, kf, label: str, array: str) -> int:
        """The last axis of decoder ``array`` of keyframe ``kf`` ('prox_jacobian': depth code
        size, 'logits_jacobian': semantic code size, 'logits0': classes), checked present and
        of the right rank: a keyframe decoded without it gets a FactorError, not an IndexError.
        The values are checked later, by ``check_depth_decoding`` / ``check_semantic_decoding``."""
        if not isinstance(getattr(kf, "camera", None), PinholeCamera):
            raise self.fail(f"{label} has no PinholeCamera .camera")
        rank, what = _DECODER_ARRAYS[array]
        a = getattr(kf, array, None)
        if a is None:
            raise self.fail(f"{label} has no {what} ({array} is None)")
        if np.ndim(a) != rank:
            raise self.fail(f"{label} {array} has shape {np.shape(a)}, expected {rank} axes")
        return int(np.shape(a)[-1])

    def check_array(self, label: str, array, shape: Tuple) -> np.ndarray:
        """float64 copy-free view of ``array``; FactorError on a wrong shape or NaN/inf."""
        if array is None:
            raise self.fail(f"{label} is missing")
        a = np.asarray(array, dtype=np.float64)
        if a.shape != tuple(shape):
            raise self.fail(f"{label} has shape {a.shape}, expected {tuple(shape)}")
        if not np.all(np.isfinite(a)):
            raise self.fail(f"{label} contains NaN or infinite values")
        return a

    def check_cameras(self, a: PinholeCamera, b: PinholeCamera, what: str = "keyframes"):
        ka = (a.width, a.height, a.fx, a.fy, a.cx, a.cy)
        kb = (b.width, b.height, b.fx, b.fy, b.cx, b.cy)
        if a.shape != b.shape:
            raise self.fail(f"{what} have different image sizes {a.width}x{a.height} and "
                            f"{b.width}x{b.height} (use the same pyramid level)")
        if not np.allclose(ka, kb, rtol=1e-9, atol=1e-9):
            raise self.fail(f"{what} have different intrinsics {ka[2:]} and {kb[2:]}")

    def check_image(self, kf, label: str) -> np.ndarray:
        """The H x W intensity of ``kf``: floats in [0, 1] (a small overshoot allowed). An 8-bit
        image (0-255) would otherwise make every pixel a Huber outlier, silently."""
        cam = getattr(kf, "camera", None)
        if not isinstance(cam, PinholeCamera):
            raise self.fail(f"{label} has no PinholeCamera .camera")
        raw = getattr(kf, "intensity", None)
        if raw is not None and np.asarray(raw).dtype.kind in "biu":
            raise self.fail(f"{label} intensity has dtype {np.asarray(raw).dtype}: intensities "
                            f"must be floats in [0, 1] (divide an 8-bit image by 255)")
        image = self.check_array(f"{label} intensity", raw, cam.shape)
        lo, hi = float(image.min()), float(image.max())
        if lo < -0.01 or hi > 1.01:
            raise self.fail(f"{label} intensity spans [{lo:.4g}, {hi:.4g}]: intensities must "
                            f"be floats in [0, 1]")
        return image

    def check_depth_decoding(self, kf, label: str) -> Tuple[np.ndarray, np.ndarray]:
        """(prox0 H x W, prox_jacobian H x W x Cd) of a LinearDecoding, checked."""
        cam = kf.camera
        jp = getattr(kf, "prox_jacobian", None)
        cd = jp.shape[-1] if jp is not None and np.ndim(jp) == 3 else -1
        p0 = self.check_array(f"{label} prox0", getattr(kf, "prox0", None), cam.shape)
        jp = self.check_array(f"{label} prox_jacobian", jp, cam.shape + (cd,))
        return p0, jp

    def depth_decoder(self, kf, label: str, index: np.ndarray) -> DepthDecoder:
        """The checked depth decoder of a LinearDecoding at flat pixel ``index``."""
        return DepthDecoder(kf.camera, *self.check_depth_decoding(kf, label), index)

    def check_semantic_decoding(self, kf, label: str) -> Tuple[np.ndarray, np.ndarray]:
        """(logits0 H x W x C, logits_jacobian H x W x C x Cs) of a LinearDecoding, checked."""
        cam = kf.camera
        l0, js = getattr(kf, "logits0", None), getattr(kf, "logits_jacobian", None)
        if l0 is None or js is None:
            raise self.fail(f"{label} has no semantic decoder (logits0 / logits_jacobian)")
        c = np.shape(l0)[-1] if np.ndim(l0) == 3 else -1
        cs = np.shape(js)[-1] if np.ndim(js) == 4 else -1
        l0 = self.check_array(f"{label} logits0", l0, cam.shape + (c,))
        js = self.check_array(f"{label} logits_jacobian", js, cam.shape + (c, cs))
        return l0, js

    def check_variables(self, variables: Sequence) -> list:
        if len(variables) != len(self.keys):
            raise self.fail(f"expected {len(self.keys)} variables, got {len(variables)}")
        return [self.check_value(v, kind, f"{'pose' if kind == POSE else 'code'} {describe(key)}")
                for key, kind, v in zip(self.keys, self.var_kinds, variables)]

    def check_value(self, v, kind, what: str):
        """``v`` as a variable of ``kind`` (a gtsam.Pose3, or a float64 code of that size);
        ``what`` names it in the FactorError ('pose x1', 'held depth code')."""
        if kind == POSE:
            if not isinstance(v, gtsam.Pose3):
                raise self.fail(f"{what} must be a gtsam.Pose3, got {type(v).__name__}")
            if not np.all(np.isfinite(v.matrix())):
                raise self.fail(f"{what} contains NaN or infinite values")
            return v
        try:
            v = np.asarray(v, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise self.fail(f"{what} must be a vector of numbers, got {type(v).__name__}") from None
        if v.shape != (kind,):
            raise self.fail(f"{what} has size {v.size}, expected {kind}")
        if not np.all(np.isfinite(v)):
            raise self.fail(f"{what} contains NaN or infinite values")
        return v

    def read(self, values: gtsam.Values) -> list:
        variables = []
        for key, kind in zip(self.keys, self.var_kinds):
            if not values.exists(key):
                raise self.fail(f"no value for key {describe(key)}")
            variables.append(values.atPose3(key) if kind == POSE else values.atVector(key))
        return self.check_variables(variables)

    # -- the reduction -------------------------------------------------------------------
    def _reduce(self, variables: list, jacobians: bool, full: bool) -> Linearization:
        cfg, m, n = self.config, self.rows_per_point, self.num_dof
        state = self.prepare(variables, jacobians)
        fills = self.fills
        T = self.column_map(state) if fills and jacobians else None
        nr = n if T is None else T.shape[0]  # columns the chunks are reduced over
        if T is not None:  # J = J_red T: [J r] = [J_red r] T1, T1 = diag(T, 1)
            T1 = np.zeros((nr + 1, n + 1))
            T1[:nr, :n], T1[nr, n] = T, 1.0
        M = np.zeros((nr + 1, nr + 1)) if jacobians else None
        cost, valid, inliers, wrr = 0.0, 0, 0, 0.0
        full_rows, full_r = [], []
        for sl, r, s_w, extra in self._chunks(state, jacobians):
            k = len(s_w)
            norm = np.sqrt(np.einsum("ij,ij->i", r, r)) / cfg.sigma
            rho, w = huber(norm, cfg.huber)
            cost += float(s_w @ rho)
            ok = s_w > 0
            valid += int(ok.sum())
            inliers += int((ok & (w >= 1.0)).sum())
            scale = np.sqrt(s_w * w) / cfg.sigma
            if jacobians:
                buf = self._buffer(k, m, nr + 1)
                if fills:
                    self.fill_jacobians(state, sl, extra, scale,
                                        buf.reshape(k * m, nr + 1)[:, :nr])
                else:
                    self._scaled_blocks(extra.blocks, scale, buf)
                np.multiply(r, scale[:, None], out=buf[:, :, nr])
                buf = buf.reshape(k * m, nr + 1)
                M += buf.T @ buf
                if full:
                    full_rows.append(buf.copy() if T is None else buf @ T1)
            elif full:
                wr = (r * scale[:, None]).ravel()
                wrr += float(wr @ wr)
                full_r.append(wr)
        if not np.isfinite(cost):
            raise self.fail("the cost is not finite (check the inputs)")
        stats = FactorStats(self.kind, cost, valid, self.num_points,
                            inliers / valid if valid else 0.0)
        lin = Linearization(cost, stats)
        if jacobians:
            if not np.all(np.isfinite(M)):
                raise self.fail("the linearisation is not finite (check the inputs)")
            if T is not None:
                M = T1.T @ M @ T1
                M = 0.5 * (M + M.T)  # exactly symmetric
            lin.H, lin.g, wrr = M[:n, :n], M[:n, n], M[n, n]
        if full:
            if jacobians:
                stacked = np.concatenate(full_rows) if full_rows else np.zeros((0, n + 1))
                wr = stacked[:, n]
                lin.blocks = self._split(np.vstack([stacked[:, :n], np.zeros((1, n))]))
            else:
                wr = np.concatenate(full_r) if full_r else np.zeros(0)
            lin.error = np.append(wr, np.sqrt(max(0.0, 2 * cost - wrr)))
        elif jacobians:
            R, y = self.compress(lin.H, lin.g)
            lin.blocks = self._split(np.vstack([R, np.zeros((1, n))]))
            lin.error = np.append(y, np.sqrt(max(0.0, 2 * cost - y @ y)))
        else:
            lin.error = np.zeros(n + 1)
            lin.error[n] = np.sqrt(2 * cost)
        return lin

    def compress(self, H: np.ndarray, g: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
        """(R (n x n), y (n)) with R^T R = H and R^T y = g; null directions give zero rows.

        Cholesky when H is clearly positive definite (~50x cheaper than an eigen-decomposition:
        single-view factors such as the depth measurement and label prior); otherwise
        eigen-decomposition, dropping eigenvalues below rank_tol * the largest. A two-view
        factor's H always takes the second path: moving both poses together changes nothing,
        so it has a 6-dimensional null space (12 % of a SLAM run's time at 2 BLAS threads, a
        review measured; a reduced Cholesky did not pass the guard either, since weakly seen
        code directions leave H ~1e10 ill-conditioned).
        """
        n = len(g)
        tol = self.config.rank_tol * max(float(np.max(np.diag(H))) if n else 0.0, 0.0)
        if tol > 0:
            try:
                L = np.linalg.cholesky(H)
                if np.min(np.diag(L)) ** 2 > 1e3 * tol:
                    return L.T.copy(), np.linalg.solve(L, g)
            except np.linalg.LinAlgError:
                pass
        lam, V = np.linalg.eigh(H)
        top = lam.max() if n else 0.0
        keep = lam > max(top, 0.0) * self.config.rank_tol
        if top <= 0:
            keep[:] = False
        sq = np.sqrt(lam[keep])
        R = np.zeros((n, n))
        y = np.zeros(n)
        k = int(keep.sum())
        R[:k] = sq[:, None] * V[:, keep].T
        y[:k] = (V[:, keep].T @ g) / sq
        return R, y

    def _scaled_blocks(self, blocks: List, scale: np.ndarray, buf: np.ndarray):
        """Blocks (see :class:`Rows`) times ``scale`` straight into ``buf`` (k x m x n + 1):
        one pass, no temporaries."""
        k, m = buf.shape[:2]
        col = 0
        sc = scale[:, None, None]
        for blk, dof in zip(blocks, self.dofs):
            if isinstance(blk, tuple):  # (coeff, matrix): coeff[..., None] * matrix
                coeff, mat = blk
                np.multiply(coeff.reshape(k, -1, 1) * sc, mat.reshape(k, -1, dof),
                            out=buf[:, :, col:col + dof])
            else:
                np.multiply(blk.reshape(k, m, dof), sc, out=buf[:, :, col:col + dof])
            col += dof

    def _buffer(self, k: int, m: int, cols: int) -> np.ndarray:
        """A reused chunk buffer: fresh multi-MB arrays cost page faults on every call."""
        size = k * m * cols
        if getattr(self, "_buf", None) is None or self._buf.size < size:
            self._buf = np.empty(size)
        return self._buf[:size].reshape(k, m, cols)

    def _split(self, J: np.ndarray) -> List[np.ndarray]:
        out, col = [], 0
        for dof in self.dofs:
            out.append(np.ascontiguousarray(J[:, col:col + dof]))
            col += dof
        return out

    def _cache_key(self, variables: list) -> bytes:
        return b"".join((v.matrix() if isinstance(v, gtsam.Pose3) else v).tobytes()
                        for v in variables)

    def linearization(self, variables: list, jacobians: bool) -> Linearization:
        """Cached: recomputed only when the variables change (or Jacobians are newly needed)."""
        key = self._cache_key(variables)
        if self._cache is not None and self._cache[0] == key:
            lin = self._cache[1]
            if lin.blocks is not None or not jacobians:
                return lin
        lin = self._reduce(variables, jacobians, full=not self.config.compress)
        self._cache = (key, lin)
        return lin

    # -- the GTSAM callback and the numpy API -------------------------------------------
    def error_function(self, this, values: gtsam.Values, H) -> np.ndarray:
        lin = self.linearization(self.read(values), jacobians=H is not None)
        if H is not None:
            for i, blk in enumerate(lin.blocks):
                H[i] = blk
        return lin.error

    def evaluate(self, values: gtsam.Values) -> FactorStats:
        return self.linearization(self.read(values), jacobians=False).stats

    def normal_equations(self, *variables) -> Tuple[np.ndarray, np.ndarray, float]:
        """(H, g, E) at ``variables`` (key order): for a caller's own Gauss-Newton,
        solve H dx = -g and retract each variable by its slice of dx."""
        lin = self.linearization(self.check_variables(variables), jacobians=True)
        return lin.H, lin.g, lin.cost

    def linearize_arrays(self, *variables) -> Tuple[np.ndarray, List[np.ndarray], float]:
        """Full form without GTSAM: (weighted whitened residual rows r (N*m), Jacobian blocks
        [N*m x dof] in key order, E). The remainder row is left out, so 0.5|r|^2 <= E."""
        lin = self._reduce(self.check_variables(variables), True, full=True)
        return lin.error[:-1], [b[:-1] for b in lin.blocks], lin.cost

    def compressed_arrays(self, *variables) -> Tuple[np.ndarray, List[np.ndarray]]:
        """The compressed form (e (n+1), blocks [(n+1) x dof]) with 0.5|e|^2 = E."""
        lin = self._reduce(self.check_variables(variables), True, full=False)
        return lin.error, lin.blocks

    def weighted_residual(self, variables: Sequence, weights: np.ndarray) -> np.ndarray:
        """sqrt(weights) * whitened raw residuals (N*m): the residual function with every
        weight frozen (given). ``weights`` (N) are typically from ``point_weights``; the
        Jacobian tests differentiate this numerically."""
        variables = self.check_variables(variables)
        state = self.prepare(variables, False)
        rows = self.rows(state, slice(0, self.num_points), False)
        r = rows.r.reshape(self.num_points, self.rows_per_point) / self.config.sigma
        return (r * np.sqrt(weights)[:, None]).ravel()

    def point_costs(self, variables: Sequence) -> Tuple[np.ndarray, np.ndarray]:
        """(robust cost s_i rho_i of each point (N), whether it takes part: s_i > 0) at
        ``variables``; the costs sum to E. For a caller that compares two estimates on the
        points both take part in (``TrackingConfig.keep_better_start``)."""
        cfg = self.config
        state = self.prepare(self.check_variables(variables), False)
        costs = np.zeros(self.num_points)
        weights = np.zeros(self.num_points)
        for sl, r, s_w, _ in self._chunks(state, False):
            rho, _ = huber(np.sqrt(np.einsum("ij,ij->i", r, r)) / cfg.sigma, cfg.huber)
            costs[sl], weights[sl] = s_w * rho, s_w
        return costs, weights > 0

    def _chunks(self, state, jacobians: bool):
        """The points chunk by chunk, as the reduction and ``point_costs`` visit them: (slice,
        residuals (k x rows per point), static weights (k), what the Jacobians need: the
        ``residuals`` context where the factor fills them, else its ``Rows``)."""
        m = self.rows_per_point
        chunk = max(1, self.config.chunk_rows // m)
        for s in range(0, self.num_points, chunk):
            sl = slice(s, min(s + chunk, self.num_points))
            if self.fills:
                r, s_w, extra = self.residuals(state, sl)
            else:
                extra = self.rows(state, sl, jacobians)
                r, s_w = extra.r, extra.weight
            yield sl, r.reshape(len(s_w), m), s_w, extra

    def point_weights(self, variables: Sequence) -> np.ndarray:
        """Total per-point weights s_i w_i at ``variables`` (the rows' squared scale)."""
        variables = self.check_variables(variables)
        state = self.prepare(variables, False)
        rows = self.rows(state, slice(0, self.num_points), False)
        r = rows.r.reshape(self.num_points, self.rows_per_point) / self.config.sigma
        _, w = huber(np.sqrt((r * r).sum(1)), self.config.huber)
        return rows.weight * w


class DenseFactor(gtsam.CustomFactor):
    """A ``gtsam.CustomFactor`` around a :class:`DenseResidual`: ``graph.add(f)`` directly."""

    def __init__(self, residual: DenseResidual):
        super().__init__(gtsam.noiseModel.Unit.Create(residual.dim), residual.keys,
                         residual.error_function)
        self.residual = residual

    @property
    def kind(self) -> str:
        return self.residual.kind

    @property
    def name(self) -> str:
        return self.residual.name

    @property
    def config(self) -> ResidualConfig:
        return self.residual.config

    def evaluate(self, values: gtsam.Values) -> FactorStats:
        return self.residual.evaluate(values)

    def normal_equations(self, *variables):
        return self.residual.normal_equations(*variables)

    def linearize_arrays(self, *variables):
        return self.residual.linearize_arrays(*variables)

    def compressed_arrays(self, *variables):
        return self.residual.compressed_arrays(*variables)
