"""Training throughput of the multitask CVAE (images/s, forward + backward + Adam step).

    python -m benchmarks.train_speed [--configs resnet_tiny:64 resnet18:64] [--width 128]
                                     [--height 96] [--batch-size 8] [--steps 10] [--threads 2]
                                     [--result-name NAME]

Each config is BACKBONE:DECODER_WIDTH. Reports the median and best step time over ``steps``
steps after two warm-up steps (the best is the figure least disturbed by other processes).
Writes benchmarks/results/train_speed.json (<result-name>.json) and prints a markdown table.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from networks.config import NetworkConfig, TrainConfig
from networks.data import TensorData
from networks.toy_data import toy_frames
from networks.training import Trainer
from scenecode_graph.errors import SceneCodeError, int_at_least

from .common import add_result_name, machine_description, run_main, write_result


def measure(backbone, decoder_width, width, height, batch, steps, code_size=32):
    data = TensorData.from_frames(toy_frames(batch * (steps + 2), width, height), width, height)
    tr = Trainer(NetworkConfig(backbone=backbone, decoder_width=decoder_width, width=width,
                               height=height, code_size=code_size),
                 TrainConfig(epochs=1, batch_size=batch), data)
    order = tr.epoch_order(0)
    times = []
    for s in range(steps + 2):
        t0 = time.perf_counter()
        tr.train_step(order[s * batch:(s + 1) * batch])
        if s >= 2:
            times.append(time.perf_counter() - t0)
    params = sum(p.numel() for p in tr.model.parameters())
    return {"images_per_s_median": batch / float(np.median(times)),
            "images_per_s_best": batch / float(np.min(times)), "params": params}


def config_spec(text: str):
    """An argparse type: BACKBONE:DECODER_WIDTH, e.g. resnet_tiny:64."""
    bb, sep, dw = text.partition(":")
    try:
        width = int(dw)
    except ValueError:
        width = 0
    if not sep or not bb or width < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected BACKBONE:DECODER_WIDTH, e.g. "
                                         "resnet_tiny:64 (a width >= 1)")
    return text


config_spec.__name__ = "BACKBONE:DECODER_WIDTH"


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.train_speed", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--configs", nargs="+", type=config_spec,
                   default=["resnet_tiny:32", "resnet_tiny:64", "resnet18:64"],
                   help="BACKBONE:DECODER_WIDTH, one or more")
    p.add_argument("--width", type=int_at_least(1), default=128)
    p.add_argument("--height", type=int_at_least(1), default=96)
    p.add_argument("--batch-size", type=int_at_least(1), default=8)
    p.add_argument("--steps", type=int_at_least(1), default=10, help="timed steps (after two "
                   "warm-up steps)")
    p.add_argument("--threads", type=int_at_least(1), default=2, help="torch threads")
    add_result_name(p, "train_speed")
    args = p.parse_args(argv)
    specs = [(spec, *spec.split(":")) for spec in args.configs]
    for spec, bb, dw in specs:  # an unknown backbone or a bad size: refused before any timing
        try:
            NetworkConfig(backbone=bb, decoder_width=int(dw), width=args.width,
                          height=args.height)
        except SceneCodeError as exc:
            p.error(f"--configs {spec} at --width {args.width} --height {args.height}: {exc}")
    torch.set_num_threads(args.threads)
    results = {}
    for spec, bb, dw in specs:
        results[spec] = measure(bb, int(dw), args.width, args.height, args.batch_size,
                                args.steps)
    path = write_result(args.result_name, {"width": args.width, "height": args.height,
                                        "batch_size": args.batch_size, "threads": args.threads,
                                        "results": results})
    print(f"wrote {path}")
    print("| backbone:decoder width | params | images/s (median, best) | size | machine |")
    print("|---|---|---|---|---|")
    for spec, r in results.items():
        print(f"| {spec} | {r['params'] / 1e6:.1f} M | {r['images_per_s_median']:.1f}, "
              f"{r['images_per_s_best']:.1f} | {args.width}x{args.height} | "
              f"{machine_description()} |")


if __name__ == "__main__":
    main()
