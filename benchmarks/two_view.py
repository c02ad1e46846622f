"""Two-view dense semantic structure from motion on held-out synthetic pairs (paper Fig. 9).

    python -m benchmarks.two_view [--pairs 40] [--gap 2] [--model PATH] [--result-name NAME]

For each pair (frames i and i + gap of a held-out sequence), estimates the relative pose, both
depth codes and both semantic codes from the two images alone (zero codes, identity motion),
with the staged schedule. Reports rotation and translation error of T_BA, depth abs-rel of the
zero-code and optimised depth (also after scaling each depth map to the ground truth's median:
its shape apart from the monocularly unobservable scale), and mIoU of the zero-code and
optimised labels (both views). The translation error |t_est - t_true| mixes the motion's
direction and its length, which two views see differently (the length only through the
network's depth scale), so each is also reported on its own: the angle between the estimated
and the true translation, and the ratio of their lengths.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace

import gtsam
import numpy as np

from scenecode_graph.data.synthetic import BASELINES, SyntheticSequence, held_out_seed
from scenecode_graph.errors import finite_float, int_at_least
from scenecode_graph.geometry import rotation_angle_deg
from scenecode_graph.mapping import MappingConfig
from scenecode_graph.metrics import DepthAccumulator, SemanticAccumulator, median_scaled
from scenecode_graph.two_view import ALIGNMENT, two_view_sfm

from .common import add_result_name, run_main, write_result

SCENE_OFFSET = 700_000  # held-out scenes 700000.. (not used by other benchmarks)


def motion_errors(estimate: gtsam.Pose3, truth: gtsam.Pose3) -> dict:
    """Errors of an estimated relative pose against the true one: rotation (deg), translation
    (m, the norm of the difference), the translation's direction (deg) and length ratio."""
    t_est, t_true = np.asarray(estimate.translation()), np.asarray(truth.translation())
    n_est, n_true = np.linalg.norm(t_est), np.linalg.norm(t_true)
    cos = float(t_est @ t_true) / max(n_est * n_true, 1e-12)
    return {"rotation_deg": rotation_angle_deg(estimate.rotation().between(truth.rotation())),
            "translation_m": float(np.linalg.norm(t_est - t_true)),
            "direction_deg": float(np.rad2deg(np.arccos(np.clip(cos, -1.0, 1.0)))),
            "scale_ratio": float(n_est / max(n_true, 1e-12))}


def _stats(values) -> dict:
    return {"median": float(np.median(values)), "mean": float(np.mean(values))}


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.two_view", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int_at_least(1), default=40)
    p.add_argument("--gap", type=int_at_least(1), default=2, help="frames between the two views")
    p.add_argument("--baseline", choices=sorted(BASELINES), default="small")
    p.add_argument("--model", default=None)
    p.add_argument("--first-seed", type=int_at_least(0), default=held_out_seed(SCENE_OFFSET),
                   help="seed of the first pair's room (default: the held-out benchmark rooms; "
                        "seeds below 1000000 are the training range, for decisions)")
    p.add_argument("--out-of-view-cost", type=finite_float(0.0), default=None, metavar="COST",
                   help="the alignment's TrackingConfig.out_of_view_cost (default: "
                        "two_view_sfm's)")
    p.add_argument("--keep-better-start", choices=("yes", "no"), default=None,
                   help="the alignment's TrackingConfig.keep_better_start (default: "
                        "two_view_sfm's)")
    add_result_name(p, "two_view")
    args = p.parse_args(argv)
    from networks import load_model
    model = load_model(args.model)
    W, H = model.config.width, model.config.height
    errors, motion, turn = [], [], []
    depth = {"zero_code": DepthAccumulator(), "optimised": DepthAccumulator()}
    depth_ms = {"zero_code": DepthAccumulator(), "optimised": DepthAccumulator()}
    sem = {"zero_code": SemanticAccumulator(), "optimised": SemanticAccumulator()}
    overrides = {name: value for name, value in (
        ("out_of_view_cost", args.out_of_view_cost),
        ("keep_better_start", None if args.keep_better_start is None
         else args.keep_better_start == "yes")) if value is not None}
    tracking = replace(ALIGNMENT, **overrides) if overrides else None
    t0 = time.time()
    for i in range(args.pairs):
        seq = SyntheticSequence(seed=args.first_seed + i, num_frames=args.gap + 1,
                                width=W, height=H, baseline=args.baseline)
        a, b = seq[0], seq[args.gap]
        result = two_view_sfm(model, a, b, MappingConfig(), tracking=tracking)
        true_T_ba = b.pose.between(a.pose)
        errors.append(motion_errors(result.T_ba, true_T_ba))
        motion.append(np.linalg.norm(true_T_ba.translation()))
        turn.append(rotation_angle_deg(true_T_ba.rotation()))
        for k, f in enumerate((a, b)):
            for name, zero in (("zero_code", True), ("optimised", False)):
                pred, valid = result.kmap.depth(k, zero_code=zero), f.depth > 0
                depth[name].update(pred, f.depth, valid)
                depth_ms[name].update(median_scaled(pred, f.depth, valid), f.depth, valid)
                sem[name].update(f.labels, result.kmap.labels(k, zero_code=zero))
        e = errors[-1]
        print(f"\rpair {i + 1}/{args.pairs}: rot err {e['rotation_deg']:.2f} deg, trans err "
              f"{e['translation_m']:.3f} m (motion {motion[-1]:.3f} m; direction "
              f"{e['direction_deg']:.1f} deg, length x{e['scale_ratio']:.2f})", end="",
              flush=True)
    print()
    out = {
        "pairs": args.pairs, "gap": args.gap, "baseline": args.baseline, "resolution": f"{W}x{H}",
        "first_seed": args.first_seed, "out_of_view_cost": args.out_of_view_cost,
        "keep_better_start": overrides.get("keep_better_start"),
        "rotation_error_deg": _stats([e["rotation_deg"] for e in errors]),
        "translation_error_m": _stats([e["translation_m"] for e in errors]),
        "translation_direction_error_deg": _stats([e["direction_deg"] for e in errors]),
        "translation_length_ratio": _stats([e["scale_ratio"] for e in errors]),
        # the errors of the identity start, i.e. before optimisation
        "true_translation_m": _stats(motion),
        "true_rotation_deg": _stats(turn),
        "depth_abs_rel": {k: v.scores()["abs_rel"] for k, v in depth.items()},
        "depth_abs_rel_median_scaled": {k: v.scores()["abs_rel"] for k, v in depth_ms.items()},
        "miou": {k: v.scores()["miou"] for k, v in sem.items()},
        "seconds": time.time() - t0,
    }
    path = write_result(args.result_name, out)
    print(out)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
