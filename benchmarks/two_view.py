"""Two-view dense semantic structure from motion on held-out synthetic pairs (paper Fig. 9).

    python -m benchmarks.two_view [--pairs 40] [--gap 2] [--model PATH] [--result-name NAME]

For each pair (frames i and i + gap of a held-out sequence), estimates the relative pose, both
depth codes and both semantic codes from the two images alone (zero codes, identity motion),
with the staged schedule. Reports rotation and translation error of T_BA, depth abs-rel of the
zero-code and optimised depth (also after scaling each depth map to the ground truth's median:
its shape apart from the monocularly unobservable scale), and mIoU of the zero-code and
optimised labels (both views).
"""
from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np

from scenecode_graph.data.synthetic import BASELINES, SyntheticSequence, held_out_seed
from scenecode_graph.errors import int_at_least
from scenecode_graph.mapping import MappingConfig
from scenecode_graph.metrics import DepthAccumulator, SemanticAccumulator, median_scaled
from scenecode_graph.two_view import two_view_sfm

from .common import add_result_name, run_main, write_result

SCENE_OFFSET = 700_000  # held-out scenes 700000.. (not used by other benchmarks)


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.two_view", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pairs", type=int_at_least(1), default=40)
    p.add_argument("--gap", type=int_at_least(1), default=2, help="frames between the two views")
    p.add_argument("--baseline", choices=sorted(BASELINES), default="small")
    p.add_argument("--model", default=None)
    add_result_name(p, "two_view")
    args = p.parse_args(argv)
    from networks import load_model
    model = load_model(args.model)
    W, H = model.config.width, model.config.height
    rot, trans, motion, turn = [], [], [], []
    depth = {"zero_code": DepthAccumulator(), "optimised": DepthAccumulator()}
    depth_ms = {"zero_code": DepthAccumulator(), "optimised": DepthAccumulator()}
    sem = {"zero_code": SemanticAccumulator(), "optimised": SemanticAccumulator()}
    t0 = time.time()
    for i in range(args.pairs):
        seq = SyntheticSequence(seed=held_out_seed(SCENE_OFFSET + i), num_frames=args.gap + 1,
                                width=W, height=H, baseline=args.baseline)
        a, b = seq[0], seq[args.gap]
        result = two_view_sfm(model, a, b, MappingConfig())
        true_T_ba = b.pose.between(a.pose)
        err = result.T_ba.between(true_T_ba)
        rot.append(np.rad2deg(np.linalg.norm(gtsam.Rot3.Logmap(err.rotation()))))
        trans.append(np.linalg.norm(err.translation()))
        motion.append(np.linalg.norm(true_T_ba.translation()))
        turn.append(np.rad2deg(np.linalg.norm(gtsam.Rot3.Logmap(true_T_ba.rotation()))))
        for k, f in enumerate((a, b)):
            for name, zero in (("zero_code", True), ("optimised", False)):
                pred, valid = result.kmap.depth(k, zero_code=zero), f.depth > 0
                depth[name].update(pred, f.depth, valid)
                depth_ms[name].update(median_scaled(pred, f.depth, valid), f.depth, valid)
                sem[name].update(f.labels, result.kmap.labels(k, zero_code=zero))
        print(f"\rpair {i + 1}/{args.pairs}: rot err {rot[-1]:.2f} deg, trans err "
              f"{trans[-1]:.3f} m (motion {motion[-1]:.3f} m)", end="", flush=True)
    print()
    out = {
        "pairs": args.pairs, "gap": args.gap, "baseline": args.baseline, "resolution": f"{W}x{H}",
        "rotation_error_deg": {"median": float(np.median(rot)), "mean": float(np.mean(rot))},
        "translation_error_m": {"median": float(np.median(trans)), "mean": float(np.mean(trans))},
        # the errors of the identity start, i.e. before optimisation
        "true_translation_m": {"median": float(np.median(motion)), "mean": float(np.mean(motion))},
        "true_rotation_deg": {"median": float(np.median(turn)), "mean": float(np.mean(turn))},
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
