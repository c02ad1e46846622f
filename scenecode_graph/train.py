"""Train the multitask CVAE: ``python -m scenecode_graph.train --out runs/x [options]``.

Data: ``--data synthetic`` (rendered on the fly; validation on held-out scenes),
``--data folder --path DIR`` (the project's dataset folder format; the last sequences, or the
last frames, by ``--val-fraction``, are held out) or ``--data toy`` (a tiny procedural set for
smoke tests). Writes to --out: checkpoint.pt (every --checkpoint-every steps and each epoch),
model.pt + model.json (weights and config, what ``networks.load_model`` reads), history.json,
curves.png and train.log; with ``--keep-epochs`` also epochN.pt, the checkpoint at the end of
epoch N, to choose an epoch with ``python -m scenecode_graph.evaluate_model``. ``--resume``
continues from --out/checkpoint.pt exactly (with a larger --epochs: an ended run, further).
``--overwrite`` starts afresh, keeping the old run's files aside until the new run starts.
Under ``torchrun --nproc_per_node N`` it trains with DistributedDataParallel.
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import re
import shutil
import sys
from pathlib import Path

import torch

from networks.checkpoint import DamagedCheckpoint, save_checkpoint
from networks.config import BACKBONES, NetworkConfig, TrainConfig
from networks.data import TensorData
from networks.plot import plot_history
from networks.training import Trainer

from .errors import ModelError, int_at_least, run_cli, show_defaults

log = logging.getLogger("scenecode_graph.train")


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m scenecode_graph.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", choices=("synthetic", "folder", "toy"), default="synthetic")
    p.add_argument("--path", help="dataset root for --data folder (only)")
    p.add_argument("--out", required=True, help="output folder")
    # None: not given (each --data refuses the others' options; the defaults are filled in)
    p.add_argument("--num-frames", type=int_at_least(1), default=None,
                   help="synthetic/toy training frames (default 3000)")
    p.add_argument("--val-frames", type=int_at_least(0), default=None,
                   help="synthetic/toy validation frames (default 100)")
    p.add_argument("--sequence-length", type=int_at_least(1), default=None,
                   help="synthetic frames per generated sequence (more sequences = more rooms; "
                        "default 20)")
    p.add_argument("--val-fraction", type=fraction, default=None,
                   help="share of a --data folder held out for validation, in [0, 1): its last "
                        "sequences (its last frames if it has one sequence); 0 holds out "
                        "nothing (default 0.1)")
    d, t = NetworkConfig(), TrainConfig()
    p.add_argument("--backbone", default=d.backbone, choices=BACKBONES)
    p.add_argument("--width", type=int, default=d.width)
    p.add_argument("--height", type=int, default=d.height)
    p.add_argument("--code-size", type=int, default=d.code_size)
    p.add_argument("--decoder-width", type=int, default=d.decoder_width)
    p.add_argument("--epochs", type=int_at_least(1), default=t.epochs)
    p.add_argument("--batch-size", type=int_at_least(1), default=t.batch_size,
                   help="per process")
    p.add_argument("--lr", type=float, default=t.lr)
    p.add_argument("--weight-decay", type=float, default=t.weight_decay)
    p.add_argument("--kl-start-epoch", type=float, default=t.kl_start_epoch)
    p.add_argument("--kl-ramp-epochs", type=float, default=t.kl_ramp_epochs)
    p.add_argument("--kl-weight", type=float, default=t.kl_weight)
    p.add_argument("--jitter", type=float, default=t.jitter)
    p.add_argument("--zero-code-weight", type=float, default=t.zero_code_weight,
                   help="also train the zero-code prediction with this weight (0: the paper)")
    p.add_argument("--no-flip", action="store_true")
    p.add_argument("--checkpoint-every", type=int_at_least(1), default=t.checkpoint_every,
                   help="steps")
    p.add_argument("--seed", type=int, default=t.seed)
    p.add_argument("--keep-epochs", action="store_true",
                   help="also keep each epoch's end as --out/epochN.pt (a full checkpoint: "
                        "weights for evaluate_model and every --model, and resumable)")
    p.add_argument("--resume", action="store_true", help="continue from --out/checkpoint.pt")
    p.add_argument("--overwrite", action="store_true",
                   help="start afresh in an --out that holds a run (else refused: --resume "
                        "continues it)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto (CUDA if there is one), cpu, cuda (refused without CUDA)")
    p.add_argument("--threads", type=int_at_least(0), default=0,
                   help="torch CPU threads (0: default)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--abort-after-step", type=int, default=None,
                   help="testing: SIGKILL itself after the first checkpoint at or past this step")
    args = show_defaults(p).parse_args(argv)
    for name, kinds in DATA_OPTIONS.items():  # ignored, one would train on other data than meant
        if getattr(args, name) is not None and args.data not in kinds:
            p.error(f"--{name.replace('_', '-')} is not used with --data {args.data} (it is "
                    f"for --data {' and '.join(kinds)})")
    for name, value in DATA_DEFAULTS.items():
        if getattr(args, name) is None:
            setattr(args, name, value)
    return args


# the data options' defaults (parse_args fills them in where not given), and the --data kinds
# that use each (the others refuse it)
DATA_DEFAULTS = {"num_frames": 3000, "val_frames": 100, "sequence_length": 20,
                 "val_fraction": 0.1}
DATA_OPTIONS = {"path": ("folder",), "val_fraction": ("folder",),
                "num_frames": ("synthetic", "toy"), "val_frames": ("synthetic", "toy"),
                "sequence_length": ("synthetic",)}


# synthetic training rooms of --seed s: s x ROOM_SEED_STRIDE onwards, one room per walk
ROOM_SEED_STRIDE = 100_000
# its validation rooms: held-out rooms s x VALIDATION_STRIDE onwards, at most
# MAX_VALIDATION_ROOMS, so that every seed validates below held-out room 10,000: clear of the
# model card's selection rooms (100..139 for seed 0 lies above its 100) and of the benchmarks'
# (600,000 onwards)
VALIDATION_STRIDE = 1_000
MAX_VALIDATION_ROOMS = 100
# what a training run writes into --out (--overwrite sets them aside, then removes them)
RUN_FILES = ("checkpoint.pt", "model.pt", "model.json", "history.json", "curves.png",
             "train.log")


def training_room_seeds(args) -> range:
    """The synthetic rooms a run trains on."""
    rooms = -(-args.num_frames // args.sequence_length)
    return range(args.seed * ROOM_SEED_STRIDE, args.seed * ROOM_SEED_STRIDE + rooms)


def validation_room_seeds(args) -> range:
    """The held-out synthetic rooms a run validates on (its curves; nothing is selected by
    them)."""
    from .data.synthetic import held_out_seed
    rooms = -(-args.val_frames // args.sequence_length)
    first = held_out_seed(args.seed * VALIDATION_STRIDE)
    return range(first, first + rooms)


def check_training_rooms(args) -> None:
    """Refuse a --seed whose training rooms would reach the held-out range (the validation,
    selection and benchmark rooms, seeds >= 1,000,000), and --val-frames that would validate
    on more than MAX_VALIDATION_ROOMS rooms (into the next seed's or the selection rooms)."""
    from .data.synthetic import HOLD_OUT_SEED
    from .errors import ConfigError
    seeds = training_room_seeds(args)
    if seeds.start < 0 or seeds.stop > HOLD_OUT_SEED:
        raise ConfigError(f"train: --seed {args.seed} with --num-frames {args.num_frames} would "
                          f"train on rooms {seeds.start:,}..{seeds.stop - 1:,}, outside the "
                          f"training range 0..{HOLD_OUT_SEED - 1:,} (seeds from 1,000,000 are "
                          f"held out for validation and benchmarks); use a smaller --seed")
    rooms = len(validation_room_seeds(args))
    if rooms > MAX_VALIDATION_ROOMS:
        raise ConfigError(f"train: --val-frames {args.val_frames} with --sequence-length "
                          f"{args.sequence_length} would validate on {rooms} rooms, more than "
                          f"the {MAX_VALIDATION_ROOMS} held out for each --seed; use fewer "
                          f"--val-frames or a longer --sequence-length")


def load_data(args, width, height):
    """(train frames, val frames)."""
    if args.data == "toy":
        from networks.toy_data import toy_frames
        return (toy_frames(args.num_frames, width, height, args.seed),
                toy_frames(args.val_frames, width, height, args.seed + 10_000))
    if args.data == "synthetic":
        from .data.synthetic import SyntheticSequence

        def frames(n, rooms):
            # many short walks: more rooms, less correlated frames
            out = []
            for seed in rooms:
                m = min(args.sequence_length, n - len(out))
                out.extend(SyntheticSequence(seed=seed, num_frames=m, width=width,
                                             height=height))
            return out
        # validation on held-out scenes (seeds >= HOLD_OUT_SEED), never seen in training
        return (frames(args.num_frames, training_room_seeds(args)),
                frames(args.val_frames, validation_room_seeds(args)))
    ds = open_folder_dataset(args)
    seqs = ds.sequences
    if len(seqs) >= 2:
        nval = held_out_count(args.val_fraction, len(seqs))
        train = [f for s in seqs[:len(seqs) - nval] for f in ds.sequence(s)]
        val = [f for s in seqs[len(seqs) - nval:] for f in ds.sequence(s)]
        return train, val
    allf = list(ds.sequence(seqs[0]))
    nval = held_out_count(args.val_fraction, len(allf))
    return allf[:len(allf) - nval], allf[len(allf) - nval:]


def held_out_count(val_fraction: float, n: int) -> int:
    """How many of ``n`` sequences (or frames) ``--val-fraction`` holds out: none for 0, else
    at least one, and never all of them."""
    if val_fraction <= 0 or n < 2:
        return 0
    return min(n - 1, max(1, round(val_fraction * n)))


def fraction(text: str) -> float:
    """An argparse type: a number in [0, 1)."""
    import argparse
    value = float(text)
    if not 0 <= value < 1:
        raise argparse.ArgumentTypeError(f"must lie in [0, 1), got {value}")
    return value


def open_folder_dataset(args):
    """The --data folder dataset at --path (its index checked; DataError naming the file)."""
    from .data.folder_format import FolderDataset
    from .errors import DataError
    if not args.path:
        raise DataError("--data folder needs --path DIR")
    path = Path(args.path)
    if (path / "camera.json").is_file() and not (path / "dataset.json").is_file():
        raise DataError(f"--path is a sequence folder (camera.json); --data folder trains on "
                        f"a dataset root (dataset.json): pass its parent, {path.parent}", path)
    return FolderDataset(path)


def kept_epoch_files(out: Path):
    """The ``epochN.pt`` files of ``--keep-epochs`` in ``out`` (and no other file)."""
    return [p for p in out.glob("epoch*.pt") if re.fullmatch(r"epoch[0-9]+\.pt", p.name)]


def keep_copy(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` atomically (a stop never leaves half an epoch file)."""
    from .atomic import atomic_write_bytes
    atomic_write_bytes(dst, src.read_bytes())


def setup_distributed(device_arg):
    world = int(os.environ.get("WORLD_SIZE", "1"))
    cuda = torch.cuda.is_available() and device_arg != "cpu"
    if world > 1:
        import torch.distributed as dist
        dist.init_process_group("nccl" if cuda else "gloo")
        local = int(os.environ.get("LOCAL_RANK", "0"))
        if cuda:
            torch.cuda.set_device(local)
            return f"cuda:{local}", dist.get_rank()
        return "cpu", dist.get_rank()
    return ("cuda" if cuda else "cpu"), 0


def main(argv=None) -> int:
    args = parse_args(argv)
    return run_cli(lambda _: run(args))


def run(args) -> Trainer:
    """Train as the options say; returns the Trainer (model, history)."""
    if args.device == "cuda" and not torch.cuda.is_available():
        from networks.training import TrainingError
        raise TrainingError("--device cuda: this machine has no CUDA device (torch "
                            f"{torch.__version__}); use --device cpu or auto")
    if args.threads:
        torch.set_num_threads(args.threads)
    device, rank = setup_distributed(args.device)
    out = Path(args.out)
    net_cfg = NetworkConfig(backbone=args.backbone, width=args.width, height=args.height,
                            code_size=args.code_size, decoder_width=args.decoder_width)
    train_cfg = TrainConfig(epochs=args.epochs, batch_size=args.batch_size, lr=args.lr,
                            weight_decay=args.weight_decay, kl_start_epoch=args.kl_start_epoch,
                            kl_ramp_epochs=args.kl_ramp_epochs, kl_weight=args.kl_weight,
                            flip=not args.no_flip, jitter=args.jitter, seed=args.seed,
                            checkpoint_every=args.checkpoint_every,
                            zero_code_weight=args.zero_code_weight)
    # the input is checked before anything is written or an old run removed
    if args.data == "synthetic":
        check_training_rooms(args)
    elif args.data == "folder":
        open_folder_dataset(args)
    from .outputs import check_out_folder, output_folder_lock
    check_out_folder(out)  # a file there (or above it) is refused by name
    check_run_folder(out, args)
    # one run at a time per folder (rank 0 holds it for all ranks): two runs into one --out
    # would interleave their logs and checkpoints. The folder is checked again under the lock,
    # since a run that held it may have changed it
    with output_folder_lock(out, "train") if rank == 0 else contextlib.nullcontext(out):
        if rank == 0:  # (another rank's check could race rank 0's --overwrite set-aside)
            check_run_folder(out, args)
        return _run_in(args, out, device, rank, net_cfg, train_cfg)


def check_run_folder(out: Path, args) -> None:
    """What --out holds against --resume / --overwrite: a TrainingError before anything is
    written or an old run removed."""
    from networks.training import TrainingError
    if (out / "dataset.json").is_file() or (out / "camera.json").is_file():
        raise TrainingError(f"--out {out} is a dataset folder: a run's checkpoints and logs "
                            f"would be mixed into the data; choose another --out")
    if (out / REPLACED_RUN).exists():  # in every mode: it may hold the only copy of a run
        raise TrainingError(f"{out / REPLACED_RUN} holds the files of a run that an earlier "
                            f"--overwrite set aside and was stopped before it could put back: "
                            f"move them into {out} (or delete the folder), then run again")
    if args.resume and args.overwrite:
        raise TrainingError("--resume continues the run in --out and --overwrite starts it "
                            "afresh: pass one of them")
    if args.resume and not (out / "checkpoint.pt").is_file():  # nothing made, nothing left
        raise TrainingError(f"--resume: {out} holds no training run (no checkpoint.pt) to "
                            "continue; leave out --resume to start one there")
    if (out / "checkpoint.pt").exists() and not (args.resume or args.overwrite):
        raise TrainingError(f"{out} already holds a training run (checkpoint.pt): pass --resume "
                            "to continue it, --overwrite to start afresh, or another --out")


def _run_in(args, out: Path, device, rank, net_cfg, train_cfg) -> Trainer:
    """``run``'s work, once ``out`` is checked (and locked)."""
    aside = out / REPLACED_RUN
    handlers = []
    try:
        if args.overwrite and not args.resume and rank == 0:  # afresh: no old file stays
            set_aside_old_run(out, aside)
        if rank == 0:
            out.mkdir(parents=True, exist_ok=True)
            fmt = logging.Formatter("%(asctime)s %(message)s")
            handlers.append(logging.StreamHandler(sys.stderr))
            handlers.append(logging.FileHandler(out / "train.log"))
            for h in handlers:
                h.setFormatter(fmt)
                log.addHandler(h)
            log.setLevel(logging.INFO)
        return _train(args, out, device, rank, net_cfg, train_cfg,  # rank 0 owns the files
                      started=lambda: discard_old_run(aside) if rank == 0 else None)
    except BaseException as exc:
        if handlers:  # train.log says how the run ended (the terminal gets run_cli's error)
            handlers[-1].handle(log.makeRecord(
                log.name, logging.ERROR, __file__, 0,
                f"stopped: {type(exc).__name__}{': ' if str(exc) else ''}{exc}", None, None))
        raise
    finally:
        for h in handlers:
            log.removeHandler(h)
            h.close()
        if rank == 0 and aside.exists():  # stopped before the new run began (or mid-move)
            restore_old_run(aside, out)


# where --overwrite keeps the old run's files until the new run has its data and starts
REPLACED_RUN = ".replaced_run"


def set_aside_old_run(out: Path, aside: Path) -> None:
    """Move the files of the run in ``out`` (RUN_FILES, epochN.pt) into ``aside``
    (``out/.replaced_run``, which ``run`` has checked is not there), if there are any. A stop
    part-way leaves each file in one of the two places: ``restore_old_run`` puts back both."""
    old = [out / name for name in RUN_FILES if (out / name).exists()] + kept_epoch_files(out)
    if not old:
        return
    aside.mkdir()
    for path in old:
        os.replace(path, aside / path.name)  # same folder tree: a rename, nothing copied


def discard_old_run(aside: Path) -> None:
    """The new run has its data and starts writing: the old one's files go."""
    if aside.exists():
        shutil.rmtree(aside)
        log.info("--overwrite: removed the previous run's files")


def restore_old_run(aside: Path, out: Path) -> None:
    """Put the old run's files back (over the stopped new run's train.log)."""
    for path in aside.iterdir():
        os.replace(path, out / path.name)
    aside.rmdir()


def _train(args, out, device, rank, net_cfg, train_cfg, started=lambda: None):
    if rank == 0:
        log.info("command: %s", " ".join(sys.argv))
        log.info("network %s", net_cfg.to_dict())
        log.info("training %s", train_cfg.to_dict())
    train_frames, val_frames = load_data(args, net_cfg.width, net_cfg.height)
    train = TensorData.from_frames(train_frames, net_cfg.width, net_cfg.height,
                                   net_cfg.proximity_a)
    val = (TensorData.from_frames(val_frames, net_cfg.width, net_cfg.height, net_cfg.proximity_a)
           if val_frames else None)
    del train_frames, val_frames
    trainer = Trainer(net_cfg, train_cfg, train, val, out, device,
                      progress=not args.no_progress)
    ckpt = out / "checkpoint.pt"
    if args.resume:
        try:
            trainer.resume(ckpt)
        except DamagedCheckpoint as exc:
            epochs = sorted(kept_epoch_files(out), key=lambda p: int(p.stem[5:]))
            if not epochs:
                raise
            raise ModelError(f"{exc}; the run kept {epochs[-1].name} (--keep-epochs): copy it "
                             f"over checkpoint.pt to resume from the end of that epoch") from None
        if rank == 0:
            log.info("resumed from %s at epoch %d, step %d", ckpt, trainer.epoch, trainer.step)
            kept = out / f"epoch{trainer.epoch}.pt"
            if (args.keep_epochs and trainer.epoch > 0 and trainer.step_in_epoch == 0
                    and not kept.exists()):  # stopped between an epoch's end and its copy
                keep_copy(ckpt, kept)
    if rank == 0:
        log.info("%d training images (%d per process), %d validation, %d steps per epoch, "
                 "device %s", len(train), trainer.per_rank, 0 if val is None else len(val),
                 trainer.steps_per_epoch, device)

    started()  # the data is loaded and the trainer built: nothing left to refuse

    def on_epoch(record):
        plot_history(trainer.history, out / "curves.png")
        if args.keep_epochs:  # checkpoint.pt was just saved at the epoch's end
            keep_copy(out / "checkpoint.pt", out / f"epoch{record['epoch']}.pt")
    trainer.run(args.abort_after_step, on_epoch)
    if rank == 0:
        save_checkpoint(out / "model.pt", trainer.model)
        net_cfg.save(out / "model.json")
        log.info("wrote %s and %s", out / "model.pt", out / "model.json")
    if trainer.distributed:
        import torch.distributed as dist
        dist.barrier()
        dist.destroy_process_group()
    return trainer


if __name__ == "__main__":
    sys.exit(main())
