"""Edge cases of scenecode_graph.metrics that the main suite leaves open: Umeyama's scale under
a reflection fix, the association window's closed end, the bootstrap's percentiles, median
scaling with predictions at the camera, the depth accumulator's per-image mean and normalised
entropy from logits."""
import gtsam
import numpy as np
import pytest

from scenecode_graph import metrics as M
from test_metrics import _noisy_matrices


def test_umeyama_scale_is_the_best_scale_for_the_returned_rotation():
    """On mirrored data the sign fix S changes the rotation, and the scale must follow it:
    s = trace(D S) / var, which is the least-squares scale for the returned R,
    sum((R xs_i) . xd_i) / sum |xs_i|^2 over centred points (trace(D) would ignore the flip)."""
    rng = np.random.default_rng(11)
    src = rng.normal(size=(30, 3)) * [3.0, 2.0, 0.3]
    dst = src * [1.0, 1.0, -1.0] + [0.5, -1.0, 2.0]  # mirrored in z: det(U) det(Vt) < 0
    R, t, s = M.umeyama(src, dst, with_scale=True)
    assert np.linalg.det(R) == pytest.approx(1.0)
    xs, xd = src - src.mean(0), dst - dst.mean(0)
    best = np.sum((xs @ R.T) * xd) / np.sum(xs ** 2)
    assert s == pytest.approx(best, rel=1e-12)
    assert s < 1.0  # the flipped thin axis cannot be matched, so the best scale shrinks
    np.testing.assert_allclose(t, dst.mean(0) - s * R @ src.mean(0), atol=1e-12)


def test_umeyama_recovers_an_exact_similarity():
    """Exact data dst = s R src + t: Umeyama returns s, R, t themselves (the textbook case,
    where no sign fix is needed)."""
    rng = np.random.default_rng(2)
    src = rng.normal(size=(15, 3))
    R = gtsam.Rot3.Expmap(np.array([-0.4, 0.7, 0.2])).matrix()
    t, s = np.array([2.0, -1.0, 0.3]), 2.5
    dst = s * src @ R.T + t
    R2, t2, s2 = M.umeyama(src, dst, with_scale=True)
    assert s2 == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-12)
    R3, _, s3 = M.umeyama(src, dst, with_scale=False)
    assert s3 == 1.0 and np.allclose(R3, R, atol=1e-12)


def test_associate_window_is_closed():
    """``max_diff`` is inclusive: a gap of exactly max_diff (0.25, exact in binary) pairs,
    one just beyond does not."""
    assert M.associate([0.0], [0.25], max_diff=0.25) == [(0, 0)]
    assert M.associate([0.0], [0.25], max_diff=0.2499999) == []
    assert M.associate([1.0, 2.0], [1.5, 2.5], max_diff=0.5) == [(0, 0), (1, 1)]


def _percentile(values, q):
    """Linear-interpolation percentile (numpy's default), by hand."""
    v = sorted(values)
    pos = q / 100 * (len(v) - 1)
    lo = int(np.floor(pos))
    hi = min(lo + 1, len(v) - 1)
    return v[lo] + (pos - lo) * (v[hi] - v[lo])


def test_paired_bootstrap_interval_is_2_5_to_97_5_percent():
    """low / high are the 2.5 / 97.5 % points of the resampled differences: a plain loop that
    draws the same groups (rng.integers(0, n_groups, (resamples, n_groups)) from the seed),
    sums the drawn groups' matrices and takes mIoU reproduces them to 1e-12."""
    rng = np.random.default_rng(21)
    a, b = _noisy_matrices(rng, 9, 0.35), _noisy_matrices(rng, 9, 0.25)
    groups = np.array([5, 5, 2, 2, 2, 9, 7, 7, 1])  # unsorted ids, unequal sizes
    resamples, seed = 300, 4
    r = M.paired_bootstrap_miou(a, b, groups=groups, resamples=resamples, seed=seed)
    ids = sorted(set(groups.tolist()))
    draws = np.random.default_rng(seed).integers(0, len(ids), (resamples, len(ids)))
    stats = []
    for row in draws:
        sum_a = np.zeros((M.N_IDS, M.N_IDS))
        sum_b = np.zeros((M.N_IDS, M.N_IDS))
        for k in row:
            members = groups == ids[k]
            sum_a += a[members].sum(0)
            sum_b += b[members].sum(0)
        stats.append(M.mean_iou(sum_b) - M.mean_iou(sum_a))
    assert r["low"] == pytest.approx(_percentile(stats, 2.5), abs=1e-12)
    assert r["high"] == pytest.approx(_percentile(stats, 97.5), abs=1e-12)
    assert r["fraction_positive"] == pytest.approx(np.mean([x > 1e-12 for x in stats]))
    assert r["difference"] == pytest.approx(M.mean_iou(b.sum(0)) - M.mean_iou(a.sum(0)))


def test_median_scaling_ignores_predictions_at_the_camera():
    """A predicted depth of 0 is a valid pixel for scoring, but it carries no scale: the
    medians are taken over positive predictions only, so pred = 1.7 gt with 40 % of the valid
    pixels at 0 still scales by exactly 1 / 1.7 (zeros stay zeros)."""
    rng = np.random.default_rng(8)
    gt = rng.uniform(1, 5, (10, 10))
    pred = 1.7 * gt
    at_camera = np.zeros(gt.size, bool)
    at_camera[rng.permutation(gt.size)[:40]] = True
    at_camera = at_camera.reshape(gt.shape)
    pred[at_camera] = 0.0
    out = M.median_scaled(pred, gt)
    np.testing.assert_allclose(out[~at_camera], gt[~at_camera], rtol=1e-12)
    assert np.all(out[at_camera] == 0.0)


def test_depth_accumulator_averages_images_not_pixels():
    """The dataset score is the plain mean of per-image metrics: an image with 3 valid
    pixels and one with 1 weigh the same (pooling the 4 pixels would give (3 e1 + e2) / 4);
    an image without a valid pixel is left out."""
    gt1 = np.array([1.0, 2.0, 4.0, 0.0])   # 3 valid pixels
    pred1 = np.array([1.1, 2.0, 4.0, 7.0])  # abs_rel 0.1 / 3, rmse sqrt(0.01 / 3)
    gt2 = np.array([0.0, 2.0, np.nan])       # 1 valid pixel
    pred2 = np.array([1.0, 3.0, 1.0])        # abs_rel 0.5, rmse 1
    acc = M.DepthAccumulator()
    acc.update(pred1, gt1)
    acc.update(pred2, gt2)
    acc.update(np.ones(2), np.zeros(2))     # no valid pixel: left out
    s = acc.scores()
    assert s["images"] == 2
    assert s["abs_rel"] == pytest.approx((0.1 / 3 + 0.5) / 2, rel=1e-12)
    assert s["rmse"] == pytest.approx((np.sqrt(0.01 / 3) + 1.0) / 2, rel=1e-12)

    def p(d):
        return M.PROXIMITY_A / (M.PROXIMITY_A + d)
    prox1 = abs(p(1.1) - p(1.0)) / 3
    prox2 = abs(p(3.0) - p(2.0))
    assert s["proximity_l1"] == pytest.approx((prox1 + prox2) / 2, rel=1e-12)


def test_entropy_from_logits_normalised_by_log_classes():
    """Equal logits over 13 classes are the uniform distribution: entropy log 13 nats, and
    exactly 1 when normalised by log C (not by C), along any axis."""
    logits = np.full((2, 3, 13), 3.7)
    np.testing.assert_allclose(M.entropy_from_logits(logits), np.log(13), rtol=1e-12)
    np.testing.assert_allclose(M.entropy_from_logits(logits, normalise=True), 1.0, rtol=1e-12)
    moved = np.moveaxis(logits, -1, 0)
    np.testing.assert_allclose(M.entropy_from_logits(moved, axis=0, normalise=True), 1.0,
                               rtol=1e-12)
    # two equally likely classes out of 13: log 2 nats, log 2 / log 13 normalised
    two = np.full(13, -1e3)
    two[[3, 8]] = 0.0
    assert M.entropy_from_logits(two, normalise=True) == pytest.approx(np.log(2) / np.log(13))


def test_semantic_scores_take_any_class_count_and_refuse_a_matrix_that_is_not_one():
    gt = np.array([[1, 2, 3, 0], [3, 3, 1, 2]])
    pred = np.array([[1, 2, 1, 3], [3, 0, 1, 2]])
    cm = M.confusion_matrix(gt, pred, num_classes=3)
    assert cm.shape == (4, 4) and cm.sum() == 7  # the unknown pixel is not counted
    scores = M.semantic_scores(cm)
    # ids 1: TP 2, gt 2, pred 3 -> 2/3; 2: 2/2; 3: TP 1, gt 3, pred 1 -> 1/3 (the pixel of
    # unknown truth predicted 3 is not counted)
    assert scores["miou"] == pytest.approx((2 / 3 + 1 + 1 / 3) / 3)
    assert scores["pixel_acc"] == pytest.approx(5 / 7)
    assert list(scores["iou"]) == ["1", "2", "3"]
    assert list(M.semantic_scores(np.eye(M.N_IDS))["iou"])[0] == "bed"
    with pytest.raises(M.DataError, match="ids 0..3"):
        M.confusion_matrix(gt, pred + 1, num_classes=3)
    for bad in (np.zeros((4, 5)), np.zeros((2, 2)), np.zeros(16)):
        with pytest.raises(M.DataError, match="square and id-indexed"):
            M.mean_iou(bad)
