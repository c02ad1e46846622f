"""Tracking on a plain wall from the true pose: the plain tracker, the out-of-view charge, and
the choice of each level's start.

    python -m benchmarks.tracking_plain_wall [--seed 500114] [--first 60] [--last 80]

Known truth: in a synthetic room (training range; by default 500114, whose frames 69-77 turn
3-7 degrees a frame at a plain wall above a plain floor, where SLAM lost its way) each frame k
is a keyframe with oracle decodings at true code 0 (its true depth) and the frame k + 1 is
tracked against it from its TRUE pose, with each of SETTINGS: ``free`` (points leaving the
view cost nothing, every level starts from the coarser one's result: the tracker of sessions
1-21), ``charged`` (``out_of_view_cost`` 2.0, session 21), ``keep_better_start`` (each finer
level starts from the coarser result or the initial pose, whichever costs less there; session
22) and ``fine_levels_only`` (levels 1 and 0 alone: a diagnostic). A tracker that stays at the
truth from the truth is what is wanted. Per pair: the rotation (degrees) and translation (m)
errors, whether the tests accepted it, and its ZNCC; summaries per setting.
"""
from __future__ import annotations

import argparse

import numpy as np

from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.errors import DataError, int_at_least
from scenecode_graph.geometry import rotation_angle_deg
from scenecode_graph.oracle import OracleDecoder
from scenecode_graph.tracking import Tracker, TrackingConfig

from .common import add_result_name, run_main, write_result

FRAMES = 100  # the SLAM benchmark's sequence length: the trajectory depends on it


# each spelt out in full, so that a changed library default does not change what they mean
SETTINGS = {
    "free": TrackingConfig(out_of_view_cost=0.0, keep_better_start=False),
    "charged": TrackingConfig(out_of_view_cost=2.0, keep_better_start=False),
    "keep_better_start": TrackingConfig(out_of_view_cost=0.0, keep_better_start=True),
    "fine_levels_only": TrackingConfig(out_of_view_cost=0.0, keep_better_start=False,
                                       levels=(1, 0)),
}


def slides(seed: int, first: int, last: int, settings=tuple(SETTINGS)) -> dict:
    """{setting: [per-pair record]} for the pairs first -> first + 1 ... last - 1 -> last,
    for each of ``settings`` (names in SETTINGS)."""
    seq = SyntheticSequence(seed=seed, num_frames=FRAMES, width=128, height=96,
                            baseline="small")
    decoder = OracleDecoder(levels=4, code_std=0.0)  # true codes 0: the true depth
    out = {}
    for name in settings:
        tracker, records = Tracker(SETTINGS[name]), []
        for k in range(first, last):
            levels = decoder(seq[k])
            truth = seq[k + 1].pose
            r = tracker.track(levels, seq[k].pose, np.zeros(levels[0].depth_code_size),
                              seq[k + 1], truth)
            error = truth.between(r.pose)
            records.append({"pair": [k, k + 1], "ok": bool(r.ok), "zncc": r.zncc,
                            "rotation_error_deg": rotation_angle_deg(error.rotation()),
                            "translation_error_m": float(np.linalg.norm(error.translation()))})
        out[name] = records
    return out


def summary(records) -> dict:
    rot = [r["rotation_error_deg"] for r in records]
    return {"pairs": len(records), "accepted": sum(r["ok"] for r in records),
            "rotation_error_deg_mean": float(np.mean(rot)),
            "rotation_error_deg_max": float(np.max(rot)),
            "beyond_5_deg": sum(x > 5 for x in rot),
            "translation_error_m_mean": float(np.mean([r["translation_error_m"]
                                                       for r in records]))}


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.tracking_plain_wall",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seed", type=int_at_least(0), default=500114)
    p.add_argument("--first", type=int_at_least(0), default=60, help="first keyframe")
    p.add_argument("--last", type=int_at_least(1), default=80, help="last tracked frame")
    add_result_name(p, "tracking_plain_wall")
    args = p.parse_args(argv)
    if not args.first < args.last < FRAMES:
        raise DataError(f"--first {args.first} and --last {args.last} must satisfy first < last "
                        f"< {FRAMES}")
    per_pair = slides(args.seed, args.first, args.last)
    result = {"seed": args.seed, "first": args.first, "last": args.last,
              "summary": {name: summary(r) for name, r in per_pair.items()},
              "pairs": per_pair}
    path = write_result(args.result_name, result)
    for name, s in result["summary"].items():
        print(f"{name}: {s}")
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
