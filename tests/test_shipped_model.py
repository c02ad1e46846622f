"""The shipped default model: loads safely, is small, and runs the default job end to end."""
import json

import gtsam
import numpy as np
import pytest

from networks import DEFAULT_MODEL, load_model
from scenecode_graph import run_sequence


def test_shipped_model_loads_and_is_small():
    model = load_model()
    assert DEFAULT_MODEL.stat().st_size <= 25 * 2 ** 20
    assert (model.config.width, model.config.height, model.config.code_size) == (128, 96, 32)
    assert (DEFAULT_MODEL.parent / "default.md").is_file()  # the model card


def test_default_run_sequence_on_a_short_sequence(tmp_path):
    rc = run_sequence.main(["--frames", "8", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["frames_per_second"] > 0
    assert metrics["miou_zero_code"] is not None and metrics["ate_rmse_m"] is not None


@pytest.mark.parametrize("seed", [500204, 500207])
def test_two_view_sfm_aligns_coarse_to_fine_before_the_schedule(seed):
    # two training-range pairs, 2 frames apart, where the staged schedule from the identity alone
    # converges to a wrong motion (4.4 and 8.9 deg when measured); the tracker's coarse-to-fine
    # alignment first puts it within about 1 deg and 5 cm
    from scenecode_graph.data.synthetic import SyntheticSequence
    from scenecode_graph.mapping import MappingConfig
    from scenecode_graph.two_view import two_view_sfm
    model = load_model()
    seq = SyntheticSequence(seed=seed, num_frames=3, width=128, height=96, baseline="small")
    a, b = seq[0], seq[2]
    true_T_ba = b.pose.between(a.pose)

    def errors(align):
        err = two_view_sfm(model, a, b, MappingConfig(), align=align).T_ba.between(true_T_ba)
        return (np.rad2deg(np.linalg.norm(gtsam.Rot3.Logmap(err.rotation()))),
                np.linalg.norm(err.translation()))
    rot_plain, _ = errors(False)
    rot, trans = errors(True)
    assert rot_plain > 4.0
    assert rot < 2.0 and trans < 0.06


def test_shipped_model_slam_keeps_poses_healthy_over_a_long_run():
    # the real network on 40 frames of a training-range room: every frame tracked, every pose a
    # rotation to rounding (rounding once grew 2.4x per frame in the motion model; the oracle
    # test in test_slam.py sees 16 frames), and the trajectory within a loose bound
    import warnings
    from scenecode_graph.data.synthetic import SyntheticSequence
    from scenecode_graph.metrics import ate_rmse, trajectory_length
    from scenecode_graph.slam import SemanticSlam, SlamConfig
    frames = list(SyntheticSequence(seed=500100, num_frames=40, width=128, height=96,
                                    baseline="small"))
    slam = SemanticSlam(load_model(), SlamConfig())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        reports = [slam.process(f) for f in frames]
    assert all(r.tracking.ok for r in reports[1:])
    poses = ([p for _, _, p in slam.tracked_trajectory] + [p for _, _, p in slam.trajectory]
             + [slam.kmap.pose(i) for i in slam.kmap.indices])
    for p in poses:
        R = p.rotation().matrix()
        assert np.all(np.isfinite(p.matrix()))
        assert np.abs(R @ R.T - np.eye(3)).max() < 1e-12
    est = [p for _, _, p in slam.trajectory]
    truth = [frames[0].pose.between(frames[i].pose) for i, _, _ in slam.trajectory]
    # measured: 4.9 % of the length (an identity trajectory: 24 %)
    assert ate_rmse(est, truth) < 0.10 * trajectory_length([f.pose for f in frames])
