"""Run monocular (or RGB-D) dense semantic SLAM on an image sequence.

    python -m scenecode_graph.run_sequence                      # built-in default: a held-out
                                                                # synthetic sequence, shipped model
    python -m scenecode_graph.run_sequence --dataset tum --path DIR [--rgbd] [--rerun save:run.rrd]

Shows progress (frame, keyframes, tracking quality, time per frame) and ends with a summary. Writes
into --out: ``trajectory.txt`` (TUM format, T_world_cam of every tracked frame),
``keyframes.txt``, ``keyframes/kf_NNNNNN_{depth,labels,labels_colour,entropy,depth_std}.png``,
``run.json`` (the options, the frames selected and the SlamConfig), ``metrics.json`` and the rerun
recording ``run.rrd`` (``--rerun`` chooses another target, ``off`` none). Every file is written
atomically; the trajectory, keyframe list and PNGs are refreshed after each keyframe,
``metrics.json`` and the recording when the run ends, so an interrupted run leaves complete
files. A run first removes an earlier run's files from --out (its own names
only, and only in a folder a run marked with ``.run_sequence``: elsewhere such files are
refused); while it runs it holds ``.scenecode_graph.lock`` there, so that a second run into the
same folder, of this command or of fuse_labels / two_view / train (which take the same lock), is
refused. After the last frame all keyframes
are refined together once (``--no-final-refinement`` skips that).
"""
from __future__ import annotations

from . import single_thread_blas  # noqa: F401  (first: before numpy loads its BLAS)

import argparse
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path
from typing import List, Optional, Sequence


from .errors import DataError, finite_float, int_at_least, run_cli, show_defaults
from .outputs import marker_name, partial_recording_path

_positive = int_at_least(1)

DATASETS = ("synthetic", "folder", "tum", "7scenes", "scenenet")


def parse_args(argv=None):
    from .slam import SlamConfig  # its pyramid levels bound --mapping-level
    p = argparse.ArgumentParser(prog="python -m scenecode_graph.run_sequence", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", choices=DATASETS, default="synthetic")
    p.add_argument("--path", default=None,
                   help="one sequence's folder (not for synthetic; a dataset root only if it "
                        "holds a single sequence)")
    p.add_argument("--seed", type=int_at_least(0), default=None,
                   help="synthetic: index i of the held-out room, seed 1,000,000 + i (default 0)")
    p.add_argument("--frames", type=int_at_least(2), default=None,
                   help="synthetic: number of frames (default 60)")
    p.add_argument("--baseline", choices=("small", "default", "large"), default=None,
                   help="synthetic: camera motion between frames (default: small)")
    p.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    p.add_argument("--oracle", action="store_true",
                   help="diagnostics: keyframe decoders built from ground-truth depth and labels "
                        "(scenecode_graph.oracle) instead of the network: isolates tracking and "
                        "mapping from the network's errors; needs depth and labels (a "
                        "sequence without them is refused before anything is removed)")
    p.add_argument("--solver", choices=("lm", "isam2"), default="lm",
                   help="solver of each window update and of the final refinement")
    p.add_argument("--backend", choices=("window", "isam2"), default="window",
                   help="mapping: the sliding window (default; its updates use --solver) or "
                        "one incremental iSAM2 over the whole map (more accurate on training "
                        "rooms, but each update's cost grows with the map: benchmarks/README)")
    p.add_argument("--start", type=int_at_least(0), default=0, help="first frame")
    p.add_argument("--end", type=_positive, default=None,
                   help="frame to stop before (past the sequence's end: its end)")
    p.add_argument("--stride", type=_positive, default=1, help="use every n-th frame")
    p.add_argument("--mapping-level", type=int, default=1,
                   choices=range(SlamConfig.pyramid_levels),
                   help="pyramid level of the mapping factors (0 = the model's resolution)")
    p.add_argument("--window", type=_positive, default=4, help="keyframes in the sliding window")
    p.add_argument("--link-neighbours", type=_positive, default=2,
                   help="previous keyframes each keyframe is linked to (3: no gain with the "
                        "shipped model on training rooms, ~1.6x the mapping time)")
    p.add_argument("--final-refinement", action=argparse.BooleanOptionalAction, default=True,
                   help="after the last frame, optimise all keyframes together once "
                        "(SemanticSlam.refine; offline, its cost grows with the map; default "
                        "on). Chosen on 20 training rooms, mono: ATE 5.13 -> 4.19 %% of the "
                        "length, better in 16; on the held-out benchmark 4.93 -> 3.86 %%; "
                        "8-65 s for a 100-frame sequence. --no-final-refinement: the online "
                        "result as it stands after the last frame")
    p.add_argument("--rgbd", action="store_true",
                   help="add the depth-measurement factor where frames carry depth")
    p.add_argument("--keep-better-start", action="store_true",
                   help="tracking starts each finer pyramid level from the coarser result or "
                        "the motion model's guess, whichever costs less there "
                        "(TrackingConfig.keep_better_start): mends tracks that a coarse level "
                        "walks off on a plain wall, but did not pass the project's rule for a "
                        "default (benchmarks/README, session 22)")
    p.add_argument("--keyframe-min-zncc", type=finite_float(0.0, maximum=1.0), default=None,
                   metavar="Z", help="a frame whose accepted tracking ZNCC falls below Z "
                   "becomes a keyframe, before tracking's own test (ZNCC 0.6) refuses the "
                   "frames after it (SlamConfig.keyframe_min_zncc; 0: off; default: the "
                   f"library's, {SlamConfig.keyframe_min_zncc:g})")
    p.add_argument("--out", default="outputs/run_sequence")
    p.add_argument("--rerun", default=None, metavar="TARGET",
                   help="save:FILE.rrd | spawn | connect[:URL] | off "
                        "(default: save:OUT/run.rrd)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return show_defaults(p).parse_args(argv)


SYNTHETIC_DEFAULTS = {"seed": 0, "frames": 60, "baseline": "small"}


def open_frames(args, model):
    from .data.sources import cli_synthetic_options, open_sequence
    from .data.synthetic import held_out_seed
    W, H = model.config.width, model.config.height
    synthetic = cli_synthetic_options(
        args.dataset, args.path, {k: getattr(args, k) for k in SYNTHETIC_DEFAULTS},
        SYNTHETIC_DEFAULTS, kinds=DATASETS)
    if args.dataset == "synthetic":
        try:
            seed = held_out_seed(synthetic["seed"])
        except DataError as exc:
            raise DataError(f"--seed is the held-out room's index i (seed 1,000,000 + i): "
                            f"{exc}") from None
        source = open_sequence("synthetic", None, seed=seed,
                               num_frames=synthetic["frames"], width=W, height=H,
                               baseline=synthetic["baseline"])
    else:
        source = open_sequence(args.dataset, args.path)
    where = args.path or "synthetic"
    if args.start >= len(source):
        raise DataError(f"--start {args.start} is past the end of the sequence, which has "
                        f"{len(source)} frames (0..{len(source) - 1})", where)
    if args.end is not None and args.end <= args.start:
        raise DataError(f"--end {args.end} must be after --start {args.start} (--end is the "
                        f"frame to stop before)", where)
    end = len(source) if args.end is None else min(args.end, len(source))
    indices = list(range(args.start, end, args.stride))
    if len(indices) < 2:
        # inclusive ranges, as the other messages write them
        raise DataError(f"sequence has {len(indices)} usable frame(s) (frames {args.start}.."
                        f"{end - 1}, stride {args.stride}); at least two are needed",
                        args.path or "synthetic")
    return source, indices


# what a run writes into --out: clear_previous_run removes these, the keyframe PNGs in
# KEYFRAME_DIR and the temp files of both, nothing else
TRAJECTORY, KEYFRAMES, METRICS, RECORDING = ("trajectory.txt", "keyframes.txt", "metrics.json",
                                             "run.rrd")
RUN_RECORD = "run.json"  # what the run was: its options and the library config they made
# and what an interrupted run leaves of its recording
RUN_FILES = (TRAJECTORY, KEYFRAMES, METRICS, RUN_RECORD, RECORDING,
             partial_recording_path(Path(RECORDING)).name)
KEYFRAME_DIR = "keyframes"
# written into --out before a run's first output: only a folder holding it has its files
# removed by the next run (files of those names without it are someone else's, and refused)
RUN_MARKER = marker_name("run_sequence")
KEYFRAME_PNGS = f"{KEYFRAME_DIR}/kf_[0-9]*_*.png"
RUN_PATTERNS = RUN_FILES + (KEYFRAME_PNGS,)
# what a --rerun save file must not be: the recording would replace it
NOT_THE_RECORDING = (TRAJECTORY, KEYFRAMES, METRICS, RUN_RECORD, KEYFRAME_PNGS)
KEYFRAMES_HEADER = "# keyframe frame timestamp tx ty tz qx qy qz qw"


def written_by_a_run(out: Path) -> bool:
    """Whether ``out`` holds a run of this command: its marker, or (a run from before the
    marker) a keyframes.txt that starts with this command's header."""
    if (out / RUN_MARKER).is_file():
        return True
    try:
        with open(out / KEYFRAMES, encoding="utf-8") as f:
            return f.readline().rstrip("\n") == KEYFRAMES_HEADER
    except (OSError, UnicodeDecodeError):
        return False


# a run from before the marker is known by its keyframes.txt
MINE = dict(ours=written_by_a_run, ours_hint=f", no {KEYFRAMES} of a run")


def write_outputs(out: Path, slam, frames_by_index, metrics=None, keyframes=None):
    """Trajectory, keyframe list and the PNGs of ``keyframes`` (default: all) in ``out``."""
    from .geometry import pose_to_tum
    from .outputs import (atomic_write_text, write_keyframe_pngs, write_metrics_json,
                          write_tum_trajectory)
    traj = [(frames_by_index[i].timestamp, p) for i, _, p in slam.trajectory]
    write_tum_trajectory(out / TRAJECTORY, [t for t, _ in traj], [p for _, p in traj])
    lines = [KEYFRAMES_HEADER]
    for kf in slam.kmap:
        v = pose_to_tum(slam.kmap.pose(kf.index))
        lines.append(f"{kf.index} {slam.keyframe_frames[kf.index]} {kf.frame.timestamp:.6f} "
                     + " ".join(f"{x:.9f}" for x in v))
    atomic_write_text(out / KEYFRAMES, "\n".join(lines) + "\n")
    for i in (slam.kmap.indices if keyframes is None else keyframes):
        kf = slam.kmap[i]
        write_keyframe_pngs(out / KEYFRAME_DIR, i, depth=slam.kmap.depth(i),
                            labels=slam.kmap.labels(i), entropy=kf.semantic_entropy,
                            depth_std=kf.depth_std)
    if metrics is not None:
        write_metrics_json(out / METRICS, metrics)


def clear_previous_run(out: Path, keep: Optional[str] = None) -> int:
    """Remove what an earlier run wrote into ``out`` (this command's own file names only, and
    temp files a killed run left), so that the folder never mixes two runs: keyframe PNGs of
    another run, or its metrics beside an interrupted run's trajectory; then mark ``out`` as
    this command's (RUN_MARKER). Files of those names in a folder without the marker were not
    written by a run: DataError, nothing removed. ``keep``: this run's own temp file (its
    recording's), not removed. Returns the count removed."""
    from .outputs import clear_previous_outputs
    return clear_previous_outputs(out, "run_sequence", RUN_PATTERNS, keep=keep, **MINE)


def check_readable(source, indices, need: int = 2) -> None:
    """Refuse a sequence of which fewer than ``need`` frames can be read, before anything is
    removed: frames are read until ``need`` have been (usually the first two), so only a
    sequence that fails is read through. The run itself still skips, with a warning, a frame
    it cannot read."""
    readable, first_error = 0, None
    for i in indices:
        try:
            source[i]
        except DataError as exc:
            first_error = first_error or f"frame {i}: {exc}"
            continue
        readable += 1
        if readable >= need:
            return
    raise DataError(f"only {readable} of the {len(indices)} frames could be read (the first "
                    f"that could not: {first_error}): a run needs at least {need}")


def check_oracle_input(source, indices, where=None) -> None:
    """``--oracle`` builds each keyframe's decoder from its ground-truth depth and labels:
    refuse, before anything is removed, a sequence whose first readable frame lacks them (a
    modality is in every frame of a sequence or in none)."""
    for i in indices:
        try:
            frame = source[i]
        except DataError:
            continue  # check_readable has made sure that some frames can be read
        missing = [name for name in ("depth", "labels") if getattr(frame, name) is None]
        if missing:
            raise DataError(f"--oracle needs ground-truth depth and labels, and frame {i} "
                            f"({frame.source}) has no {' and no '.join(missing)}", where)
        return


def rerun_target(args):
    """The rerun target: by default a recording beside the other outputs; ``off``: none."""
    from .rerun_log import command_target
    return command_target(args.rerun, Path(args.out) / RECORDING)


def slam_config(args):
    """The library's SlamConfig (as the benchmarks use it), changed only where an option says."""
    from .slam import SlamConfig
    base = SlamConfig()
    mapping = replace(base.mapping, graph=replace(base.mapping.graph, level=args.mapping_level),
                      solver=replace(base.mapping.solver, method=args.solver))
    tracking = replace(base.tracking, keep_better_start=args.keep_better_start)
    config = replace(base, window=args.window, link_neighbours=args.link_neighbours,
                     rgbd=args.rgbd, mapping=mapping, backend=args.backend, tracking=tracking)
    if args.keyframe_min_zncc is not None:
        config = replace(config, keyframe_min_zncc=args.keyframe_min_zncc)
    return config


def run(args) -> dict:
    from networks import load_model
    from .outputs import check_out_folder, output_folder_lock
    from .rerun_log import check_target

    model = load_model(args.model)
    source, indices = open_frames(args, model)
    check_readable(source, indices)  # before the old run is cleared
    decoder = model
    if args.oracle:
        check_oracle_input(source, indices, args.path or "synthetic")  # so is this
        from .oracle import OracleDecoder
        decoder = OracleDecoder(levels=4)
    config = slam_config(args)
    # before the rerun target, which lies inside it by default
    check_out_folder(args.out, subfolders=(KEYFRAME_DIR,))
    target = rerun_target(args)
    if target is not None:
        # a bad target is refused before the old run is cleared
        check_target(target, args.out, NOT_THE_RECORDING, "run_sequence")
    # one run at a time per folder: a second would interleave its files with this one's
    with output_folder_lock(Path(args.out), "run_sequence") as out:
        return run_into(out, args, model, decoder, config, source, indices, target)


def run_into(out: Path, args, model, decoder, config, source, indices, target) -> dict:
    """The run proper, once the inputs are checked and ``out`` (created) is this run's alone."""
    from .rerun_log import RerunLogger

    from .outputs import previous_outputs
    # someone else's files are refused before the recording opens: a refused run leaves
    # nothing, not even a run.partial.rrd
    previous_outputs(out, "run_sequence", RUN_PATTERNS, **MINE)
    # the recording is closed complete when the run ends; on an exception (an error, Ctrl-C)
    # it is kept at once as run.partial.rrd. It is opened before the old run is cleared: a
    # viewer that cannot be started must not cost the old run either
    with RerunLogger(target) as logger:
        # only now: bad input above must not cost the old run
        cleared = clear_previous_run(out, keep=logger.temp_file)
        if cleared:
            print(f"replacing the previous run in {out} ({cleared} files)")
        return _run_logged(out, args, model, decoder, config, source, indices, logger)


def _run_logged(out: Path, args, model, decoder, config, source, indices, logger) -> dict:
    """run_into's work, logging to ``logger``."""
    from collections import Counter

    from .evaluation import evaluate_run_explained
    from .outputs import atomic_write_json
    from .slam import SemanticSlam
    from .uncertainty import update_uncertainty

    frames_by_index = {}

    def on_frame(slam, report):
        frame = frames_by_index[report.index]
        logger.log_frame(report.index, frame, report.pose)
        if report.tracking is not None:
            logger.log_scalar("tracking/inlier_ratio", report.tracking.inlier_ratio)
        logger.log_scalar("timing/frame_ms", 1000 * report.seconds)
        if report.is_keyframe:
            on_map_update(slam, report.mapping, [slam.kmap.indices[-1]])

    def log_keyframe(slam, i):
        kf = slam.kmap[i]
        logger.log_keyframe(i, kf.frame.rgb, kf.frame.camera, slam.kmap.pose(i),
                            slam.kmap.depth(i), slam.kmap.labels(i), kf.semantic_entropy,
                            kf.depth_std)

    def on_map_update(slam, stages, new):
        """Only the keyframes this update moved (and ``new``) are re-logged and re-written;
        every caller passes stages or a new keyframe, so something always changed. Keyframes
        a window holds fixed did not move, and their marginals in it (held by priors of
        sigma 1e-6) are not their uncertainty: they keep the maps they have."""
        changed = list(new)
        if stages:
            final = stages[-1].graph
            changed = sorted(set(keyframes_moved_by(stages)) | set(changed))
            # the incremental backend's iSAM2 holds the marginals itself (no Marginals rebuild)
            update_uncertainty(slam.kmap, final, changed, marginals=stages[-1].marginals)
            # each factor with its error at the update's result (cached by the dense factors)
            logger.log_factor_graph(final, slam.kmap.values)
        for i in changed:
            log_keyframe(slam, i)
        write_outputs(out, slam, frames_by_index, keyframes=changed)
        # the frames as tracked are the white strip (log_frame); this one follows the map
        logger.log_trajectory("optimised", [p for _, _, p in slam.trajectory])

    slam = SemanticSlam(decoder, config, on_frame=on_frame,
                        stage_callback=logger.log_stage_errors)
    progress = None
    if not args.quiet:
        from tqdm import tqdm
        progress = tqdm(total=len(indices), unit="frame", dynamic_ncols=True)
    t0 = time.perf_counter()
    size = None
    skipped = 0
    try:
        for i in indices:
            try:
                frame = source[i]
            except DataError as exc:
                warnings.warn(f"frame {i} skipped: {exc}")
                skipped += 1
                slam.skip_frame()  # the motion model counts it
                continue
            if size is None:
                size = frame.camera.shape
            elif frame.camera.shape != size:
                warnings.warn(f"frame {i} ({frame.source}) has another size than the first frame; "
                              "resized to the model's input like every frame")
            frame = frame.resized(model.config.width, model.config.height)
            frames_by_index[i] = frame
            logger.set_frame(frame.index)  # the mapping's stage errors belong to this frame
            report = slam.process(frame)
            if progress is not None:
                q = report.tracking
                progress.set_postfix(kf=len(slam.kmap), inl=f"{q.inlier_ratio:.2f}" if q else "-",
                                     ms=f"{1000 * report.seconds:.0f}")
                progress.update(1)
    finally:
        if progress is not None:
            progress.close()
    if len(frames_by_index) < 2:
        raise DataError(f"only {len(frames_by_index)} of the {len(indices)} frames could be "
                        f"read ({skipped} skipped, see the warnings): a run needs at least 2")
    seconds = time.perf_counter() - t0  # uncertainty maps were updated with each window
    if slam.incremental is not None and not args.final_refinement and len(slam.kmap):
        # iSAM2 moves keyframes beyond each update's links: every map from its final marginals
        update_uncertainty(slam.kmap, slam.incremental.factors, slam.kmap.indices,
                           marginals=slam.incremental.isam)
        for i in slam.kmap.indices:
            log_keyframe(slam, i)
    refine_seconds = None
    if args.final_refinement:
        t1 = time.perf_counter()
        # logged after the last frame (its groups at N, N + 1, ...), so the recording keeps
        # the online map at the last frame and shows the refined one after it
        after = max(frames_by_index) + 1
        logger.set_frame(after)
        for g, stages in enumerate(slam.refine()):
            logger.set_frame(after + g)
            on_map_update(slam, stages, [])
        refine_seconds = time.perf_counter() - t1
    # a metric undefined on this run (the Sim3 ATE of a camera that never moved) is null,
    # and the summary says why: the run's work is written all the same
    metrics, reasons = evaluate_run_explained(slam.kmap, slam.trajectory, frames_by_index,
                                              seconds, len(frames_by_index))
    if refine_seconds is not None:  # not in frames_per_second: that is the online loop's
        metrics["final_refinement_seconds"] = refine_seconds
    atomic_write_json(out / RUN_RECORD, run_record(args, config, indices))
    write_outputs(out, slam, frames_by_index, metrics)  # metrics.json last: the run is done
    logger.close()
    lost = len(frames_by_index) - len(slam.trajectory)  # read, but not tracked
    made_by = Counter(slam.keyframe_reasons.values())  # keyframe rule -> keyframes it made
    print(summary(metrics, len(frames_by_index), len(slam.kmap), skipped, out, reasons, lost,
                  made_by))
    return metrics


def run_record(args, config, indices: Sequence[int]) -> dict:
    """``run.json``: every option as the run took it, an option left unset recorded as the
    value it took (the synthetic room's seed, frames and baseline, the rerun target, the
    library's keyframe_min_zncc), the frames selected (``indices``, those found unreadable
    included), and the SlamConfig the
    options made, so that a run's figures can be traced to its settings."""
    import dataclasses
    from importlib.metadata import PackageNotFoundError, version
    try:
        package = version("scenecode-graph")
    except PackageNotFoundError:  # run from a source tree that is not installed
        package = None
    options = {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()}
    if args.dataset == "synthetic":
        for k, default in SYNTHETIC_DEFAULTS.items():
            options[k] = default if options[k] is None else options[k]
    options["rerun"] = rerun_target(args) or "off"
    options["keyframe_min_zncc"] = config.keyframe_min_zncc
    frames = {"first": indices[0], "last": indices[-1], "stride": args.stride,
              "count": len(indices)} if len(indices) else None
    return {"command": "python -m scenecode_graph.run_sequence", "options": options,
            "frames": frames, "model": args.model or "shipped (scenecode_graph/models/default.pt)",
            "config": dataclasses.asdict(config), "scenecode_graph_version": package}


def keyframes_moved_by(stages) -> List[int]:
    """The keyframes a map update's stage graphs estimate: those they touch, less those they
    hold fixed (``KeyframeGraph.held``). With the incremental backend the graphs are the
    factors on the new links' keyframes: iSAM2 may also move others a little, which are
    re-logged when a later update reaches them, and all of them after the last frame."""
    import gtsam
    touched = {gtsam.Symbol(k).index() for a in stages for k in a.graph.keyVector()}
    return sorted(touched - {i for a in stages for i in a.graph.held})


def summary(m, frames, keyframes, skipped, out, reasons=None, lost: int = 0,
            made_by=None) -> str:
    """The closing lines; ``reasons`` (metric -> why it is None) adds one line per metric;
    ``lost``: frames read but rejected by tracking (not in the trajectory); ``made_by``
    (keyframe rule -> count, slam.KEYFRAME_REASONS and "first") says why each keyframe is one."""
    def f(v, fmt, unit=""):
        return "n/a" if v is None else format(v, fmt) + unit
    rules = (" (" + ", ".join(f"{rule} {n}" for rule, n in sorted(made_by.items())) + ")"
             if made_by else "")
    lines = [f"frames {frames} ({skipped} skipped on reading, {lost} lost by tracking), "
             f"keyframes {keyframes}{rules}, "
             f"{f(m['frames_per_second'], '.1f')} frames/s"
             + (f", final refinement {m['final_refinement_seconds']:.1f} s"
                if "final_refinement_seconds" in m else ""),
             f"ATE RMSE {f(m['ate_rmse_m'], '.3f', ' m')} (SE3), "
             f"{f(m['ate_rmse_sim3_m'], '.3f', ' m')} (Sim3)",
             f"depth abs-rel: zero code {f(m['depth_abs_rel_zero_code'], '.3f')}, optimised "
             f"{f(m['depth_abs_rel_optimised'], '.3f')}",
             f"mIoU: zero code {f(m['miou_zero_code'], '.3f')}, fused {f(m['miou_fused'], '.3f')}"]
    lines += [f"{key} n/a: {why}" for key, why in (reasons or {}).items()]
    lines.append(f"outputs in {out}")
    return "\n".join(lines)


def main(argv=None) -> int:
    args = parse_args(argv)
    return run_cli(lambda _: run(args))


if __name__ == "__main__":
    sys.exit(main())
