"""How often the tracker accepts a wrong pose, and what its ZNCC test removes (session 19).

    python -m benchmarks.tracking_accept [--seeds 40] [--code-scale 1] [--result-name NAME]

Known truth: for each synthetic room (seeds 0.., training range; baselines small, default and
large) a keyframe with oracle decodings (its true depth at a random code, levels 0-3) is tracked
against a later frame (1 and 3 frames later) from the true pose perturbed by a rotation of 0-40
degrees about a random axis and a translation of 0, 0.1 or 0.3 m in a random direction. Every
track is run once with the ZNCC test off (``min_zncc=-1``: only a frame without contrast, NaN,
is refused by it) and scored both ways from its ZNCC: the landing and inlier tests accept it,
and it passes ZNCC >= ``TrackingConfig().min_zncc`` or not. ``threshold_sweep`` in the JSON
counts the same tracks at other ZNCC and inlier-ratio thresholds. ``--code-scale S`` tracks
with S times the true code, so with a wrong keyframe depth (0: the zero code; -1: twice its
error), and reports that depth's abs-rel.

A result is *right* within 2 degrees and 5 cm of the truth and *wrong* beyond 5 degrees or 10
cm (*grossly* beyond 15 degrees or 0.5 m). Rows: counts per start rotation, for the tracks
started at the true pose itself, and in all, over all pairs and over the pairs whose true motion
a keyframe rule allows (at most 12 degrees and 0.3 m).
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace
from typing import Optional

import gtsam
import numpy as np

from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.errors import finite_float, int_at_least
from scenecode_graph.geometry import rotation_angle_deg
from scenecode_graph.oracle import oracle_decoding
from scenecode_graph.tracking import Tracker, TrackingConfig

from .common import add_result_name, run_main, write_result

BASELINES = ("small", "default", "large")
GAPS = (1, 3)  # frames from the keyframe to the tracked frame
START_ROTATIONS_DEG = (0, 5, 10, 15, 20, 25, 30, 40)
START_TRANSLATIONS_M = (0.0, 0.1, 0.3)
RIGHT = (2.0, 0.05)  # deg, m
WRONG = (5.0, 0.1)
GROSS = (15.0, 0.5)
# about what the SLAM keyframe rules let a frame move from its keyframe (the overlap rule; the
# translation rule is relative to the scene depth, 0.3 m at the rooms' typical 2.5 m)
KEYFRAME_MOTION = (12.0, 0.3)
ZNCC_SWEEP = (0.4, 0.5, 0.6, 0.7, 0.8)
INLIER_SWEEP = (0.6, 0.7, 0.8)


def motion_size(T: gtsam.Pose3):
    """(rotation in degrees, translation in metres) of a relative pose."""
    return rotation_angle_deg(T.rotation()), float(np.linalg.norm(T.translation()))


def beyond(size, limits) -> bool:
    return size[0] > limits[0] or size[1] > limits[1]


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def tracks(seeds: int, rotations=None, translations=None, width: int = 128, height: int = 96,
           code_scale: float = 1.0, out_of_view_cost: Optional[float] = None,
           keep_better_start: Optional[bool] = None):
    """One record per track: start perturbation, true motion, whether the landing and inlier
    tests accept it, its ZNCC, inlier ratio and error against the truth, and the keyframe
    depth's abs-rel. ``rotations`` (degrees) and ``translations`` (m): the starts, by default
    START_ROTATIONS_DEG x START_TRANSLATIONS_M; ``code_scale``: the tracked code is this times
    the true one (1: the true depth); ``out_of_view_cost``, ``keep_better_start``:
    TrackingConfig's (None: its default)."""
    rotations = START_ROTATIONS_DEG if rotations is None else rotations
    translations = START_TRANSLATIONS_M if translations is None else translations
    config = TrackingConfig(min_zncc=-1.0)  # ZNCC recorded, not tested
    for name, value in (("out_of_view_cost", out_of_view_cost),
                        ("keep_better_start", keep_better_start)):
        if value is not None:
            config = replace(config, **{name: value})
    tracker = Tracker(config)
    out = []
    for seed in range(seeds):
        for b, baseline in enumerate(BASELINES):
            frames = list(SyntheticSequence(seed=seed, num_frames=max(GAPS) + 1, width=width,
                                            height=height, baseline=baseline))
            rng = np.random.default_rng([seed, b])
            code = 0.5 * rng.normal(size=8)
            levels = oracle_decoding(frames[0], rng, code, levels=4)
            tracked_code = code_scale * code
            truth = frames[0].depth
            seen = truth > 0
            abs_rel = float(np.mean(np.abs(levels[0].depth(tracked_code)[seen] - truth[seen])
                                    / truth[seen]))
            for gap in GAPS:
                true = frames[gap].pose
                motion = motion_size(frames[0].pose.between(true))
                for rot in rotations:
                    for trans in translations:
                        start = true.compose(gtsam.Pose3(
                            gtsam.Rot3.Expmap(np.deg2rad(rot) * _unit(rng)), trans * _unit(rng)))
                        r = tracker.track(levels, frames[0].pose, tracked_code, frames[gap],
                                          start)
                        out.append({"seed": seed, "baseline": baseline, "gap": gap,
                                    "start_deg": rot, "start_m": trans, "motion": motion,
                                    "accepted": bool(r.ok), "zncc": r.zncc,
                                    "inlier_ratio": r.inlier_ratio, "depth_abs_rel": abs_rel,
                                    "error": motion_size(r.pose.between(true))})
    return out


def count(records, min_zncc: float) -> dict:
    """Counts of results accepted without the ZNCC test and with it at ``min_zncc``."""
    def tally(with_zncc):
        acc = [t for t in records if t["accepted"] and (not with_zncc or t["zncc"] >= min_zncc)]
        return {"accepted": len(acc),
                "right": sum(not beyond(t["error"], RIGHT) for t in acc),
                "wrong": sum(beyond(t["error"], WRONG) for t in acc),
                "grossly_wrong": sum(beyond(t["error"], GROSS) for t in acc)}
    return {"tracks": len(records), "without_zncc": tally(False), "with_zncc": tally(True)}


def summarise(records, min_zncc: float) -> dict:
    keyframe_like = [t for t in records if not beyond(t["motion"], KEYFRAME_MOTION)]
    table = {}
    for name, subset in (("all", records), ("keyframe_motion", keyframe_like)):
        table[name] = {str(rot): count([t for t in subset if t["start_deg"] == rot], min_zncc)
                       for rot in sorted({t["start_deg"] for t in subset})}
        # started at the true pose itself: what goes wrong here is the objective's optimum
        table[name]["exact start"] = count(
            [t for t in subset if t["start_deg"] == 0 and t["start_m"] == 0], min_zncc)
        table[name]["total"] = count(subset, min_zncc)
    return table


def threshold_sweep(records) -> dict:
    """Wrong and right results (over all pairs) that the landing and inlier tests accept and
    that pass, in turn, each ZNCC threshold of ZNCC_SWEEP and each inlier-ratio threshold of
    INLIER_SWEEP (instead of ZNCC)."""
    accepted = [t for t in records if t["accepted"]]

    def kept(test):
        passed = [t for t in accepted if test(t)]
        return {"wrong": sum(beyond(t["error"], WRONG) for t in passed),
                "grossly_wrong": sum(beyond(t["error"], GROSS) for t in passed),
                "right": sum(not beyond(t["error"], RIGHT) for t in passed)}
    right = [t["zncc"] for t in accepted if not beyond(t["error"], RIGHT)]
    return {"zncc": {str(z): kept(lambda t, z=z: t["zncc"] >= z) for z in ZNCC_SWEEP},
            "inlier_ratio": {str(i): kept(lambda t, i=i: t["inlier_ratio"] >= i)
                             for i in INLIER_SWEEP},
            "right_zncc_min": min(right) if right else None,
            "right_zncc_p01": float(np.percentile(right, 1)) if right else None}


def zncc_cost_ms(repeats: int = 20) -> dict:
    """Median time of one track and of the ZNCC it includes (seed 0, small baseline, the next
    frame, from the true pose): what the test adds to a frame's tracking."""
    from factors import ImageView, TrackingResidual
    frames = list(SyntheticSequence(seed=0, num_frames=2, width=128, height=96))
    rng = np.random.default_rng(0)
    code = 0.5 * rng.normal(size=8)
    levels = oracle_decoding(frames[0], rng, code, levels=4)
    tracker = Tracker()
    track_s, zncc_s = [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        r = tracker.track(levels, frames[0].pose, code, frames[1], frames[1].pose)
        track_s.append(time.perf_counter() - t0)
        residual = TrackingResidual(levels[0], ImageView(levels[0].camera, frames[1].gray),
                                    frames[0].pose, code)
        t0 = time.perf_counter()
        residual.zncc(r.pose)
        zncc_s.append(time.perf_counter() - t0)
    return {"track_ms": 1000 * float(np.median(track_s)),
            "zncc_ms": 1000 * float(np.median(zncc_s))}


CHARGE = 2.0  # the out-of-view charge session 21 tried (the robust cost at the Huber threshold)


def tracker_cost_ms(configs: dict, rounds: int = 3) -> dict:
    """What a tracker setting costs a track: the frames 1-7 after each of three keyframes (seed
    0, small baseline, true depth) tracked from the previous frame's true pose, as SLAM's
    motion model starts near it, with each of ``configs`` (name -> TrackingConfig), the
    settings interleaved round by round; {name: (median ms, mean LM iterations)}."""
    frames = list(SyntheticSequence(seed=0, num_frames=30, width=128, height=96))
    rng = np.random.default_rng(0)
    keyframes = {k: oracle_decoding(frames[k], rng, np.zeros(8), levels=4) for k in (0, 10, 20)}
    seconds = {name: [] for name in configs}
    iterations = {name: [] for name in configs}
    for _ in range(rounds):
        for name, config in configs.items():
            tracker = Tracker(config)
            for k, levels in keyframes.items():
                for j in range(k + 1, k + 8):
                    t0 = time.perf_counter()
                    r = tracker.track(levels, frames[k].pose, np.zeros(8), frames[j],
                                      frames[j - 1].pose)
                    seconds[name].append(time.perf_counter() - t0)
                    iterations[name].append(r.iterations)
    return {name: (1000 * float(np.median(seconds[name])), float(np.mean(iterations[name])))
            for name in configs}


def charge_cost_ms(rounds: int = 3) -> dict:
    """What ``TrackingConfig.out_of_view_cost`` CHARGE costs a track (``tracker_cost_ms``)."""
    cost = tracker_cost_ms({"with": TrackingConfig(out_of_view_cost=CHARGE),
                            "without": TrackingConfig(out_of_view_cost=0.0)}, rounds)
    out = {"out_of_view_cost": CHARGE}
    for name, (ms, iterations) in cost.items():
        out[f"track_ms_{name}_charge"], out[f"iterations_{name}_charge"] = ms, iterations
    return out


def keep_better_start_cost_ms(rounds: int = 3) -> dict:
    """What ``TrackingConfig.keep_better_start`` costs a track (``tracker_cost_ms``)."""
    cost = tracker_cost_ms({"with": TrackingConfig(keep_better_start=True),
                            "without": TrackingConfig(keep_better_start=False)}, rounds)
    return {f"{key}_{name}": value for name, pair in cost.items()
            for key, value in zip(("track_ms", "iterations"), pair)}


def markdown_table(table) -> str:
    lines = ["| pairs | start deg | tracks | accepted | right | wrong (gross) | with ZNCC: "
             "accepted | right | wrong (gross) |", "|---|---|---|---|---|---|---|---|---|"]
    for name, rows in table.items():
        for rot, c in rows.items():
            a, z = c["without_zncc"], c["with_zncc"]
            lines.append(f"| {name} | {rot} | {c['tracks']} | {a['accepted']} | {a['right']} | "
                         f"{a['wrong']} ({a['grossly_wrong']}) | {z['accepted']} | {z['right']} "
                         f"| {z['wrong']} ({z['grossly_wrong']}) |")
    return "\n".join(lines)


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.tracking_accept", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", type=int_at_least(1), default=40,
                   help="rooms (seeds 0..N-1), each with 3 baselines, 2 frame gaps, 24 starts")
    p.add_argument("--code-scale", type=finite_float(float("-inf")), default=1.0,
                   help="track with this times the true code: a wrong keyframe depth (0: the "
                        "zero code, -1: twice its error; 1: the true depth)")
    p.add_argument("--out-of-view-cost", type=finite_float(0.0), default=None, metavar="COST",
                   help="TrackingConfig.out_of_view_cost (default: the library's)")
    p.add_argument("--keep-better-start", choices=("yes", "no"), default=None,
                   help="TrackingConfig.keep_better_start (default: the library's)")
    add_result_name(p, "tracking_accept")
    args = p.parse_args(argv)
    t0 = time.time()
    keep_better_start = (TrackingConfig().keep_better_start if args.keep_better_start is None
                         else args.keep_better_start == "yes")
    records = tracks(args.seeds, code_scale=args.code_scale,
                     out_of_view_cost=args.out_of_view_cost,
                     keep_better_start=keep_better_start)
    min_zncc = TrackingConfig().min_zncc
    table = summarise(records, min_zncc)
    result = {"table": table, "min_zncc": min_zncc, "seeds": args.seeds,
              "code_scale": args.code_scale,
              "out_of_view_cost": (TrackingConfig().out_of_view_cost
                                   if args.out_of_view_cost is None else args.out_of_view_cost),
              "keep_better_start": keep_better_start,
              # the tracked keyframe depth's abs-rel, averaged over the keyframes
              "depth_abs_rel_mean": float(np.mean(list(
                  {(t["seed"], t["baseline"]): t["depth_abs_rel"] for t in records}.values()))),
              "threshold_sweep": threshold_sweep(records),
              "thresholds": {"right": RIGHT, "wrong": WRONG, "gross": GROSS,
                             "keyframe_motion": KEYFRAME_MOTION},
              "speed": zncc_cost_ms(), "charge_cost": charge_cost_ms(),
              "keep_better_start_cost": keep_better_start_cost_ms(),
              "seconds": time.time() - t0}
    path = write_result(args.result_name, result)
    print(markdown_table(table))
    print(result["threshold_sweep"], result["speed"], result["charge_cost"])
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
