"""Render speed of the synthetic world: time per frame at the paper's 256x192.

    python -m benchmarks.render_speed [--frames 60] [--width 256] [--height 192] [--seeds 3]

Renders ``frames`` views (spread over ``seeds`` rooms, after one warm-up frame per room) and
writes median/p90 milliseconds per frame to benchmarks/results/render_speed.json, then prints a
markdown table row for benchmarks/README.md. Target: median <= 50 ms on a 2-core machine.
"""
from __future__ import annotations

import argparse
import time

import numpy as np

from scenecode_graph.data.synthetic import SyntheticSequence

from .common import machine_description, write_result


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
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--width", type=int, default=256)
    ap.add_argument("--height", type=int, default=192)
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args(argv)
    result = measure(args.frames, args.width, args.height, args.seeds)
    path = write_result("render_speed", result)
    print("| resolution | frames | median ms | p90 ms | machine |")
    print("|---|---|---|---|---|")
    print(f"| {result['resolution']} | {result['frames']} | {result['median_ms']} | "
          f"{result['p90_ms']} | {machine_description()} |")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
