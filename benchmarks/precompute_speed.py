"""Per-keyframe precompute time: P0, Jp, S0, Js, b at every pyramid level, float64.

    python -m benchmarks.precompute_speed [--model PATH] [--frames 20] [--levels 3]
                                          [--batch-size 1] [--threads 2] [--result-name NAME]

Keyframes arrive one at a time in SLAM, so the default batch is 1. Uses the shipped model
(scenecode_graph/models/default.pt) when it exists, else an untrained model of the default
config (the same architecture, so the same time); the result says which. Writes
benchmarks/results/precompute_speed.json (<result-name>.json) and prints a markdown table row.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from networks import DEFAULT_MODEL, NetworkConfig, SceneCodeNet, load_model, precompute
from networks.toy_data import toy_frames
from scenecode_graph.errors import DataError, int_at_least
from scenecode_graph.geometry import PinholeCamera

from .common import add_result_name, machine_description, run_main, write_result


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
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.precompute_speed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=None, help="checkpoint (default: the shipped model)")
    p.add_argument("--frames", type=int_at_least(1), default=20, help="keyframes timed")
    p.add_argument("--levels", type=int_at_least(1), default=3, help="pyramid levels")
    p.add_argument("--batch-size", type=int_at_least(1), default=1)
    p.add_argument("--threads", type=int_at_least(1), default=2, help="torch threads")
    add_result_name(p, "precompute_speed")
    args = p.parse_args(argv)
    if args.frames < args.batch_size:  # measure() would time no batch at all
        p.error(f"--frames {args.frames} is fewer than --batch-size {args.batch_size}: not one "
                "batch to time")
    torch.set_num_threads(args.threads)
    if args.model or DEFAULT_MODEL.is_file():
        model, which = load_model(args.model), str(args.model or DEFAULT_MODEL)
    else:
        torch.manual_seed(0)
        model, which = SceneCodeNet(NetworkConfig()).eval(), "untrained default config"
    try:  # the pyramid's own check: every level but the last must halve evenly
        PinholeCamera.from_fov(model.config.width, model.config.height, 60.0).level(
            args.levels - 1)
    except DataError as exc:
        p.error(f"--levels {args.levels}: the model's {model.config.width}x"
                f"{model.config.height} input has no such pyramid ({exc})")
    res = measure(model, args.frames, args.levels, args.batch_size)
    cfg = model.config
    res.update(model=which, config=cfg.to_dict(), levels=args.levels,
               batch_size=args.batch_size, threads=args.threads)
    path = write_result(args.result_name, res)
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
