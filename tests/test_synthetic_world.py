import gtsam
import numpy as np
import pytest

from scenecode_graph.classes import NUM_CLASSES
from scenecode_graph.data.frame import FrameSource
from scenecode_graph.data.synthetic import (HOLD_OUT_SEED, ROT_MEAN_DEG, TRANS_MEAN,
                                            SyntheticSequence, make_room, render_frame)
from scenecode_graph.data.synthetic.trajectory import MIN_CLEARANCE, rotation_steps_deg
from scenecode_graph.errors import DataError
from scenecode_graph.geometry import bilinear, relative_pose, transform_points


def _motion(seq):
    R = np.stack([p.rotation().matrix() for p in seq.poses])
    t = np.stack([p.translation() for p in seq.poses])
    return rotation_steps_deg(R), np.linalg.norm(np.diff(t, axis=0), axis=1)


def _warp(fa, fb):
    """Pixels of view a seen in view b: (mask over a, uv in b, depth of a's points in b)."""
    pts = transform_points(relative_pose(fa.pose, fb.pose), fa.camera.backproject_image(fa.depth))
    uv, z = fb.camera.project(pts.reshape(-1, 3))
    inside = fb.camera.in_image(uv) & (z > 0)
    return inside, uv, z


def test_frames_have_the_documented_types_and_ranges():
    seq = SyntheticSequence(seed=0, num_frames=6, width=64, height=48)
    assert isinstance(seq, FrameSource) and len(seq) == 6
    f = seq[5]
    assert f.rgb.shape == (48, 64, 3) and f.rgb.dtype == np.float32
    assert 0 <= f.rgb.min() and f.rgb.max() <= 1
    assert f.depth.dtype == np.float32 and f.labels.dtype == np.uint8
    assert f.instances.dtype == np.int32
    assert f.source == "synthetic(seed=0)[5]" and f.index == 5
    assert 55 <= np.rad2deg(2 * np.arctan(0.5 * 64 / f.camera.fx)) <= 65
    frames = list(seq)
    assert len(frames) == 6
    for fr in frames:
        assert fr.depth.min() > 0.3                     # valid everywhere, no near-plane artefacts
        assert 0 <= fr.labels.min() and fr.labels.max() <= NUM_CLASSES
    # render_frame renders any view, the sequence's own frames included
    again = render_frame(seq.room, f.pose, f.camera)
    np.testing.assert_array_equal(again.rgb, f.rgb)


def test_same_seed_identical_different_seed_different():
    a = SyntheticSequence(seed=3, num_frames=4, width=64, height=48)
    b = SyntheticSequence(seed=3, num_frames=4, width=64, height=48)
    c = SyntheticSequence(seed=4, num_frames=4, width=64, height=48)
    for i in (0, 3):
        fa, fb = a[i], b[i]
        for name in ("rgb", "depth", "labels", "instances"):
            np.testing.assert_array_equal(getattr(fa, name), getattr(fb, name))
        np.testing.assert_array_equal(fa.pose.matrix(), fb.pose.matrix())
    assert not np.array_equal(a[0].rgb, c[0].rgb)
    assert not np.array_equal(a.poses[1].matrix(), c.poses[1].matrix())


def test_depth_reprojects_into_other_views():
    seq = SyntheticSequence(seed=2, num_frames=4, width=128, height=96)
    frames = list(seq)
    for ia, ib in [(0, 1), (1, 3), (3, 2)]:
        fa, fb = frames[ia], frames[ib]
        inside, uv, z = _warp(fa, fb)
        # inverse depth is affine in the image over a plane, so bilinear lookups of it are exact
        # inside planar regions; the z-test drops points occluded in b
        inv_b, _, _ = bilinear(1.0 / fb.depth.astype(np.float64), uv[inside])
        zb = 1.0 / inv_b
        err = np.abs(zb - z[inside])
        visible = err < 0.05 * z[inside]
        assert visible.mean() > 0.5
        assert np.median(err[visible]) < 1e-3


def test_brightness_constancy_between_views():
    seq = SyntheticSequence(seed=5, num_frames=3, width=128, height=96)
    fa, fb = seq[0], seq[1]
    inside, uv, z = _warp(fa, fb)
    zb = 1.0 / bilinear(1.0 / fb.depth.astype(np.float64), uv[inside])[0]
    visible = np.abs(zb - z[inside]) < 0.01 * z[inside]
    col_b = bilinear(fb.rgb.astype(np.float64), uv[inside][visible])[0]
    col_a = fa.rgb.reshape(-1, 3)[inside][visible]
    assert visible.sum() > 1000
    assert np.median(np.abs(col_a - col_b)) < 0.01
    # ... and the images are textured: photometric alignment needs gradients
    gy, gx = np.gradient(fa.gray)
    assert np.median(np.hypot(gx, gy)) > 0.005


def test_default_motion_matches_scenenet_table1():
    rot, trans = zip(*[_motion(SyntheticSequence(seed=s, num_frames=30, width=32, height=24))
                       for s in (0, 1, 7)])
    rot, trans = np.concatenate(rot), np.concatenate(trans)
    assert abs(rot.mean() - ROT_MEAN_DEG) < 0.3 * ROT_MEAN_DEG
    assert abs(trans.mean() - TRANS_MEAN) < 0.3 * TRANS_MEAN
    assert trans.std() > 0.2 * trans.mean()            # the speed varies, as in SceneNet
    small = _motion(SyntheticSequence(seed=0, num_frames=30, width=32, height=24,
                                      baseline="small"))
    large = _motion(SyntheticSequence(seed=0, num_frames=30, width=32, height=24,
                                      baseline="large"))
    assert small[0].mean() < rot.mean() < large[0].mean()
    assert small[1].mean() < trans.mean() < large[1].mean()


def test_cameras_stay_inside_the_room_clear_of_furniture():
    for seed in (0, 11):
        seq = SyntheticSequence(seed=seed, num_frames=40, width=32, height=24, baseline="large")
        eyes = np.stack([p.translation() for p in seq.poses])
        assert np.all(eyes > 0) and np.all(eyes < seq.room.size)
        assert seq.room.clearance(eyes).min() >= MIN_CLEARANCE - 1e-9


def test_every_class_appears_across_a_few_seeds():
    in_rooms, rendered = set(), set()
    for seed in range(6):
        seq = SyntheticSequence(seed=seed, num_frames=40, width=64, height=48)
        in_rooms |= set(seq.room.labels.tolist()) | set(seq.room.shell_labels.tolist())
        for f in seq:
            rendered |= set(np.unique(f.labels).tolist())
    assert in_rooms == set(range(1, NUM_CLASSES + 1))
    assert rendered == set(range(1, NUM_CLASSES + 1))


def test_rooms_mix_appearance_across_classes():
    # the same material family (e.g. wood) serves several classes within the rooms
    room = make_room(0)
    patterns = room.materials["pattern"]
    by_pattern = {}
    for lab, mat in zip(room.labels, room.material):
        by_pattern.setdefault(int(patterns[mat]), set()).add(int(lab))
    assert max(len(v) for v in by_pattern.values()) >= 3


def test_hold_out_seed_convention_and_bad_arguments():
    a = SyntheticSequence(seed=2, num_frames=2, width=32, height=24, hold_out=True)
    b = SyntheticSequence(seed=2 + HOLD_OUT_SEED, num_frames=2, width=32, height=24)
    assert a.held_out and b.held_out and a.seed == b.seed
    np.testing.assert_array_equal(a[1].rgb, b[1].rgb)
    assert not SyntheticSequence(seed=2, num_frames=1, width=32, height=24).held_out
    with pytest.raises(DataError, match="baseline"):
        SyntheticSequence(seed=0, num_frames=2, baseline="huge")
    with pytest.raises(DataError, match="num_frames"):
        SyntheticSequence(seed=0, num_frames=0)
    outside = gtsam.Pose3(gtsam.Rot3(), np.array([-1.0, 1.0, 1.0]))
    with pytest.raises(DataError, match="outside the room"):
        render_frame(a.room, outside, a.camera)
