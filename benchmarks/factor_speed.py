"""Speed of the dense factors: median linearize time vs the floor (one BLAS [J r]^T [J r]).

    python -m benchmarks.factor_speed [--repeats 7] [--out benchmarks/results/factor_speed.json]

For photometric / geometric / semantic factors at 256x192 and 128x96 (code size 32, 13 classes,
stride 1): ``linearize_ms`` is the median time of ``factor.linearize(values)`` with the cache
cleared (the whole path GTSAM takes: warp, Jacobians, chunked reduction, compression);
``floor_ms`` the median time of one BLAS product [J r]^T [J r] of the same full Jacobian
(N*m x (n+1)), i.e. what forming the normal equations costs at the least; ``ratio`` their ratio.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

import gtsam
import numpy as np

from factors import GeometricFactor, PhotometricFactor, SemanticFactor
from factors.scene import two_views
from scenecode_graph.errors import int_at_least
from scenecode_graph.keys import D, S, X

from .common import output_file, run_main, write_result_file

RESOLUTIONS = ((256, 192), (128, 96))
CODE, CLASSES = 32, 13


def make(kind, width, height):
    kf_a, kf_b, T_a, T_b = two_views(0, width, height, depth_code=CODE,
                                     semantic_code=CODE if kind == "semantic" else 0,
                                     classes=CLASSES)
    rng = np.random.default_rng(1)
    cd = 0.3 * rng.normal(size=CODE)
    if kind == "photometric":
        return PhotometricFactor(kf_a, kf_b, X(0), X(1), D(0)), [T_a, T_b, cd]
    if kind == "geometric":
        return (GeometricFactor(kf_a, kf_b, X(0), X(1), D(0), D(1)),
                [T_a, T_b, cd, 0.3 * rng.normal(size=CODE)])
    return (SemanticFactor(kf_a, kf_b, X(0), X(1), D(0), S(0), S(1)),
            [T_a, T_b, cd, 0.3 * rng.normal(size=CODE), 0.3 * rng.normal(size=CODE)])


def median_ms(fn, repeats):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * float(np.median(times))


def measure(kind, width, height, repeats):
    f, variables = make(kind, width, height)
    values = gtsam.Values()
    for k, x in zip(f.keys(), variables):
        values.insert(k, x)

    def linearize():
        f.residual._cache = None  # measure the work, not the cache
        f.linearize(values)

    lin_ms = median_ms(linearize, repeats)
    r, blocks, _ = f.linearize_arrays(*variables)
    Jr = np.hstack(blocks + [r[:, None]])
    del r, blocks
    floor_ms = median_ms(lambda: Jr.T @ Jr, repeats)
    return {"linearize_ms": round(lin_ms, 3), "floor_ms": round(floor_ms, 3),
            "ratio": round(lin_ms / floor_ms, 3), "rows": int(Jr.shape[0]),
            "dof": int(Jr.shape[1] - 1)}


DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "factor_speed.json"


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.factor_speed",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int_at_least(1), default=7,
                    help="timed linearisations per factor and resolution (after one warm-up)")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="the JSON file to write")
    args = ap.parse_args(argv)
    output_file(args.out, "--out")  # refused now, not after the measurements
    data = {}
    for kind in ("photometric", "geometric", "semantic"):
        data[kind] = {}
        for w, h in RESOLUTIONS:
            row = measure(kind, w, h, args.repeats)
            data[kind][f"{w}x{h}"] = row
            print(f"{kind:12s} {w}x{h}: linearize {row['linearize_ms']:9.2f} ms  floor "
                  f"{row['floor_ms']:9.2f} ms  ratio {row['ratio']:.2f}", flush=True)
    data["machine"] = {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                       "processor": platform.processor() or platform.machine(),
                       "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS", "default"),
                       "load_average_1min": round(os.getloadavg()[0], 2)}
    print("wrote", write_result_file(args.out, data))


if __name__ == "__main__":
    main()
