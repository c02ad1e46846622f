"""The benchmarks' command lines: bad input is one ``error:`` line naming the option, file or
value (exit status 2, no traceback), counts below their minimum are refused by name before
anything is measured or written, and ``--result-name`` sends a trial run's files to a name of
its own (figures beside the JSON, wherever the command runs from)."""
import json
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import gtsam
import numpy as np
import pytest

import benchmarks.common
from benchmarks import (code_capacity, factor_speed, label_fusion, precompute_speed,
                        render_speed, slam, tracking_accept, tracking_plain_wall, train_speed,
                        two_view)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def results_dir(tmp_path, monkeypatch):
    """RESULTS_DIR in a temporary folder, and the working directory in another one (so that a
    file written relative to the working directory shows)."""
    results = tmp_path / "results"
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", results)
    cwd = tmp_path / "cwd"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    return results


def _refused(main, argv, capsys) -> str:
    """main(argv) must exit with status 2 and one error on stderr, not a traceback."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error:" in err
    return err


@pytest.mark.parametrize("module, extra", [
    (two_view, ["--pairs", "1"]),
    (slam, ["--sequences", "1", "--frames", "2", "--modes", "mono"]),
    (label_fusion, ["--references", "1", "--figures", "0"]),
    (precompute_speed, ["--frames", "1"]),
])
def test_a_missing_model_is_one_error_line_naming_it(module, extra, results_dir, tmp_path,
                                                     capsys):
    missing = tmp_path / "nonexistent.pt"
    err = _refused(module.main, [*extra, "--model", str(missing)], capsys)
    assert f"error: {missing}: model file not found" in err
    assert not results_dir.exists() or not list(results_dir.glob("*.json"))


def test_the_command_line_exits_with_status_2_and_no_traceback(tmp_path):
    missing = tmp_path / "nonexistent.pt"
    run = subprocess.run([sys.executable, "-m", "benchmarks.two_view", "--model", str(missing)],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 2
    assert run.stderr.strip() == f"error: {missing}: model file not found"


@pytest.mark.parametrize("module, argv, named", [
    (slam, ["--baseline", "bogus"], "argument --baseline: invalid choice: 'bogus'"),
    (slam, ["--merge", "nope"], "nope.json: --merge: no such result"),
    (slam, ["--merge", "a", "b", "--result-name", "a"], "--result-name a is one of the --merge"),
    (slam, ["--photometric-occlusion", "-1"], "--photometric-occlusion -1.0"),
    (slam, ["--semantic-prior-sigma", "0"], "--semantic-prior-sigma 0.0: GraphConfig: "
                                            "semantic_prior_sigma must be finite and positive"),
    (slam, ["--out-of-view-cost", "-1"], "--out-of-view-cost -1.0: TrackingConfig: "
                                         "out_of_view_cost must be finite and >= 0"),
    (precompute_speed, ["--threads", "0"], "argument --threads: must be >= 1, got 0"),
    (precompute_speed, ["--frames", "1", "--batch-size", "2"], "--frames 1 is fewer than "
                                                               "--batch-size 2"),
    (train_speed, ["--configs", "resnet_tiny"], "argument --configs: 'resnet_tiny'"),
    (train_speed, ["--configs", "resnet99:8"], "--configs resnet99:8"),
    (train_speed, ["--width", "100"], "--width 100"),
    (render_speed, ["--frames", "2", "--seeds", "3"], "--frames 2 is fewer than --seeds 3"),
    (two_view, ["--result-name", "../two_view"], "argument --result-name: '../two_view'"),
    (tracking_plain_wall, ["--first", "5", "--last", "3"], "--first 5 and --last 3 must"),
    (label_fusion, ["--result-name", "a/b"], "argument --result-name: 'a/b'"),
])
def test_bad_values_are_refused_by_name(module, argv, named, results_dir, capsys):
    err = _refused(module.main, argv, capsys)
    assert named in err
    assert not results_dir.exists()  # refused before anything is written


def test_merge_refuses_a_part_that_is_not_a_slam_result(results_dir, capsys):
    results_dir.mkdir()
    (results_dir / "broken.json").write_text("{not json")
    (results_dir / "other.json").write_text(json.dumps({"command": "x", "pairs": 2}))
    assert "broken.json: --merge: cannot read it" in _refused(
        slam.main, ["--merge", "broken"], capsys)
    assert "other.json: --merge: not a result of benchmarks.slam" in _refused(
        slam.main, ["--merge", "other"], capsys)


def test_an_output_path_of_the_wrong_kind_is_refused_before_the_work(results_dir, tmp_path,
                                                                    capsys):
    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    err = _refused(label_fusion.main, ["--references", "1", "--figures", "0", "--out",
                                       str(afile)], capsys)
    assert f"--out cannot be made: {afile} is a file, not a folder for the outputs" in err
    assert f"error: {afile}: --runs is a file, not a folder for the outputs" in _refused(
        code_capacity.main, ["--runs", str(afile)], capsys)
    assert f"error: {tmp_path}: --out: a folder, not a file" in _refused(
        factor_speed.main, ["--out", str(tmp_path)], capsys)
    # a file in the way of the file's folder is named as that, not as --out itself
    assert f"error: {afile}: --out's folder is a file, not a folder for the outputs" in \
        _refused(factor_speed.main, ["--out", str(afile / "speed.json")], capsys)
    assert afile.read_text() == "not a folder"


@pytest.mark.parametrize("module, option, value", [
    (render_speed, "--frames", "0"), (render_speed, "--seeds", "0"),
    (render_speed, "--width", "0"),
    (factor_speed, "--repeats", "0"),
    (slam, "--sequences", "0"), (slam, "--frames", "1"),
    (two_view, "--pairs", "0"), (two_view, "--gap", "0"),
    (precompute_speed, "--frames", "0"), (precompute_speed, "--levels", "0"),
    (precompute_speed, "--batch-size", "0"),
    (train_speed, "--steps", "0"), (train_speed, "--batch-size", "0"),
    (train_speed, "--threads", "0"),
    (code_capacity, "--epochs", "0"), (code_capacity, "--num-frames", "0"),
    (code_capacity, "--test-frames", "0"), (code_capacity, "--sizes", "-1"),
    (code_capacity, "--kl-start-epoch", "-1"),
    (label_fusion, "--references", "0"), (label_fusion, "--figures", "-1"),
    (label_fusion, "--jobs", "0"), (tracking_accept, "--seeds", "0"),
])
def test_counts_below_their_minimum_are_refused_by_name(module, option, value, results_dir,
                                                        capsys):
    err = _refused(module.main, [option, value], capsys)
    assert f"argument {option}:" in err
    assert not results_dir.exists()  # nothing measured, nothing written


def test_precompute_levels_beyond_the_models_pyramid_are_refused(results_dir,
                                                                 untrained_model_path, capsys):
    err = _refused(precompute_speed.main, ["--model", str(untrained_model_path), "--frames", "1",
                                           "--levels", "7"], capsys)
    assert "--levels 7: the model's 128x96 input has no such pyramid" in err


def _written(results_dir) -> set:
    return {p.name for p in results_dir.iterdir()}


def test_render_speed_result_name(results_dir):
    render_speed.main(["--frames", "1", "--seeds", "1", "--width", "16", "--height", "12",
                       "--result-name", "trial"])
    assert _written(results_dir) == {"trial.json"}
    data = json.loads((results_dir / "trial.json").read_text())
    assert (data["frames"], data["resolution"]) == (1, "16x12")


def test_precompute_speed_result_name(results_dir, untrained_model_path):
    precompute_speed.main(["--model", str(untrained_model_path), "--frames", "1", "--levels", "1",
                           "--threads", "1", "--result-name", "trial"])
    assert _written(results_dir) == {"trial.json"}
    data = json.loads((results_dir / "trial.json").read_text())
    assert (data["keyframes"], data["levels"], data["model"]) == (1, 1, str(untrained_model_path))


def test_train_speed_result_name(results_dir):
    train_speed.main(["--configs", "resnet_tiny:8", "--width", "32", "--height", "32",
                      "--batch-size", "2", "--steps", "1", "--threads", "1",
                      "--result-name", "trial"])
    assert _written(results_dir) == {"trial.json"}
    data = json.loads((results_dir / "trial.json").read_text())
    assert set(data["results"]) == {"resnet_tiny:8"} and data["batch_size"] == 2


def test_two_view_result_name(results_dir, untrained_model_path, monkeypatch):
    """The run's plumbing, with the two-view optimisation (seconds a pair) replaced by its
    start: identity motion and the frames' own depth and labels."""
    def start(model, a, b, config, tracking=None):
        frames = (a, b)
        kmap = SimpleNamespace(depth=lambda k, zero_code: frames[k].depth,
                               labels=lambda k, zero_code: frames[k].labels)
        return SimpleNamespace(T_ba=gtsam.Pose3(), kmap=kmap)

    monkeypatch.setattr(two_view, "two_view_sfm", start)
    two_view.main(["--pairs", "1", "--gap", "1", "--model", str(untrained_model_path),
                   "--result-name", "trial"])
    assert _written(results_dir) == {"trial.json"}
    data = json.loads((results_dir / "trial.json").read_text())
    assert data["pairs"] == 1 and data["depth_abs_rel"]["optimised"] == pytest.approx(0)


def test_the_tracking_options_reach_the_trackers(results_dir, untrained_model_path,
                                                 monkeypatch):
    """--keep-better-start and --out-of-view-cost: into the two-view alignment (from
    two_view_sfm's own ALIGNMENT), SLAM's tracking config and tracking_accept's tracker, and
    recorded; left out, the libraries' defaults are used."""
    from benchmarks import tracking_accept
    from scenecode_graph.two_view import ALIGNMENT
    seen = []

    def start(model, a, b, config, tracking=None):
        seen.append(tracking)
        kmap = SimpleNamespace(depth=lambda k, zero_code: (a, b)[k].depth,
                               labels=lambda k, zero_code: (a, b)[k].labels)
        return SimpleNamespace(T_ba=gtsam.Pose3(), kmap=kmap)
    monkeypatch.setattr(two_view, "two_view_sfm", start)
    base = ["--pairs", "1", "--gap", "1", "--model", str(untrained_model_path)]
    two_view.main(base + ["--keep-better-start", "yes", "--out-of-view-cost", "1.5"])
    assert seen[-1].keep_better_start and seen[-1].out_of_view_cost == 1.5
    assert seen[-1].levels == ALIGNMENT.levels
    data = json.loads((results_dir / "two_view.json").read_text())
    assert data["keep_better_start"] is True and data["out_of_view_cost"] == 1.5
    two_view.main(base)
    assert seen[-1] is None  # two_view_sfm's own
    assert slam.slam_config(False, keep_better_start=True).tracking.keep_better_start
    assert not slam.slam_config(False, keep_better_start=False).tracking.keep_better_start
    configs = []
    monkeypatch.setattr(tracking_accept, "Tracker", configs.append)
    tracking_accept.tracks(0, keep_better_start=True)  # no rooms: only the tracker is made
    assert configs[-1].keep_better_start and configs[-1].min_zncc == -1.0


def test_code_capacity_result_name_and_its_figure_beside_the_json(results_dir,
                                                                   untrained_model_path,
                                                                   monkeypatch):
    """Training replaced by an untrained model's folder; the figure follows RESULTS_DIR and the
    result's name, not the working directory."""
    monkeypatch.setattr(code_capacity, "train", lambda size, args: untrained_model_path.parent)
    code_capacity.main(["--sizes", "8", "--test-frames", "1", "--result-name", "trial"])
    assert _written(results_dir) == {"trial.json", "trial.png"}
    assert set(json.loads((results_dir / "trial.json").read_text())) >= {"8", "shipped_model"}
    assert not any(Path.cwd().iterdir())


@pytest.mark.parametrize("module, default", [
    (two_view, "two_view"), (render_speed, "render_speed"), (slam, "slam"),
    (precompute_speed, "precompute_speed"), (train_speed, "train_speed"),
    (code_capacity, "code_capacity"), (tracking_accept, "tracking_accept"),
    (tracking_plain_wall, "tracking_plain_wall"),
])
def test_the_default_result_name_is_the_benchmarks_own(module, default, capsys):
    with pytest.raises(SystemExit) as exc:
        module.main(["--help"])
    assert exc.value.code == 0
    assert f"(default: {default};" in " ".join(capsys.readouterr().out.split())


def test_label_fusion_figures_follow_the_results_folder(results_dir, tmp_path, capsys):
    """Without --out the example figures' folder is made beside the JSON (RESULTS_DIR), not under
    the working directory; it is made (and so checked) before the model is loaded."""
    missing = tmp_path / "nonexistent.pt"
    _refused(label_fusion.main, ["--references", "1", "--figures", "1", "--model", str(missing)],
             capsys)
    assert (results_dir / "label_fusion_figures").is_dir()
    assert not any(Path.cwd().iterdir())
    _refused(label_fusion.main, ["--references", "1", "--figures", "1", "--model", str(missing),
                                 "--out", str(tmp_path / "figs")], capsys)
    assert (tmp_path / "figs" / "label_fusion_figures").is_dir()
    # a trial run under another name draws into its own folder, not the committed figures'
    _refused(label_fusion.main, ["--references", "1", "--figures", "1", "--model", str(missing),
                                 "--result-name", "trial"], capsys)
    assert (results_dir / "trial_figures").is_dir()
    # and a run that draws nothing makes no folder
    _refused(label_fusion.main, ["--references", "1", "--figures", "0", "--model", str(missing),
                                 "--result-name", "none"], capsys)
    assert not (results_dir / "none_figures").exists()


def test_main_still_returns_its_result(results_dir):
    """run_main hands the body's return value back (label_fusion's callers use its dict)."""
    assert benchmarks.common.run_main(lambda argv: {"argv": argv}, ["x"]) == {"argv": ["x"]}


def test_two_view_errors_are_against_the_pairs_true_motion(results_dir, untrained_model_path,
                                                           monkeypatch):
    """The error rows, with the optimisation replaced by an answer off the truth by a known
    motion: the benchmark must report that motion's size (the truth's inverse, which has the
    same rotation and translation sizes as the truth, used to pass unnoticed)."""
    off = gtsam.Pose3(gtsam.Rot3.Rx(np.deg2rad(3.0)), np.array([0.02, 0.0, 0.0]))

    def answer(model, a, b, config, tracking=None):
        frames = (a, b)
        kmap = SimpleNamespace(depth=lambda k, zero_code: frames[k].depth,
                               labels=lambda k, zero_code: frames[k].labels)
        return SimpleNamespace(T_ba=b.pose.between(a.pose).compose(off), kmap=kmap)

    monkeypatch.setattr(two_view, "two_view_sfm", answer)
    two_view.main(["--pairs", "2", "--gap", "2", "--model", str(untrained_model_path),
                   "--result-name", "trial"])
    data = json.loads((results_dir / "trial.json").read_text())
    assert data["rotation_error_deg"]["mean"] == pytest.approx(3.0, abs=1e-6)
    assert data["translation_error_m"]["median"] == pytest.approx(0.02, abs=1e-9)


def test_a_result_written_to_any_path_is_strict_json_with_machine_and_command(tmp_path,
                                                                             monkeypatch):
    """factor_speed --out: the shared writer, wherever the file goes (its own writer had let
    NaN through, failed on numpy scalars with a temp file left, and dropped the command)."""
    from benchmarks.common import write_result_file
    monkeypatch.chdir(tmp_path)
    path = write_result_file(Path("sub") / "r.json", {"x": float("nan"), "y": np.float32(1.5)})
    data = json.loads(path.read_text())  # strict: json.loads would take NaN, so check it
    assert data["x"] is None and data["y"] == 1.5
    assert data["command"].startswith("python -m") and data["machine"]
    assert [p.name for p in (tmp_path / "sub").iterdir()] == ["r.json"]


def test_code_capacity_reuses_a_trained_size_only_if_its_options_were_these(tmp_path,
                                                                          monkeypatch):
    """A finished cs<size> run is reused only when it was trained with the options asked for
    now; one trained otherwise is refused by name (it used to be reported as if it were)."""
    from benchmarks.common import BenchmarkError

    def trains(cmd):
        (tmp_path / "cs8" / "model.pt").write_text("a model")
        return SimpleNamespace(returncode=0)
    args = SimpleNamespace(runs=str(tmp_path), epochs=2, num_frames=40, kl_start_epoch=1.0)
    (tmp_path / "cs8").mkdir()
    monkeypatch.setattr(code_capacity.subprocess, "run", trains)
    assert code_capacity.train(8, args) == tmp_path / "cs8"
    monkeypatch.setattr(code_capacity.subprocess, "run", lambda cmd: pytest.fail("retrained"))
    assert code_capacity.train(8, args) == tmp_path / "cs8"  # the same options: reused
    args.epochs = 3
    with pytest.raises(BenchmarkError, match="trained with other options .*--epochs 2"):
        code_capacity.train(8, args)
