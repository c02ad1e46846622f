"""Compare two label-fusion runs on the same references, image by image.

    python -m benchmarks.compare_label_fusion A B [--result-name NAME] [--resamples 2000]

A and B are runs of ``python -m benchmarks.label_fusion --per-image`` (a result name, e.g.
``label_fusion_2000``, for results/<name>_per_image.npz, or the path of such a file) on the
same references: two models, or two settings. Two runs scored on separate sets of references
differ by the sets as well as by what changed (two sets of 2000 drawn alike have disagreed by
0.3-0.55 mIoU points in code fusion minus multiplication), so this pairs them: every bootstrap
resample draws the same scenes for both runs. For each number of views it reports B - A in mIoU
for every method both runs scored, and the contrasts the Table-2 target compares as a
difference of differences: (B's code - B's multiplication) - (A's code - A's multiplication).
Writes results/<name>.json (default compare_<A>_<B>) and prints the table.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from scenecode_graph.errors import DataError
from scenecode_graph.metrics import mean_iou, paired_bootstrap_contrast

from . import common
from .common import write_result
from .per_image import load_per_image

# (x, y): how much more B's x gains over its y than A's x over its y
CONTRASTS = (("code", "multiplication"), ("code", "average"))
SUFFIX = "_per_image.npz"


def resolve(name: str) -> Path:
    """A name ending in .npz as the path it is (relative to the working folder), any other
    name as results/<name>_per_image.npz."""
    path = Path(name)
    return path if path.suffix == ".npz" else Path(common.RESULTS_DIR) / f"{name}{SUFFIX}"


def check_same_references(path_a, seeds_a, stacks_a, path_b, seeds_b, stacks_b) -> None:
    """DataError unless both runs scored the same references: the same scene seeds, and in
    every reference the same number of ground-truth pixels of every class."""
    if len(seeds_a) != len(seeds_b):
        raise DataError(f"{path_a} holds {len(seeds_a)} references and {path_b} "
                        f"{len(seeds_b)}: compare runs on the same references")
    differ = np.flatnonzero(seeds_a != seeds_b)
    if len(differ):
        k = differ[0]
        raise DataError(f"reference {k} is from scene seed {seeds_a[k]} in {path_a} and "
                        f"{seeds_b[k]} in {path_b}: compare runs on the same references")
    truth_a, truth_b = stacks_a[1, "single"].sum(2), stacks_b[1, "single"].sum(2)
    differ = np.flatnonzero(np.any(truth_a != truth_b, axis=1))
    if len(differ):
        k = differ[0]
        raise DataError(f"reference {k} (scene seed {seeds_a[k]}) has different ground truth "
                        f"in {path_a} and {path_b} (another resolution or renderer?)")


def compare(path_a, path_b, resamples: int = 2000) -> dict:
    """The comparison of two per-image files (see the module's docstring), as a dict."""
    meta_a, seeds_a, stacks_a = load_per_image(path_a)
    meta_b, seeds_b, stacks_b = load_per_image(path_b)
    for path, stacks in ((path_a, stacks_a), (path_b, stacks_b)):
        if (1, "single") not in stacks:
            raise DataError("has no single-view rows (every label_fusion run scores them)", path)
    check_same_references(path_a, seeds_a, stacks_a, path_b, seeds_b, stacks_b)

    def boot(stacks, weights):
        r = paired_bootstrap_contrast(stacks, weights, seeds_a, resamples)
        return {"miou_difference": 100 * r["difference"],
                "ci95": [100 * r["low"], 100 * r["high"]],
                "fraction_positive": r["fraction_positive"]}

    views = {}
    for n in range(1, 5):
        methods = [m for (k, m) in stacks_a if k == n and (n, m) in stacks_b]
        rows = {m: {"miou_a": 100 * mean_iou(stacks_a[n, m].sum(0)),
                    "miou_b": 100 * mean_iou(stacks_b[n, m].sum(0)),
                    **boot([stacks_a[n, m], stacks_b[n, m]], [-1.0, 1.0])} for m in methods}
        contrasts = {}
        for x, y in CONTRASTS:
            if x in methods and y in methods:
                contrasts[f"{x} - {y}"] = boot(
                    [stacks_b[n, x], stacks_b[n, y], stacks_a[n, x], stacks_a[n, y]],
                    [1.0, -1.0, -1.0, 1.0])
        views[str(n)] = {"methods": rows, "contrasts": contrasts}
    return {"a": {"file": str(path_a), **meta_a}, "b": {"file": str(path_b), **meta_b},
            "references": int(len(seeds_a)), "scenes": int(len(np.unique(seeds_a))),
            "resamples": resamples, "views": views}


def markdown_table(result) -> str:
    lines = ["| views | compared | A | B | B - A (points) | 95 % interval | resamples with B "
             "ahead |", "|---|---|---|---|---|---|---|"]

    def row(n, name, r, a="", b=""):
        lo, hi = r["ci95"]
        lines.append(f"| {n} | {name} | {a} | {b} | {r['miou_difference']:+.2f} | "
                     f"{lo:+.2f} .. {hi:+.2f} | {100 * r['fraction_positive']:.1f} % |")

    for n, v in result["views"].items():
        for m, r in v["methods"].items():
            row(n, m, r, f"{r['miou_a']:.2f}", f"{r['miou_b']:.2f}")
        for name, r in v["contrasts"].items():
            row(n, f"({name}) B - A", r)
    return "\n".join(lines)


def _stem(path: Path) -> str:
    name = path.name
    return name[:-len(SUFFIX)] if name.endswith(SUFFIX) else path.stem


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m benchmarks.compare_label_fusion",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("a", help="run A: a result name or a *_per_image.npz file")
    p.add_argument("b", help="run B, on the same references")
    p.add_argument("--result-name", default=None,
                   help="results/<name>.json (default compare_<A>_<B>)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    args = p.parse_args(argv)
    if args.resamples < 1:
        p.error("--resamples must be at least 1")
    path_a, path_b = resolve(args.a), resolve(args.b)
    try:
        result = compare(path_a, path_b, args.resamples)
    except DataError as exc:
        p.error(str(exc))
    name = args.result_name or f"compare_{_stem(path_a)}_{_stem(path_b)}"
    path = write_result(name, result)
    print(markdown_table(result))
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
