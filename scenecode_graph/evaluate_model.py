"""Evaluate trained CVAE models on frames with ground truth (the paper's Figure 4 metrics).

    python -m scenecode_graph.evaluate_model [--model M [M ...]] [--out results.json]
    python -m scenecode_graph.evaluate_model --model runs/x/epoch9.pt runs/x --dataset folder \\
        --path data/test

For each model, the zero-code prediction (code 0: what every factor starts from) and the encoded
one (the recognition models' code for the ground truth: what the code can hold), or the
discriminative one for a code-size-0 model: proximity L1, depth abs-rel, pixel accuracy and mIoU
(``networks.metrics.evaluate``). ``--model`` takes a ``model.pt``, a training run's folder (its
``model.pt``) or a training checkpoint (``checkpoint.pt``, or a copy of it kept at an epoch's
end), so the epochs of one run can be compared.

The default frames are the model card's selection set: 40 held-out synthetic rooms (seeds
1,000,100 to 1,000,139), 10-frame walks with the default baseline, rendered at each model's
input size. They are neither training rooms nor any benchmark's test rooms. ``--dataset KIND
--path P`` evaluates another source instead (a folder dataset root: all its sequences); every
frame needs depth and labels.
"""
from __future__ import annotations

import argparse
import sys
from typing import Dict, List, Sequence

from .errors import DataError, int_at_least, run_cli

# the model card's epoch-selection rooms: held out, and after the training run's 100
# validation rooms (1,000,000..1,000,099); the benchmarks' test rooms start at 1,600,000
SELECTION_FIRST_SEED = 1_000_100
METRICS = ("proximity_l1", "depth_abs_rel", "pixel_acc", "miou")


def synthetic_frames(first_seed: int, scenes: int, length: int, width: int, height: int,
                     baseline: str = "default") -> List:
    from .data.synthetic import SyntheticSequence
    return [f for s in range(scenes)
            for f in SyntheticSequence(seed=first_seed + s, num_frames=length, width=width,
                                       height=height, baseline=baseline, hold_out=True)]


def source_frames(kind: str, path) -> List:
    """Every frame of a source; each must carry depth and labels."""
    from .data.sources import open_source
    frames = list(open_source(kind, path))
    if not frames:
        raise DataError("no frames to evaluate", path)
    for f in frames:
        if f.depth is None or f.labels is None:
            raise DataError("evaluation needs depth and labels in every frame (missing "
                            f"{'depth' if f.depth is None else 'labels'})", f.source)
    return frames


def evaluate_models(models: Dict[str, object], frames_for_size) -> Dict[str, dict]:
    """{name: {mode: metrics}}; ``frames_for_size(width, height)`` gives the frames, made once
    per input size."""
    from networks import evaluate
    cache, out = {}, {}
    for name, model in models.items():
        size = (model.config.width, model.config.height)
        if size not in cache:
            cache[size] = frames_for_size(*size)
        out[name] = evaluate(model, cache[size])
    return out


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
    p.add_argument("--model", nargs="+", default=[None],
                   help="model.pt, run folder or training checkpoint (default: the shipped model)")
    p.add_argument("--dataset", default="synthetic",
                   help="synthetic (the selection rooms) | folder | nyuv2 | scenenet | 7scenes | "
                        "tum; the frames need depth and labels")
    p.add_argument("--path", default=None, help="the source's path (not for synthetic)")
    p.add_argument("--first-seed", type=int, default=SELECTION_FIRST_SEED,
                   help="synthetic: first held-out room (seeds below 1,000,000 are mapped to "
                        "held-out rooms)")
    p.add_argument("--scenes", type=int_at_least(1), default=40, help="synthetic: rooms")
    p.add_argument("--sequence-length", type=int_at_least(1), default=10,
                   help="synthetic: frames per room")
    p.add_argument("--baseline", default="default", help="synthetic: small | default | large")
    p.add_argument("--out", default=None, help="also write the results to this JSON file")
    return p.parse_args(argv)


def run(args, argv: Sequence[str] = None) -> Dict[str, dict]:
    """Evaluate as the options say; prints the table, writes ``--out``; returns the results."""
    from networks import load_model
    from .atomic import atomic_write_json
    from .data.synthetic import BASELINES

    if args.dataset == "synthetic":
        if args.path is not None:
            raise DataError("--path is not used with --dataset synthetic", args.path)
        if args.baseline not in BASELINES:
            raise DataError(f"unknown --baseline {args.baseline!r}; known: "
                            f"{', '.join(sorted(BASELINES))}")

        def frames_for_size(w, h):
            return synthetic_frames(args.first_seed, args.scenes, args.sequence_length, w, h,
                                    args.baseline)
        frames_desc = {"dataset": "synthetic", "first_seed": args.first_seed,
                       "scenes": args.scenes, "sequence_length": args.sequence_length,
                       "baseline": args.baseline, "hold_out": True}
    else:
        frames = source_frames(args.dataset, args.path)  # checked before any model is loaded

        def frames_for_size(_w, _h):
            return frames  # evaluate() resizes them to each model's input
        frames_desc = {"dataset": args.dataset, "path": str(args.path), "frames": len(frames)}
    names = ["shipped" if m is None else str(m) for m in args.model]
    if len(set(names)) != len(names):
        raise DataError(f"a model is listed twice: {' '.join(names)}")
    models = {name: load_model(m) for name, m in zip(names, args.model)}
    results = evaluate_models(models, frames_for_size)
    print(format_table(results))
    if args.out is not None:
        given = sys.argv[1:] if argv is None else list(argv)
        command = " ".join(["python -m scenecode_graph.evaluate_model"] + given)
        atomic_write_json(args.out, {"command": command, "frames": frames_desc,
                                     "models": results})
    return results


def main(argv=None) -> int:
    def body(a):
        run(parse_args(a), a)
        return 0
    return run_cli(body, argv)


if __name__ == "__main__":
    sys.exit(main())
