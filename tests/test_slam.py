"""SLAM end to end on known truth: oracle decoders (true depth and labels at known codes)."""
import warnings

import numpy as np
import pytest

from scenecode_graph.data.frame import Frame
from scenecode_graph.data.synthetic import SyntheticSequence, held_out_seed
from scenecode_graph.evaluation import evaluate_run
from scenecode_graph.metrics import trajectory_length
from scenecode_graph.oracle import OracleDecoder
from scenecode_graph.slam import SemanticSlam, SlamConfig


@pytest.fixture(scope="module")
def frames():
    return list(SyntheticSequence(seed=held_out_seed(1), num_frames=16, width=128, height=96,
                                  baseline="small"))


def test_slam_tracks_maps_and_fuses(frames):
    slam = SemanticSlam(OracleDecoder(), SlamConfig())
    reports = [slam.process(f) for f in frames]
    assert sum(r.is_keyframe for r in reports) >= 3
    assert all(r.tracking.ok for r in reports[1:])
    m = evaluate_run(slam.kmap, slam.trajectory, {f.index: f for f in frames}, 1.0, len(frames))
    length = trajectory_length([f.pose for f in frames])
    assert m["ate_rmse_m"] < 0.05 * length  # the target: ATE under 5% of the length
    assert m["depth_abs_rel_optimised"] < 0.5 * m["depth_abs_rel_zero_code"]
    assert m["miou_fused"] > m["miou_zero_code"] + 0.1
    for r in reports:
        for stage in r.mapping:
            assert stage.errors[-1] <= stage.errors[0]


def test_black_frame_mid_sequence_is_skipped(frames):
    slam = SemanticSlam(OracleDecoder(), SlamConfig())
    seq = list(frames[:8])
    black = seq[4]
    seq[4] = Frame(np.zeros_like(black.rgb), black.camera, index=black.index, source="black")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        reports = [slam.process(f) for f in seq]
    assert reports[4].pose is None and not reports[4].tracking.ok
    assert any("tracking failed at frame 4" in str(w.message) for w in caught)
    assert all(r.tracking.ok for r in reports[5:])  # re-tracked against the keyframe
    assert 4 not in [i for i, _, _ in slam.trajectory]
    # SLAM starts at the identity: compare with the true motion since the first frame
    true_motion = seq[0].pose.between(seq[-1].pose)
    err = np.linalg.norm(slam.trajectory[-1][2].between(true_motion).translation())
    assert err < 0.05
