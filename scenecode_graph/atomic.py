"""Atomic file writing, in one place for the whole project.

Data goes to a hidden temp file in the target's folder, is flushed to disk, and only then
replaces the target with ``os.replace`` (the folder is synced after it, so the new name survives
a power cut too, where the file system allows): an exception or a kill mid-write leaves the previous
file (or none) in place, never half a file; the temp file is removed on an exception (a killed
process can leave a hidden ``.NAME.*.tmp`` beside it). Written files get the mode an ordinary
``open()`` would give them.
"""
from __future__ import annotations

import json
import math
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator, Mapping, Tuple, Union

import numpy as np

PathLike = Union[str, Path]


def _read_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# mkstemp makes 0600 files; results get the mode an ordinary open() would give them
FILE_MODE = 0o666 & ~_read_umask()


def nearest_existing(path: PathLike) -> Path:
    """``path`` itself or the nearest folder above it that exists: what decides whether a
    file or folder there can be made (it must be a folder, and writable)."""
    path = Path(path)
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def make_temp_beside(path: Path) -> Tuple[int, str]:
    """A temp file (fd, name) in ``path``'s folder, hidden, with the usual file mode."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=str(path.parent))
    os.chmod(tmp, FILE_MODE)
    return fd, tmp


def _sync_folder(folder: Path) -> None:
    try:
        fd = os.open(str(folder), os.O_RDONLY)
    except OSError:  # a platform or file system without folder handles: rename only
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def replace_durably(tmp: PathLike, path: PathLike, synced: bool = False) -> Path:
    """Move a complete temp file onto ``path``: its data synced first (unless ``synced``),
    then ``os.replace``, then the folder synced."""
    if not synced:
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
    os.replace(tmp, path)
    _sync_folder(Path(path).parent)
    return Path(path)


# -- atomic writing ------------------------------------------------------------------------
@contextmanager
def atomic_open(path: PathLike, mode: str = "w") -> Iterator:
    """Open a temp file beside ``path`` for writing; it replaces ``path`` only on success."""
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open writes whole files: mode 'w' or 'wb', not {mode!r}")
    fd, tmp = make_temp_beside(Path(path))
    try:
        with os.fdopen(fd, mode, **({"encoding": "utf-8"} if mode == "w" else {})) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        replace_durably(tmp, path, synced=True)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: PathLike, data: bytes) -> Path:
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: PathLike, text: str) -> Path:
    with atomic_open(path, "w") as f:
        f.write(text)
    return Path(path)


def to_jsonable(obj):
    """numpy scalars/arrays to Python, NaN/inf to None, Paths to str (recursively)."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def atomic_write_json(path: PathLike, obj, indent: int = 2) -> Path:
    """JSON of ``obj`` (through ``to_jsonable``: strict JSON, NaN becomes null)."""
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False, sort_keys=False)
    return atomic_write_text(path, text + "\n")
