"""Training: the loss falls, resume after a kill is exact, DDP ranks agree, NaN stops cleanly."""
import os
import signal
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch

from networks.checkpoint import read_checkpoint
from networks.config import NetworkConfig, TrainConfig
from networks.data import TensorData
from networks.toy_data import toy_frames
from networks.training import Trainer, TrainingError
from scenecode_graph.train import main

W, H = 64, 32
ROOT = Path(__file__).resolve().parents[1]
TINY = ["--data", "toy", "--width", str(W), "--height", str(H), "--decoder-width", "8",
        "--code-size", "4", "--num-frames", "24", "--val-frames", "4", "--batch-size", "4",
        "--epochs", "2", "--checkpoint-every", "2", "--kl-start-epoch", "0.5",
        "--kl-ramp-epochs", "1", "--no-progress", "--threads", "1"]
# the network and batch of TINY, for --data folder (which refuses the frame counts of toy data)
FOLDER_TINY = ["--width", str(W), "--height", str(H), "--decoder-width", "8", "--code-size", "4",
               "--batch-size", "4"]


def tiny_cfg(**kw):
    return NetworkConfig(width=W, height=H, code_size=4, decoder_width=8, recognition_width=4, **kw)


def run_cli(args, **kw):
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    return subprocess.run([sys.executable, "-m", "scenecode_graph.train", *args], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=300, **kw)


def params(path):
    return read_checkpoint(path)["model"]


def test_short_training_run_loss_falls():
    data = TensorData.from_frames(toy_frames(16, W, H, seed=0), W, H)
    held_out = TensorData.from_frames(toy_frames(8, W, H, seed=1), W, H)  # other scenes
    cfg = TrainConfig(epochs=6, batch_size=8, lr=2e-3, kl_start_epoch=0, seed=1)
    torch.set_num_threads(1)
    history = Trainer(tiny_cfg(), cfg, data, held_out).run()
    losses = [h["train"]["loss"] for h in history]
    assert losses[-1] < losses[0] - 0.3, losses
    assert (history[-1]["val"]["encoded"]["proximity_l1"]
            < history[0]["val"]["encoded"]["proximity_l1"])


def test_a_batch_of_one_is_refused_only_where_batch_norm_would_see_one_value():
    from networks.cvae import SceneCodeNet
    from scenecode_graph.errors import ModelError
    square = NetworkConfig(width=32, height=32, code_size=4, decoder_width=8, recognition_width=4)
    data = TensorData.from_frames(toy_frames(2, 32, 32, seed=0), 32, 32)
    with pytest.raises(ModelError, match="a batch of 1 is too small for 32x32 images"):
        Trainer(square, TrainConfig(epochs=1, batch_size=1), data)
    Trainer(square, TrainConfig(epochs=1, batch_size=2), data).train_step(torch.arange(2))
    # at 64x32 the coarsest map is 2x1: a batch of one trains, and the check left the model as
    # it was built (eval-mode probe: no batch-norm statistics moved)
    data = TensorData.from_frames(toy_frames(2, W, H, seed=0), W, H)
    trainer = Trainer(tiny_cfg(), TrainConfig(epochs=1, batch_size=1, seed=3), data)
    torch.manual_seed(3)
    fresh = SceneCodeNet(tiny_cfg()).state_dict()
    assert all(torch.equal(v, fresh[k]) for k, v in trainer.model.state_dict().items())
    assert trainer.model.training  # the mode it was built in
    parts = trainer.train_step(torch.arange(1))
    assert all(torch.isfinite(torch.tensor(v)) for v in parts.values())
    # the probe runs where the model is (a GPU in training; 'meta', shapes only, stands in)
    from networks.training import smallest_batch_norm_map
    elsewhere = SceneCodeNet(tiny_cfg()).to("meta")
    assert smallest_batch_norm_map(elsewhere, data) == (1, 2)  # H 32 and W 64, stride 32


def test_resume_after_kill_mid_epoch_is_exact(tmp_path, capsys):
    full, killed = tmp_path / "full", tmp_path / "killed"
    r = run_cli(TINY + ["--out", str(full)])
    assert r.returncode == 0, r.stderr
    r = run_cli(TINY + ["--out", str(killed), "--abort-after-step", "3"])
    assert r.returncode == -signal.SIGKILL, r.stderr
    state = read_checkpoint(killed / "checkpoint.pt")["train"]
    # 6 steps per epoch: killed right after the checkpoint at step 4, in the middle of epoch 1
    assert (state["epoch"], state["step_in_epoch"], state["step"]) == (0, 4, 4)
    assert not (killed / "model.pt").exists()
    assert main(TINY + ["--out", str(killed), "--resume", "--lr", "1"]) == 2  # refused
    assert "trained with lr=0.0001, this run asks for lr=1.0" in capsys.readouterr().err
    other_data = [a if a != "24" else "28" for a in TINY]  # --num-frames 28
    assert main(other_data + ["--out", str(killed), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "checkpoint was trained on 24 training images, this run has 28" in err
    assert "--num-frames" in err and "train.log records its command" in err
    # a checkpoint written by two processes is not resumed by one
    data = read_checkpoint(killed / "checkpoint.pt")
    assert data["train"]["processes"] == 1
    data["train"]["processes"] = 2
    two = tmp_path / "two"
    two.mkdir()
    torch.save(data, two / "checkpoint.pt")
    assert main(TINY + ["--out", str(two), "--resume"]) == 2
    assert "trained with processes 2, this run has 1" in capsys.readouterr().err
    r = run_cli(TINY + ["--out", str(killed), "--resume"])
    assert r.returncode == 0, r.stderr
    assert "resumed from" in (killed / "train.log").read_text()
    a, b = params(full / "model.pt"), params(killed / "model.pt")
    for k in a:
        assert torch.equal(a[k], b[k]), k
    ha = read_checkpoint(full / "checkpoint.pt")["train"]["history"]
    hb = read_checkpoint(killed / "checkpoint.pt")["train"]["history"]
    assert ha == hb
    for name in ("history.json", "curves.png", "model.json", "train.log"):
        assert (killed / name).stat().st_size > 0


WORKER = textwrap.dedent("""
    import sys, torch
    from scenecode_graph.train import parse_args, run
    trainer = run(parse_args(sys.argv[2:]))
    torch.save(trainer.model.state_dict(), f"{sys.argv[1]}/rank{trainer.rank}.pt")
""")


def test_ddp_two_gloo_processes_end_with_identical_parameters(tmp_path):
    (tmp_path / "worker.py").write_text(WORKER)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "--master_addr", "127.0.0.1", "--master_port", str(port),
                        str(tmp_path / "worker.py"), str(tmp_path),
                        *TINY, "--epochs", "1", "--device", "cpu", "--out", str(tmp_path / "out")],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    init = tiny_cfg()
    torch.manual_seed(0)
    from networks.cvae import SceneCodeNet
    start = SceneCodeNet(init).state_dict()
    assert any(not torch.equal(a[k], start[k]) for k in a)  # it trained
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # 24 frames / 2 ranks / batch 4 = 3 steps per epoch
    assert read_checkpoint(tmp_path / "out" / "checkpoint.pt")["train"]["step"] == 3
    assert "24 training images (12 per process)" in (tmp_path / "out" / "train.log").read_text()


def test_nan_batch_stops_with_the_step_and_keeps_the_last_checkpoint(tmp_path):
    data = TensorData.from_frames(toy_frames(12, W, H, seed=0), W, H)
    cfg = TrainConfig(epochs=1, batch_size=4, checkpoint_every=1, seed=0)
    trainer = Trainer(tiny_cfg(), cfg, data, None, tmp_path)
    bad = int(trainer.epoch_order(0)[5])  # in the second batch: step 1
    data.rgb[bad, :, 3, 7] = float("nan")
    torch.set_num_threads(1)
    with pytest.raises(TrainingError, match=r"non-finite loss at step 1 \(epoch 0, batch 1\)"):
        trainer.run()
    state = read_checkpoint(tmp_path / "checkpoint.pt")["train"]
    assert state["step"] == 1  # the checkpoint of the last good step, intact
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".tmp"]


def test_cli_bad_options_give_a_message(tmp_path, capsys):
    assert main(["--data", "folder", "--out", str(tmp_path)]) == 2
    assert "--data folder needs --path" in capsys.readouterr().err
    assert main(["--data", "folder", "--path", str(tmp_path / "nope"), "--out",
                 str(tmp_path)]) == 2
    assert "dataset.json" in capsys.readouterr().err
    assert main(TINY + ["--out", str(tmp_path / "r"), "--resume"]) == 2
    assert "--resume: " in (err := capsys.readouterr().err) and "holds no training run" in err
    assert not (tmp_path / "r").exists()  # nothing left behind (no folder, no train.log)
    assert main(TINY + ["--out", str(tmp_path / "r"), "--resume", "--overwrite"]) == 2
    assert "pass one of them" in capsys.readouterr().err
    (tmp_path / "afile").write_text("x")
    assert main(TINY + ["--out", str(tmp_path / "afile")]) == 2
    assert "afile: --out is a file, not a folder" in capsys.readouterr().err
    # a run already in --out is not replaced by a forgotten --resume
    (tmp_path / "held").mkdir()
    (tmp_path / "held" / "checkpoint.pt").write_bytes(b"an earlier run")
    assert main(TINY + ["--out", str(tmp_path / "held")]) == 2
    assert "already holds a training run" in capsys.readouterr().err
    assert (tmp_path / "held" / "checkpoint.pt").read_bytes() == b"an earlier run"
    (tmp_path / "held" / "model.pt").write_bytes(b"the earlier run's model")
    # --overwrite with bad data removes nothing: the input is checked first
    assert main(["--data", "folder", "--path", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "held"), "--overwrite"]) == 2
    assert "dataset.json" in capsys.readouterr().err
    assert (tmp_path / "held" / "model.pt").read_bytes() == b"the earlier run's model"
    assert (tmp_path / "held" / "checkpoint.pt").read_bytes() == b"an earlier run"
    assert main(TINY + ["--out", str(tmp_path / "held"), "--overwrite", "--epochs", "1"]) == 0
    assert (tmp_path / "held" / "model.pt").read_bytes() != b"the earlier run's model"
    for bad in (["--sequence-length", "0"], ["--num-frames", "0"], ["--epochs", "0"],
                ["--batch-size", "0"], ["--checkpoint-every", "0"]):
        with pytest.raises(SystemExit):  # argparse: a usage error, not a ZeroDivisionError
            main(["--out", str(tmp_path / "s")] + bad)
        assert bad[0] in capsys.readouterr().err
    # synthetic training rooms never reach the held-out range (validation, benchmarks)
    assert main(["--out", str(tmp_path / "s"), "--seed", "10", "--num-frames", "40"]) == 2
    err = capsys.readouterr().err
    assert "--seed 10" in err and "1,000,000..1,000,001" in err
    assert not (tmp_path / "s").exists()
    assert main(["--out", str(tmp_path / "s"), "--seed", "9", "--num-frames", "1000010",
                 "--sequence-length", "10"]) == 2
    assert "rooms 900,000..1,000,000" in capsys.readouterr().err  # one room too many
    assert main(["--out", str(tmp_path / "s"), "--val-frames", "1001",
                 "--sequence-length", "10"]) == 2
    assert "validate on 101 rooms, more than the 100" in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_validation_rooms_stay_clear_of_the_selection_and_benchmark_rooms():
    from benchmarks import code_capacity, label_fusion, slam, two_view
    from scenecode_graph.data.synthetic import held_out_seed
    from scenecode_graph.train import parse_args, validation_room_seeds
    taken = set(range(held_out_seed(100), held_out_seed(140)))  # the model card's selection
    offsets = [m.SCENE_OFFSET for m in (label_fusion, slam, two_view)]
    offsets.append(code_capacity.TEST_SCENE_OFFSET)
    taken |= set(range(held_out_seed(min(offsets)), held_out_seed(999_999)))
    rooms_by_seed = [set(validation_room_seeds(parse_args(["--out", "x", "--seed", str(s),
                                                           "--val-frames", "1000",
                                                           "--sequence-length", "10"])))
                     for s in range(10)]  # every seed the training-room guard allows
    assert all(len(rooms) == 100 and not rooms & taken for rooms in rooms_by_seed)
    assert len(set.union(*rooms_by_seed)) == 1000  # no two seeds share a validation room
    # the shipped model's run (seed 0, 100 frames in 10-frame walks) validates where it did
    assert validation_room_seeds(parse_args(["--out", "x", "--sequence-length", "10"])) == \
        range(held_out_seed(0), held_out_seed(10))


def test_keep_epochs_keeps_each_epochs_end_and_overwrite_removes_them(tmp_path, capsys):
    out = tmp_path / "kept"
    assert main(TINY + ["--out", str(out), "--keep-epochs"]) == 0
    first, last = params(out / "epoch1.pt"), params(out / "epoch2.pt")
    final = params(out / "model.pt")
    assert all(torch.equal(last[k], final[k]) for k in final)  # epoch 2 is the run's model
    assert not all(torch.equal(first[k], final[k]) for k in final)
    state = read_checkpoint(out / "epoch1.pt")["train"]  # resumable: the epoch's end
    assert (state["epoch"], state["step_in_epoch"]) == (1, 0)
    # an epoch file evaluates as the model it holds
    from scenecode_graph import evaluate_model
    results = evaluate_model.run(evaluate_model.parse_args(
        ["--model", str(out / "epoch2.pt"), str(out), "--scenes", "1", "--sequence-length",
         "2"]))
    assert results[str(out / "epoch2.pt")] == results[str(out)]
    # a stop between an epoch's end and its copy: the resumed run writes the missing copy
    (out / "epoch2.pt").unlink()
    assert main(TINY + ["--out", str(out), "--resume", "--keep-epochs"]) == 0
    rewritten = params(out / "epoch2.pt")  # read once: a read per key took minutes
    assert all(torch.equal(rewritten[k], final[k]) for k in final)
    # fewer epochs than the run has trained: refused, not silently the latest model
    assert main(TINY + ["--out", str(out), "--resume", "--epochs", "1"]) == 2
    assert "has trained 2 epochs, more than --epochs 1" in capsys.readouterr().err
    (out / "epoch2_best.pt").write_bytes(b"a user's file")
    assert main(TINY + ["--out", str(out), "--overwrite", "--epochs", "1"]) == 0
    kept = sorted(p.name for p in out.glob("epoch*.pt"))
    assert kept == ["epoch2_best.pt"]  # no epoch of the old run, and nothing else removed


def test_resuming_an_ended_run_with_more_epochs_is_the_longer_run(tmp_path):
    longer, extended = tmp_path / "longer", tmp_path / "extended"
    assert main(TINY + ["--out", str(longer)]) == 0  # 2 epochs
    assert main(TINY + ["--out", str(extended), "--epochs", "1"]) == 0
    assert main(TINY + ["--out", str(extended), "--resume"]) == 0  # on to epoch 2
    a, b = params(longer / "model.pt"), params(extended / "model.pt")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_cli_trains_on_a_dataset_folder_holding_out_the_last_sequence(tmp_path):
    from scenecode_graph.data.folder_format import FolderWriter
    writer = FolderWriter(tmp_path / "ds")
    for s in range(3):
        writer.write_sequence(f"seq_{s:03d}", toy_frames(4, 2 * W, 2 * H, seed=s))
    assert main(["--data", "folder", "--path", str(tmp_path / "ds"), "--epochs", "1",
                 "--out", str(tmp_path / "out"), *FOLDER_TINY]) == 0
    log = (tmp_path / "out" / "train.log").read_text()
    assert "8 training images (8 per process), 4 validation" in log  # frames resized to 64x32
    assert "val zero_code(" in log


def test_a_sequence_folder_is_refused_naming_the_root_to_pass(tmp_path, capsys):
    from scenecode_graph.data.folder_format import FolderWriter
    FolderWriter(tmp_path / "ds").write_sequence("seq", toy_frames(4, 2 * W, 2 * H, seed=0))
    assert main(["--data", "folder", "--path", str(tmp_path / "ds" / "seq"), "--out",
                 str(tmp_path / "out"), *FOLDER_TINY]) == 2
    err = capsys.readouterr().err
    assert "is a sequence folder" in err and f"pass its parent, {tmp_path / 'ds'}" in err
    assert not (tmp_path / "out").exists()
    # nor is a dataset folder a place for a run's files
    before = sorted(p.name for p in (tmp_path / "ds").iterdir())
    assert main(["--data", "folder", "--path", str(tmp_path / "ds"), "--out",
                 str(tmp_path / "ds"), *FOLDER_TINY]) == 2
    assert "is a dataset folder" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == before


def test_val_fraction_zero_holds_out_nothing_and_a_bad_one_is_refused(tmp_path, capsys):
    from scenecode_graph.data.folder_format import FolderWriter
    from scenecode_graph.train import held_out_count
    assert [held_out_count(0.0, n) for n in (1, 2, 10)] == [0, 0, 0]
    assert [held_out_count(0.1, n) for n in (1, 2, 10, 30)] == [0, 1, 1, 3]
    assert held_out_count(0.9, 3) == 2  # never every sequence
    writer = FolderWriter(tmp_path / "ds")
    for s in range(3):
        writer.write_sequence(f"seq_{s:03d}", toy_frames(4, W, H, seed=s))
    folder = ["--data", "folder", "--path", str(tmp_path / "ds"), "--epochs", "1", *FOLDER_TINY]
    assert main(folder + ["--out", str(tmp_path / "out"), "--val-fraction", "0"]) == 0
    assert "12 training images (12 per process), 0 validation" in (
        tmp_path / "out" / "train.log").read_text()
    with pytest.raises(SystemExit):
        main(folder + ["--out", str(tmp_path / "bad"), "--val-fraction", "1"])
    assert "--val-fraction: must lie in [0, 1), got 1.0" in capsys.readouterr().err


def test_a_run_stopped_inside_its_last_epoch_is_not_ended_by_a_resume(tmp_path, capsys):
    """A checkpoint from inside epoch 2 holds part-trained weights: resuming it with
    --epochs 1 would write them as the model of a 1-epoch run."""
    out = tmp_path / "run"
    r = run_cli(TINY + ["--out", str(out), "--abort-after-step", "7"])  # 6 steps per epoch
    assert r.returncode == -signal.SIGKILL, r.stderr
    state = read_checkpoint(out / "checkpoint.pt")["train"]
    assert (state["epoch"], state["step_in_epoch"]) == (1, 2)
    assert main(TINY + ["--out", str(out), "--resume", "--epochs", "1"]) == 2
    err = capsys.readouterr().err
    assert "stopped 2 steps into epoch 2, more than --epochs 1; pass --epochs 2" in err
    assert not (out / "model.pt").exists()


def test_a_non_finite_gradient_stops_before_the_step_and_keeps_the_last_checkpoint(tmp_path):
    data = TensorData.from_frames(toy_frames(12, W, H, seed=0), W, H)
    cfg = TrainConfig(epochs=1, batch_size=4, checkpoint_every=1, seed=0)
    trainer = Trainer(tiny_cfg(), cfg, data, None, tmp_path)
    torch.set_num_threads(1)
    calls = []

    def overflow(grad):  # the loss stays finite; the second step's gradient does not
        calls.append(1)
        return grad * float("inf") if len(calls) == 2 else grad
    trainer.model.semantic_log_var.register_hook(overflow)
    with pytest.raises(TrainingError, match=r"non-finite gradient at step 1 \(epoch 0, batch 1\)"):
        trainer.run()
    assert all(torch.isfinite(p).all() for p in trainer.model.parameters())  # no step taken
    state = read_checkpoint(tmp_path / "checkpoint.pt")["train"]
    assert state["step"] == 1


def test_overwrite_keeps_the_old_run_until_the_new_one_starts(tmp_path, capsys, monkeypatch):
    import scenecode_graph.train as train_cli
    out = tmp_path / "run"
    assert main(TINY + ["--out", str(out), "--epochs", "1", "--keep-epochs"]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert {"checkpoint.pt", "model.pt", "epoch1.pt", "train.log"} <= set(before)
    # refused only once the data is there (batch larger than the frames): it used to remove
    # the old run first and leave only the new train.log
    assert main(TINY + ["--out", str(out), "--overwrite", "--batch-size", "100"]) == 2
    assert "fewer than one batch of 100" in capsys.readouterr().err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    # a Ctrl-C while the new run's data is made: the old run is put back too
    def interrupted(*a):
        raise KeyboardInterrupt
    monkeypatch.setattr(train_cli, "load_data", interrupted)
    with pytest.raises(KeyboardInterrupt):  # run, not main: main ends the process by SIGINT
        train_cli.run(train_cli.parse_args(TINY + ["--out", str(out), "--overwrite"]))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    monkeypatch.undo()
    # files set aside by a stop that could not put them back (SIGKILL) are never deleted
    (out / train_cli.REPLACED_RUN).mkdir()
    for mode in (["--overwrite"], ["--resume"], []):  # whatever the mode
        assert main(TINY + ["--out", str(out)] + mode) == 2
        assert ".replaced_run holds the files of a run" in capsys.readouterr().err
    # a stop while the log is opened, after the old files were set aside: put back too
    def no_log(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(train_cli.logging, "FileHandler", no_log)
    (out / train_cli.REPLACED_RUN).rmdir()
    with pytest.raises(KeyboardInterrupt):
        train_cli.run(train_cli.parse_args(TINY + ["--out", str(out), "--overwrite"]))
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    monkeypatch.undo()
    (out / train_cli.REPLACED_RUN).mkdir()
    (out / train_cli.REPLACED_RUN).rmdir()
    assert main(TINY + ["--out", str(out), "--overwrite", "--epochs", "1", "--seed", "1"]) == 0
    assert (out / "model.pt").read_bytes() != before["model.pt"]  # another seed's model
    assert not (out / "epoch1.pt").exists() and not (out / train_cli.REPLACED_RUN).exists()


def test_a_second_run_into_a_folder_in_use_is_refused_and_touches_nothing(tmp_path, capsys):
    """Two trainings into one --out used to both run, interleaving train.log and leaving one
    seed's checkpoint; --overwrite would set aside a live run's files. The folder is locked
    for the whole run, as the other commands lock theirs."""
    from scenecode_graph.outputs import LOCK_NAME, output_folder_lock
    out = tmp_path / "run"
    assert main(TINY + ["--out", str(out), "--epochs", "1"]) == 0

    def files():
        return {p.name: p.read_bytes() for p in out.iterdir() if p.name != LOCK_NAME}
    before = files()
    with output_folder_lock(out, "train"):  # stands for a run still going
        for mode in (["--overwrite"], ["--resume", "--epochs", "2"]):
            assert main(TINY + ["--out", str(out)] + mode) == 2
            err = capsys.readouterr().err
            assert f"another run (train, pid {os.getpid()})" in err and str(out) in err
            assert files() == before
    assert main(TINY + ["--out", str(out), "--resume", "--epochs", "2"]) == 0  # released
    assert read_checkpoint(out / "checkpoint.pt")["train"]["epoch"] == 2


def test_a_corrupt_checkpoint_names_the_kept_epoch_to_resume_from(tmp_path, capsys):
    import shutil
    out = tmp_path / "run"
    assert main(TINY + ["--out", str(out), "--epochs", "1", "--keep-epochs"]) == 0
    data = (out / "checkpoint.pt").read_bytes()
    (out / "checkpoint.pt").write_bytes(data[:len(data) // 2])  # a disk that filled up
    assert main(TINY + ["--out", str(out), "--resume"]) == 2
    err = capsys.readouterr().err
    assert "corrupt or truncated checkpoint" in err and "the run kept epoch1.pt" in err
    last = (out / "train.log").read_text().splitlines()[-1]  # the log says why it stopped
    assert "stopped: ModelError:" in last and "the run kept epoch1.pt" in last
    shutil.copyfile(out / "epoch1.pt", out / "checkpoint.pt")  # as the message says
    assert main(TINY + ["--out", str(out), "--resume"]) == 0
    assert read_checkpoint(out / "checkpoint.pt")["train"]["epoch"] == 2


@pytest.mark.parametrize("extra, message", [
    (["--data", "toy", "--path", "/nonexistent"], "--path is not used with --data toy"),
    (["--val-fraction", "0.2"], "--val-fraction is not used with --data synthetic"),
    (["--data", "folder", "--path", "x", "--num-frames", "10"],
     "--num-frames is not used with --data folder"),
    (["--data", "folder", "--path", "x", "--sequence-length", "5"],
     "--sequence-length is not used with --data folder"),
    (["--threads", "-1"], "argument --threads: must be >= 0, got -1"),
    (["--data", "toy", "--sequence-length", "5"],
     "--sequence-length is not used with --data toy"),
    (["--device", "tpu"], "--device: invalid choice"),
])
def test_options_for_other_data_or_out_of_range_are_refused(tmp_path, capsys, extra, message):
    with pytest.raises(SystemExit):  # argparse: before any data is made
        main(["--out", str(tmp_path / "r")] + extra)
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("extra, message", [
    (["--kl-weight", "-1"], "kl_weight must be finite and >= 0, got -1.0"),
    (["--zero-code-weight", "-3"], "zero_code_weight must be finite and >= 0"),
    (["--kl-start-epoch", "-4"], "kl_start_epoch must be finite and >= 0"),
    (["--jitter", "-5"], "jitter must be finite and >= 0"),
    (["--jitter", "1"], "jitter must be below 1"),
    (["--kl-weight", "nan"], "kl_weight must be finite"),
])
def test_training_weights_that_would_reward_the_loss_are_refused(tmp_path, capsys, extra,
                                                                 message):
    assert main(TINY + ["--out", str(tmp_path / "r")] + extra) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "r").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal without CUDA")
def test_device_cuda_without_cuda_is_refused(tmp_path, capsys):
    assert main(TINY + ["--out", str(tmp_path / "r"), "--device", "cuda"]) == 2
    assert "--device cuda: this machine has no CUDA device" in capsys.readouterr().err
