"""Shared helpers of the benchmark scripts: machine description and atomic JSON results."""
from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

from scenecode_graph.atomic import atomic_open, atomic_write_json

RESULTS_DIR = Path(__file__).resolve().parent / "results"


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
    out_dir.mkdir(parents=True, exist_ok=True)
    payload = dict(data)
    payload.setdefault("machine", machine_description())
    payload.setdefault("command", " ".join(["python -m", _module_name()] + sys.argv[1:]))
    return atomic_write_json(out_dir / f"{name}.json", payload)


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
