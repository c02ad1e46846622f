"""Write synthetic-world sequences as a dataset in the project folder format.

    python -m scenecode_graph.make_dataset --scenes N --frames M --out DIR
        [--width 256] [--height 192] [--seed 0] [--baseline default] [--hold-out] [--overwrite]

One sequence (shard) per scene, named ``scene_<seed>``: scenes use seeds seed .. seed+N-1, or
the held-out test scenes (seed + 1_000_000 ...) with ``--hold-out``. Sequences already in DIR are
kept (an interrupted run resumes) unless ``--overwrite``; one of another length or size is refused.
Format: scenecode_graph.data.folder_format.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Iterator, Optional

from tqdm import tqdm

from .data.folder_format import FolderWriter
from .data.frame import Frame
from .data.synthetic import BASELINES, HOLD_OUT_SEED, SyntheticSequence
from .errors import DataError, int_at_least, run_cli, show_defaults

_positive = int_at_least(1)


def _frames(seq: SyntheticSequence, bar: tqdm) -> Iterator[Frame]:
    for frame in seq:
        yield frame
        bar.update(1)


def make_dataset(out, scenes: int, frames: int, width: int = 256, height: int = 192,
                 seed: int = 0, baseline: str = "default", hold_out: bool = False,
                 overwrite: bool = False, progress: bool = True) -> list:
    """Render and write ``scenes`` sequences of ``frames`` frames; returns the sequence names."""
    out = Path(out)
    if seed < 0:  # seed + 1,000,000 would land in the training rooms
        raise DataError(f"--seed must be >= 0, got {seed}")
    first = seed + HOLD_OUT_SEED if hold_out and seed < HOLD_OUT_SEED else seed
    if not hold_out and first + scenes > HOLD_OUT_SEED:  # training data from the test rooms
        raise DataError(f"--seed {seed} with --scenes {scenes} reaches the held-out rooms "
                        f"(seeds from {HOLD_OUT_SEED:,}, kept for validation and benchmarks): "
                        f"pass --hold-out to write those on purpose, or a smaller --seed")
    writer = FolderWriter(out)
    names = [f"scene_{s:07d}" for s in range(first, first + scenes)]
    kept = [] if overwrite else [n for n in names if (out / n).is_dir()]
    for name in kept:  # all checked before anything is written
        _check_kept(out / name, frames, width, height)
    for name in kept:  # a run stopped between a folder's rename and its listing left it out
        writer.register(name)
    with tqdm(total=scenes * frames, unit="frame", disable=not progress,
              desc=f"writing {out}") as bar:
        for s, name in zip(range(first, first + scenes), names):
            if name in kept:  # written by an earlier run
                bar.update(frames)
                continue
            seq = SyntheticSequence(seed=s, num_frames=frames, width=width, height=height,
                                    baseline=baseline)
            writer.write_sequence(name, _frames(seq, bar), seq.camera, overwrite=overwrite)
    if kept:
        print(f"kept {len(kept)} sequence(s) already in {out} (--overwrite rewrites them; the "
              "camera motion, --baseline, is not checked)")
    return names


def _check_kept(folder: Path, frames: int, width: int, height: int) -> None:
    """A sequence kept from an earlier run must be what this run asks for (a resume), not a
    different dataset left in the same folder."""
    from .data.folder_format import FolderSource
    seq = FolderSource(folder)
    cam = seq.camera
    if (len(seq), cam.width, cam.height) != (frames, width, height):
        raise DataError(f"already holds {len(seq)} frames at {cam.width}x{cam.height}, this run "
                        f"asks for {frames} at {width}x{height}: pass --overwrite to rewrite it, "
                        "or choose another --out", folder)


def main(argv: Optional[list] = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m scenecode_graph.make_dataset",
                                 description="Write synthetic scenes in the project folder format.")
    ap.add_argument("--scenes", type=_positive, required=True, help="number of scenes (shards)")
    ap.add_argument("--frames", type=_positive, required=True, help="frames per scene")
    ap.add_argument("--out", required=True, help="dataset root folder")
    ap.add_argument("--width", type=_positive, default=256)
    ap.add_argument("--height", type=_positive, default=192)
    ap.add_argument("--seed", type=int, default=0, help="seed of the first scene")
    ap.add_argument("--baseline", choices=sorted(BASELINES), default="default")
    ap.add_argument("--hold-out", action="store_true",
                    help=f"held-out test scenes (seeds >= {HOLD_OUT_SEED})")
    ap.add_argument("--overwrite", action="store_true",
                    help="rewrite sequences already in --out (else they are kept, so that an "
                         "interrupted run resumes; one of another length or size is refused)")
    args = show_defaults(ap).parse_args(argv)

    def body(_):
        from .outputs import check_out_folder
        check_out_folder(args.out)  # a file there, or above it: refused as every command does
        names = make_dataset(args.out, args.scenes, args.frames, args.width, args.height,
                             args.seed, args.baseline, args.hold_out, args.overwrite)
        print(f"{len(names)} sequences in {args.out}")
        return 0
    return run_cli(body)  # errors as one line; Ctrl-C leaves whole sequences only


if __name__ == "__main__":
    sys.exit(main())
