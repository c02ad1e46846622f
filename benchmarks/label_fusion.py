"""Paper Table 2: multi-view semantic label fusion on held-out synthetic sequences.

    python -m benchmarks.label_fusion [--references 500] [--model PATH] [--jobs N]

Each held-out sequence gives reference frames, each extended with the next 1-3 frames (2-4
views), with perfect depth and poses for data association (occluded pixels masked). Baselines
shift from small to large across sequences so that the set covers a wide spread of baselines;
their consecutive-frame motion statistics are reported as Table 1 does. For every number of
views: pixel accuracy, class accuracy and mIoU (percent) of the single view (zero code),
element-wise multiplication and averaging, code fusion, code fusion without the zero-code
prior, code fusion with the label-space prior and code fusion linking every pair of views (both
not in the paper; the latter at 3-4 views, where it differs), all evaluated on the
reference view, over the whole image and split into the pixels that another view sees (the
overlap) and those it does not; plus the mean entropy before and after fusion and example
figures like the paper's Figures 7 and 8. How sure the rankings are: a paired bootstrap over
sequences (the two references of a room are drawn together) of the mIoU differences that the
target compares (``paired_bootstrap`` in the JSON).
"""
from __future__ import annotations

import argparse
import multiprocessing
import os
import time
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import NamedTuple

import gtsam
import numpy as np

from scenecode_graph.data.synthetic import SyntheticSequence, held_out_seed
from scenecode_graph.errors import ConfigError, FactorError, finite_float, int_at_least
from scenecode_graph.fuse_labels import views_from_frames
from scenecode_graph.geometry import image_pyramid
from scenecode_graph.label_fusion import (ASSOCIATION_DEPTHS, FusionConfig, METHODS, fit_code,
                                         fuse_all, reference_correspondences)
from scenecode_graph.linear_decoding import softmax
from scenecode_graph.metrics import (SemanticAccumulator, confusion_matrix, entropy,
                                     motion_statistics, paired_bootstrap_miou)

from . import common
from .common import output_folder, result_name, run_main, save_figure, write_result
from .per_image import save_per_image

BASELINES = ("small", "default", "large")
FIGURE_METHODS = ("single", "multiplication", "average", "code", "code_label_prior")
SCENE_OFFSET = 600_000  # held-out scenes 600000.. (training validates on the first held-out ones)
# with --bounds: the fit to the truth at 2 views, the fit to multiplication at 2-4 views
BOUNDS = ("code_fit_truth", "code_fit_multiplication")
REFS_PER_SEQUENCE = 2
FRAMES_PER_SEQUENCE = 10  # references at 0 and 5, each with its next 3 frames
REFERENCE_STRIDE = 5  # frames from one reference of a sequence to the next
# (B, A) pairs whose mIoU difference B - A the paired bootstrap reports
COMPARED = (("code", "multiplication"), ("code", "average"), ("code", "single"),
            ("multiplication", "single"), ("code", "code_no_prior"), ("code_all_pairs", "code"),
            ("code_all_pairs", "multiplication"))


def parse_methods(text: str):
    """The methods named in a comma-separated list, in METHODS' order with "single" always
    first; None if a name is not one of METHODS."""
    names = {m.strip() for m in text.split(",") if m.strip()}
    if not names <= set(METHODS):
        return None
    return tuple(m for m in METHODS if m == "single" or m in names)


def example_figure(path: Path, frames, fused_by_n):
    """Paper Figs. 7-8 style, one row per number of views (2, 3, 4: the two-view case of Fig. 7
    and the multi-view one of Fig. 8): the reference image, its ground truth, the zero code, the
    fused labels of each method, the entropies before and after, and the view the row adds."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scenecode_graph.classes import colourise
    rows = []
    for n in sorted(k for k in fused_by_n if k >= 2):
        probs = fused_by_n[n]
        cols = [("reference", frames[0].rgb), ("ground truth", colourise(frames[0].labels))]
        for m in FIGURE_METHODS:
            cols.append((m if m != "single" else "zero code",
                         colourise(probs[m].argmax(-1) + 1)))
        cols.append(("entropy zero code", entropy(probs["single"])))
        cols.append(("entropy code fusion", entropy(probs["code"])))
        cols.append(("entropy code + label prior", entropy(probs["code_label_prior"])))
        cols.append((f"view {n - 1} (added)", frames[n - 1].rgb))
        rows.append((n, cols))
    fig, axes = plt.subplots(len(rows), len(rows[0][1]), squeeze=False,
                             figsize=(2.2 * len(rows[0][1]), 2.0 * len(rows)))
    for (n, cols), line in zip(rows, axes):
        for ax, (title, img) in zip(line, cols):
            ax.imshow(img, vmin=0, vmax=np.log(13) if img.ndim == 2 else None)
            ax.set_title(title, fontsize=7)
            ax.set_xticks([])
            ax.set_yticks([])
        line[0].set_ylabel(f"{n} views", fontsize=8)
    fig.suptitle("label fusion into the reference view (entropy in nats, 0 to ln 13)",
                 fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.label_fusion", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--references", type=int_at_least(1), default=500)
    p.add_argument("--model", default=None)
    p.add_argument("--figures", type=int_at_least(0), default=4, help="example figures to save")
    p.add_argument("--out", default=None,
                   help="folder of the example figures, in its <result name>_figures/ "
                        "(default: the results folder, beside the JSON: benchmarks/results)")
    p.add_argument("--first-seed", type=int_at_least(0), default=held_out_seed(SCENE_OFFSET),
                   help="seed of the first scene (default: held-out scenes; seeds below "
                        "1000000 are the training range, e.g. 500000 for tuning)")
    p.add_argument("--result-name", type=result_name, default=None,
                   help="results/<name>.json (default label_fusion; label_fusion_motion with "
                        "--motion-only)")
    p.add_argument("--bounds", action="store_true",
                   help="also the reference code fitted to the multiplication result (2-4 "
                        "views) and to the ground truth (2 views): what a code could reach "
                        "(fit_code)")
    p.add_argument("--semantic-huber", type=float, default=FusionConfig().semantic.huber,
                   help="Huber threshold of the semantic factors, in sigmas (0: none); the "
                        "default is FusionConfig's")
    p.add_argument("--association-depth", choices=ASSOCIATION_DEPTHS,
                   default=FusionConfig.association_depth,
                   help="code fusion's association depth at its level "
                        "(FusionConfig.association_depth)")
    p.add_argument("--prior-sigma", type=float, default=FusionConfig.prior_sigma,
                   help="zero-code prior of code fusion (FusionConfig.prior_sigma, tuned for "
                        "the shipped model; re-tune it for another model)")
    p.add_argument("--iterations", type=int_at_least(1),
                   default=FusionConfig().solver.max_iterations,
                   help="Levenberg-Marquardt iterations of code fusion (FusionConfig.solver; "
                        "it has converged by the default, 6, see benchmarks/README.md)")
    p.add_argument("--methods", default=",".join(METHODS),
                   help="comma-separated methods to run (single is always run; fewer methods "
                        "run faster, e.g. single,multiplication,average,code to compare models)")
    p.add_argument("--per-image", action="store_true",
                   help="also save every reference's confusion matrices to "
                        "results/<name>_per_image.npz, to compare two runs on the same "
                        "references later (python -m benchmarks.compare_label_fusion)")
    p.add_argument("--motion-only", action="store_true",
                   help="only the motion statistics of the references' sequences (Table 1, and "
                        "from each reference to its later views), from the trajectories alone: "
                        "nothing is rendered or fused")
    p.add_argument("--ray-length-as-depth", action="store_true",
                   help="a what-if about the paper's data, not a setting: every method's data "
                        "association takes each pixel's distance from the camera centre for its "
                        "depth z (SceneNet RGB-D stores that ray length; read as z, points off "
                        "the optical axis land too far). Evaluation, and its overlap split, "
                        "keep the true depth")
    p.add_argument("--pose-noise", nargs=2, type=finite_float(0.0), metavar=("DEGREES", "METRES"),
                   default=(0.0, 0.0),
                   help="a what-if for poses from a SLAM system, not a setting: every later "
                        "view's pose, as the methods' data association sees it, is off its true "
                        "pose by a rotation of DEGREES about a random axis and a translation of "
                        "METRES in a random direction (in its camera frame; seeded by scene, "
                        "reference and view). The reference's pose, the evaluation and its "
                        "overlap split keep the truth")
    p.add_argument("--jobs", type=int_at_least(1), default=1,
                   help="worker processes, one scene at a time each, with one thread each "
                        "(the same table as one job with one thread)")
    args = p.parse_args(argv)
    if args.pose_noise[0] > 180:
        p.error(f"argument --pose-noise: a rotation of at most 180 degrees, got "
                f"{args.pose_noise[0]:g}")
    if args.motion_only:
        if args.per_image or args.bounds:
            p.error("--motion-only renders and scores nothing: drop --per-image and --bounds")
        return motion_only(args.references, args.first_seed,
                           args.result_name or "label_fusion_motion")
    args.result_name = args.result_name or "label_fusion"
    methods = parse_methods(args.methods)
    if methods is None:
        p.error(f"--methods {args.methods!r}: choose from {', '.join(METHODS)}")
    if args.bounds and "multiplication" not in methods:
        p.error("--bounds fits the code to the multiplication result: add multiplication to "
                "--methods")
    if args.figures and not set(FIGURE_METHODS) <= set(methods):
        p.error(f"--figures needs the methods {', '.join(FIGURE_METHODS)}: add them to "
                "--methods, or pass --figures 0")
    try:
        config = FusionConfig().with_semantic_huber(args.semantic_huber)
    except FactorError as exc:
        p.error(f"{exc} (--semantic-huber)")
    try:
        config = replace(config, prior_sigma=args.prior_sigma,
                         association_depth=args.association_depth,
                         solver=replace(config.solver, max_iterations=args.iterations))
    except ConfigError as exc:
        p.error(f"{exc} (--prior-sigma)")
    # the figures' folder: refused now if --out is a file, not after the model and the scenes
    # (named after the result: a trial run under another name leaves the committed ones alone)
    fig_dir = (Path(common.RESULTS_DIR if args.out is None else args.out)
               / f"{args.result_name}_figures")
    output_folder(fig_dir, "--out", create=args.figures > 0)  # a bad --out is refused anyway
    from networks import load_model
    model = load_model(args.model)
    W, H = model.config.width, model.config.height
    methods_all = methods + (BOUNDS if args.bounds else ())
    acc = {n: {m: SemanticAccumulator() for m in methods_all} for n in range(1, 5)}
    # the same split by region: pixels some other view sees, and those none does
    regions = {r: {n: {m: SemanticAccumulator() for m in methods_all} for n in range(1, 5)}
               for r in ("overlap", "outside")}
    ent = {n: {m: [] for m in methods_all} for n in range(1, 5)}
    per_image = {n: {m: [] for m in methods_all} for n in range(1, 5)}  # confusion matrices
    scene_of_image = []
    poses_all = []
    n_seq = -(-args.references // REFS_PER_SEQUENCE)
    tasks = [SceneTask(s, args.first_seed + s,
                       min(REFS_PER_SEQUENCE, args.references - REFS_PER_SEQUENCE * s),
                       REFS_PER_SEQUENCE * s, args.figures, str(fig_dir), args.bounds, config,
                       methods, args.ray_length_as_depth, tuple(args.pose_noise))
             for s in range(n_seq)]
    done, t0 = 0, time.time()
    with scene_results(tasks, model, args.model, args.jobs) as results:
        for s, poses, records in results:
            poses_all.append(poses)
            for record in records:
                for (n, m), (cm, cm_overlap, cm_outside, mean_entropy) in record.items():
                    per_image[n][m].append(cm)
                    acc[n][m].matrix += cm
                    regions["overlap"][n][m].matrix += cm_overlap
                    regions["outside"][n][m].matrix += cm_outside
                    ent[n][m].append(mean_entropy)
                scene_of_image.append(s)
                done += 1
            print(f"\r{done}/{args.references} references, {time.time() - t0:.0f} s", end="",
                  flush=True)
    print()
    table = {}
    for n in range(1, 5):
        table[str(n)] = {}
        for m in methods_all:
            if not ent[n][m]:
                continue
            s = acc[n][m].scores()
            table[str(n)][m] = {"pixel_acc": 100 * s["pixel_acc"],
                                "class_acc": 100 * s["class_acc"],
                                "miou": 100 * s["miou"], "mean_entropy": float(np.mean(ent[n][m])),
                                **{f"miou_{r}": 100 * regions[r][n][m].scores()["miou"]
                                   for r in regions if n > 1}}
    motion = _motion_statistics(poses_all)
    to_reference = reference_motion(poses_all, [t.references for t in tasks])
    bootstrap = paired_differences(per_image, scene_of_image)
    config_record = {"level": config.level, "prior_sigma": config.prior_sigma,
                     "semantic_sigma": config.semantic.sigma,
                     "semantic_huber": config.semantic.huber,
                     "iterations": config.solver.max_iterations,
                     "label_prior_sigma": config.label_prior_sigma, "pairing": config.pairing,
                     "association_depth": config.association_depth,
                     "ray_length_as_depth": args.ray_length_as_depth,
                     "pose_noise": {"degrees": args.pose_noise[0], "metres": args.pose_noise[1]}}
    result = {**table, "paired_bootstrap": bootstrap, "references": done, "resolution": f"{W}x{H}",
              "motion_statistics": motion, "reference_motion": to_reference,
              "seconds": time.time() - t0,
              "config": config_record, "methods": list(methods)}
    if args.per_image:  # first, so that the JSON never names a file that is not there
        result["per_image"] = f"{args.result_name}_per_image.npz"
        saved = save_per_image(
            Path(common.RESULTS_DIR) / result["per_image"], per_image,
            [args.first_seed + s for s in scene_of_image],
            {"model": args.model or "shipped", "first_seed": args.first_seed,
             "references": done, "methods": list(methods_all), "config": config_record})
        print(f"wrote {saved}")
    path = write_result(args.result_name, result)
    print(markdown_table(table))
    print(bootstrap_table(bootstrap))
    print(f"wrote {path}")
    return result


def motion_only(references: int, first_seed: int, result_name: str) -> dict:
    """The motion statistics of the benchmark's sequences (Table 1, and from each reference to
    its later views) from their trajectories alone: nothing is rendered or fused."""
    n_seq = -(-references // REFS_PER_SEQUENCE)
    poses = [SyntheticSequence(seed=first_seed + s, num_frames=FRAMES_PER_SEQUENCE,
                               baseline=BASELINES[s % len(BASELINES)]).poses
             for s in range(n_seq)]
    refs = [min(REFS_PER_SEQUENCE, references - REFS_PER_SEQUENCE * s) for s in range(n_seq)]
    result = {"references": references, "first_seed": first_seed,
              "motion_statistics": _motion_statistics(poses),
              "reference_motion": reference_motion(poses, refs)}
    print(result)
    print(f"wrote {write_result(result_name, result)}")
    return result


class SceneTask(NamedTuple):
    scene: int  # index in the benchmark (picks the baseline)
    seed: int
    references: int  # 1 or REFS_PER_SEQUENCE
    first_reference: int  # number of its first reference in the benchmark
    figures: int  # example figures are saved for references numbered below this
    figure_dir: str
    bounds: bool
    config: FusionConfig
    methods: tuple  # of METHODS, "single" first
    ray_length_as_depth: bool = False  # the association's depths are ray lengths (--help)
    pose_noise: tuple = (0.0, 0.0)  # (degrees, metres) off each later view's pose (--help)


_MODEL = {}  # the network of a worker process, loaded once by _init_worker


def _init_worker(model_path):
    import torch
    from networks import load_model
    torch.set_num_threads(1)
    _MODEL["model"] = load_model(model_path)


def _score_in_worker(task: "SceneTask"):
    return score_scene(task, _MODEL["model"])


@contextmanager
def scene_results(tasks, model, model_path, jobs: int):
    """score_scene's results in scene order: here, or in ``jobs`` spawned processes (each with
    one thread; a worker that dies raises BrokenProcessPool instead of hanging)."""
    if jobs == 1:
        yield (score_scene(t, model) for t in tasks)
        return
    from concurrent.futures import ProcessPoolExecutor
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[name] = "1"  # read by the workers' BLAS at import; jobs x 1 thread
    pool = ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(model_path,))
    try:
        yield pool.map(_score_in_worker, tasks)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def score_scene(task: SceneTask, model):
    """One scene: (scene index, its poses, one record per reference), a record being
    {(views, method): (confusion matrix, same in the overlap, same outside, mean entropy)}.
    Saves the example figures of the references numbered below ``task.figures``."""
    (s, seed, refs, first_ref, figures, fig_dir, bounds, config, scene_methods, as_ray,
     pose_noise) = task
    frames = list(SyntheticSequence(seed=seed, num_frames=FRAMES_PER_SEQUENCE,
                                    width=model.config.width, height=model.config.height,
                                    baseline=BASELINES[s % len(BASELINES)]))
    records = []
    for r in range(refs):
        group = frames[REFERENCE_STRIDE * r: REFERENCE_STRIDE * r + 4]
        views = views_from_frames(model, group)
        # what the methods associate with; the overlap split below keeps the true depth
        fusing = [ray_length_as_depth(v) for v in views] if as_ray else views
        if any(pose_noise):
            fusing = fusing[:1] + [
                replace(v, pose=perturbed_pose(v.pose, *pose_noise,
                                               np.random.default_rng([seed, r, k])))
                for k, v in enumerate(fusing[1:], start=1)]
        gt = group[0].labels
        fused_by_n, record = {}, {}
        for n in range(1, 5):
            # all pairs are the reference pairs below 3 views (without the prior: at every
            # number of views, as the issue asks; the paper's Table 2 shows it at 2 only)
            methods = [m for m in scene_methods if m != "code_all_pairs" or n >= 3]
            fused = fuse_all(fusing[:n], config, methods)
            if n >= 2 and bounds:  # the truth does not depend on n: fitted once
                fused.update(code_bounds(views, fused["multiplication"], gt, config,
                                         truth=n == 2))
            fused_by_n[n] = fused
            seen = overlap_mask(views[:n], config)
            for m, prob in fused.items():
                labels = (prob.argmax(-1) + 1).astype(np.uint8)
                record[n, m] = (confusion_matrix(gt, labels), confusion_matrix(gt, labels, seen),
                                confusion_matrix(gt, labels, ~seen),
                                float(entropy(prob).mean()))
        records.append(record)
        if first_ref + r < figures:
            example_figure(Path(fig_dir) / f"example_{first_ref + r:02d}.png", group, fused_by_n)
    return s, [f.pose for f in frames], records


def perturbed_pose(pose: gtsam.Pose3, degrees: float, metres: float, rng) -> gtsam.Pose3:
    """``pose`` moved in its own frame by a rotation of exactly ``degrees`` about a random axis
    and a translation of exactly ``metres`` in a random direction: a pose error of known size
    (its camera centre moves by ``metres``, its orientation turns by ``degrees``)."""
    axis, direction = (v / np.linalg.norm(v) for v in rng.normal(size=(2, 3)))
    error = gtsam.Pose3(gtsam.Rot3.Expmap(np.radians(degrees) * axis), metres * direction)
    return pose.compose(error)


def ray_length_as_depth(view):
    """The view with each pixel's ray length (distance from the camera centre, as SceneNet
    RGB-D stores depth) in place of its depth z: what an association that took such data for z
    would use. The length is z times |K^-1 [u, v, 1]|, so it is z on the optical axis only."""
    norm = np.linalg.norm(view.levels[0].camera.rays(), axis=-1)
    return replace(view, depth=view.depth * norm)


def overlap_mask(views, config) -> np.ndarray:
    """Reference pixels (level 0) that at least one other view sees (not occluded)."""
    seen = np.zeros(views[0].depth.shape, bool)
    for _, valid in reference_correspondences(views, config.occlusion_tolerance):
        seen |= valid
    return seen


def code_bounds(views, multiplication, gt, config, truth: bool = True):
    """Reference-view probabilities of its code fitted (at the fusion level, with the fusion
    prior) to the multiplication result and, with ``truth``, to the one-hot ground truth
    (labelled pixels)."""
    L = config.level
    targets = {"code_fit_multiplication": (image_pyramid(multiplication, L + 1)[L], None)}
    if truth:
        c = views[0].levels[0].num_classes
        valid = gt > 0
        onehot = np.zeros(gt.shape + (c,))
        onehot[valid, gt[valid] - 1] = 1.0
        labelled = image_pyramid(valid.astype(float), L + 1)[L] > 0.999
        targets["code_fit_truth"] = (image_pyramid(onehot, L + 1)[L], labelled)
    out = {}
    for name, (target, mask) in targets.items():
        code = fit_code(views[0].levels[L], target, mask, config.prior_sigma,
                        config.semantic.sigma)
        out[name] = softmax(views[0].levels[0].logits(code))
    return out


def _motion_statistics(poses_by_sequence):
    """Table 1 statistics of consecutive-frame motion, pooled over all sequences."""
    poses, pairs = [], []
    for seq in poses_by_sequence:
        pairs += [(len(poses) + i, len(poses) + i + 1) for i in range(len(seq) - 1)]
        poses += seq
    return motion_statistics(poses, pairs)


def reference_motion(poses_by_sequence, references_by_sequence):
    """{k: Table-1 statistics of the motion from each reference to its k-th later view}: the
    baselines that fusion with k + 1 views adds (the Table-1 statistics above are of every
    consecutive pair of the sequences, as the paper's)."""
    out = {}
    for k in (1, 2, 3):
        poses, pairs = [], []
        for seq, refs in zip(poses_by_sequence, references_by_sequence):
            first = [len(poses) + REFERENCE_STRIDE * r for r in range(refs)]
            pairs += [(i, i + k) for i in first]
            poses += list(seq)
        out[str(k)] = motion_statistics(poses, pairs)
    return out


def paired_differences(per_image, scene_of_image, resamples: int = 2000):
    """{views: {"B - A": paired bootstrap of mIoU B - A in percent}} for COMPARED."""
    out = {}
    for n in range(2, 5):
        rows = {}
        for b, a in COMPARED:
            if len(per_image[n].get(a, ())) and len(per_image[n].get(b, ())):  # both run
                r = paired_bootstrap_miou(per_image[n][a], per_image[n][b], scene_of_image,
                                          resamples)
                rows[f"{b} - {a}"] = {"miou_difference": 100 * r["difference"],
                                      "ci95": [100 * r["low"], 100 * r["high"]],
                                      "fraction_positive": r["fraction_positive"]}
        out[str(n)] = rows
    return out


def bootstrap_table(bootstrap) -> str:
    lines = ["| views | B - A | mIoU difference (points) | 95 % interval "
             "| resamples with B ahead |", "|---|---|---|---|---|"]
    for n, rows in bootstrap.items():
        for name, r in rows.items():
            lo, hi = r["ci95"]
            lines.append(f"| {n} | {name} | {r['miou_difference']:+.2f} | {lo:+.2f} .. {hi:+.2f} "
                         f"| {100 * r['fraction_positive']:.1f} % |")
    return "\n".join(lines)


def markdown_table(table) -> str:
    lines = ["| views | method | pixel acc. | class acc. | mIoU | mIoU overlap | mIoU outside | "
             "mean entropy |", "|---|---|---|---|---|---|---|---|"]
    for n, rows in table.items():
        for m, r in rows.items():
            split = " | ".join(f"{r[k]:.2f}" if k in r else "-"
                               for k in ("miou_overlap", "miou_outside"))
            lines.append(f"| {n} | {m} | {r['pixel_acc']:.2f} | {r['class_acc']:.2f} | "
                         f"{r['miou']:.2f} | {split} | {r['mean_entropy']:.3f} |")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
