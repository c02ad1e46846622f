"""Paper Figure 4: reconstruction and zero-code accuracy against code size.

    python -m benchmarks.code_capacity [--sizes 0 8 16 32 64] [--epochs 4] [--num-frames 1500]
                                       [--result-name code_capacity]

For each code size, trains a model with the project's own training command and the paper's
losses (a reduced budget: see --epochs / --num-frames, recorded in the JSON) into
``runs/code_capacity/cs<K>`` (resumable: a finished size is not retrained), then evaluates on
held-out synthetic scenes (and the shipped model on the same frames, for reference): depth error
(proximity L1, depth abs-rel) and semantic pixel accuracy and mIoU for the discriminative
baseline (code size 0), zero-code predictions and encoded predictions (code from the
recognition models given the ground truth). Writes benchmarks/results/code_capacity.json and
code_capacity.png beside it (<result-name>.json and .png).
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from scenecode_graph.errors import finite_float, int_at_least

from . import common
from .common import BenchmarkError, add_result_name, run_main, save_figure, write_result

TEST_SCENE_OFFSET = 900_000  # held-out scenes 900000.. (not used by other benchmarks)


def test_frames(n: int, width: int, height: int, per_scene: int = 10):
    from scenecode_graph.data.synthetic import SyntheticSequence, held_out_seed
    out, s = [], 0
    while len(out) < n:
        out.extend(SyntheticSequence(seed=held_out_seed(TEST_SCENE_OFFSET + s),
                                     num_frames=min(per_scene, n - len(out)), width=width,
                                     height=height, baseline="large"))
        s += 1
    return out


def train(size: int, args) -> Path:
    """Train code size ``size`` into ``--runs``/cs<size>, or reuse the model a finished run
    there made with the same options (its ``done`` file records them); a finished run with
    other options is refused, not silently reported under the new ones."""
    from scenecode_graph.atomic import atomic_write_text
    out = Path(args.runs) / f"cs{size}"
    recipe = ["--code-size", str(size), "--epochs", str(args.epochs), "--num-frames",
              str(args.num_frames), "--kl-start-epoch", str(args.kl_start_epoch),
              "--kl-ramp-epochs", "1"]
    done = out / "done"
    if (out / "model.pt").is_file() and done.is_file():
        made_with = done.read_text().strip()
        if made_with != " ".join(recipe):
            raise BenchmarkError(f"{out} holds a model trained with other options "
                                 f"({made_with!r}, not {' '.join(recipe)!r}): give another "
                                 f"--runs, or remove {out} to train it again")
        return out
    cmd = [sys.executable, "-m", "scenecode_graph.train", "--out", str(out), *recipe,
           "--no-progress"]
    if (out / "checkpoint.pt").is_file():
        cmd.append("--resume")
    print(" ".join(cmd), flush=True)
    status = subprocess.run(cmd).returncode
    if status != 0:  # its own error is above; this names the step that stopped
        raise BenchmarkError(f"training code size {size} failed (exit status {status}): "
                             f"{' '.join(cmd)}")
    atomic_write_text(done, " ".join(recipe) + "\n")
    return out


def main(argv=None):
    return run_main(_main, argv)


def _main(argv):
    p = argparse.ArgumentParser(prog="python -m benchmarks.code_capacity", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sizes", type=int_at_least(0), nargs="+", default=[0, 8, 16, 32, 64],
                   help="code sizes (0: the discriminative baseline)")
    p.add_argument("--epochs", type=int_at_least(1), default=4)
    p.add_argument("--num-frames", type=int_at_least(1), default=1500)
    p.add_argument("--kl-start-epoch", type=finite_float(0.0), default=1.0)
    p.add_argument("--test-frames", type=int_at_least(1), default=300)
    p.add_argument("--runs", default="runs/code_capacity",
                   help="training runs, one folder per code size; a size trained there before "
                        "with the same options is reused, one trained otherwise is refused")
    add_result_name(p, "code_capacity", " and results/NAME.png")
    args = p.parse_args(argv)
    common.output_folder(args.runs, "--runs", create=False)
    from networks import load_model
    from networks.metrics import evaluate
    t0 = time.time()
    results, data = {}, None
    for size in args.sizes:
        model = load_model(train(size, args) / "model.pt")
        if data is None:
            data = test_frames(args.test_frames, model.config.width, model.config.height)
        results[str(size)] = evaluate(model, data)
        print(size, results[str(size)], flush=True)
    budget = {"epochs": args.epochs, "num_frames": args.num_frames,
              "kl_start_epoch": args.kl_start_epoch, "test_frames": args.test_frames,
              "zero_code_weight": 0.0}
    # the shipped model (full budget, zero-code loss) on the same test frames, for reference
    shipped = evaluate(load_model(), data)
    path = write_result(args.result_name, {**results, "shipped_model": shipped,
                                           "budget": budget, "seconds": time.time() - t0})
    plot(results, Path(common.RESULTS_DIR) / f"{args.result_name}.png")
    print(markdown_table(results))
    print(f"wrote {path}")


def markdown_table(results) -> str:
    lines = ["| code size | mode | depth abs-rel | proximity L1 | pixel acc. | mIoU |",
             "|---|---|---|---|---|---|"]
    for size, modes in results.items():
        for mode, r in modes.items():
            lines.append(f"| {size} | {mode} | {r['depth_abs_rel']:.4f} | {r['proximity_l1']:.4f} "
                         f"| {100 * r['pixel_acc']:.2f} | {100 * r['miou']:.2f} |")
    return "\n".join(lines)


def plot(results, path: Path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    sizes = sorted(int(s) for s in results if int(s) > 0)
    fig, axes = plt.subplots(1, 2, figsize=(8, 3))
    for ax, key, label in ((axes[0], "depth_abs_rel", "depth abs-rel (lower is better)"),
                           (axes[1], "miou", "mIoU (higher is better)")):
        for mode in ("zero_code", "encoded"):
            ax.plot(sizes, [results[str(s)][mode][key] for s in sizes], "o-", label=mode)
        if "0" in results:
            ax.axhline(results["0"]["discriminative"][key], color="k", ls="--",
                       label="discriminative (code 0)")
        ax.set_xscale("log", base=2)
        ax.set_xlabel("code size")
        ax.set_title(label, fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


if __name__ == "__main__":
    main()
