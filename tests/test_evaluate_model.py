"""python -m scenecode_graph.evaluate_model: the Figure-4 metrics of several models on frames
with ground truth, with clear errors for bad models and frames."""
import dataclasses
import json

import pytest
import torch

from networks import NetworkConfig, SceneCodeNet, evaluate, load_model
from networks.checkpoint import save_checkpoint
from scenecode_graph import evaluate_model
from scenecode_graph.data.folder_format import FolderWriter
from scenecode_graph.data.synthetic import SyntheticSequence


def test_shipped_model_beats_an_untrained_one_and_the_json_matches_the_metrics(
        tmp_path, untrained_model_path, capsys):
    out = tmp_path / "eval.json"
    argv = ["--model", "scenecode_graph/models/default.pt", str(untrained_model_path),
            "--scenes", "2", "--sequence-length", "2", "--out", str(out)]
    assert evaluate_model.main(argv) == 0
    table = capsys.readouterr().out
    assert "zero_code" in table and "encoded" in table
    saved = json.loads(out.read_text())
    assert saved["command"].endswith(" ".join(argv))
    assert saved["frames"]["first_seed"] == evaluate_model.SELECTION_FIRST_SEED
    shipped = saved["models"]["scenecode_graph/models/default.pt"]["metrics"]
    untrained = saved["models"][str(untrained_model_path)]["metrics"]
    # each model is evaluated on its own: the trained one is far better on held-out rooms
    assert shipped["zero_code"]["miou"] > untrained["zero_code"]["miou"] + 0.1
    assert shipped["encoded"]["depth_abs_rel"] < untrained["encoded"]["depth_abs_rel"]
    assert saved["models"]["scenecode_graph/models/default.pt"]["width"] == 128
    # and the numbers are networks.metrics.evaluate's on the selection rooms
    frames = [f for s in (1_000_100, 1_000_101) for f in SyntheticSequence(
        seed=s, num_frames=2, width=128, height=96, baseline="default")]
    direct = evaluate(load_model(), frames)
    for mode in ("zero_code", "encoded"):
        for name in evaluate_model.METRICS:
            assert shipped[mode][name] == pytest.approx(direct[mode][name], rel=1e-9)


def test_the_default_model_is_the_shipped_one_and_frames_are_made_once_per_size(
        tmp_path, monkeypatch):
    small = tmp_path / "small.pt"
    torch.manual_seed(2)
    save_checkpoint(small, SceneCodeNet(dataclasses.replace(NetworkConfig(), width=64,
                                                            height=32)).eval())
    sizes = []
    real = evaluate_model.synthetic_frames

    def counted(first, scenes, length, w, h, baseline):
        sizes.append((w, h))
        return real(first, scenes, length, w, h, baseline)
    monkeypatch.setattr(evaluate_model, "synthetic_frames", counted)
    out = tmp_path / "e.json"
    args = ["--scenes", "1", "--sequence-length", "1", "--first-seed", "7", "--out", str(out)]
    # "--model a --model b" keeps both
    results = evaluate_model.run(evaluate_model.parse_args(
        ["--model", "shipped", "--model", str(small)] + args))
    assert sizes == [(128, 96), (64, 32)]
    saved = json.loads(out.read_text())
    assert saved["frames"]["first_seed"] == 1_000_007  # the rooms actually used
    assert saved["models"]["shipped"]["path"].endswith("default.pt")
    assert saved["models"][str(small)]["width"] == 64
    assert set(results) == {"shipped", str(small)}
    assert list(evaluate_model.run(evaluate_model.parse_args(
        ["--scenes", "1", "--sequence-length", "1"]))) == ["shipped"]


def test_a_training_checkpoint_is_accepted_and_a_code_size_0_model_is_discriminative(
        tmp_path):
    torch.manual_seed(1)
    ckpt = tmp_path / "epoch3.pt"  # a training checkpoint: weights plus training state
    save_checkpoint(ckpt, SceneCodeNet(NetworkConfig()).eval(), {"epoch": 3})
    disc = tmp_path / "disc.pt"
    save_checkpoint(disc, SceneCodeNet(dataclasses.replace(NetworkConfig(), code_size=0)).eval())
    args = evaluate_model.parse_args(["--model", str(ckpt), str(disc), "--scenes", "1",
                                      "--sequence-length", "1"])
    results = evaluate_model.run(args)
    assert set(results[str(ckpt)]) == {"zero_code", "encoded"}
    assert set(results[str(disc)]) == {"discriminative"}
    for modes in results.values():
        for m in modes.values():
            assert 0.0 <= m["pixel_acc"] <= 1.0 and 0.0 <= m["miou"] <= 1.0
            assert m["depth_abs_rel"] > 0.0


def test_bad_models_and_frames_are_named(tmp_path, untrained_model_path, capsys):
    missing = tmp_path / "nope.pt"
    assert evaluate_model.main(["--model", str(missing), "--scenes", "1"]) == 2
    assert str(missing) in capsys.readouterr().err
    m = str(untrained_model_path)
    assert evaluate_model.main(["--model", m, m, "--scenes", "1"]) == 2
    assert "listed twice" in capsys.readouterr().err
    # a folder dataset without labels: the frame's file is named before any model is loaded
    frames = [dataclasses.replace(f, labels=None) for f in
              evaluate_model.synthetic_frames(5, 1, 2, 64, 48)]
    FolderWriter(tmp_path / "ds").write_sequence("rgbd_only", frames)
    out = tmp_path / "eval.json"
    assert evaluate_model.main(["--model", str(missing), "--dataset", "folder", "--path",
                                str(tmp_path / "ds"), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "missing labels" in err and "rgbd_only" in err
    assert not out.exists()
    assert evaluate_model.main(["--baseline", "huge", "--scenes", "1"]) == 2
    assert "huge" in capsys.readouterr().err
    assert evaluate_model.main(["--path", str(tmp_path)]) == 2
    assert "--path is not used with --dataset synthetic" in capsys.readouterr().err
    assert evaluate_model.main(["--dataset", "folder", "--path", str(tmp_path / "ds"),
                                "--scenes", "3"]) == 2
    assert "--scenes: for --dataset synthetic only" in capsys.readouterr().err
    assert evaluate_model.main(["--dataset", "kinect", "--path", str(tmp_path)]) == 2
    assert "unknown --dataset 'kinect'; known: synthetic, folder" in capsys.readouterr().err
    assert evaluate_model.main(["--scenes", "1", "--out", str(tmp_path)]) == 2  # a folder
    assert "--out must be a file" in capsys.readouterr().err


def test_the_figure_draws_the_first_model_on_the_evaluated_frames(tmp_path, monkeypatch):
    import matplotlib.image
    calls = []
    real = evaluate_model.synthetic_frames

    def counted(*a):
        calls.append(a)
        return real(*a)
    monkeypatch.setattr(evaluate_model, "synthetic_frames", counted)
    torch.manual_seed(1)
    disc = tmp_path / "disc.pt"
    save_checkpoint(disc, SceneCodeNet(dataclasses.replace(NetworkConfig(), code_size=0)).eval())
    shapes = {}
    for name, model, frames in (("coded", "shipped", 3), ("disc", str(disc), 2)):
        figure = tmp_path / "figs" / f"{name}.png"  # its folder is made
        evaluate_model.run(evaluate_model.parse_args(
            ["--model", model, "--scenes", "2", "--sequence-length", "2", "--figure",
             str(figure), "--figure-frames", str(frames)]))
        shapes[name] = matplotlib.image.imread(figure).shape
    assert len(calls) == 2  # once per run: the figure reuses the metrics' frames
    # a row per frame; 7 panels with a code (truth, encoded, zero code), 5 without one
    coded_h, coded_w = shapes["coded"][:2]
    disc_h, disc_w = shapes["disc"][:2]
    assert coded_h / disc_h == pytest.approx(3 / 2, rel=0.1)
    assert coded_w / disc_w == pytest.approx(7 / 5, rel=0.1)


def test_a_figure_folder_is_refused_before_any_work(tmp_path, capsys):
    assert evaluate_model.main(["--scenes", "1", "--figure", str(tmp_path)]) == 2
    assert "--figure must be a file, not a folder" in capsys.readouterr().err
