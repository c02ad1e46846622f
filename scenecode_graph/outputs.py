"""Result files, all written atomically: trajectories, depth / label / entropy PNGs, metrics.json.

Every writer goes through ``scenecode_graph.atomic`` (temp file beside the target, fsync,
``os.replace``): a kill mid-write leaves the previous file (or none), never half a file.

Formats
  * trajectory: TUM RGB-D, one line per pose ``timestamp tx ty tz qx qy qz qw`` (T_world_cam,
    metres, Hamilton unit quaternion), ``#`` comment header.
  * depth PNG: uint16, ``value = round(metres * 5000)`` (the TUM / dataset-folder depth factor:
    0.2 mm steps); 0 = invalid (also for NaN / non-positive input); depths beyond 13.107 m are
    clipped to 65535 so far predictions never abort a run.
  * labels: ``NAME.png`` uint8 raw ids 0..13 (0 = unknown) and ``NAME_colour.png`` coloured with
    ``classes.colourise``.
  * entropy / uncertainty PNGs: 8-bit RGB through a matplotlib colour map; entropy on the fixed
    range [0, log 13] nats so maps are comparable across keyframes and runs, depth standard
    deviation on [0, vmax] metres (default: the 99th percentile of the map).
  * metrics.json: exactly ``METRIC_KEYS``; null where unknown (or NaN).
"""
from __future__ import annotations

import math
import os
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, Iterator, List, Mapping, Optional, Sequence, Tuple

import gtsam
import numpy as np

from .classes import NUM_CLASSES, colourise
from .data import image_io
from .data.folder_format import DEPTH_FACTOR
from .errors import DataError
from .atomic import (FILE_MODE, PathLike, atomic_open, atomic_write_bytes, atomic_write_json,  # noqa: F401
                     atomic_write_text, make_temp_beside, nearest_existing, to_jsonable)
from .geometry import pose_from_tum, pose_to_tum

METRIC_KEYS = (
    "ate_rmse_m", "ate_rmse_sim3_m", "depth_abs_rel_zero_code", "depth_abs_rel_optimised",
    "miou_zero_code", "miou_fused", "frames_per_second",
    "final_refinement_seconds",  # null with run_sequence --no-final-refinement
)
MAX_ENTROPY = math.log(NUM_CLASSES)


def _png_bytes(img: np.ndarray, path: PathLike) -> bytes:
    import cv2
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise DataError("cannot encode PNG", path)
    return buf.tobytes()


# -- trajectories --------------------------------------------------------------------------
def write_tum_trajectory(path: PathLike, timestamps: Sequence[float],
                         poses: Sequence[gtsam.Pose3]) -> Path:
    """TUM trajectory file of T_world_cam poses (see the module docstring)."""
    if len(timestamps) != len(poses):
        raise DataError(f"{len(timestamps)} timestamps for {len(poses)} poses", path)
    lines = ["# timestamp tx ty tz qx qy qz qw (T_world_cam, metres)"]
    for t, pose in zip(timestamps, poses):
        row = pose_to_tum(pose)
        if not (np.isfinite(row).all() and math.isfinite(float(t))):
            raise DataError(f"pose at timestamp {t} is not finite", path)
        lines.append(f"{float(t):.6f} " + " ".join(f"{v:.9f}" for v in row))
    return atomic_write_text(path, "\n".join(lines) + "\n")


def read_tum_trajectory(path: PathLike) -> Tuple[np.ndarray, List[gtsam.Pose3]]:
    """Timestamps and poses of a TUM trajectory file; errors name the file and line."""
    stamps, poses = [], []
    for n, line in enumerate(image_io.read_text_lines(path), start=1):
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        vals = image_io.parse_floats(fields, path, n, count=8)
        stamps.append(vals[0])
        poses.append(pose_from_tum(vals[1:], str(path), n))
    return np.asarray(stamps, np.float64), poses


# -- images --------------------------------------------------------------------------------
def write_depth_png(path: PathLike, depth: np.ndarray, depth_factor: float = DEPTH_FACTOR) -> Path:
    """uint16 depth PNG, metres * depth_factor; invalid (NaN, <= 0) -> 0, far -> clipped."""
    d = np.asarray(depth, np.float64)
    if d.ndim != 2:
        raise DataError(f"depth must be HxW, got shape {d.shape}", path)
    q = np.where(np.isfinite(d) & (d > 0), np.rint(np.clip(d, 0, None) * depth_factor), 0)
    q = np.clip(np.nan_to_num(q, posinf=65535), 0, 65535).astype(np.uint16)
    return atomic_write_bytes(path, _png_bytes(q, path))


def write_label_pngs(path: PathLike, labels: np.ndarray) -> Tuple[Path, Path]:
    """Raw ids to ``path`` and their colours to ``<stem>_colour.png`` beside it."""
    path = Path(path)
    lab = np.asarray(labels)
    if lab.ndim != 2:
        raise DataError(f"labels must be HxW, got shape {lab.shape}", path)
    if lab.size and (lab.min() < 0 or lab.max() > NUM_CLASSES):
        raise DataError(f"label ids outside 0..{NUM_CLASSES} (found {lab.min()}..{lab.max()})",
                        path)
    colour_path = path.with_name(path.stem + "_colour.png")
    atomic_write_bytes(path, _png_bytes(lab.astype(np.uint8), path))
    atomic_write_bytes(colour_path, _png_bytes(colourise(lab)[..., ::-1], colour_path))
    return path, colour_path


def colour_map(values: np.ndarray, vmin: float, vmax: float, cmap: str = "viridis") -> np.ndarray:
    """HxW values to HxWx3 uint8 RGB on [vmin, vmax]; non-finite values are black."""
    import matplotlib
    v = np.asarray(values, np.float64)
    span = vmax - vmin if vmax > vmin else 1.0
    x = np.clip((np.nan_to_num(v, nan=vmin) - vmin) / span, 0, 1)
    rgb = (matplotlib.colormaps[cmap](x)[..., :3] * 255 + 0.5).astype(np.uint8)
    rgb[~np.isfinite(v)] = 0
    return rgb


def write_colour_mapped_png(path: PathLike, values: np.ndarray, vmin: float, vmax: float,
                            cmap: str = "viridis") -> Path:
    v = np.asarray(values)
    if v.ndim != 2:
        raise DataError(f"map must be HxW, got shape {v.shape}", path)
    return atomic_write_bytes(path, _png_bytes(colour_map(v, vmin, vmax, cmap)[..., ::-1], path))


def write_entropy_png(path: PathLike, entropy: np.ndarray, vmax: float = MAX_ENTROPY) -> Path:
    """Entropy in nats on [0, log 13] (pass vmax=1 for normalised entropy)."""
    return write_colour_mapped_png(path, entropy, 0.0, vmax, "magma")


def write_uncertainty_png(path: PathLike, depth_std: np.ndarray,
                          vmax: Optional[float] = None) -> Path:
    """Depth standard deviation (m) on [0, vmax]; vmax defaults to the 99th percentile."""
    s = np.asarray(depth_std, np.float64)
    if vmax is None:
        fin = s[np.isfinite(s)]
        vmax = float(np.percentile(fin, 99)) if fin.size else 1.0
    return write_colour_mapped_png(path, s, 0.0, vmax, "inferno")


def write_keyframe_pngs(out_dir: PathLike, kf_id: int, depth: Optional[np.ndarray] = None,
                        labels: Optional[np.ndarray] = None,
                        entropy: Optional[np.ndarray] = None,
                        depth_std: Optional[np.ndarray] = None) -> Dict[str, Path]:
    """A keyframe's maps as ``kf_NNNNNN_{depth,labels,labels_colour,entropy,depth_std}.png``."""
    out = Path(out_dir)
    stem = f"kf_{int(kf_id):06d}"
    written: Dict[str, Path] = {}
    if depth is not None:
        written["depth"] = write_depth_png(out / f"{stem}_depth.png", depth)
    if labels is not None:
        written["labels"], written["labels_colour"] = write_label_pngs(
            out / f"{stem}_labels.png", labels)
    if entropy is not None:
        written["entropy"] = write_entropy_png(out / f"{stem}_entropy.png", entropy)
    if depth_std is not None:
        written["depth_std"] = write_uncertainty_png(out / f"{stem}_depth_std.png", depth_std)
    return written


# -- metrics -------------------------------------------------------------------------------
def metrics_record(**values) -> Dict[str, Optional[float]]:
    """The metrics.json record: every key of METRIC_KEYS, null where not given or NaN."""
    unknown = sorted(set(values) - set(METRIC_KEYS))
    if unknown:
        raise DataError(f"unknown metrics {unknown}; "
                        f"metrics.json holds exactly {list(METRIC_KEYS)}")
    rec = {}
    for k in METRIC_KEYS:
        v = values.get(k)
        rec[k] = None if v is None or not math.isfinite(float(v)) else float(v)
    return rec


def write_metrics_json(path: PathLike, metrics: Mapping[str, Optional[float]]) -> Path:
    """metrics.json with exactly METRIC_KEYS (missing ones null, unknown ones refused)."""
    return atomic_write_json(path, metrics_record(**dict(metrics)))


def partial_recording_path(final: Path) -> Path:
    """Where an unfinished rerun recording meant for ``final`` is kept: FILE.partial.rrd
    (``rerun_log.RerunLogger``; ``run_sequence`` clears it with the rest of an earlier run)."""
    return final.with_name(final.stem + ".partial.rrd")


def check_out_folder(out: PathLike, subfolders: Sequence[str] = (),
                     option: str = "--out") -> Path:
    """``option`` (``--out``) as a folder: one that exists, or can be made (a DataError when
    it, or a folder above it, is a file), checked before a command does any work; likewise
    each of ``subfolders`` the command writes into."""
    out = Path(out)
    folder = nearest_existing(out)
    if not folder.is_dir():
        what = "is a file" if folder == out else f"cannot be made: {folder} is a file"
        raise DataError(f"{option} {what}, not a folder for the outputs", out)
    for name in subfolders:
        if (out / name).exists() and not (out / name).is_dir():
            raise DataError(f"is a file where the outputs' folder {name}/ goes", out / name)
    return out


def marker_name(command: str) -> str:
    """The file that marks a folder as ``command``'s outputs (``clear_previous_outputs``)."""
    return f".{command}"


def previous_outputs(out: Path, command: str, patterns: Sequence[str],
                     keep: Optional[PathLike] = None, ours=None, ours_hint: str = "") -> List[Path]:
    """The files an earlier run of ``command`` left in ``out``: those matching ``patterns``
    (globs relative to ``out``) and the temp files a killed run left of them. A folder holding
    such files but not ``command``'s marker (``.<command>``, written by
    ``clear_previous_outputs``; or ``ours(out)``, a run from before the markers, described by
    ``ours_hint``) did not get them from ``command``: DataError naming them, nothing touched.
    ``keep``: this run's own temp file, not listed."""
    from pathlib import PurePath
    found: List[Path] = []
    for pattern in patterns:
        where = PurePath(pattern)
        found += out.glob(pattern)
        found += (out / where.parent).glob(f".{where.name}.*.tmp")
    kept = Path(keep).resolve() if keep is not None else None
    found = [path for path in found if path.is_file() and path.resolve() != kept]
    marker = out / marker_name(command)
    if found and not marker.is_file() and not (ours is not None and ours(out)):
        names = ", ".join(str(path.relative_to(out)) for path in found[:3])
        raise DataError(f"holds {names}{' ...' if len(found) > 3 else ''}, which no {command} "
                        f"run wrote there (no {marker.name} marker{ours_hint}): choose another "
                        f"--out, or move those files away", out)
    return found


def summary_has(path: Path, keys: Sequence[str]) -> bool:
    """Whether the JSON file ``path`` is an object holding ``keys``: how a command knows its
    own summary from a run before the markers."""
    import json
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and all(k in data for k in keys)


def clear_previous_outputs(out: Path, command: str, patterns: Sequence[str], **kwargs) -> int:
    """Remove what ``previous_outputs`` finds, so that the folder never mixes two runs (new
    PNGs beside the last run's summary, which would look complete), then mark ``out`` as
    ``command``'s. Returns the count removed."""
    found = previous_outputs(out, command, patterns, **kwargs)
    for path in found:
        path.unlink()
    atomic_write_text(out / marker_name(command),
                      f"scenecode_graph.{command} writes this folder; the next run into it "
                      f"replaces its files\n")
    return len(found)


LOCK_NAME = ".scenecode_graph.lock"  # one per output folder, whichever command holds it


@contextmanager
def output_folder_lock(out: PathLike, command: str) -> Iterator[Path]:
    """Hold ``out/.scenecode_graph.lock`` (an exclusive flock; ``out`` is created) while a
    command works into ``out``: a second run into the same folder, of this command or of
    another, is refused with a DataError that names the folder, the command and the process,
    instead of the two interleaving their files.
    The kernel drops the lock when its holder dies, so a killed run never leaves the folder
    locked; the (empty) lock file stays, since removing it would let two runs lock two files.
    A folder that cannot be written is a DataError; one on a filesystem without flock (some
    network mounts) gets a warning and no lock."""
    import fcntl
    import warnings
    out = check_out_folder(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
        handle = open(out / LOCK_NAME, "a+")
    except OSError as exc:
        raise DataError(f"cannot write into this folder ({exc.strerror or exc})", out) from None
    with handle:
        locked = False
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
            locked = True
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise DataError(f"another run ({holder}) is writing into this folder; wait for "
                            f"it or choose another --out", out) from None
        except OSError as exc:
            warnings.warn(f"{out}: the folder cannot be locked ({exc.strerror or exc}); a "
                          f"second run into it would not be refused")
        if locked:
            handle.truncate(0)
            handle.write(f"{command}, pid {os.getpid()}")  # "a+": at 0 of the emptied file
            handle.flush()
        try:
            yield out
        finally:
            if locked:
                handle.truncate(0)
