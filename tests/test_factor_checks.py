"""Construction-time checks of the factors (errors name the factor and its keys), the
occlusion rule's handling of holes in B's depth, and chunked reduction against one chunk."""
import dataclasses

import gtsam
import numpy as np
import pytest

import factors.base
import factors.geometric
import factors.warp
from factors import (CodePriorFactor, DenseFactor, DepthMeasurementFactor,
                     FixedAssociationSemanticFactor, GeometricFactor, ImageView, LabelPriorFactor,
                     PhotometricFactor, ResidualConfig, SemanticFactor, TrackingResidual)
from factors.scene import two_views
from factors.warp import occluder_depth
from scenecode_graph.errors import FactorError
from scenecode_graph.geometry import bilinear, correspondences, relative_pose
from scenecode_graph.keys import D, S, X
from scenecode_graph.linear_decoding import depth_to_proximity


@pytest.fixture(scope="module")
def scene():
    return two_views(21, semantic_code=3, classes=4)


def constructors(scene):
    """name -> (make(kf_a, kf_b, config), the name the errors must start with)."""
    _, _, T_a, T_b = scene
    depth = np.full(scene[0].camera.shape, 2.0)
    return {
        "photometric": (lambda a, b, c: PhotometricFactor(a, b, X(0), X(1), D(0), c),
                        r"photometric factor \(x0, x1, d0\)"),
        "geometric": (lambda a, b, c: GeometricFactor(a, b, X(0), X(1), D(0), D(1), c),
                      r"geometric factor \(x0, x1, d0, d1\)"),
        "semantic": (lambda a, b, c: SemanticFactor(a, b, X(0), X(1), D(0), S(0), S(1), c),
                     r"semantic factor \(x0, x1, d0, s0, s1\)"),
        "fixed": (lambda a, b, c: FixedAssociationSemanticFactor(a, b, S(0), S(1), depth, T_a,
                                                                 T_b, config=c),
                  r"semantic_fixed factor \(s0, s1\)"),
        "depth": (lambda a, b, c: DepthMeasurementFactor(a, D(0), depth, c),
                  r"depth factor \(d0\)"),
        "label_prior": (lambda a, b, c: LabelPriorFactor(a, S(0), c),
                        r"label_prior factor \(s0\)"),
        "tracking": (lambda a, b, c: TrackingResidual(a, b, T_a, np.zeros(8), X(4), c),
                     r"photometric tracking factor \(x4\)"),
    }


@pytest.mark.parametrize("kind", ["photometric", "geometric", "semantic", "fixed", "depth",
                                  "label_prior", "tracking"])
def test_a_config_that_is_no_residual_config_is_named(scene, kind):
    # a dict used to reach `config.stride` first: AttributeError, no factor named
    make, name = constructors(scene)[kind]
    with pytest.raises(FactorError, match=name + ": config must be a ResidualConfig, got dict"):
        make(scene[0], scene[1], {"stride": 2})


@pytest.mark.parametrize("kind, which, array, message", [
    ("photometric", "a", "prox_jacobian", "keyframe A has no depth decoding"),
    ("tracking", "a", "prox_jacobian", "keyframe A has no depth decoding"),
    ("geometric", "b", "prox_jacobian", "keyframe B has no depth decoding"),
    ("semantic", "a", "prox_jacobian", "keyframe A has no depth decoding"),
    ("semantic", "b", "logits_jacobian", "keyframe B has no semantic decoder"),
    ("fixed", "a", "logits_jacobian", "keyframe A has no semantic decoder"),
    ("fixed", "a", "logits0", "keyframe A has no semantic decoder"),
    ("depth", "a", "prox_jacobian", "keyframe has no depth decoding"),
    ("label_prior", "a", "logits0", "keyframe has no semantic decoder"),
])
def test_a_keyframe_without_a_decoder_is_named(scene, kind, which, array, message):
    # np.shape(None)[-1] used to raise "IndexError: tuple index out of range"
    make, name = constructors(scene)[kind]
    kfs = {"a": scene[0], "b": scene[1]}
    kfs[which] = dataclasses.replace(kfs[which], **{array: None})
    with pytest.raises(FactorError, match=rf"{name}: {message} \({array} is None\)"):
        make(kfs["a"], kfs["b"], None)


def test_a_decoder_array_of_the_wrong_rank_is_named(scene):
    kf_a, kf_b, _, _ = scene
    flat = dataclasses.replace(kf_a, prox_jacobian=kf_a.prox_jacobian[..., 0])
    with pytest.raises(FactorError, match=r"\(x0, x1, d0\): keyframe A prox_jacobian has shape "
                                          r"\(24, 32\), expected 3 axes"):
        PhotometricFactor(flat, kf_b, X(0), X(1), D(0))


@pytest.mark.parametrize("field, value", [
    ("sigma", "1"), ("sigma", True), ("sigma", None), ("huber", "2"), ("min_depth", None),
    ("slant_max_deg", "80"), ("occlusion_threshold", [0.1]), ("occlusion_weight", None),
    ("rank_tol", "0"),
])
def test_residual_config_refuses_non_numbers_by_name(field, value):
    # sigma="1" used to fail inside numpy (TypeError), naming neither the field nor the class
    with pytest.raises(FactorError, match=rf"ResidualConfig: {field} must be a number"):
        ResidualConfig(**{field: value})


def test_residual_config_refuses_a_non_boolean_compress():
    with pytest.raises(FactorError, match="compress must be True or False"):
        ResidualConfig(compress="no")  # a non-empty string was silently True


def test_residual_config_numbers_of_any_numeric_type_pass():
    cfg = ResidualConfig(sigma=np.float32(0.5), huber=2, min_depth=np.float64(0.1),
                         slant_max_deg=np.int64(60))
    assert cfg.sigma == 0.5 and cfg.huber == 2


def test_code_prior_sigma_error_names_the_factor_and_key():
    with pytest.raises(FactorError, match=r"^code_prior factor \(d3\): sigma must be positive"):
        CodePriorFactor(D(3), 8, 0.0)
    with pytest.raises(FactorError, match=r"^code_prior factor \(d3\): sigma must be a number"):
        CodePriorFactor(D(3), 8, "1")


# -- the tracking residual's keys and held variables -------------------------------------
def test_tracking_on_pose_key_x0(scene):
    """The held keyframe pose and code are no variables and have no keys, so the tracked
    frame may be X(0): the same system as on X(1), in a GTSAM graph too."""
    kf_a, kf_b, T_a, T_b = scene
    code = np.random.default_rng(3).normal(size=8)
    on_x0 = TrackingResidual(kf_a, kf_b, T_a, code, key_pose_b=X(0))
    on_x1 = TrackingResidual(kf_a, kf_b, T_a, code)
    assert on_x0.keys == [X(0)] and on_x0.name == "photometric tracking factor (x0)"
    for a, b in zip(on_x0.normal_equations(T_b), on_x1.normal_equations(T_b)):
        np.testing.assert_array_equal(a, b)
    f = DenseFactor(on_x0)  # and in a GTSAM graph, on x0
    values = gtsam.Values()
    values.insert(X(0), T_b)
    assert list(f.keys()) == [X(0)]
    assert f.error(values) == pytest.approx(on_x1.normal_equations(T_b)[2], rel=1e-12)


def test_tracking_reports_the_held_variables_not_placeholder_keys(scene):
    kf_a, kf_b, T_a, _ = scene
    name = r"photometric tracking factor \(x7\)"
    with pytest.raises(FactorError, match=name + ": held depth code has size 5, expected 8"):
        TrackingResidual(kf_a, kf_b, T_a, np.zeros(5), key_pose_b=X(7))
    code = np.zeros(8)
    code[1] = np.nan
    with pytest.raises(FactorError, match=name + ": held depth code contains NaN"):
        TrackingResidual(kf_a, kf_b, T_a, code, key_pose_b=X(7))
    bad = gtsam.Pose3(gtsam.Rot3(), np.array([0.0, np.inf, 0.0]))
    with pytest.raises(FactorError, match=name + ": held keyframe pose contains NaN"):
        TrackingResidual(kf_a, kf_b, bad, np.zeros(8), key_pose_b=X(7))
    with pytest.raises(FactorError, match=name + ": held keyframe pose must be a gtsam.Pose3"):
        TrackingResidual(kf_a, kf_b, np.eye(4), np.zeros(8), key_pose_b=X(7))
    # no occlusion test to give a depth map to: refused, not silently ignored
    tracking = TrackingResidual(kf_a, kf_b, T_a, np.zeros(8), key_pose_b=X(7))
    with pytest.raises(FactorError, match=name + ": has no occlusion test"):
        tracking.set_depth_b(np.ones(kf_a.camera.shape))
    tracking.set_depth_b(None)  # off, as it is
    # nor a depth map to a factor whose occlusion test is off (the default: no threshold)
    for make, prefix in (
            (lambda c, db: PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), c, depth_b=db),
             r"photometric factor \(x0, x1, d0\)"),
            (lambda c, db: SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1), c,
                                          depth_b=db), r"semantic factor \(x0, x1, d0, s0, s1\)")):
        kind = "photometric" if prefix.startswith("photometric") else "semantic"
        off = ResidualConfig.default(kind)
        assert off.occlusion_threshold is None
        with pytest.raises(FactorError, match=prefix + ": depth_b given, but config."
                                                       "occlusion_threshold is None"):
            make(off, np.ones(kf_a.camera.shape))
        make(off, None)
        make(off.with_(occlusion_threshold=0.1), np.ones(kf_a.camera.shape))


# -- intensities ---------------------------------------------------------------------------
def test_an_8_bit_image_is_refused(scene):
    """A uint8 image (0-255) used to be accepted, and every pixel became an outlier."""
    kf_a, kf_b, T_a, _ = scene
    grey8 = np.rint(kf_a.intensity * 255).astype(np.uint8)
    with pytest.raises(FactorError, match=r"photometric factor \(x0, x1, d0\): keyframe A "
                                          r"intensity has dtype uint8: intensities must be "
                                          r"floats in \[0, 1\]"):
        PhotometricFactor(dataclasses.replace(kf_a, intensity=grey8), kf_b, X(0), X(1), D(0))
    view = ImageView(kf_b.camera, np.rint(kf_b.intensity * 255).astype(np.int64))
    with pytest.raises(FactorError, match=r"tracking factor \(x1\): view B intensity has dtype"):
        TrackingResidual(kf_a, view, T_a, np.zeros(8))


def test_intensities_outside_0_1_are_refused(scene):
    kf_a, kf_b, _, _ = scene
    as_255 = ImageView(kf_b.camera, kf_b.intensity * 255.0)  # floats, but 0-255
    with pytest.raises(FactorError, match=r"\(x0, x1, d0\): view B intensity spans \[.*\]: "
                                          r"intensities must be floats in \[0, 1\]"):
        PhotometricFactor(kf_a, as_255, X(0), X(1), D(0))
    centred = ImageView(kf_b.camera, kf_b.intensity - 0.5)  # zero-mean
    with pytest.raises(FactorError, match="intensities must be floats in"):
        PhotometricFactor(kf_a, centred, X(0), X(1), D(0))
    # a small overshoot (resampling) is accepted
    edge = kf_b.intensity.copy()
    edge[0, 0], edge[0, 1] = 1.005, -0.005
    PhotometricFactor(kf_a, ImageView(kf_b.camera, edge), X(0), X(1), D(0))


# -- holes in B's depth --------------------------------------------------------------------
def plane_seen_by_two_views():
    """Two small semantic views of seed 7 and one plane's depth in each (A's and B's frame):
    a depth_b that agrees with depth_a wherever A's points land in B."""
    kf_a, kf_b, T_a, T_b = two_views(7, width=64, height=48, semantic_code=3, classes=4)
    cam = kf_a.camera
    normal, distance = np.array([0.15, -0.1, 1.0]), 2.0
    T_ab = T_a.between(T_b)  # B's frame into A's
    R, t = T_ab.rotation().matrix(), T_ab.translation()
    return (kf_a, kf_b, T_a, T_b, plane_depth(cam, normal, distance),
            plane_depth(cam, R.T @ normal, distance - normal @ t))


def plane_depth(camera, normal, distance):
    """Depth image of the plane normal . X = distance (camera frame)."""
    return distance / (camera.rays() @ normal)


def test_a_hole_in_depth_b_hides_only_the_points_it_is_nearest_to():
    """The element-wise label fusion's rule (geometry.correspondences), in the fixed-association
    and the photometric factor alike: a hole (depth <= 0) in depth_b hides the points whose
    nearest pixel it is; elsewhere B's depth is the bilinear mean of the surface corners, so a
    hole no longer pulls the depth down, and hides the points, around it (session 15; it did
    before, dropping about 3x as many around these isolated holes). Where depth_b has no hole
    the sampling is plain bilinear, bit for bit. A plane seen by both views makes depth_b
    consistent with depth_a."""
    kf_a, kf_b, T_a, T_b, depth_a, depth_b = plane_seen_by_two_views()
    cam = kf_a.camera
    holes = np.zeros(cam.shape, bool)
    grid = holes[::3, ::3]
    grid[...] = np.random.default_rng(0).random(grid.shape) < 0.3
    with_holes = np.where(holes, 0.0, depth_b)

    def kept(db, threshold=None):
        cfg = ResidualConfig.default("semantic").with_(occlusion_threshold=threshold)
        return FixedAssociationSemanticFactor(kf_a, kf_b, S(0), S(1), depth_a, T_a, T_b,
                                              depth_b=db, config=cfg).residual.weight > 0

    T_ba = relative_pose(T_a, T_b)
    in_b = kept(None)
    uv, _, valid = correspondences(cam, depth_a, T_ba, cam)
    uv = uv.reshape(-1, 2)
    assert np.array_equal(valid.ravel(), in_b) and in_b.sum() > 2000
    assert np.array_equal(kept(depth_b), in_b)  # consistent depths: nothing is hidden
    inside = in_b
    np.testing.assert_array_equal(occluder_depth(depth_b, uv[inside]),
                                  bilinear(depth_b, uv[inside])[0])  # no hole: plain bilinear
    nearest_drops = in_b & ~correspondences(cam, depth_a, T_ba, cam, with_holes)[2].ravel()
    assert nearest_drops.sum() > 30
    for thr in (0.1, 0.3):
        np.testing.assert_array_equal(in_b & ~kept(with_holes, thr), nearest_drops)
    # the points next to a hole keep the plane's depth, from their other corners
    near_hole = in_b & ~nearest_drops & (bilinear(holes.astype(float), uv)[0] > 0)
    assert near_hole.sum() > 30
    sampled = occluder_depth(with_holes, uv[near_hole])
    np.testing.assert_allclose(sampled, bilinear(depth_b, uv[near_hole])[0], rtol=0.02)
    # the photometric factor's occlusion weight (FrozenOccluder) samples depth_b the same way
    flat_a = dataclasses.replace(kf_a, prox0=depth_to_proximity(depth_a))  # zero code: the plane
    cfg = ResidualConfig.default("photometric").with_(occlusion_threshold=0.1,
                                                      occlusion_weight=0.0, slant_max_deg=None)
    f = PhotometricFactor(flat_a, kf_b, X(0), X(1), D(0), cfg, depth_b=with_holes)
    weight = f.residual.prepare([T_a, T_b, np.zeros(8)], False)[2]
    assert np.array_equal(weight > 0, in_b & ~nearest_drops)


def test_occlusion_weight_is_recomputed_at_each_evaluation():
    """As documented (not "frozen at the linearisation point"): a fixed depth_b, but the
    down-weighted points follow the warp when the pose moves."""
    kf_a, kf_b, T_a, T_b = two_views(6)
    depth_b = kf_b.depth(np.zeros(8))
    depth_b[:, : depth_b.shape[1] // 2] *= 0.5  # a surface in front over half of B
    cfg = ResidualConfig.default("photometric").with_(occlusion_threshold=0.1)
    f = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), cfg, depth_b=depth_b)
    plain = PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0), cfg)
    c = np.zeros(8)
    moved = T_b.retract(np.array([0.0, 0.05, 0.0, 0.1, 0.0, 0.0]))
    hidden = []
    for T in (T_b, moved):
        w, w_plain = (g.residual.point_weights([T_a, T, c]) for g in (f, plain))
        hidden.append((w > 0) & (w < w_plain))
    assert hidden[0].sum() > 20 and not np.array_equal(hidden[0], hidden[1])


# -- chunked reduction ---------------------------------------------------------------------
def linearisation(factor, variables):
    """Everything the chunk loop produces: the error-only pass, (H, g, E), GTSAM's system from
    the compressed factor, and the full weighted rows and blocks."""
    values = gtsam.Values()
    for key, v in zip(factor.keys(), variables):
        values.insert(key, v)
    out = [np.array(factor.error(values))]  # first: no cached linearisation to reuse
    out += [np.atleast_1d(x) for x in factor.normal_equations(*variables)]
    A, b = factor.linearize(values).jacobian()
    out += [A.T @ A, A.T @ b, np.array(0.5 * b @ b)]
    r, blocks, _ = factor.linearize_arrays(*variables)
    return out + [r] + list(blocks)


def test_small_chunks_give_the_one_chunk_linearisation(monkeypatch):
    """6144 points: several default chunks (4096 rows), and hundreds at 37 rows; with
    geometric.CORNER_ROWS small, many corner gathers per chunk too."""
    kf_a, kf_b, T_a, T_b = two_views(31, width=96, height=64, semantic_code=5, classes=4)
    assert kf_a.camera.width * kf_a.camera.height > 4096
    rng = np.random.default_rng(32)
    cd, cb, sa, sb = (0.5 * rng.normal(size=n) for n in (8, 8, 5, 5))
    T_b = T_b.retract(0.01 * rng.normal(size=6))
    depth_a, depth_b = kf_a.depth(cd), kf_b.depth(cb)
    measured = depth_a + 0.05 * rng.normal(size=depth_a.shape)

    def cfg(kind):
        return ResidualConfig.default(kind).with_(occlusion_threshold=0.1)

    cases = {
        "photometric": (lambda c: PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0),
                                                    c("photometric"), depth_b=depth_b),
                        [T_a, T_b, cd]),
        "geometric": (lambda c: GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1),
                                                c("geometric")), [T_a, T_b, cd, cb]),
        "semantic": (lambda c: SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1),
                                              c("semantic"), depth_b=depth_b),
                     [T_a, T_b, cd, sa, sb]),
        "fixed": (lambda c: FixedAssociationSemanticFactor(kf_a, kf_b, S(0), S(1), depth_a, T_a,
                                                           T_b, depth_b, c("semantic")),
                  [sa, sb]),
        "label_prior": (lambda c: LabelPriorFactor(kf_a, S(0), c("semantic")), [sa]),
        "depth": (lambda c: DepthMeasurementFactor(kf_a, D(0), measured, c("depth")), [cd]),
        "tracking": (lambda c: DenseFactor(TrackingResidual(kf_a, kf_b, T_a, cd, X(1),
                                                            c("photometric"))), [T_b]),
    }
    default = {k: linearisation(make(cfg), v) for k, (make, v) in cases.items()}
    monkeypatch.setattr(factors.geometric, "CORNER_ROWS", 5)
    for kind, (make, variables) in cases.items():
        small = make(lambda k: cfg(k).with_(chunk_rows=37))
        assert small.residual.num_points > 4096 // small.residual.rows_per_point
        for i, (a, b) in enumerate(zip(linearisation(small, variables), default[kind])):
            scale = np.abs(b).max()
            assert scale > 0, (kind, i)
            assert np.abs(a - b).max() <= 1e-12 * scale, (kind, i)


def test_a_new_kind_without_defaults_or_config_is_named():
    # ResidualConfig.default used to raise "ResidualConfig: no defaults for residual type
    # 'mydepth'", naming no factor
    class MyResidual(factors.base.DenseResidual):
        kind = "mydepth"

        def __init__(self, key, config=None):
            config = self.begin([key], config)
            super().__init__([key], [4], 10, 1, config)

    with pytest.raises(FactorError, match=r"mydepth factor \(d3\): no config given, and "
                                          r"residual type 'mydepth' has no defaults"):
        MyResidual(D(3))
    assert MyResidual(D(3), ResidualConfig(sigma=0.1)).config.sigma == 0.1


def test_set_depth_b_before_the_camera_is_named(scene):
    # following the factor guide's occlusion recipe in the wrong order used to raise
    # "AttributeError: ... has no attribute 'camera'"
    class Occluded(factors.warp.FrozenOccluder, factors.base.DenseResidual):
        kind = "photometric"

        def __init__(self, kf, depth_b, camera_first):
            config = self.begin([D(0)], ResidualConfig.default("photometric").with_(
                occlusion_threshold=0.1))
            super().__init__([D(0)], [4], 10, 1, config)
            if camera_first:
                self.camera = kf.camera
            self.set_depth_b(depth_b)

    depth = np.full(scene[0].camera.shape, 2.0)
    with pytest.raises(FactorError, match=r"photometric factor \(d0\): set_depth_b needs "
                                          r"self.camera"):
        Occluded(scene[0], depth, camera_first=False)
    assert Occluded(scene[0], None, camera_first=False).depth_b is None  # off: no camera needed
    assert Occluded(scene[0], depth, camera_first=True).depth_b.shape == depth.shape
