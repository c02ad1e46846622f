"""Multi-view semantic label fusion on a user's frames (paper section 4.2).

    python -m scenecode_graph.fuse_labels --dataset folder --path DIR --frames 0 3 6 [--out DIR]

The first listed frame is the reference view; code fusion pairs every later one with it, as the
paper does. Each frame must have a depth image and a pose (e.g. from an RGB-D SLAM system).
Writes, for every method (the zero-code single view, element-wise multiplication and averaging,
code fusion with and without the zero-code prior, and, not in the paper, code fusion with the
label-space prior, ``code_label_prior``, and code fusion linking every pair of frames,
``code_all_pairs``, which with two frames is code fusion), the reference view's labels and
entropy as PNGs, and ``fusion.json`` with the entropy before and after and, where the frames
have ground-truth labels, pixel accuracy, class accuracy and mIoU per method. One run at a time
per --out (``.scenecode_graph.lock``, shared with the other commands).

The rerun recording (``--rerun``, by default ``OUT/fusion.rrd``) holds every frame as keyframe
``kf_N`` (N its place in --frames: image, pose, the given depth and its zero-code labels), each
method's labels and entropy in the reference view (``fusion/METHOD/...``), each code-fusion
solve's error per LM iteration (``factor_errors/METHOD``), and code fusion's factor graph with
each factor's error at its result.
"""
from __future__ import annotations

from . import single_thread_blas  # noqa: F401  (first: before numpy loads its BLAS)

import argparse
import sys
from pathlib import Path
from typing import List, Sequence

import numpy as np

from .data.frame import Frame
from .data.sources import LOADERS
from .errors import DataError, finite_float, run_cli, show_defaults
from .label_fusion import METHODS, FusionConfig, FusionView, fuse_all
from .outputs import partial_recording_path, summary_has


def views_from_frames(model, frames: Sequence[Frame], levels: int = 3) -> List[FusionView]:
    """Precompute the network outputs of frames that carry depth and pose."""
    from networks import precompute
    for f in frames:
        if f.depth is None or f.pose is None:
            raise DataError("label fusion needs a depth image and a pose for every frame "
                            f"(missing {'depth' if f.depth is None else 'pose'})", f.source)
    decodings = precompute(model, list(frames), levels=levels)
    return [FusionView(d, f.depth.astype(np.float64), f.pose) for d, f in zip(decodings, frames)]


# the sources whose frames carry no pose (NYUv2's labelled set: single images)
POSELESS = ("nyuv2",)
FUSION_DATASETS = tuple(k for k in LOADERS if k not in POSELESS)


def main(argv=None) -> int:
    return run_cli(_main, argv)


def _main(argv=None) -> int:
    from networks import load_model
    from .data.sources import cli_synthetic_options, open_sequence
    from .outputs import (check_out_folder, clear_previous_outputs, output_folder_lock,
                          previous_outputs)
    from .rerun_log import RerunLogger, check_target, command_target

    p = argparse.ArgumentParser(prog="python -m scenecode_graph.fuse_labels", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", default="synthetic",
                   help="synthetic (the first held-out room) | folder | tum | 7scenes | "
                        "scenenet (nyuv2 has no poses)")
    p.add_argument("--path", default=None,
                   help="one sequence's folder (not needed for synthetic)")
    p.add_argument("--frames", type=int, nargs="+", default=[0, 2, 4],
                   help="frame indices; the first is the reference view")
    p.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    positive, non_negative = finite_float(0.0, inclusive=False), finite_float(0.0)
    p.add_argument("--prior-sigma", type=positive, default=FusionConfig.prior_sigma,
                   help="sigma of the zero-code prior on every view's semantic code")
    p.add_argument("--label-prior-sigma", type=positive, default=FusionConfig.label_prior_sigma,
                   help="sigma of the label-space prior of the code_label_prior method")
    p.add_argument("--semantic-huber", type=non_negative,
                   default=FusionConfig().semantic.huber,
                   help="Huber threshold of the semantic factors (and of the label-space "
                        "prior), in sigmas (sigma 0.2 of softmax difference); 0 for none")
    p.add_argument("--out", default="outputs/fuse_labels")
    p.add_argument("--rerun", default=None, metavar="TARGET",
                   help=f"save:FILE.rrd | spawn | connect[:URL] | off "
                        f"(default: save:OUT/{RECORDING})")
    args = show_defaults(p).parse_args(argv)
    if len(args.frames) < 2:
        p.error("--frames needs at least two indices (reference and one more view)")
    repeated = sorted({i for i in args.frames if args.frames.count(i) > 1})
    if repeated:  # a view fused with itself counts its own evidence twice
        p.error(f"--frames: index {repeated[0]} is given more than once")
    # (the option types have refused a bad value by the option's name)
    config = FusionConfig(prior_sigma=args.prior_sigma, label_prior_sigma=args.label_prior_sigma
                          ).with_semantic_huber(args.semantic_huber)
    if args.dataset in POSELESS:  # would fail at the first view, after the model is loaded
        p.error(f"--dataset {args.dataset}: its frames are single images without camera "
                f"poses, and label fusion needs a pose and depth for every view: use "
                f"{' | '.join(FUSION_DATASETS)}")
    cli_synthetic_options(args.dataset, args.path, {}, {}, FUSION_DATASETS)  # --path needs it
    # the folder and the rerun target (inside it by default) are checked before any work
    check_out_folder(args.out)
    target = command_target(args.rerun, Path(args.out) / RECORDING)
    if target is not None:
        check_target(target, args.out, WRITTEN, "fuse_labels")
    model = load_model(args.model)
    options = {}
    if args.dataset == "synthetic":  # a held-out room, as run_sequence's default
        from .data.synthetic import held_out_seed
        options = {"seed": held_out_seed(0)}
    source = open_sequence(args.dataset, args.path, **options)
    outside = [i for i in args.frames if not 0 <= i < len(source)]
    if outside:
        raise DataError(f"frame index {outside[0]} is out of range: the sequence has "
                        f"{len(source)} frames (0..{len(source) - 1})", args.path or "synthetic")
    frames = [source[i].resized(model.config.width, model.config.height) for i in args.frames]
    views = views_from_frames(model, frames)  # refuses frames without depth or pose
    with output_folder_lock(args.out, "fuse_labels") as out:  # one run at a time per folder
        previous_outputs(out, "fuse_labels", OUTPUTS, **MINE)  # someone else's: refused now
        # a save target's recording is moved into place complete when the run ends (kept as
        # FILE.partial.rrd if it fails)
        with RerunLogger(target, app_id="scenecode_graph_fuse_labels") as logger:
            fused = fuse_all(views, config)
            # the last run's files go only now, and all of them: its fusion.json beside this
            # run's PNGs would look complete if the writing stopped part way
            clear_previous_outputs(out, "fuse_labels", OUTPUTS, keep=logger.temp_file, **MINE)
            write_fusion_outputs(out, args.frames, config, fused, frames[0].labels)
            log_fusion(logger, frames, views, config, fused)
    return 0


def log_fusion(logger, frames: Sequence[Frame], views: Sequence[FusionView],
               config: FusionConfig, fused) -> None:
    """The run in rerun (see the module docstring): the views, each method's result, each
    code-fusion solve's errors and code fusion's graph at its result."""
    if not logger.enabled:
        return
    import gtsam
    from .keys import S
    from .label_fusion import code_fusion_graph
    from .metrics import entropy
    for i, (frame, view) in enumerate(zip(frames, views)):
        logger.log_keyframe(i, frame.rgb, frame.camera, view.pose, view.depth,
                            view.levels[0].logits0.argmax(-1) + 1)  # its zero-code labels
    for method, prob in fused.items():
        logger.log_fused_labels(method, frames[0].rgb, prob.argmax(-1) + 1, entropy(prob))
    for method, errors in fused.errors.items():
        for it, error in enumerate(errors):
            logger.log_factor_errors(it, {method: error})
    if "code" in fused.codes:
        graph, _ = code_fusion_graph(views, config)  # rebuilt: fuse_all keeps only codes
        result = gtsam.Values()
        for i, code in enumerate(fused.codes["code"]):
            result.insert(S(i), np.asarray(code, float))
        logger.log_factor_graph(graph, result)


# what a run writes into --out (and the next run into it removes first): exact names, so that
# another command's files in the same folder (two_view's labels_a.png) are never taken for ours
RECORDING = "fusion.rrd"
# (WRITTEN: what a --rerun save file must not be, since the recording would replace it)
WRITTEN = ("fusion.json",) + tuple(name for m in METHODS for name in (
    f"labels_{m}.png", f"labels_{m}_colour.png", f"entropy_{m}.png"))
OUTPUTS = WRITTEN + (RECORDING, partial_recording_path(Path(RECORDING)).name)

# a run from before the markers is known by its summary
MINE = dict(ours=lambda out: summary_has(out / "fusion.json",
                                          ("frames", "config", "methods")),
            ours_hint=", no fusion.json of a run")


def write_fusion_outputs(out: Path, frame_indices, config: FusionConfig, fused, gt) -> None:
    """The labels and entropy PNGs of every method, and ``fusion.json`` (written last)."""
    from .metrics import SemanticAccumulator, entropy
    from .outputs import atomic_write_json, write_entropy_png, write_label_pngs
    summary = {"frames": frame_indices,
               "config": {"prior_sigma": config.prior_sigma,
                          "semantic_huber": config.semantic.huber,
                          "label_prior_sigma": config.label_prior_sigma,
                          "pairing": config.pairing},
               "methods": {}}
    for method, prob in fused.items():
        labels = (prob.argmax(-1) + 1).astype(np.uint8)
        h = entropy(prob)
        write_label_pngs(out / f"labels_{method}.png", labels)
        write_entropy_png(out / f"entropy_{method}.png", h)
        rec = {"mean_entropy": float(h.mean())}
        if gt is not None:
            acc = SemanticAccumulator()
            acc.update(gt, labels)
            s = acc.scores()
            rec.update({k: s[k] for k in ("pixel_acc", "class_acc", "miou") if k in s})
        summary["methods"][method] = rec
        print(f"{method:15s} " + "  ".join(f"{k} {v:.3f}" for k, v in rec.items()))
    # the code-fusion solves' faults (e.g. an undetermined direction without the prior)
    summary["faults"] = dict(getattr(fused, "faults", {}))
    for method, faults in summary["faults"].items():
        for fault in faults:
            print(f"  fault ({method}): {fault}")
    atomic_write_json(out / "fusion.json", summary)
    print(f"outputs in {out}")


if __name__ == "__main__":
    sys.exit(main())
