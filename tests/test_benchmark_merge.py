"""benchmarks.slam: --merge joins parts of one mode on different seeds, not overwriting them;
its config options reach SLAM."""
import json
from dataclasses import replace

import pytest

import benchmarks.common
from benchmarks import slam


def _part(seed, ate, mode="mono"):
    seq = {k: 0.5 for k in slam.KEYS}
    seq.update({"seed": seed, "ate_rmse_m": ate, "ate_rmse_sim3_m": ate / 2,
                "trajectory_length_m": 10.0, "tracking_fps": 25.0, "mapping": [[4, 8, 3000.0]],
                "depth_abs_rel_zero_code_median_scaled": 0.2,
                "depth_abs_rel_optimised_median_scaled": 0.1})
    return {"modes": {mode: {"sequences": [seq]}}, "frames": 100, "baseline": "small",
            "resolution": "128x96", "command": f"python -m benchmarks.slam --first-seed {seed}"}


@pytest.fixture
def results_dir(tmp_path, monkeypatch):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    return tmp_path


def test_merge_joins_one_mode_run_on_two_seed_ranges(results_dir):
    for name, seed, ate in (("a", 500110, 0.4), ("b", 500120, 0.8)):
        (results_dir / f"{name}.json").write_text(json.dumps(_part(seed, ate)))
    slam.merge(["a", "b"], "joined")
    out = json.loads((results_dir / "joined.json").read_text())
    assert [s["seed"] for s in out["modes"]["mono"]["sequences"]] == [500110, 500120]
    assert out["summary"]["ate_percent_of_length"] == pytest.approx(6.0)  # 4 % and 8 %
    assert set(out["runs"]) == {"a", "b"}
    assert (out["backend"], out["model"]) == ("window", "shipped")  # recorded in the merge
    assert (results_dir / "joined_mapping.png").exists()


def test_a_failed_sequence_is_counted_not_hidden_in_the_means(capsys):
    ok, failed = _part(1, 0.4)["modes"]["mono"]["sequences"][0], {"seed": 2, "mapping": []}
    failed.update({k: None for k in slam.KEYS})
    out = slam.summarise([ok, failed])
    assert (out["sequences_averaged"], out["failed_seeds"]) == (2, [2])
    assert out["ate_rmse_m"] == pytest.approx(0.4)  # the mean of the one that has an ATE
    assert "1 of 2 sequences have no ATE (seeds [2])" in capsys.readouterr().out
    assert slam.summarise([ok])["failed_seeds"] == []


def test_tracking_counts_are_summed_over_the_sequences_that_record_them():
    seqs = [_part(seed, 0.4)["modes"]["mono"]["sequences"][0] for seed in (1, 2, 3)]
    for seq, rejections, retries in zip(seqs, (0, 2, 1), (1, 2, None)):
        seq["tracking_rejections"] = rejections
        if retries is not None:  # the third as recorded before the retry count existed
            seq["tracking_retries_accepted"] = retries
    for seq, reasons in zip(seqs, ({"first": 1, "zncc": 2}, {"first": 1, "rotation": 3}, None)):
        if reasons is not None:  # the third as recorded before the reasons existed
            seq["keyframe_reasons"] = reasons
    out = slam.summarise(seqs[:2])
    assert (out["tracking_rejections"], out["tracking_retries_accepted"]) == (2, 3)
    assert out["keyframe_reasons"] == {"first": 2, "rotation": 3, "zncc": 2}
    # a merge with a sequence that predates a count: not a total over some of the sequences
    out = slam.summarise(seqs)
    assert out["tracking_rejections"] == 3
    assert out["tracking_retries_accepted"] is None and out["keyframe_reasons"] is None
    assert slam.summarise(seqs[2:])["tracking_retries_accepted"] is None  # not a 0


def test_merge_of_two_modes_keeps_both(results_dir):
    (results_dir / "m.json").write_text(json.dumps(_part(1, 0.4)))
    (results_dir / "r.json").write_text(json.dumps(_part(1, 0.2, mode="rgbd")))
    slam.merge(["m", "r"])
    out = json.loads((results_dir / "slam.json").read_text())
    assert set(out["modes"]) == {"mono", "rgbd"}
    assert out["summary"] == out["modes"]["mono"]["summary"]


@pytest.mark.parametrize("change, message", [
    (lambda b: b.update(frames=50), "differ in frames"),
    (lambda b: b["modes"]["mono"]["sequences"][0].update(seed=500110), "a sequence twice"),
    (lambda b: b["modes"]["mono"]["sequences"][0].update(refined={}), "mixes runs"),
    (lambda b: b.update(backend="isam2"), "differ in backend"),  # a: before the key, window
    (lambda b: b.update(photometric_occlusion=0.1), "differ in photometric_occlusion"),
    (lambda b: b.update(semantic_prior_sigma=0.2), "differ in semantic_prior_sigma"),
    (lambda b: b.update(stages=["geometry"]), "differ in stages"),
    (lambda b: b.update(out_of_view_cost=2.0), "differ in out_of_view_cost"),
    (lambda b: b.update(model="runs/x/model.pt"), "differ in model"),
    # a: recorded before the key, when the rule was off; b: today's default, recorded as taken
    (lambda b: b.update(keyframe_min_zncc=0.7), "differ in keyframe_min_zncc"),
    (lambda b: b["modes"]["mono"]["sequences"][0].pop("seed"), "do not all record their seed"),
])
def test_merge_refuses_parts_that_do_not_belong_together(results_dir, change, message):
    a, b = _part(500110, 0.4), _part(500120, 0.8)
    change(b)
    (results_dir / "a.json").write_text(json.dumps(a))
    (results_dir / "b.json").write_text(json.dumps(b))
    with pytest.raises(SystemExit, match=message):
        slam.merge(["a", "b"], "joined")
    assert not (results_dir / "joined.json").exists()


def test_photometric_occlusion_option_reaches_the_mapping_config_and_is_off_by_default():
    assert slam.slam_config(False).mapping.graph.photometric.occlusion_threshold is None
    config = slam.slam_config(True, 0.1)
    photometric = config.mapping.graph.photometric
    assert (photometric.occlusion_threshold, photometric.occlusion_weight) == (0.1, 0.1)
    assert config.rgbd and photometric.stride == slam.SlamConfig().mapping.graph.photometric.stride


def test_semantic_prior_stages_and_out_of_view_options_reach_their_configs_alone():
    default = slam.SlamConfig()
    assert slam.slam_config(True) == slam.SlamConfig(rgbd=True)
    config = slam.slam_config(True, None, "window", 0.2)
    assert config.mapping.graph.semantic_prior_sigma == 0.2
    assert replace(config.mapping.graph, semantic_prior_sigma=0.05) == default.mapping.graph
    both = slam.slam_config(False, 0.1, "window", 0.2).mapping.graph  # the two options combine
    assert both.photometric.occlusion_threshold == 0.1 and both.semantic_prior_sigma == 0.2
    assert default.mapping.stages == ("geometry", "semantics", "joint")
    two = slam.slam_config(True, None, "window", None, ["geometry", "semantics"])
    assert two.mapping.stages == ("geometry", "semantics")
    assert replace(two.mapping, stages=default.mapping.stages) == default.mapping
    charged = slam.slam_config(False, None, "window", None, None, 2.0)
    assert charged.tracking.out_of_view_cost == 2.0
    assert replace(charged.tracking, out_of_view_cost=default.tracking.out_of_view_cost) == \
        default.tracking and charged.mapping == default.mapping


def test_backend_option_reaches_the_slam_config_and_is_the_window_by_default():
    assert slam.slam_config(False).backend == "window"
    config = slam.slam_config(False, None, "isam2")
    assert config.backend == "isam2" and config.mapping == slam.SlamConfig().mapping


@pytest.mark.parametrize("given, recorded", [([], slam.SlamConfig().keyframe_min_zncc),
                                              (["--keyframe-min-zncc", "0"], 0.0)])
def test_a_run_records_the_keyframe_min_zncc_it_took(results_dir, monkeypatch, given, recorded):
    # an unset option is recorded as the library's value, not None: the default changed in
    # session 23 (0 -> 0.7), and a None would let a run merge with one from before the change
    import types
    import networks
    seen = []

    def fake_run(model, seed, *args, keyframe_min_zncc=None, **kwargs):
        seen.append(keyframe_min_zncc)
        seq = _part(seed, 0.4)["modes"]["mono"]["sequences"][0]
        slam.add_percentages(seq)  # the figures the run's progress line prints
        seq.update({f"miou_{m}{n}": 0.5 for m in slam.ELEMENTWISE for n in slam.NEIGHBOURS})
        return seq
    monkeypatch.setattr(slam, "run_sequence", fake_run)
    monkeypatch.setattr(networks, "load_model", lambda path=None: types.SimpleNamespace(
        config=types.SimpleNamespace(width=128, height=96)))
    slam.main(["--sequences", "1", "--modes", "mono", "--result-name", "kz", *given])
    out = json.loads((results_dir / "kz.json").read_text())
    assert out["keyframe_min_zncc"] == recorded and seen == [float(given[1]) if given else None]
    assert given or recorded == 0.7  # the documented default (README, SlamConfig)


@pytest.mark.parametrize("value", ["1.5", "nan", "-0.1"])
def test_a_keyframe_min_zncc_outside_0_1_is_refused(value, capsys):
    with pytest.raises(SystemExit):
        slam.main(["--modes", "mono", "--keyframe-min-zncc", value])
    assert "--keyframe-min-zncc" in capsys.readouterr().err


def test_a_run_recorded_with_the_option_unset_merges_as_the_default_it_took(results_dir):
    # runs of session 23 before the value was recorded wrote None for an unset option (then 0)
    a, b = _part(500110, 0.4), _part(500120, 0.8)
    a["keyframe_min_zncc"], b["keyframe_min_zncc"] = None, 0.0
    (results_dir / "a.json").write_text(json.dumps(a))
    (results_dir / "b.json").write_text(json.dumps(b))
    assert slam.merge(["a", "b"], "joined")["keyframe_min_zncc"] == 0.0
