"""Shared helpers of the benchmark scripts: machine description, atomic JSON results, and the
command-line plumbing every benchmark's main() shares (errors, --result-name, output paths)."""
from __future__ import annotations

import argparse
import os
import platform
import sys
from pathlib import Path

from scenecode_graph.atomic import atomic_open, atomic_write_json
from scenecode_graph.errors import DataError, SceneCodeError, run_cli
from scenecode_graph.outputs import check_out_folder

RESULTS_DIR = Path(__file__).resolve().parent / "results"


class BenchmarkError(SceneCodeError):
    """A benchmark that cannot go on (a step it runs failed); the message says which."""


def run_main(body, argv=None):
    """Run a benchmark's ``body(argv)`` and return what it returns (a result for callers that
    use it). Bad input reaches the user as one ``error: ...`` line on stderr and exit status 2
    (``SystemExit(2)``, as argparse's own refusals): every SceneCodeError (a missing model, an
    out-of-range value, an unreadable result...) names its file or value. Ctrl-C and SIGTERM
    unwind as in the project's CLIs (``scenecode_graph.errors.run_cli``)."""
    returned = []

    def call(args):
        returned.append(body(args))
        return 0

    status = run_cli(call, argv)
    if status != 0:
        raise SystemExit(status)
    return returned[0]


def result_name(text: str) -> str:
    """An argparse type: the name of a result, results/<name>.json (a plain file name: no
    folder, so that a run never writes outside the results folder)."""
    if not text or text in (".", "..") or any(c in text for c in "/\\"):
        raise argparse.ArgumentTypeError(f"{text!r}: a plain name is needed (no folder), "
                                         "written as results/<name>.json")
    return text


result_name.__name__ = "result name"  # argparse: "invalid result name value"


def add_result_name(parser: argparse.ArgumentParser, default: str, extra: str = "") -> None:
    """``--result-name NAME`` (default ``default``): where the run writes results/NAME.json."""
    parser.add_argument("--result-name", type=result_name, default=default, metavar="NAME",
                        help=f"write results/NAME.json{extra} (default: {default}; give trial "
                             "runs another name, so that they leave the committed results alone)")


def output_folder(path, option: str, create: bool = True) -> Path:
    """``path`` as a folder for a run's files, made now (with ``create``), so that a bad
    ``option`` is refused before the work, not after: DataError naming the option and the
    path where it, or a folder above it, is a file, or it cannot be made."""
    path = check_out_folder(path, option=option)
    if create:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise DataError(f"{option}: cannot make the folder ({exc.strerror or exc})",
                            path) from None
    return path


def output_file(path, option: str) -> Path:
    """``path`` as a file a run will write: DataError naming the option where it is a folder or
    its folder cannot be made (checked before the work)."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{option}: a folder, not a file", path)
    output_folder(path.parent, f"{option}'s folder")
    return path


def machine_description() -> str:
    """One line naming the CPU, the core count and the Python/OS, e.g. for benchmark tables."""
    cpu = platform.processor() or platform.machine()
    try:  # the model name is more telling than the architecture where Linux exposes it
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return (f"{cpu}, {os.cpu_count()} cores, {platform.system()} {platform.release()}, "
            f"Python {platform.python_version()}")


def write_result(name: str, data: dict, results_dir: Path = None) -> Path:
    """Write ``data`` (plus "machine" and "command") to results/<name>.json atomically."""
    out_dir = Path(results_dir) if results_dir is not None else RESULTS_DIR
    return write_result_file(out_dir / f"{name}.json", data)


def write_result_file(path, data: dict) -> Path:
    """Write ``data`` (plus "machine" and "command") to the JSON file ``path`` atomically
    (strict JSON: a NaN is written as null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = dict(data)
    payload.setdefault("machine", machine_description())
    payload.setdefault("command", " ".join(["python -m", _module_name()] + sys.argv[1:]))
    return atomic_write_json(path, payload)


def save_figure(fig, path) -> Path:
    """Save a matplotlib figure atomically and close it."""
    import matplotlib.pyplot as plt
    path = Path(path)
    with atomic_open(path, "wb") as f:
        fig.savefig(f, format=path.suffix.lstrip(".") or "png", dpi=110)
    plt.close(fig)
    return path


def _module_name() -> str:
    """The ``-m`` module of the running script (argv[0] is its file path)."""
    main = sys.modules.get("__main__")
    spec = getattr(main, "__spec__", None)
    return spec.name if spec is not None and spec.name else sys.argv[0]
