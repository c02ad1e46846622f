"""Evaluate trained CVAE models on frames with ground truth (the paper's Figure 4 metrics).

    python -m scenecode_graph.evaluate_model [--model M [M ...]] [--out results.json]
    python -m scenecode_graph.evaluate_model --model runs/x/epoch9.pt runs/x --dataset folder \\
        --path data/test

For each model, the zero-code prediction (code 0: what every factor starts from) and the encoded
one (the recognition models' code for the ground truth: what the code can hold), or the
discriminative one for a code-size-0 model: proximity L1, depth abs-rel, pixel accuracy and mIoU
(``networks.metrics.evaluate``). ``--figure F.png`` also draws the first model's predictions on a
few of the frames (the paper's Fig. 5: ground truth, encoded, zero code). ``--model`` takes a
``model.pt``, a training run's folder (its ``model.pt``) or a training checkpoint
(``checkpoint.pt``, or a copy of it kept at an epoch's end), so the epochs of one run can be
compared.

The default frames are the model card's selection set: 40 held-out synthetic rooms (seeds
1,000,100 to 1,000,139), 10-frame walks with the default baseline, rendered at each model's
input size. They are neither training rooms nor any benchmark's test rooms. ``--dataset KIND
--path P`` evaluates another source instead (a folder dataset root: all its sequences); every
frame needs depth and labels.
"""
from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Dict, List, Sequence

from .atomic import nearest_existing
from .errors import DataError, int_at_least, run_cli, show_defaults

# the model card's epoch-selection rooms: held out, and after the shipped training run's 10
# validation rooms (1,000,000..1,000,009); the benchmarks' test rooms start at 1,600,000
SELECTION_FIRST_SEED = 1_000_100
METRICS = ("proximity_l1", "depth_abs_rel", "pixel_acc", "miou")
SYNTHETIC_DEFAULTS = {"first_seed": SELECTION_FIRST_SEED, "scenes": 40, "sequence_length": 10,
                      "baseline": "default"}


def synthetic_frames(first_seed: int, scenes: int, length: int, width: int, height: int,
                     baseline: str = "default") -> List:
    """Held-out rooms ``first_seed ..`` (seeds below 1,000,000 are mapped to held-out rooms)."""
    from .data.synthetic import SyntheticSequence
    return [f for s in range(scenes)
            for f in SyntheticSequence(seed=first_seed + s, num_frames=length, width=width,
                                       height=height, baseline=baseline, hold_out=True)]


def checked(frame):
    if frame.depth is None or frame.labels is None:
        raise DataError("evaluation needs depth and labels in every frame (missing "
                        f"{'depth' if frame.depth is None else 'labels'})", frame.source)
    return frame


def source_frames(source, width: int, height: int, max_frames: int = 0) -> List:
    """The first ``max_frames`` (0: all) frames of a source, each checked and resized to the
    model's input as it is read (a large dataset is never held at full resolution)."""
    n = len(source) if max_frames == 0 else min(max_frames, len(source))
    return [checked(source[i]).resized(width, height) for i in range(n)]


def once_per_size(frames_for_size):
    """``frames_for_size(width, height)``, each size's frames made once and kept."""
    made = {}

    def frames(width, height):
        if (width, height) not in made:
            made[width, height] = frames_for_size(width, height)
        return made[width, height]
    return frames


def evaluate_models(models: Dict[str, object], frames_for_size) -> Dict[str, dict]:
    """{name: {mode: metrics}}; ``frames_for_size(width, height)`` gives the frames (pass it
    through ``once_per_size`` to make each size's once)."""
    from networks import evaluate
    return {name: evaluate(model, frames_for_size(model.config.width, model.config.height))
            for name, model in models.items()}


def format_table(results: Dict[str, dict]) -> str:
    lines = ["| model | prediction | proximity L1 | depth abs-rel | pixel acc. % | mIoU % |",
             "|---|---|---|---|---|---|"]
    for name, modes in results.items():
        for mode, m in modes.items():
            lines.append(f"| {name} | {mode} | {m['proximity_l1']:.4f} | "
                         f"{m['depth_abs_rel']:.4f} | {100 * m['pixel_acc']:.1f} | "
                         f"{100 * m['miou']:.1f} |")
    return "\n".join(lines)


def parse_args(argv: Sequence[str] = None):
    p = argparse.ArgumentParser(prog="python -m scenecode_graph.evaluate_model",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", nargs="+", action="extend", default=None,
                   help="model.pt, run folder or training checkpoint; 'shipped' is the shipped "
                        "model (the default)")
    p.add_argument("--dataset", default="synthetic",
                   help="synthetic (the selection rooms) | folder | nyuv2 | scenenet | 7scenes | "
                        "tum; the frames need depth and labels")
    p.add_argument("--path", default=None, help="the source's path (not for synthetic)")
    p.add_argument("--max-frames", type=int_at_least(0), default=0,
                   help="another source: its first N frames only (0: all)")
    p.add_argument("--first-seed", type=int, default=None,
                   help=f"synthetic: first held-out room (default {SELECTION_FIRST_SEED:,}; "
                        "seeds below 1,000,000 are mapped to held-out rooms)")
    p.add_argument("--scenes", type=int_at_least(1), default=None,
                   help="synthetic: rooms (default 40)")
    p.add_argument("--sequence-length", type=int_at_least(1), default=None,
                   help="synthetic: frames per room (default 10)")
    p.add_argument("--baseline", default=None,
                   help="synthetic: small | default (the default) | large")
    p.add_argument("--threads", type=int_at_least(0), default=0,
                   help="torch CPU threads (0: torch's default)")
    p.add_argument("--out", default=None, help="also write the results to this JSON file")
    p.add_argument("--figure", default=None,
                   help="also draw the first model's predictions (paper Fig. 5: ground truth, "
                        "encoded, zero code) on --figure-frames frames into this PNG")
    p.add_argument("--figure-frames", type=int_at_least(1), default=4,
                   help="frames in --figure, spread over the evaluated ones (default 4)")
    return show_defaults(p).parse_args(argv)


def _synthetic_options(args) -> dict:
    from .data.sources import cli_synthetic_options
    options = cli_synthetic_options(args.dataset, args.path,
                                    {k: getattr(args, k) for k in SYNTHETIC_DEFAULTS},
                                    SYNTHETIC_DEFAULTS)
    if args.dataset != "synthetic":
        return {}
    if args.max_frames:
        raise DataError("--max-frames is for other sources; synthetic frames are set by "
                        "--scenes and --sequence-length")
    from .data.synthetic import BASELINES
    if options["baseline"] not in BASELINES:
        raise DataError(f"unknown --baseline {options['baseline']!r}; known: "
                        f"{', '.join(sorted(BASELINES))}")
    return options


def _check_out(out, flag: str = "--out") -> None:
    if out is None:
        return
    out = Path(out)  # its folder is made when the results are written, like other --out's
    if out.is_dir():
        raise DataError(f"{flag} must be a file, not a folder", out)
    folder = nearest_existing(out.parent)
    if not folder.is_dir():
        raise DataError(f"{flag}: cannot make a folder for it ({folder} is a file)", out)


def run(args, argv: Sequence[str] = None) -> Dict[str, dict]:
    """Evaluate as the options say; prints the table, writes ``--out``; returns the results."""
    import torch

    from networks import DEFAULT_MODEL, load_model
    from .atomic import atomic_write_json
    from .data.synthetic import HOLD_OUT_SEED, held_out_seed

    if args.threads:
        torch.set_num_threads(args.threads)
    synthetic = _synthetic_options(args)
    _check_out(args.out)
    _check_out(args.figure, "--figure")
    if synthetic:
        first = synthetic["first_seed"]
        first = first if first >= HOLD_OUT_SEED else held_out_seed(first)  # the rooms used
        frames_desc = {"dataset": "synthetic", "first_seed": first,
                       "scenes": synthetic["scenes"],
                       "sequence_length": synthetic["sequence_length"],
                       "baseline": synthetic["baseline"], "hold_out": True,
                       "frames": synthetic["scenes"] * synthetic["sequence_length"]}

        def frames_for_size(w, h):
            return synthetic_frames(first, synthetic["scenes"], synthetic["sequence_length"],
                                    w, h, synthetic["baseline"])
    else:
        from .data.sources import open_source
        source = open_source(args.dataset, args.path)
        if len(source) == 0:
            raise DataError("no frames to evaluate", args.path)
        checked(source[0])  # a source without labels is named before any model is loaded
        frames_desc = {"dataset": args.dataset, "path": str(args.path),
                       "frames": len(source) if args.max_frames == 0
                       else min(args.max_frames, len(source))}

        def frames_for_size(w, h):
            return source_frames(source, w, h, args.max_frames)
    names = args.model or ["shipped"]
    if len(set(names)) != len(names):
        raise DataError(f"a model is listed twice: {' '.join(names)}")
    paths = {n: DEFAULT_MODEL if n == "shipped" else Path(n) for n in names}
    models = {n: load_model(p) for n, p in paths.items()}
    frames_once = once_per_size(frames_for_size)  # the figure draws from the same frames
    results = evaluate_models(models, frames_once)
    print(format_table(results))
    if args.figure is not None:
        from networks.plot import plot_predictions
        first = models[names[0]]
        Path(args.figure).parent.mkdir(parents=True, exist_ok=True)
        plot_predictions(first, frames_once(first.config.width, first.config.height),
                         args.figure, args.figure_frames)
    if args.out is not None:
        given = sys.argv[1:] if argv is None else list(argv)
        atomic_write_json(args.out, {
            "command": shlex.join(["python", "-m", "scenecode_graph.evaluate_model", *given]),
            "frames": frames_desc,
            "models": {n: {"path": str(paths[n]), "width": m.config.width,
                           "height": m.config.height, "code_size": m.config.code_size,
                           "metrics": results[n]} for n, m in models.items()}})
    return results


def main(argv=None) -> int:
    def body(a):
        run(parse_args(a), a)
        return 0
    return run_cli(body, argv)


if __name__ == "__main__":
    sys.exit(main())
