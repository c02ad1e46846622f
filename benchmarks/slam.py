"""Monocular (and RGB-D) dense semantic SLAM on held-out synthetic sequences (paper section 5).

    python -m benchmarks.slam [--sequences 10] [--frames 100] [--modes mono rgbd] [--model PATH]
                              [--final-refinement] [--backend window|isam2]

Per sequence and mode: ATE RMSE (SE3 and Sim3 alignment), depth abs-rel and mIoU of zero-code and
optimised keyframes, frames per second overall, tracking frames per second (frames that are not
keyframes), and the time of each mapping update against the number of keyframes in its window
and in the map (the sliding window keeps it bounded; with ``--backend isam2`` the "window" is
the keyframes whose factors the update's error covers, and nothing bounds the cost). Writes
``benchmarks/results/slam.json`` and ``benchmarks/results/slam_mapping.png``.
"""
from __future__ import annotations

import argparse
import time
import warnings
from collections import Counter, defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from scenecode_graph.data.synthetic import BASELINES, SyntheticSequence, held_out_seed
from scenecode_graph.errors import DataError, SceneCodeError, finite_float, int_at_least
from scenecode_graph.evaluation import evaluate_run
from scenecode_graph.graph_builder import STAGES, overlapping_pairs
from scenecode_graph.label_fusion import elementwise_fusion, keyframe_views
from scenecode_graph.metrics import (DepthAccumulator, SemanticAccumulator, median_scaled,
                                     trajectory_length)
from scenecode_graph.slam import SemanticSlam, SlamConfig

from .common import (add_result_name, result_name, run_main, save_figure,
                     write_result)

SCENE_OFFSET = 800_000  # held-out scenes 800000.. (not used by other benchmarks)
KEYS = ("ate_rmse_m", "ate_rmse_sim3_m", "depth_abs_rel_zero_code", "depth_abs_rel_optimised",
        "miou_zero_code", "miou_fused", "frames_per_second")
# what --final-refinement records after the refinement, per sequence and in the summary
REFINED_KEYS = ("ate_percent_of_length", "ate_sim3_percent_of_length", "depth_abs_rel_optimised",
                "depth_abs_rel_optimised_median_scaled", "miou_fused", "seconds")


def slam_config(rgbd: bool, photometric_occlusion: Optional[float] = None,
                backend: str = "window",
                semantic_prior_sigma: Optional[float] = None,
                stages: Optional[Sequence[str]] = None,
                out_of_view_cost: Optional[float] = None,
                keep_better_start: Optional[bool] = None,
                keyframe_min_zncc: Optional[float] = None) -> SlamConfig:
    """The default SLAM config; ``photometric_occlusion``: the mapping's photometric factors
    down-weight (by ResidualConfig's occlusion_weight, as the geometric factor does) points
    more than this relative depth behind the other keyframe's surface (paper sec. 5; off by
    default, see benchmarks/README); ``backend``: SlamConfig.backend;
    ``semantic_prior_sigma``: the mapping's zero-code prior on the semantic codes
    (GraphConfig.semantic_prior_sigma; None: the default); ``stages``: the mapping schedule
    (MappingConfig.stages; None: the paper's, geometry, semantics, joint);
    ``out_of_view_cost``, ``keep_better_start``: TrackingConfig's (None: the default);
    ``keyframe_min_zncc``: SlamConfig's (None: the default)."""
    config = SlamConfig(rgbd=rgbd, backend=backend)
    if keyframe_min_zncc is not None:
        config = replace(config, keyframe_min_zncc=keyframe_min_zncc)
    for name, value in (("out_of_view_cost", out_of_view_cost),
                        ("keep_better_start", keep_better_start)):
        if value is not None:
            config = replace(config, tracking=replace(config.tracking, **{name: value}))
    graph = config.mapping.graph
    if photometric_occlusion is not None:
        graph = replace(graph, photometric=graph.photometric.with_(
            occlusion_threshold=photometric_occlusion))
    if semantic_prior_sigma is not None:
        graph = replace(graph, semantic_prior_sigma=semantic_prior_sigma)
    mapping = replace(config.mapping, graph=graph)
    if stages is not None:
        mapping = replace(mapping, stages=tuple(stages))
    return replace(config, mapping=mapping)


def run_sequence(model, seed, frames_n, baseline, rgbd, refine=False,
                 photometric_occlusion: Optional[float] = None, backend: str = "window",
                 semantic_prior_sigma: Optional[float] = None,
                 stages: Optional[Sequence[str]] = None,
                 out_of_view_cost: Optional[float] = None,
                 keep_better_start: Optional[bool] = None,
                 keyframe_min_zncc: Optional[float] = None):
    seq = SyntheticSequence(seed=seed, num_frames=frames_n,
                            width=model.config.width, height=model.config.height,
                            baseline=baseline)
    frames = list(seq)
    slam = SemanticSlam(model, slam_config(rgbd, photometric_occlusion, backend,
                                           semantic_prior_sigma, stages, out_of_view_cost,
                                           keep_better_start, keyframe_min_zncc))
    track_s, mapping, zncc, rejected, retried = [], [], [], 0, 0
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for f in frames:
            r = slam.process(f)
            if r.tracking is not None:  # every frame but the first keyframe
                if r.tracking.ok:
                    zncc.append(r.tracking.zncc)
                    retried += r.tracking.attempts > 1
                else:
                    rejected += 1
            if r.is_keyframe and r.mapping:
                mapping.append((r.window_size, len(slam.kmap), 1000 * r.mapping_seconds))
            elif not r.is_keyframe:
                track_s.append(r.seconds)
    seconds = time.perf_counter() - t0
    by_index = {f.index: f for f in frames}
    # the ground-truth path over the frames the ATE covers, the tracked ones (a lost frame is
    # left out of both; in the committed runs every frame was tracked, so it is the whole path)
    length = trajectory_length([by_index[i].pose for i, _, _ in slam.trajectory])

    def evaluate():
        m = evaluate_run(slam.kmap, slam.trajectory, by_index, seconds, len(frames))
        m["trajectory_length_m"] = length
        add_percentages(m)
        m.update(median_scaled_depth(slam.kmap))
        return m

    m = evaluate()
    m.update(elementwise_miou(slam.kmap, measured_depth=rgbd))
    m.update({"seed": seed, "tracking_fps": 1.0 / float(np.median(track_s)) if track_s else None,
              "keyframes": len(slam.kmap), "tracked_frames": len(slam.trajectory),
              # how close the accepted frames came to the tracker's ZNCC test, how many it or
              # the other tests refused (TrackingConfig), and how many were accepted only on
              # the retry from the last good pose, their first start refused
              "tracking_zncc_min": min(zncc) if zncc else None,
              "tracking_zncc_median": float(np.median(zncc)) if zncc else None,
              "tracking_rejections": rejected, "tracking_retries_accepted": retried,
              # which keyframe rule made each keyframe (SemanticSlam.keyframe_reasons)
              "keyframe_reasons": dict(sorted(Counter(slam.keyframe_reasons.values()).items())),
              "mapping": mapping})
    if refine:  # the same run, then one global refinement (SemanticSlam.refine)
        t1 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            slam.refine()
        r = evaluate()
        r["seconds"] = time.perf_counter() - t1
        m["refined"] = {k: r[k] for k in REFINED_KEYS}
    return m


ELEMENTWISE = ("multiplication", "average")
# the baseline's neighbour sets: every overlapping keyframe of the final map, or only those
# the sliding window links (SlamConfig.link_neighbours before and after), as code fusion saw
NEIGHBOURS = {"": None, "_links": SlamConfig().link_neighbours}


def elementwise_miou(kmap, measured_depth: bool, min_overlap: float = 0.25) -> dict:
    """SemanticFusion-style fusion on the SLAM map, the baseline for ``miou_fused``: each
    keyframe's zero-code probabilities fused element-wise (label_fusion.elementwise_fusion)
    with those of the keyframes that overlap it (graph_builder.overlapping_pairs), associated
    by the map's final poses and depths (the measured depth in RGB-D mode, the optimised one in
    mono), occlusion-masked; mIoU pooled over the keyframes, as miou_fused. ``miou_METHOD``
    takes every overlapping keyframe, earlier and later: the whole final map, where code fusion
    saw each window as it came; ``miou_METHOD_links`` only those within the window's links
    (SlamConfig.link_neighbours keyframes before or after), the keyframes code fusion linked."""
    pairs = overlapping_pairs(kmap, min_overlap=min_overlap)
    # one depth for the whole map: the measured one only where every keyframe has it
    measured_depth = measured_depth and all(kf.frame.depth is not None for kf in kmap)
    position = {k: n for n, k in enumerate(kmap.indices)}
    acc = {(m, s): SemanticAccumulator() for m in ELEMENTWISE for s in NEIGHBOURS}
    scored = False
    for kf in kmap:
        if kf.frame.labels is None or not kf.level(0).num_classes:
            continue
        for suffix, reach in NEIGHBOURS.items():
            others = [b for a, b in pairs if a == kf.index and
                      (reach is None or abs(position[b] - position[a]) <= reach)]
            views = keyframe_views(kmap, [kf.index] + others, measured_depth=measured_depth)
            for m in ELEMENTWISE:
                labels = (elementwise_fusion(views, m).argmax(-1) + 1).astype(np.uint8)
                acc[m, suffix].update(kf.frame.labels, labels)
        scored = True
    scores = {k: a.scores()["miou"] for k, a in acc.items()}  # NaN: no labelled pixel
    return {f"miou_{m}{s}": (v if scored and np.isfinite(v) else None)
            for (m, s), v in scores.items()}


def median_scaled_depth(kmap):
    """Depth abs-rel of zero-code and optimised keyframes after per-keyframe median scaling: the
    shape of the depth, apart from its (monocularly unobservable) scale."""
    acc = {"zero_code": DepthAccumulator(), "optimised": DepthAccumulator()}
    for kf in kmap:
        gt = kf.frame.depth
        if gt is None:
            continue
        for name, zero in (("zero_code", True), ("optimised", False)):
            pred = kmap.depth(kf.index, zero_code=zero)
            acc[name].update(median_scaled(pred, gt, gt > 0), gt, gt > 0)
    return {f"depth_abs_rel_{k}_median_scaled": (a.scores()["abs_rel"] if a.per_image else None)
            for k, a in acc.items()}


def add_percentages(m):
    """ATE as a percentage of the trajectory length (the ground-truth path over the tracked
    frames, those the ATE is over), rigid (SE3) and similarity (Sim3) aligned: monocular scale
    is unobservable but for the network's depth prior, so the usual monocular protocol is the
    Sim3 one; both are reported. None where the ATE is, or the path has no length (a camera
    that never moved: no percentage of it)."""
    length = m.get("trajectory_length_m")
    for key, ate in (("ate_percent_of_length", "ate_rmse_m"),
                     ("ate_sim3_percent_of_length", "ate_rmse_sim3_m")):
        defined = m.get(ate) is not None and length is not None and length > 0
        m[key] = 100 * m[ate] / length if defined else None


def summarise(per_seq):
    """Means over the sequences; ``sequences_averaged`` says how many, and ``failed_seeds``
    lists those without an ATE (fewer than 2 tracked poses), which the means leave out: a
    failed sequence must not pass for a better average unseen."""
    out = {"sequences_averaged": len(per_seq),
           "failed_seeds": [s.get("seed") for s in per_seq if s.get("ate_rmse_m") is None]}
    if out["failed_seeds"]:
        print(f"warning: {len(out['failed_seeds'])} of {len(per_seq)} sequences have no ATE "
              f"(seeds {out['failed_seeds']}); the means leave them out", flush=True)
    for k in KEYS + ("ate_percent_of_length", "ate_sim3_percent_of_length", "tracking_fps",
                     "depth_abs_rel_zero_code_median_scaled",
                     "depth_abs_rel_optimised_median_scaled",
                     *(f"miou_{m}{s}" for m in ELEMENTWISE for s in NEIGHBOURS)):
        vals = [s[k] for s in per_seq if s.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    zncc = [s["tracking_zncc_min"] for s in per_seq if s.get("tracking_zncc_min") is not None]
    out["tracking_zncc_min"] = min(zncc) if zncc else None  # the lowest over all sequences
    # counts that runs of older sessions did not record (rejections before session 19, retries
    # before 21, keyframe reasons before 23): None unless every sequence has them, so that a
    # merge of old and new runs does not show a total over some of its sequences as the whole
    for k, empty in (("tracking_rejections", 0), ("tracking_retries_accepted", 0),
                     ("keyframe_reasons", Counter())):
        counted = [s[k] for s in per_seq if k in s]
        if len(counted) < len(per_seq) or not counted:
            out[k] = None
        elif k == "keyframe_reasons":
            out[k] = dict(sorted(sum(map(Counter, counted), empty).items()))
        else:
            out[k] = sum(counted, empty)
    by_window = defaultdict(list)
    for s in per_seq:
        for w, _, ms in s["mapping"]:
            by_window[w].append(ms)
    out["mapping_ms_by_window_size"] = {str(w): float(np.median(v))
                                        for w, v in sorted(by_window.items())}
    refined = [s["refined"] for s in per_seq if "refined" in s]
    if refined:
        values = {k: [r[k] for r in refined if r[k] is not None] for k in REFINED_KEYS}
        out["refined"] = {k: float(np.mean(v)) if v else None for k, v in values.items()}
    return out


def plot(results, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(5, 3))
    for mode, res in results.items():
        pts = [(n, ms) for s in res["sequences"] for _, n, ms in s["mapping"]]
        if pts:
            n, ms = np.array(pts).T
            ax.scatter(n, ms, s=6, label=mode, alpha=0.6)
    ax.set_xlabel("keyframes in the map")
    ax.set_ylabel("mapping update (ms)")
    ax.set_title("mapping cost as the map grows", fontsize=9)
    if ax.get_legend_handles_labels()[0]:  # a run too short to map has no points
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


# what runs must share to be merged, with the value of runs that lack the key (recorded before
# it existed) or recorded it as None (an unset option)
MERGE_KEYS = {"frames": None, "baseline": None, "resolution": None, "backend": "window",
              "photometric_occlusion": None, "semantic_prior_sigma": None, "stages": None,
              "out_of_view_cost": None, "keep_better_start": None,
              # recorded as the value the run took (its default changed in session 23, 0 -> 0.7)
              "keyframe_min_zncc": 0.0,
              "model": "shipped"}


def read_part(path: Path) -> dict:
    """One run's results/<NAME>.json for --merge: DataError naming the file where it is missing,
    unreadable or not a run of this benchmark."""
    import json
    if not path.is_file():
        raise DataError("--merge: no such result (a run's --result-name, written first)", path)
    try:
        part = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise DataError(f"--merge: cannot read it ({exc})", path) from None
    if not isinstance(part, dict) or not isinstance(part.get("modes"), dict) or \
            "command" not in part:
        raise DataError("--merge: not a result of benchmarks.slam (no modes or command)", path)
    return part


def merge(names, result_name="slam"):
    """One results/<result_name>.json from runs of single modes, or of one mode on different
    seeds (their sequences are joined); each run's command is kept."""
    from .common import RESULTS_DIR
    parts = [read_part(RESULTS_DIR / f"{n}.json") for n in names]
    out = {"modes": {}, "runs": {n: p["command"] for n, p in zip(names, parts)}}
    runs_of_mode = {}
    for name, p in zip(names, parts):
        for mode, res in p["modes"].items():
            for seq in res["sequences"]:  # derived figures, for runs that predate them
                add_percentages(seq)
            out["modes"].setdefault(mode, {"sequences": []})["sequences"].extend(res["sequences"])
            runs_of_mode.setdefault(mode, []).append(name)
        # what the run measured with: runs from before a key was recorded had its default
        for k, default in MERGE_KEYS.items():
            value = p.get(k)  # missing or recorded as None (unset): the default it took
            value = default if value is None else value
            if out.setdefault(k, value) != value:
                raise SystemExit(f"--merge: the runs differ in {k} ({out[k]} and {value})")
    for mode, res in out["modes"].items():
        seeds = [s["seed"] for s in res["sequences"] if "seed" in s]
        if len(seeds) < len(res["sequences"]) and len(runs_of_mode[mode]) > 1:
            raise SystemExit(f"--merge: {mode} joins runs {runs_of_mode[mode]} whose sequences "
                             f"do not all record their seed, so a sequence counted twice could "
                             f"not be told apart")
        if len(set(seeds)) < len(seeds):
            raise SystemExit(f"--merge: {mode} has a sequence twice (seeds {sorted(seeds)})")
        if len({"refined" in s for s in res["sequences"]}) > 1:
            raise SystemExit(f"--merge: {mode} mixes runs with and without --final-refinement")
        res["summary"] = summarise(res["sequences"])
    first = "mono" if "mono" in out["modes"] else next(iter(out["modes"]))
    out["sequences"] = out["modes"][first]["sequences"]
    out["summary"] = out["modes"][first]["summary"]
    path = write_result(result_name, out)
    plot(out["modes"], RESULTS_DIR / f"{result_name}_mapping.png")
    print(f"wrote {path}")
    return out


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.slam", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sequences", type=int_at_least(1), default=10)
    p.add_argument("--frames", type=int_at_least(2), default=100, help="frames per sequence")
    p.add_argument("--baseline", choices=sorted(BASELINES), default="small")
    p.add_argument("--first-seed", type=int_at_least(0), default=held_out_seed(SCENE_OFFSET),
                   help="seed of the first sequence (default: the held-out benchmark scenes; "
                        "seeds below 1000000 are the training range, for decisions)")
    p.add_argument("--modes", nargs="+", default=["mono", "rgbd"], choices=["mono", "rgbd"])
    p.add_argument("--model", default=None)
    add_result_name(p, "slam", " and results/NAME_mapping.png (run modes in parallel "
                    "processes, then --merge)")
    p.add_argument("--final-refinement", action="store_true",
                   help="also evaluate each run after one global refinement of all keyframes "
                        "(SemanticSlam.refine), under 'refined'; the online figures are unchanged")
    p.add_argument("--photometric-occlusion", type=float, default=None, metavar="THRESHOLD",
                   help="mapping's photometric factors down-weight points more than THRESHOLD "
                        "(relative depth) behind the other keyframe's surface (default: off)")
    p.add_argument("--backend", choices=("window", "isam2"), default="window",
                   help="mapping backend (SlamConfig.backend): the sliding window (default) or "
                        "one incremental iSAM2 over the whole map")
    p.add_argument("--semantic-prior-sigma", type=float, default=None, metavar="SIGMA",
                   help="the mapping's zero-code prior sigma on the semantic codes "
                        "(GraphConfig.semantic_prior_sigma; default: the library's)")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=None,
                   help="the mapping schedule, in order (MappingConfig.stages; default: the "
                        "paper's, geometry semantics joint)")
    p.add_argument("--out-of-view-cost", type=float, default=None, metavar="COST",
                   help="tracking's cost of a keyframe point that does not land in the frame "
                        "(TrackingConfig.out_of_view_cost; default: the library's)")
    p.add_argument("--keep-better-start", choices=("yes", "no"), default=None,
                   help="tracking starts each finer level from the coarser result or the "
                        "initial pose, whichever costs less there "
                        "(TrackingConfig.keep_better_start; default: the library's)")
    p.add_argument("--keyframe-min-zncc", type=finite_float(0.0, maximum=1.0), default=None,
                   metavar="Z", help="a frame whose accepted tracking ZNCC falls below Z "
                   "becomes a keyframe (SlamConfig.keyframe_min_zncc, 0: off; default: the "
                   f"library's, {SlamConfig.keyframe_min_zncc:g})")
    p.add_argument("--merge", nargs="+", metavar="NAME", type=result_name,
                   help="combine results/<NAME>.json of single-mode runs (or of one mode on "
                        "other seeds) into results/<--result-name>.json")
    args = p.parse_args(argv)
    if args.merge:
        if args.result_name in args.merge:
            p.error(f"--result-name {args.result_name} is one of the --merge runs: the merge "
                    "would overwrite it; name the merged result otherwise")
        return merge(args.merge, args.result_name)
    keep_better_start = (None if args.keep_better_start is None
                         else args.keep_better_start == "yes")
    try:  # the mapping config of every mode, checked before the model is loaded
        for mode in args.modes:
            slam_config(mode == "rgbd", args.photometric_occlusion, args.backend,
                        args.semantic_prior_sigma, args.stages, args.out_of_view_cost,
                        keep_better_start, args.keyframe_min_zncc)
    except SceneCodeError as exc:
        given = [f"{flag} {value}" for flag, value in (
            ("--photometric-occlusion", args.photometric_occlusion),
            ("--semantic-prior-sigma", args.semantic_prior_sigma),
            ("--out-of-view-cost", args.out_of_view_cost),
            ("--keyframe-min-zncc", args.keyframe_min_zncc)) if value is not None]
        p.error(f"{', '.join(given) or 'the default config'}: {exc}")
    from networks import load_model
    model = load_model(args.model)
    t0 = time.time()
    results = {}
    for mode in args.modes:
        per_seq = []
        for i in range(args.sequences):
            m = run_sequence(model, args.first_seed + i, args.frames, args.baseline,
                             mode == "rgbd", refine=args.final_refinement,
                             photometric_occlusion=args.photometric_occlusion,
                             backend=args.backend,
                             semantic_prior_sigma=args.semantic_prior_sigma,
                             stages=args.stages, out_of_view_cost=args.out_of_view_cost,
                             keep_better_start=keep_better_start,
                             keyframe_min_zncc=args.keyframe_min_zncc)
            per_seq.append(m)
            f = {k: ("n/a" if v is None else f"{v:.3f}") for k, v in m.items()
                 if not isinstance(v, (list, dict))}
            print(f"{mode} seq {i}: ATE {f['ate_rmse_m']} m ({f['ate_percent_of_length']}% of "
                  f"length), depth {f['depth_abs_rel_zero_code']} -> {f['depth_abs_rel_optimised']}"
                  f", mIoU {f['miou_zero_code']} -> {f['miou_fused']} (multiplication "
                  f"{f['miou_multiplication']}, over the links {f['miou_multiplication_links']}), "
                  f"{f['frames_per_second']} "
                  f"fps, tracking {f['tracking_fps']} fps", flush=True)
            if "refined" in m:
                print(f"  refined: {m['refined']}", flush=True)
        results[mode] = {"sequences": per_seq, "summary": summarise(per_seq)}
    out = {"modes": results, "frames": args.frames, "baseline": args.baseline,
           "resolution": f"{model.config.width}x{model.config.height}", "seconds": time.time() - t0,
           "photometric_occlusion": args.photometric_occlusion, "backend": args.backend,
           "semantic_prior_sigma": args.semantic_prior_sigma, "stages": args.stages,
           "out_of_view_cost": args.out_of_view_cost, "keep_better_start": keep_better_start,
           "keyframe_min_zncc": slam_config(False, keyframe_min_zncc=args.keyframe_min_zncc)
           .keyframe_min_zncc,
           "model": args.model or "shipped"}
    # the first mode (monocular by default) also at the top level: per sequence and summary
    out["sequences"] = results[args.modes[0]]["sequences"]
    out["summary"] = results[args.modes[0]]["summary"]
    path = write_result(args.result_name, out)
    from .common import RESULTS_DIR
    plot(results, RESULTS_DIR / f"{args.result_name}_mapping.png")
    for mode, r in results.items():
        print(mode, r["summary"])
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
