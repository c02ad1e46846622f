"""Two-view dense semantic structure from motion (paper sections 4-5, Figures 1 and 9).

From two images alone: precompute both keyframes' linear decoders, start from zero codes and
the identity (or a given) relative motion, align B to A coarse to fine with the tracker (as
SLAM's front-end does), and run the staged schedule (geometry and pose, then semantics, then
jointly). Keyframe 0 holds the gauge (its pose stays the identity, or the pose
given for it), so the result is the pose of view B relative to view A plus both views' codes.

Two images need not overlap, and from images alone that is known only from the estimate: a
failed alignment (the schedule then starts from the given motion) and an estimate in which less
than ``min_overlap`` of either view lands in the other are reported in ``faults`` (and in
``two_view.json``), with a warning, not hidden.

    python -m scenecode_graph.two_view IMAGE_A IMAGE_B [--hfov 60] [--out DIR]
                                       [--rerun save:FILE.rrd|spawn|connect[:URL]|off]

The rerun recording (by default ``OUT/two_view.rrd``) holds both views as keyframes 0 and 1
(image, pose, optimised depth and labels), each stage's error per iteration in all and by
factor type, and the last stage's factor graph with each factor's error, as run_sequence's.
"""
from __future__ import annotations

from . import single_thread_blas  # noqa: F401  (first: before numpy loads its BLAS)

import argparse
import sys
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import List, Optional

import gtsam
import numpy as np

from .data.frame import Frame
from .errors import DataError, run_cli, show_defaults
from .geometry import PinholeCamera, rotation_angle_deg
from .graph_builder import overlap
from .keyframes import KeyframeMap
from .mapping import MappingConfig, StageCallback, StageReport, optimise_map
from .outputs import partial_recording_path, summary_has
from .tracking import Tracker, TrackingConfig


@dataclass
class TwoViewResult:
    kmap: KeyframeMap
    reports: List[StageReport]
    faults: List[str] = field(default_factory=list)  # alignment, overlap and every stage's

    @property
    def T_ba(self) -> gtsam.Pose3:
        """Estimated motion mapping points of camera A into camera B."""
        return self.kmap.pose(1).between(self.kmap.pose(0))


def two_view_sfm(model, frame_a: Frame, frame_b: Frame,
                 config: MappingConfig = MappingConfig(),
                 initial_T_ba: Optional[gtsam.Pose3] = None,
                 pose_a: Optional[gtsam.Pose3] = None,
                 align: bool = True,
                 callback: Optional[StageCallback] = None,
                 tracking: Optional[TrackingConfig] = None) -> TwoViewResult:
    """Estimate T_BA, both depth codes and both semantic codes from two frames (``callback``:
    optimise_map's, called at every iteration of every stage; ``tracking``: the alignment's
    config, by default ``ALIGNMENT``).

    With ``align`` (the default) the starting motion (identity, or ``initial_T_ba``) is first
    refined coarse to fine by the tracker (photometric, on A's zero-code depth), as SLAM's
    tracking front-end does before mapping: the staged schedule works at one pyramid level and
    from the identity alone it can converge to a wrong motion."""
    from networks import precompute
    tracking = ALIGNMENT if tracking is None else tracking
    levels = max(3, config.graph.level + 1, max(tracking.levels) + 1 if align else 0)
    decodings = precompute(model, [frame_a, frame_b], levels=levels)
    pose_a = gtsam.Pose3() if pose_a is None else pose_a
    T_ba = gtsam.Pose3() if initial_T_ba is None else initial_T_ba
    pose_b = pose_a.compose(T_ba.inverse())
    faults: List[str] = []
    if align:
        h, w = decodings[0][0].camera.shape
        seen_b = frame_b if frame_b.camera.shape == (h, w) else frame_b.resized(w, h)
        result = Tracker(tracking).track(decodings[0], pose_a, np.zeros(
            decodings[0][0].depth_code_size), seen_b, pose_b)
        if result.ok:
            pose_b = result.pose
        else:
            faults.append(_warn("the coarse-to-fine alignment failed; the schedule started "
                                "from the " + ("given" if initial_T_ba else "identity")
                                + " motion"))
    kmap = KeyframeMap()
    kmap.add(frame_a, decodings[0], pose_a, index=0)
    kmap.add(frame_b, decodings[1], pose_b, index=1)
    reports = optimise_map(kmap, [(0, 1), (1, 0)], config, gauge=0, callback=callback)
    faults += [f"{r.stage}: {f}" for r in reports for f in r.faults]
    seen = min(overlap(kmap, 0, 1), overlap(kmap, 1, 0))
    if seen < config.graph.min_overlap:
        faults.append(_warn(f"in the estimate only {100 * seen:.0f} % of a view lands in the "
                            f"other (min_overlap {100 * config.graph.min_overlap:.0f} %): the "
                            f"images may not overlap, and the motion is not to be trusted"))
    return TwoViewResult(kmap, reports, faults)


# the alignment's tracker: SLAM's, with points leaving the view free (out_of_view_cost 0, said
# here so that it stays so). Its start is the identity, and there the charge did worse: on 40
# training-range pairs (500200+, benchmarks.two_view) rotation error median / mean 0.86 / 1.16
# deg without it, 0.97 / 1.55 with it (session 21; session 19 saw the same on perturbed starts).
# keep_better_start changed no figure on the same pairs (session 22), so it is off here too
ALIGNMENT = TrackingConfig(out_of_view_cost=0.0, keep_better_start=False)


def _warn(fault: str) -> str:
    warnings.warn(f"scenecode_graph.two_view: {fault}")
    return fault


def _field_of_view(text: str) -> float:
    value = float(text)
    if not 0 < value < 180:
        raise argparse.ArgumentTypeError(f"must be in (0, 180) degrees, got {value}")
    return value


def main(argv=None) -> int:
    return run_cli(_main, argv)


def _main(argv=None) -> int:
    from networks import load_model
    from .data.image_io import read_rgb
    from .outputs import (check_out_folder, clear_previous_outputs, output_folder_lock,
                          previous_outputs)
    from .rerun_log import RerunLogger, check_target, command_target

    p = argparse.ArgumentParser(prog="python -m scenecode_graph.two_view", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("image_a")
    p.add_argument("image_b")
    p.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    camera = p.add_mutually_exclusive_group()
    camera.add_argument("--hfov", type=_field_of_view, default=60.0,
                        help="horizontal field of view, degrees (default 60)")
    camera.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                        help="intrinsics of the input images (instead of --hfov)")
    p.add_argument("--solver", choices=("lm", "isam2"), default="lm")
    p.add_argument("--out", default="outputs/two_view")
    p.add_argument("--rerun", default=None, metavar="TARGET",
                   help=f"save:FILE.rrd | spawn | connect[:URL] | off "
                        f"(default: save:OUT/{RECORDING})")
    args = show_defaults(p).parse_args(argv)
    model = load_model(args.model)
    frames, sizes = [], []
    for path in (args.image_a, args.image_b):
        rgb = read_rgb(path)
        h, w = rgb.shape[:2]
        sizes.append((w, h))
        if sizes[0] != (w, h):  # one camera: the factors need the two views' intrinsics equal
            raise DataError(f"is {w}x{h}, {args.image_a} is {sizes[0][0]}x{sizes[0][1]}: "
                            "two_view needs two images of the same camera and size", path)
        cam = (intrinsics_camera(args.intrinsics, w, h, path) if args.intrinsics
               else PinholeCamera.from_fov(w, h, args.hfov))
        frames.append(Frame(rgb, cam, source=str(path)).validate()
                      .resized(model.config.width, model.config.height))
    config = MappingConfig()
    config.solver.method = args.solver
    # the folder and the rerun target (inside it by default) are checked, and the folder held,
    # before the work: a bad --out or --rerun costs no optimisation
    check_out_folder(args.out)
    target = command_target(args.rerun, Path(args.out) / RECORDING)
    if target is not None:
        check_target(target, args.out, WRITTEN, "two_view")
    with output_folder_lock(args.out, "two_view") as out:
        previous_outputs(out, "two_view", OUTPUTS, **MINE)  # someone else's: refused now
        # a save target's recording is moved into place complete when the run ends (kept as
        # FILE.partial.rrd if it fails)
        with RerunLogger(target, app_id="scenecode_graph_two_view") as logger:
            logger.set_frame(0)
            result = two_view_sfm(model, frames[0], frames[1], config,
                                  callback=logger.log_stage_errors)
            # the last run's files go only now, and all of them: its two_view.json beside
            # this run's PNGs would look complete if the writing stopped part way
            clear_previous_outputs(out, "two_view", OUTPUTS, keep=logger.temp_file, **MINE)
            write_two_view_outputs(out, result)
            log_two_view(logger, result)
    return 0


def log_two_view(logger, result: TwoViewResult) -> None:
    """Both views as keyframes 0 and 1 (image, pose, optimised depth and labels) and the last
    stage's factor graph with each factor's error at the result."""
    for i in (0, 1):
        frame = result.kmap[i].frame
        logger.log_keyframe(i, frame.rgb, frame.camera, result.kmap.pose(i),
                            result.kmap.depth(i), result.kmap.labels(i))
    if result.reports:
        logger.log_factor_graph(result.reports[-1].graph, result.kmap.values)


# what a run writes into --out (and the next run into it removes first)
RECORDING = "two_view.rrd"
# (WRITTEN: what a --rerun save file must not be, since the recording would replace it)
WRITTEN = ("two_view.json", "depth_[ab].png", "labels_[ab].png", "labels_[ab]_colour.png")
OUTPUTS = WRITTEN + (RECORDING, partial_recording_path(Path(RECORDING)).name)
# a run from before the markers is known by its summary
MINE = dict(ours=lambda out: summary_has(out / "two_view.json",
                                          ("T_ba_matrix", "codes", "stages")),
            ours_hint=", no two_view.json of a run")


def intrinsics_camera(intrinsics, w: int, h: int, path) -> PinholeCamera:
    """The camera of ``--intrinsics FX FY CX CY`` for a w x h image: a bad value or a
    principal point outside the image (intrinsics of another resolution) is a DataError
    naming the option and the image."""
    try:
        cam = PinholeCamera(*intrinsics, w, h)
    except DataError as exc:
        raise DataError(f"--intrinsics: {exc}", path) from None
    if not (0 <= cam.cx <= w and 0 <= cam.cy <= h):
        raise DataError(f"--intrinsics: principal point ({cam.cx:g}, {cam.cy:g}) lies outside "
                        f"the {w}x{h} image (intrinsics of another resolution?)", path)
    if not (0.15 * w <= cam.cx <= 0.85 * w and 0.15 * h <= cam.cy <= 0.85 * h):
        # real lenses put it near the centre; far off it, as at a corner, the intrinsics are
        # most likely of another resolution (e.g. twice the image's)
        warnings.warn(f"{path}: --intrinsics' principal point ({cam.cx:g}, {cam.cy:g}) is far "
                      f"from the centre of the {w}x{h} image: intrinsics of another "
                      f"resolution?")
    return cam


def write_two_view_outputs(out: Path, result) -> None:
    """Depth and label PNGs of both views, then ``two_view.json`` (written last)."""
    from .outputs import atomic_write_json, write_depth_png, write_label_pngs
    T = result.T_ba
    summary = {"T_ba_rotation_deg": rotation_angle_deg(T.rotation()),
               "T_ba_translation_m": T.translation().tolist(),
               "T_ba_matrix": T.matrix().tolist(),
               "stages": {r.stage: r.errors for r in result.reports},
               "faults": list(result.faults),
               "codes": {name: {"depth": result.kmap.depth_code(i).tolist(),
                                "semantic": result.kmap.semantic_code(i).tolist()}
                         for i, name in enumerate("ab")}}
    for i, name in enumerate("ab"):
        write_depth_png(out / f"depth_{name}.png", result.kmap.depth(i))
        write_label_pngs(out / f"labels_{name}.png", result.kmap.labels(i))
    atomic_write_json(out / "two_view.json", summary)
    print(f"T_BA: rotation {summary['T_ba_rotation_deg']:.2f} deg, translation "
          f"{np.round(T.translation(), 3).tolist()} m; outputs in {out}")
    for r in result.reports:
        print(f"  stage {r.stage:9s} error {r.errors[0]:.4g} -> {r.final_error:.4g} "
              f"({len(r.errors) - 1} iterations)")
    for fault in result.faults:
        print(f"  fault: {fault}")


if __name__ == "__main__":
    sys.exit(main())
