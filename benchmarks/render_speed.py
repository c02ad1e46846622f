"""Render speed of the synthetic world: time per frame at the paper's 256x192.

    python -m benchmarks.render_speed [--frames 60] [--width 256] [--height 192] [--seeds 3]
                                      [--result-name render_speed]

Renders ``frames`` views (spread over ``seeds`` rooms, frames // seeds each, after one warm-up
frame per room) and writes median/p90 milliseconds per frame to
benchmarks/results/render_speed.json (<result-name>.json), then prints a markdown table row for
benchmarks/README.md. Target: median <= 50 ms on a 2-core machine.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.errors import int_at_least

from .common import add_result_name, machine_description, run_main, write_result


def measure(frames: int = 60, width: int = 256, height: int = 192, seeds: int = 3) -> dict:
    per_seed = max(1, frames // seeds)
    times = []
    for seed in range(seeds):
        seq = SyntheticSequence(seed=seed, num_frames=per_seed + 1, width=width, height=height)
        seq[0]  # warm-up: texture library and ray cache
        for i in range(1, per_seed + 1):
            t0 = time.perf_counter()
            seq[i]
            times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1000
    return {"median_ms": round(float(np.median(ms)), 2),
            "p90_ms": round(float(np.percentile(ms, 90)), 2),
            "mean_ms": round(float(ms.mean()), 2), "resolution": f"{width}x{height}",
            "frames": int(len(ms)), "scenes": int(seeds), "target_ms": 50.0}


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.render_speed",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int_at_least(1), default=60,
                    help="frames timed, spread over --seeds rooms (at least one per room)")
    ap.add_argument("--width", type=int_at_least(1), default=256)
    ap.add_argument("--height", type=int_at_least(1), default=192)
    ap.add_argument("--seeds", type=int_at_least(1), default=3, help="rooms")
    add_result_name(ap, "render_speed")
    args = ap.parse_args(argv)
    if args.frames < args.seeds:  # measure() would time one frame per room, not --frames
        ap.error(f"--frames {args.frames} is fewer than --seeds {args.seeds}: each room needs "
                 "at least one timed frame")
    result = measure(args.frames, args.width, args.height, args.seeds)
    path = write_result(args.result_name, result)
    print("| resolution | frames | median ms | p90 ms | machine |")
    print("|---|---|---|---|---|")
    print(f"| {result['resolution']} | {result['frames']} | {result['median_ms']} | "
          f"{result['p90_ms']} | {machine_description()} |")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
