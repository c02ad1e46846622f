"""One entry point for every data source: ``open_source(kind, path, **options) -> FrameSource``
(``open_sequence``: the same, refusing a dataset root of several sequences).

kinds and their options:
  synthetic  path ignored (may be None); options go to ``synthetic.SyntheticSequence``
             (``seed=0``, ``num_frames=50``, ``width=256``, ``height=192``, ``baseline=...``,
             ``hold_out``, ``hfov_deg``)
  folder     a dataset root (``dataset.json``; ``sequence=NAME`` picks one, else all sequences
             chained) or one sequence folder (``camera.json``)
  tum        a TUM RGB-D sequence folder; ``max_dt=0.02``, ``camera=None``,
             ``depth_factor=5000``
  7scenes    a 7-Scenes sequence folder (``seq-XX``); ``camera=None``
  nyuv2      ``nyu_depth_v2_labeled.mat``; ``indices=None``, ``crop=VALID_CROP``, ``label_map=None``
  scenenet   a SceneNet RGB-D trajectory folder; ``side_file=None``, ``camera=None``
"""
from __future__ import annotations

import bisect
from pathlib import Path
from typing import Callable, Dict, Sequence

from ..errors import DataError
from .frame import Frame, FrameSource


class ConcatSource(FrameSource):
    """Several sources one after another (e.g. all sequences of a dataset)."""

    def __init__(self, sources: Sequence[FrameSource], name: str = "concat"):
        self.sources = list(sources)
        self.name = name
        if not self.sources:
            raise DataError("empty sequence: no sources", name)
        self.starts = [0]
        for s in self.sources:
            self.starts.append(self.starts[-1] + len(s))

    def __len__(self):
        return self.starts[-1]

    def _load(self, i: int) -> Frame:
        k = bisect.bisect_right(self.starts, i) - 1
        return self.sources[k][i - self.starts[k]]


def _folder(path, sequence=None):
    from .folder_format import FolderDataset, FolderSource
    path = Path(path)
    if (path / "dataset.json").is_file():
        ds = FolderDataset(path)
        if sequence is not None:
            return ds.sequence(sequence)
        return ConcatSource([ds.sequence(s) for s in ds.sequences], name=str(path))
    if (path / "camera.json").is_file():
        if sequence is not None:
            raise DataError("sequence= needs a dataset root, this is a sequence folder", path)
        return FolderSource(path)
    if not path.exists():
        raise DataError("no such folder", path)
    if not path.is_dir():
        raise DataError("is a file, not a dataset root or a sequence folder", path)
    raise DataError("neither a dataset root (dataset.json) nor a sequence folder "
                    "(camera.json)", path)


def _tum(path, **options):
    from .tum import TUMSource
    return TUMSource(path, **options)


def _seven_scenes(path, **options):
    from .seven_scenes import SevenScenesSource
    return SevenScenesSource(path, **options)


def _nyuv2(path, **options):
    from .nyuv2 import NYUv2Source
    return NYUv2Source(path, **options)


def _scenenet(path, **options):
    from .scenenet import SceneNetSource
    return SceneNetSource(path, **options)


def _synthetic(path=None, **options):
    from .synthetic import SyntheticSequence
    return SyntheticSequence(**options)


LOADERS: Dict[str, Callable[..., FrameSource]] = {
    "synthetic": _synthetic, "folder": _folder, "tum": _tum, "7scenes": _seven_scenes,
    "nyuv2": _nyuv2, "scenenet": _scenenet,
}


def cli_synthetic_options(dataset: str, path, given: Dict[str, object],
                          defaults: Dict[str, object],
                          kinds: Sequence[str] = tuple(LOADERS)) -> Dict[str, object]:
    """The command-line check shared by the CLIs that take ``--dataset`` and ``--path``:
    ``--path`` belongs to the other kinds, and the synthetic-only options (``given``: those the
    user passed, by option name without dashes) to synthetic, so that neither is dropped
    without a word (a ``--path`` left without ``--dataset folder`` would otherwise run the
    built-in room). ``kinds``: the datasets the command takes. Returns the synthetic options,
    ``defaults`` filled in ({} for other kinds)."""
    if dataset not in kinds:
        raise DataError(f"unknown --dataset {dataset!r}; known: {', '.join(kinds)}")
    given = {k: v for k, v in given.items() if v is not None}
    if dataset == "synthetic":
        if path is not None:
            raise DataError("--path is not used with --dataset synthetic (the default without "
                            f"--dataset): pass --dataset "
                            f"{'|'.join(k for k in kinds if k != 'synthetic')} with it", path)
        return {**defaults, **given}
    if path is None:
        raise DataError(f"--dataset {dataset} needs --path")
    if given:
        names = ", ".join("--" + k.replace("_", "-") for k in given)
        raise DataError(f"{names}: for --dataset synthetic only, not {dataset}")
    return {}


def open_source(kind: str, path=None, **options) -> FrameSource:
    """The FrameSource of ``kind`` at ``path`` (see the module docstring for the options)."""
    if kind not in LOADERS:
        raise DataError(f"unknown source kind {kind!r}; known: {', '.join(sorted(LOADERS))}")
    if kind != "synthetic" and path is None:
        raise DataError(f"source kind {kind!r} needs a path")
    try:
        return LOADERS[kind](path, **options)
    except TypeError as e:
        # A misspelt option should name the loader, not surface as a bare TypeError.
        if "unexpected keyword" in str(e):
            raise DataError(f"{kind}: {e}", path) from None
        raise


def open_sequence(kind: str, path=None, **options) -> FrameSource:
    """``open_source`` for what needs one continuous sequence (SLAM, label fusion): a folder
    dataset root is taken only if it holds a single sequence, since chaining its rooms would
    make one trajectory jump from room to room."""
    if kind == "folder" and path is not None and "sequence" not in options \
            and (Path(path) / "dataset.json").is_file():
        from .folder_format import FolderDataset
        dataset = FolderDataset(path)  # dataset.json is read once, here
        names = dataset.sequences
        if len(names) > 1:
            shown = ", ".join(names[:3]) + (", ..." if len(names) > 3 else "")
            raise DataError(f"a dataset root with {len(names)} sequences ({shown}): this needs "
                            f"one sequence; pass its folder, e.g. {Path(path) / names[0]}", path)
        if not options:  # (any other option goes to open_source, which checks it)
            return dataset.sequence(names[0])
    return open_source(kind, path, **options)
