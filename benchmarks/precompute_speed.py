"""Per-keyframe precompute time: P0, Jp, S0, Js, b at every pyramid level, float64.

    python -m benchmarks.precompute_speed [--model PATH] [--frames 20] [--levels 3]
                                          [--batch-size 1] [--threads 2]

Keyframes arrive one at a time in SLAM, so the default batch is 1. Uses the shipped model
(scenecode_graph/models/default.pt) when it exists, else an untrained model of the default
config (the same architecture, so the same time); the result says which. Writes
benchmarks/results/precompute_speed.json and prints a markdown table row.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from networks import DEFAULT_MODEL, NetworkConfig, SceneCodeNet, load_model, precompute
from networks.toy_data import toy_frames

from .common import machine_description, write_result


def measure(model, frames: int, levels: int, batch_size: int) -> dict:
    cfg = model.config
    data = toy_frames(frames + batch_size, cfg.width, cfg.height, seed=0)
    precompute(model, data[:batch_size], levels, batch_size=batch_size)  # warm-up
    total, net = [], []
    for i in range(batch_size, len(data) - batch_size + 1, batch_size):
        chunk = data[i:i + batch_size]
        rgb = torch.from_numpy(np.stack([f.rgb.transpose(2, 0, 1) for f in chunk]))
        t0 = time.perf_counter()
        with torch.no_grad():
            model.linearise(rgb)
        t1 = time.perf_counter()
        precompute(model, chunk, levels, batch_size=batch_size)
        t2 = time.perf_counter()
        net.append((t1 - t0) / batch_size)
        total.append((t2 - t1) / batch_size)
    return {"ms_per_keyframe_median": 1e3 * float(np.median(total)),
            "ms_per_keyframe_p90": 1e3 * float(np.percentile(total, 90)),
            "ms_network_only_median": 1e3 * float(np.median(net)),
            "keyframes": len(total)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    p.add_argument("--frames", type=int, default=20)
    p.add_argument("--levels", type=int, default=3)
    p.add_argument("--batch-size", type=int, default=1)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.model or DEFAULT_MODEL.is_file():
        model, which = load_model(args.model), str(args.model or DEFAULT_MODEL)
    else:
        torch.manual_seed(0)
        model, which = SceneCodeNet(NetworkConfig()).eval(), "untrained default config"
    res = measure(model, args.frames, args.levels, args.batch_size)
    cfg = model.config
    res.update(model=which, config=cfg.to_dict(), levels=args.levels,
               batch_size=args.batch_size, threads=args.threads)
    path = write_result("precompute_speed", res)
    print(f"wrote {path}")
    print("| model | size | code | levels | batch | ms/keyframe (median, p90) | network only "
          "| machine |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {cfg.backbone} | {cfg.width}x{cfg.height} | {cfg.code_size} | {args.levels} | "
          f"{args.batch_size} | {res['ms_per_keyframe_median']:.1f}, "
          f"{res['ms_per_keyframe_p90']:.1f} | {res['ms_network_only_median']:.1f} | "
          f"{machine_description()} |")


if __name__ == "__main__":
    main()
