"""The label-fusion benchmark's per-image results: one confusion matrix per reference image,
number of views and method, saved so that two runs on the same references (two models, two
settings) can be compared image by image later (``benchmarks.compare_label_fusion``).

The file is a compressed NumPy archive, written atomically, read without pickles:

* ``seed`` (references,): the seed of the scene each reference comes from; the bootstrap draws
  the references of a scene together;
* ``cm_<views>_<method>`` (references, 14, 14): the confusion matrices (rows: ground truth);
* ``meta``: a JSON string: format version, model, first seed, references, methods, config.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

from scenecode_graph.atomic import atomic_open
from scenecode_graph.errors import DataError
from scenecode_graph.metrics import N_IDS

FORMAT = "scenecode-graph label-fusion per-image 1"


def save_per_image(path, per_image, seeds, meta) -> Path:
    """Write ``per_image`` ({views: {method: [confusion matrix per reference]}}) with the scene
    seed of each reference and ``meta`` (JSON-able) to ``path`` atomically."""
    path = Path(path)
    seeds = np.asarray(seeds, np.int64)
    arrays = {"seed": seeds, "meta": np.array(json.dumps({"format": FORMAT, **meta}))}
    for n, by_method in per_image.items():
        for m, cms in by_method.items():
            if len(cms):
                stack = np.asarray(cms, np.int64)
                if stack.shape != (len(seeds), N_IDS, N_IDS):
                    raise DataError(f"{n} views, {m}: {stack.shape} confusion matrices "
                                    f"for {len(seeds)} references", path)
                arrays[f"cm_{n}_{m}"] = stack
    with atomic_open(path, "wb") as f:
        np.savez_compressed(f, **arrays)
    return path


def load_per_image(path):
    """(meta, seeds, {(views, method): stack}) of a file written by ``save_per_image``;
    DataError naming the file if it is missing, not such a file, or inconsistent."""
    path = Path(path)
    if not path.is_file():
        raise DataError("no such per-image file (benchmarks.label_fusion --per-image "
                        "writes one)", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile) as exc:
        raise DataError(f"not a NumPy archive ({exc})", path) from None
    try:
        meta = json.loads(str(arrays.pop("meta")))
        seeds = arrays.pop("seed")
    except (KeyError, ValueError) as exc:
        raise DataError(f"not a label-fusion per-image file (no meta or seed: "
                        f"{exc})", path) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise DataError(f"format {meta.get('format') if isinstance(meta, dict) else meta!r}"
                        f", expected {FORMAT!r}", path)
    stacks = {}
    for key, stack in arrays.items():
        parts = key.split("_", 2)
        if len(parts) != 3 or parts[0] != "cm" or not parts[1].isdigit():
            raise DataError(f"unexpected array {key!r}", path)
        _, n, m = parts
        if stack.shape != (len(seeds), N_IDS, N_IDS):
            raise DataError(f"{key} has shape {stack.shape}, expected "
                            f"({len(seeds)}, {N_IDS}, {N_IDS})", path)
        stacks[int(n), m] = stack
    if not stacks:
        raise DataError("holds no confusion matrices", path)
    return meta, seeds, stacks
