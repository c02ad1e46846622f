"""The two-view and SLAM benchmarks' own loops, run small: what they report is what their
labels say (the motion a pair really has, every frame tracked, lengths from the poses)."""
import json

import gtsam
import numpy as np
import pytest

import benchmarks.common
from benchmarks import slam, two_view
from scenecode_graph.data.synthetic import SyntheticSequence, held_out_seed
from scenecode_graph.slam import KEYFRAME_REASONS as SLAM_KEYFRAME_REASONS


def test_two_view_reports_the_pairs_true_motion(tmp_path, monkeypatch, untrained_model_path,
                                                capsys):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    two_view.main(["--pairs", "2", "--gap", "2", "--model", str(untrained_model_path)])
    out = json.loads((tmp_path / "two_view.json").read_text())
    motion, turn = [], []
    for i in range(2):
        seq = SyntheticSequence(seed=held_out_seed(two_view.SCENE_OFFSET + i), num_frames=3,
                                width=128, height=96, baseline="small")
        T = seq[2].pose.between(seq[0].pose)
        motion.append(np.linalg.norm(T.translation()))
        turn.append(np.rad2deg(np.linalg.norm(gtsam.Rot3.Logmap(T.rotation()))))
    assert out["true_translation_m"]["mean"] == pytest.approx(np.mean(motion))
    assert out["true_rotation_deg"]["median"] == pytest.approx(np.median(turn))
    assert (out["pairs"], out["gap"], out["resolution"]) == (2, 2, "128x96")
    assert set(out["translation_direction_error_deg"]) == {"median", "mean"}
    # (the formulas are checked on known estimates below; here: both pairs reach the table)
    assert all(np.isfinite(v) and v > 0 for v in out["translation_length_ratio"].values())
    assert all(np.isfinite(v) for v in out["translation_direction_error_deg"].values())
    for key in ("depth_abs_rel", "depth_abs_rel_median_scaled", "miou"):
        assert set(out[key]) == {"zero_code", "optimised"}
        assert all(np.isfinite(v) for v in out[key].values())
    with pytest.raises(SystemExit):
        two_view.main(["--pairs", "0"])
    assert "--pairs" in capsys.readouterr().err


def test_two_view_motion_errors_on_known_estimates():
    truth = gtsam.Pose3(gtsam.Rot3.Ypr(0.1, -0.05, 0.02), np.array([0.1, 0.0, -0.05]))
    exact = two_view.motion_errors(truth, truth)
    assert exact == pytest.approx({"rotation_deg": 0.0, "translation_m": 0.0,
                                   "direction_deg": 0.0, "scale_ratio": 1.0}, abs=1e-6)
    # the right direction at twice the length: as far off in metres as standing still, but
    # the direction is exact and the length ratio says what is wrong
    doubled = gtsam.Pose3(truth.rotation(), 2 * truth.translation())
    e = two_view.motion_errors(doubled, truth)
    length = np.linalg.norm(truth.translation())
    assert e["translation_m"] == pytest.approx(length)
    assert e["direction_deg"] == pytest.approx(0.0, abs=1e-6) and e["scale_ratio"] == 2.0
    # a 5 degree turn of the rotation and a sideways translation of the same length
    turned = gtsam.Pose3(truth.rotation().compose(gtsam.Rot3.Rz(np.deg2rad(5))),
                         np.array([0.0, np.linalg.norm(truth.translation()), 0.0]))
    e = two_view.motion_errors(turned, truth)
    assert e["rotation_deg"] == pytest.approx(5.0)
    assert e["direction_deg"] == pytest.approx(90.0) and e["scale_ratio"] == pytest.approx(1.0)


def test_slam_benchmark_sequence_tracks_every_frame_and_measures_the_path():
    from networks import load_model
    model = load_model()  # the shipped model: an untrained one loses track at once
    seed = held_out_seed(slam.SCENE_OFFSET)
    m = slam.run_sequence(model, seed, 8, "small", rgbd=True)
    poses = [f.pose for f in SyntheticSequence(seed=seed, num_frames=8, width=128, height=96,
                                               baseline="small")]
    length = sum(np.linalg.norm(a.between(b).translation()) for a, b in zip(poses, poses[1:]))
    assert m["trajectory_length_m"] == pytest.approx(length)
    assert (m["seed"], m["tracked_frames"]) == (seed, 8) and m["keyframes"] >= 1
    assert m["tracking_rejections"] == 0 and m["tracking_retries_accepted"] == 0
    # every keyframe is counted under the rule that made it, the first under "first"
    assert sum(m["keyframe_reasons"].values()) == m["keyframes"]
    assert m["keyframe_reasons"]["first"] == 1
    assert set(m["keyframe_reasons"]) <= {"first", *SLAM_KEYFRAME_REASONS}
    assert 0.6 <= m["tracking_zncc_min"] <= m["tracking_zncc_median"] <= 1.0
    assert m["ate_percent_of_length"] == pytest.approx(100 * m["ate_rmse_m"] / length)
    assert m["ate_rmse_sim3_m"] <= m["ate_rmse_m"] + 1e-12  # Sim3 has one freedom more
    summary = slam.summarise([m])
    assert (summary["sequences_averaged"], summary["failed_seeds"]) == (1, [])
    assert summary["ate_rmse_m"] == pytest.approx(m["ate_rmse_m"])
    assert (summary["tracking_zncc_min"], summary["tracking_rejections"],
            summary["tracking_retries_accepted"]) == (m["tracking_zncc_min"], 0, 0)
    assert summary["keyframe_reasons"] == m["keyframe_reasons"]


def test_tracking_accept_counts_each_track_once_and_zncc_only_removes():
    from benchmarks import tracking_accept as ta
    records = ta.tracks(1, rotations=(0, 30), translations=(0.0,))
    assert len(records) == 3 * 2 * 2  # baselines x frame gaps x starts
    # started at the truth on the small baseline one frame on: found, and accepted
    easy = [t for t in records if (t["baseline"], t["gap"], t["start_deg"]) == ("small", 1, 0)]
    assert easy[0]["accepted"] and not ta.beyond(easy[0]["error"], ta.RIGHT)
    assert easy[0]["zncc"] > 0.8  # 0.90: seed 0 is a low-contrast room
    table = ta.summarise(records, 0.6)
    total = table["all"]["total"]
    assert total["tracks"] == len(records)
    for c in [*table["all"].values(), *table["keyframe_motion"].values()]:
        a = c["without_zncc"]
        assert a["right"] + a["wrong"] <= a["accepted"] <= c["tracks"]
        assert a["grossly_wrong"] <= a["wrong"]
    sweep = ta.threshold_sweep(records)
    assert sweep["zncc"]["0.6"] == {k: total["with_zncc"][k]
                                    for k in ("wrong", "grossly_wrong", "right")}
    assert sweep["right_zncc_min"] == min(t["zncc"] for t in accepted_right(records, ta))
    rows = [c for k, c in table["all"].items() if k not in ("total", "exact start")]
    assert table["all"]["exact start"]["tracks"] == 6  # translations (0,): the 0-deg row
    for k in total["without_zncc"]:
        assert sum(c["without_zncc"][k] for c in rows) == total["without_zncc"][k]
    accepted = [t for t in records if t["accepted"]]
    assert total["with_zncc"]["accepted"] == sum(t["zncc"] >= 0.6 for t in accepted)


def accepted_right(records, ta):
    return [t for t in records if t["accepted"] and not ta.beyond(t["error"], ta.RIGHT)]


def test_tracking_accept_with_a_wrong_code_tracks_a_wrong_depth():
    from benchmarks import tracking_accept as ta
    true = ta.tracks(1, rotations=(0,), translations=(0.0,))
    zero = ta.tracks(1, rotations=(0,), translations=(0.0,), code_scale=0.0)
    assert all(t["depth_abs_rel"] < 1e-9 for t in true)
    assert all(t["depth_abs_rel"] > 0.01 for t in zero)


def test_tracking_accept_writes_its_table(tmp_path, monkeypatch):
    from benchmarks import tracking_accept as ta
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    monkeypatch.setattr(ta, "START_ROTATIONS_DEG", (0,))
    monkeypatch.setattr(ta, "START_TRANSLATIONS_M", (0.0,))
    ta.main(["--seeds", "1", "--result-name", "acc"])
    data = json.loads((tmp_path / "acc.json").read_text())
    assert data["min_zncc"] == 0.6 and data["table"]["all"]["total"]["tracks"] == 6
    assert set(data["threshold_sweep"]["zncc"]) == {"0.4", "0.5", "0.6", "0.7", "0.8"}
    assert 0 < data["speed"]["zncc_ms"] < data["speed"]["track_ms"]
    assert data["out_of_view_cost"] == ta.TrackingConfig().out_of_view_cost  # the default's
    cost = data["charge_cost"]  # the same tracks with and without the charge
    assert cost["out_of_view_cost"] == ta.CHARGE > 0 == data["out_of_view_cost"]
    assert cost["track_ms_with_charge"] > 0 and cost["track_ms_without_charge"] > 0
    assert cost["iterations_with_charge"] >= 1 and cost["iterations_without_charge"] >= 1
    kbs = data["keep_better_start_cost"]  # and with and without keep_better_start
    assert kbs["track_ms_with"] > 0 and kbs["track_ms_without"] > 0
    assert kbs["iterations_with"] >= 1 and kbs["iterations_without"] >= 1
    assert data["keep_better_start"] is ta.TrackingConfig().keep_better_start
    ta.main(["--seeds", "1", "--out-of-view-cost", "7", "--result-name", "acc7"])
    assert json.loads((tmp_path / "acc7.json").read_text())["out_of_view_cost"] == 7.0


def test_tracking_accept_passes_the_out_of_view_cost_to_the_tracker(monkeypatch):
    from benchmarks import tracking_accept as ta
    seen = []
    real = ta.Tracker.__init__

    def spy(self, config=ta.TrackingConfig()):
        seen.append(config.out_of_view_cost)
        real(self, config)
    monkeypatch.setattr(ta.Tracker, "__init__", spy)
    ta.tracks(1, rotations=(0,), translations=(0.0,), out_of_view_cost=3.5)
    assert seen == [3.5]


def test_slam_elementwise_baseline_fuses_overlapping_keyframes_on_truth():
    """The SLAM benchmark's SemanticFusion-style baseline, on a map whose poses are the truth
    and whose zero-code labels are wrong in each keyframe its own way (oracle decodings, random
    true semantic codes): fusing the overlapping keyframes beats each one alone where the
    association's depth is right (the map's, at the true depth code; or the measured one), and
    gains less where it is the map's wrong depth; a keyframe with no overlapping one keeps its
    own labels."""
    from scenecode_graph.keyframes import KeyframeMap
    from scenecode_graph.metrics import SemanticAccumulator
    from scenecode_graph.oracle import oracle_decoding
    frames = list(SyntheticSequence(seed=3, num_frames=4, width=64, height=48, baseline="small"))

    def keyframe_map(chosen, depth_code_std):
        rng = np.random.default_rng(0)
        kmap = KeyframeMap()
        for f in chosen:  # the map starts at depth code 0: the true depth only for std 0
            kmap.add(f, oracle_decoding(f, rng, depth_code_std * rng.normal(size=4),
                                        1.5 * rng.normal(size=4)), f.pose, index=f.index)
        return kmap

    def zero_code_miou(kmap):
        acc = SemanticAccumulator()
        for kf in kmap:
            acc.update(kf.frame.labels, kmap.labels(kf.index, zero_code=True))
        return acc.scores()["miou"]
    kmap = keyframe_map(frames, 0.0)
    zero, fused = zero_code_miou(kmap), slam.elementwise_miou(kmap, measured_depth=False)
    assert fused["miou_multiplication"] > zero + 0.05 and fused["miou_average"] > zero + 0.05
    wrong = keyframe_map(frames, 1.0)  # its decoded depth about 8 % off
    by_map = slam.elementwise_miou(wrong, measured_depth=False)["miou_multiplication"]
    measured = slam.elementwise_miou(wrong, measured_depth=True)["miou_multiplication"]
    assert measured > by_map + 0.05 and measured > zero_code_miou(wrong) + 0.05
    alone = keyframe_map(frames[:1], 0.0)
    assert slam.elementwise_miou(alone, measured_depth=False)["miou_multiplication"] == \
        pytest.approx(zero_code_miou(alone), abs=1e-12)


def test_slam_elementwise_baseline_over_the_links_takes_only_near_keyframes(monkeypatch):
    """miou_METHOD_links fuses each keyframe only with the keyframes within the window's links;
    on a map of three overlapping keyframes with links of 1 it leaves out the pair 0-2."""
    from scenecode_graph.keyframes import KeyframeMap
    from scenecode_graph.oracle import oracle_decoding
    frames = list(SyntheticSequence(seed=3, num_frames=3, width=64, height=48, baseline="small"))
    rng = np.random.default_rng(0)
    kmap = KeyframeMap()
    for f in frames:
        kmap.add(f, oracle_decoding(f, rng, np.zeros(4), 1.5 * rng.normal(size=4)), f.pose,
                 index=f.index)
    fused, real = [], slam.elementwise_fusion

    def recording(views, method):
        fused.append([v.levels[0] for v in views])
        return real(views, method)
    monkeypatch.setattr(slam, "elementwise_fusion", recording)
    monkeypatch.setitem(slam.NEIGHBOURS, "_links", 1)
    slam.elementwise_miou(kmap, measured_depth=False)
    ids = {id(kmap[k].levels[0]): k for k in kmap.indices}
    # per keyframe: all its overlapping keyframes, then those within 1, each for two methods
    assert [[ids[id(d)] for d in views] for views in fused[::2]] == [
        [0, 1, 2], [0, 1], [1, 0, 2], [1, 0, 2], [2, 0, 1], [2, 1]]


def test_tracking_plain_wall_slides_with_the_plain_tracker_and_stays_otherwise(tmp_path,
                                                                                monkeypatch):
    """One pair of the plain-wall turn (frames 73 -> 74 of room 500114, true depth, true start):
    the free tracker walks away, the others stay; the JSON holds each setting, per pair."""
    from benchmarks import tracking_plain_wall as pw
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    pw.main(["--first", "73", "--last", "74", "--result-name", "wall"])
    data = json.loads((tmp_path / "wall.json").read_text())
    assert set(data["summary"]) == set(pw.SETTINGS)
    assert all(s["pairs"] == 1 for s in data["summary"].values())
    free = data["summary"].pop("free")["rotation_error_deg_max"]
    assert free > 3.0 and all(s["rotation_error_deg_max"] < 1.0
                              for s in data["summary"].values())
    assert data["pairs"]["free"][0]["pair"] == [73, 74]
