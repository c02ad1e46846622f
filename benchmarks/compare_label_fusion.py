"""Compare two label-fusion runs on the same references, image by image.

    python -m benchmarks.compare_label_fusion A B [--result-name NAME] [--resamples 2000]
                                              [--drop-mismatched]
    python -m benchmarks.compare_label_fusion --pool A B [C ...] --result-name NAME

A and B are runs of ``python -m benchmarks.label_fusion --per-image`` (a result name, e.g.
``label_fusion_2000``, for results/<name>_per_image.npz, or the path of such a file) on the
same references: two models, or two settings. Two runs scored on separate sets of references
differ by the sets as well as by what changed (two sets of 2000 drawn alike have disagreed by
0.34-0.56 mIoU points in code fusion minus multiplication), so this pairs them: every bootstrap
resample draws the same scenes for both runs. For each number of views it reports B - A in mIoU
for every method both runs scored, and the contrasts the Table-2 target compares as a
difference of differences: (B's code - B's multiplication) - (A's code - A's multiplication).
Writes results/<name>.json (default compare_<A>_<B>) and prints the table. Runs whose ground
truth differs at a reference are refused; ``--drop-mismatched`` leaves those references out of
both runs instead and lists them under ``dropped`` (two machines' renderers can flip a few
boundary labels of a reference, and so its image).

With ``--pool``, the runs are instead one model and setting on disjoint references (e.g. two
sets of 2000, or one set scored in parts): they are joined into one set, and the run's own
comparisons (code - multiplication, ...; ``label_fusion.COMPARED``) are bootstrapped over all
of its scenes. Each run cycles the baselines (small, default, large) from its own first scene,
so parts give exactly what one longer run would where each part starts a multiple of three
scenes after the first; otherwise they are simply a larger set drawn the same way.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from scenecode_graph.errors import DataError
from scenecode_graph.metrics import mean_iou, paired_bootstrap_contrast

from . import common
from .common import result_name, run_main, write_result
from .label_fusion import bootstrap_table, paired_differences
from .per_image import load_per_image

# (x, y): how much more B's x gains over its y than A's x over its y
CONTRASTS = (("code", "multiplication"), ("code", "average"))
SUFFIX = "_per_image.npz"


def resolve(name: str) -> Path:
    """A name ending in .npz as the path it is (relative to the working folder), any other
    name as results/<name>_per_image.npz."""
    path = Path(name)
    return path if path.suffix == ".npz" else Path(common.RESULTS_DIR) / f"{name}{SUFFIX}"


def check_same_references(path_a, seeds_a, stacks_a, path_b, seeds_b, stacks_b,
                          drop_mismatched: bool = False) -> np.ndarray:
    """DataError unless both runs scored the same references: the same scene seeds, and in
    every reference the same number of ground-truth pixels of every class. With
    ``drop_mismatched``, references whose ground truth differs (another machine's renderer
    can flip a few boundary labels) are left out instead: returns the mask of those kept."""
    if len(seeds_a) != len(seeds_b):
        raise DataError(f"{path_a} holds {len(seeds_a)} references and {path_b} "
                        f"{len(seeds_b)}: compare runs on the same references")
    differ = np.flatnonzero(seeds_a != seeds_b)
    if len(differ):
        k = differ[0]
        raise DataError(f"reference {k} is from scene seed {seeds_a[k]} in {path_a} and "
                        f"{seeds_b[k]} in {path_b}: compare runs on the same references")
    truth_a, truth_b = stacks_a[1, "single"].sum(2), stacks_b[1, "single"].sum(2)
    mismatched = np.any(truth_a != truth_b, axis=1)
    differ = np.flatnonzero(mismatched)
    if len(differ) and (not drop_mismatched or len(differ) == len(seeds_a)):
        k = differ[0]
        hint = ("" if drop_mismatched else
                "; --drop-mismatched leaves such references out of the comparison")
        raise DataError(f"reference {k} (scene seed {seeds_a[k]}) has different ground truth "
                        f"in {path_a} and {path_b} (another resolution or renderer?)"
                        f"{' at every reference' if len(differ) == len(seeds_a) else ''}{hint}")
    return ~mismatched


def compare(path_a, path_b, resamples: int = 2000, drop_mismatched: bool = False) -> dict:
    """The comparison of two per-image files (see the module's docstring), as a dict.
    ``drop_mismatched``: see ``check_same_references``; the references left out are listed
    under ``dropped``."""
    meta_a, seeds_a, stacks_a = load_per_image(path_a)
    meta_b, seeds_b, stacks_b = load_per_image(path_b)
    for path, stacks in ((path_a, stacks_a), (path_b, stacks_b)):
        if (1, "single") not in stacks:
            raise DataError("has no single-view rows (every label_fusion run scores them)", path)
    kept = check_same_references(path_a, seeds_a, stacks_a, path_b, seeds_b, stacks_b,
                                 drop_mismatched)
    dropped = [{"reference": int(k), "scene_seed": int(seeds_a[k])}
               for k in np.flatnonzero(~kept)]
    seeds_a = seeds_a[kept]
    stacks_a = {key: stack[kept] for key, stack in stacks_a.items()}
    stacks_b = {key: stack[kept] for key, stack in stacks_b.items()}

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
            "dropped": dropped, "resamples": resamples, "views": views}


# config keys recorded since a session, with the value every run before it had: a run that
# lacks one is the same setting as a run that records its default
CONFIG_DEFAULTS = {"association_depth": "block_mean", "ray_length_as_depth": False,
                   "pose_noise": {"degrees": 0.0, "metres": 0.0}}


def _setting(meta: dict, key: str):
    value = meta.get(key)
    return {**CONFIG_DEFAULTS, **value} if key == "config" and isinstance(value, dict) else value


def pool(paths, resamples: int = 2000) -> dict:
    """One run's figures from per-image files of the same model and setting on disjoint
    references (see the module's docstring), as a dict."""
    loaded = [load_per_image(path) for path in paths]
    first_meta = loaded[0][0]
    for path, (meta, _, _) in zip(paths, loaded):
        for key in ("model", "config"):
            if _setting(meta, key) != _setting(first_meta, key):
                raise DataError(f"{key} is {meta.get(key)!r}, in {paths[0]} "
                                f"{first_meta.get(key)!r}: pool runs of one model and setting",
                                path)
    seen = {}
    for k, (path, (_, seeds, _)) in enumerate(zip(paths, loaded)):
        for seed in np.unique(seeds):  # the same file named twice is caught here too
            if seed in seen:
                raise DataError(f"scene seed {seed} is in {paths[seen[seed]]} and {path}: "
                                f"pooled runs must hold disjoint references")
            seen[seed] = k
    keys = set.intersection(*(set(stacks) for _, _, stacks in loaded))
    seeds = np.concatenate([s for _, s, _ in loaded])
    per_image = {n: {m: np.concatenate([stacks[n, m] for _, _, stacks in loaded])
                     for (k, m) in sorted(keys) if k == n} for n in range(1, 5)}
    table = {str(n): {m: 100 * mean_iou(cms.sum(0)) for m, cms in rows.items()}
             for n, rows in per_image.items()}
    return {"runs": [str(p) for p in paths], "model": first_meta.get("model"),
            "config": first_meta.get("config"), "references": int(len(seeds)),
            "scenes": int(len(np.unique(seeds))), "miou": table,
            "paired_bootstrap": paired_differences(per_image, seeds, resamples)}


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
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.compare_label_fusion",
                                description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("runs", nargs="+", metavar="RUN",
                   help="A and B (result names or *_per_image.npz files), on the same "
                        "references; with --pool, two or more runs on disjoint references")
    p.add_argument("--pool", action="store_true",
                   help="join runs of one model and setting on disjoint references into one "
                        "set and bootstrap its own comparisons")
    p.add_argument("--result-name", type=result_name, default=None,
                   help="results/<name>.json (default compare_<A>_<B>; needed with --pool)")
    p.add_argument("--resamples", type=int, default=2000, help="bootstrap resamples")
    p.add_argument("--drop-mismatched", action="store_true",
                   help="leave out, and list, the references whose ground truth differs "
                        "between A and B (runs rendered on two machines), instead of refusing")
    args = p.parse_args(argv)
    if args.resamples < 1:
        p.error("--resamples must be at least 1")
    if args.pool:
        if args.drop_mismatched:
            p.error("--drop-mismatched is for comparing two runs on the same references; "
                    "--pool joins runs on disjoint ones")
        if len(args.runs) < 2 or not args.result_name:
            p.error("--pool joins two or more runs into results/<--result-name>.json")
        try:
            result = pool([resolve(r) for r in args.runs], args.resamples)
        except DataError as exc:
            p.error(str(exc))
        path = write_result(args.result_name, result)
        print(bootstrap_table(result["paired_bootstrap"]))
        print(f"wrote {path}")
        return result
    if len(args.runs) != 2:
        p.error("compare two runs, A and B (or pool several with --pool)")
    path_a, path_b = (resolve(r) for r in args.runs)
    try:
        result = compare(path_a, path_b, args.resamples, args.drop_mismatched)
    except DataError as exc:
        p.error(str(exc))
    name = args.result_name or f"compare_{_stem(path_a)}_{_stem(path_b)}"
    path = write_result(name, result)
    print(markdown_table(result))
    if result["dropped"]:
        print(f"left out {len(result['dropped'])} references whose ground truth differs: "
              + ", ".join(f"{d['reference']} (seed {d['scene_seed']})" for d in result["dropped"]))
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
