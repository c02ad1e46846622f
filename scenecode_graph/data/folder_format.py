"""The project's dataset folder format: a writer, a dataset reader and a per-sequence source.

Layout (format ``scenecode-folder``, version 1)::

    ROOT/
      dataset.json            {"format": "scenecode-folder", "version": 1,
                               "sequences": ["seq_000", "seq_001", ...]}
      seq_000/                one folder per sequence (a shard for training)
        camera.json           {"fx": .., "fy": .., "cx": .., "cy": .., "width": W, "height": H,
                               "depth_factor": 5000}
        rgb/000000.png        8-bit RGB, frames numbered 000000, 000001, ... without gaps
        depth/000000.png      uint16, metres = value / depth_factor (5000, as TUM: 0.2 mm steps,
                              at most 13.107 m); 0 = invalid           (optional)
        labels/000000.png     uint8 NYU13 ids 0..13, 0 = unknown       (optional)
        instances/000000.png  uint16 instance ids, 0 = none            (optional)
        poses.txt             one line per frame: ``index tx ty tz qx qy qz qw`` (T_world_cam,
                              Hamilton unit quaternion, metres); ``#`` lines are comments
                                                                       (optional)
        timestamps.txt        one line per frame: ``index seconds``    (optional; else the index)

* An optional modality is either present for every frame of a sequence or absent (its folder or
  file missing); a partial one is an error, not a silent gap.
* All frames of a sequence have the camera of ``camera.json`` (one size per sequence).
* Only sequences listed in ``dataset.json`` exist; folders starting with ``.`` are writes in
  progress (or interrupted ones) and are ignored. The next ``FolderWriter`` on the root
  removes those whose writer is gone, and puts back a sequence that an overwrite killed
  between its two renames left set aside.

``FolderWriter(root).write_sequence(name, frames, camera=None)`` writes a sequence into a hidden
temp folder inside ``root``, renames it into place when complete and then adds it to
``dataset.json`` (rewritten atomically under a file lock, so parallel writers of different
sequences are safe).
"""
from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterable, Iterator, List, Optional

import numpy as np

from ..errors import DataError
from ..geometry import PinholeCamera, pose_from_tum, pose_to_tum
from . import image_io
from .frame import Frame, FrameSource

FORMAT_NAME = "scenecode-folder"
FORMAT_VERSION = 1
DEPTH_FACTOR = 5000.0
MODALITIES = ("depth", "labels", "instances")
_INTRINSICS = ("fx", "fy", "cx", "cy", "width", "height")


def _frame_name(i: int) -> str:
    return f"{i:06d}.png"


def _read_json(path: Path) -> dict:
    if not path.is_file():
        raise DataError("file not found", path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        line = getattr(e, "lineno", None)
        raise DataError(f"invalid JSON ({getattr(e, 'msg', e)})", path, line) from None
    if not isinstance(data, dict):
        raise DataError("expected a JSON object", path)
    return data


def camera_to_json(camera: PinholeCamera, depth_factor: float = DEPTH_FACTOR) -> dict:
    return {"fx": float(camera.fx), "fy": float(camera.fy), "cx": float(camera.cx),
            "cy": float(camera.cy), "width": int(camera.width), "height": int(camera.height),
            "depth_factor": float(depth_factor)}


def read_camera_json(path: Path):
    """(PinholeCamera, depth_factor) from a camera.json."""
    data = _read_json(path)
    missing = [k for k in _INTRINSICS if k not in data]
    if missing:
        raise DataError(f"missing keys {missing}", path)
    try:
        w, h = data["width"], data["height"]
        if int(w) != w or int(h) != h:
            raise DataError(f"width/height must be integers, got {w}x{h}", path)
        cam = PinholeCamera(float(data["fx"]), float(data["fy"]), float(data["cx"]),
                            float(data["cy"]), int(w), int(h))
        factor = float(data.get("depth_factor", DEPTH_FACTOR))
    except DataError as e:
        if e.path is None:
            raise DataError(str(e), path) from None
        raise
    except (TypeError, ValueError) as e:
        raise DataError(f"bad intrinsics ({e})", path) from None
    if not np.isfinite(factor) or factor <= 0:
        raise DataError(f"depth_factor must be positive, got {factor}", path)
    return cam, factor


def _parse_indexed(path: Path, n: int, count: int) -> List[List[float]]:
    """Lines ``index v1 .. v_count`` for indices 0..n-1, each exactly once."""
    rows: List[Optional[List[float]]] = [None] * n
    for lineno, text in enumerate(image_io.read_text_lines(path), 1):
        text = text.strip()
        if not text or text.startswith("#"):
            continue
        fields = text.split()
        if len(fields) != count + 1:
            raise DataError(f"expected {count + 1} fields (index and {count} values), got "
                            f"{len(fields)}",
                            path, lineno)
        try:
            idx = int(fields[0])
        except ValueError:
            raise DataError(f"frame index {fields[0]!r} is not an integer", path, lineno) from None
        if not 0 <= idx < n:
            raise DataError(f"frame index {idx} outside 0..{n - 1}", path, lineno)
        if rows[idx] is not None:
            raise DataError(f"frame index {idx} appears twice", path, lineno)
        rows[idx] = image_io.parse_floats(fields[1:], path, lineno)
        rows[idx].append(lineno)
    missing = [i for i, r in enumerate(rows) if r is None]
    if missing:
        raise DataError(f"no line for frames {missing[:10]}{' ...' if len(missing) > 10 else ''}",
                        path)
    return rows  # type: ignore[return-value]


# below this median depth (metres) a frame was more likely stored in millimetres and read with
# the default factor 5000 (a room's 2-5 m read as 0.4-1 m) than taken this close up: a warning,
# since a close-up (a table top) is legitimate
MILLIMETRE_SUSPECT_M = 1.0


def _warn_if_millimetres(depth: np.ndarray, factor: float, path: Path) -> None:
    valid = depth[depth > 0]
    median = float(np.median(valid)) if valid.size else np.inf
    if factor != 1000 and median < MILLIMETRE_SUSPECT_M:
        import warnings
        warnings.warn(f"{path}: median depth {median:.2f} m with depth_factor "
                      f"{factor:g}: if this depth is in millimetres (Kinect, 7-Scenes, "
                      f"ScanNet), set \"depth_factor\": 1000 in camera.json", stacklevel=3)


class FolderSource(FrameSource):
    """One sequence folder of the project format (see the module docstring)."""

    def __init__(self, seq_dir):
        self.dir = Path(seq_dir)
        self.name = str(self.dir)
        if not self.dir.is_dir():
            raise DataError("sequence folder not found", self.dir)
        self.camera, self.depth_factor = read_camera_json(self.dir / "camera.json")
        rgb_dir = self.dir / "rgb"
        files = sorted(rgb_dir.glob("*.png")) if rgb_dir.is_dir() else []
        if not files:
            others = sorted(f.name for f in rgb_dir.iterdir()) if rgb_dir.is_dir() else []
            found = f" (found {', '.join(others[:3])}{', ...' if len(others) > 3 else ''})" \
                if others else ""
            raise DataError(f"empty sequence: no frames in rgb/, which should hold "
                            f"000000.png, 000001.png, ...{found}", self.dir)
        expected = [_frame_name(i) for i in range(len(files))]
        names = [f.name for f in files]
        if names != expected:
            bad = next(n for n, e in zip(names, expected) if n != e)
            raise DataError(f"frames must be numbered 000000.png.. without gaps; found {bad!r} "
                            f"where {expected[names.index(bad)]!r} was expected", rgb_dir)
        self.n = len(files)
        # A modality folder that exists must hold every frame (checked when a frame is read).
        self.modalities = tuple(m for m in MODALITIES if (self.dir / m).is_dir())
        self.poses = None
        if (self.dir / "poses.txt").is_file():
            path = self.dir / "poses.txt"
            self.poses = [pose_from_tum(r[:7], str(path), int(r[7]))
                          for r in _parse_indexed(path, self.n, 7)]
        self._depth_scale_checked = False  # once per sequence, at its first depth image
        self.timestamps = None
        if (self.dir / "timestamps.txt").is_file():
            self.timestamps = [r[0] for r in _parse_indexed(self.dir / "timestamps.txt", self.n, 1)]

    def __len__(self):
        return self.n

    def _load(self, i: int) -> Frame:
        name = _frame_name(i)
        rgb_path = self.dir / "rgb" / name
        rgb = image_io.read_rgb(rgb_path)
        image_io.check_same_size(self.camera.shape, rgb, "colour image", rgb_path,
                                 reference="the size in camera.json")
        out = {}
        for m in self.modalities:
            path = self.dir / m / name
            if m == "depth":
                arr = image_io.read_depth(path, self.depth_factor)
                if not self._depth_scale_checked:
                    self._depth_scale_checked = True
                    _warn_if_millimetres(arr, self.depth_factor, path)
            elif m == "labels":
                arr = image_io.read_labels(path)
            else:
                arr = image_io.read_instances(path)
            image_io.check_same_size(rgb.shape, arr, m, path)
            out[m] = arr
        return Frame(rgb=rgb, camera=self.camera, depth=out.get("depth"),
                     labels=out.get("labels"), instances=out.get("instances"),
                     pose=None if self.poses is None else self.poses[i],
                     timestamp=float(i) if self.timestamps is None else self.timestamps[i],
                     source=str(rgb_path))


class FolderDataset:
    """A dataset root: ``.sequences`` (names), ``.sequence(name)``, iteration over all frames."""

    def __init__(self, root):
        self.root = Path(root)
        meta_path = self.root / "dataset.json"
        meta = _read_json(meta_path)
        if meta.get("format") != FORMAT_NAME:
            raise DataError(f"format is {meta.get('format')!r}, expected {FORMAT_NAME!r}",
                            meta_path)
        if meta.get("version") != FORMAT_VERSION:
            raise DataError(f"unsupported version {meta.get('version')!r} "
                            f"(this reader knows {FORMAT_VERSION})", meta_path)
        seqs = meta.get("sequences")
        if not isinstance(seqs, list) or not all(isinstance(s, str) for s in seqs):
            raise DataError("'sequences' must be a list of folder names", meta_path)
        if not seqs:
            raise DataError("empty dataset: no sequences", meta_path)
        for s in seqs:
            if not (self.root / s).is_dir():
                raise DataError(f"sequence {s!r} is listed but its folder is missing", meta_path)
        self.sequences: List[str] = list(seqs)
        self.meta = meta

    def sequence(self, name: str) -> FolderSource:
        if name not in self.sequences:
            raise DataError(f"no sequence {name!r} (have {self.sequences[:5]}...)",
                            self.root / "dataset.json")
        return FolderSource(self.root / name)

    def __len__(self):
        return len(self.sequences)

    def __iter__(self) -> Iterator[Frame]:
        for s in self.sequences:
            yield from self.sequence(s)


def _host() -> str:
    """This machine's name as a staging folder carries it (letters, digits and '-')."""
    import re
    import socket
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname()) or "host"


def _process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this machine (one of another user's counts)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):
        return True
    return True


class FolderWriter:
    """Writes sequences into a dataset root (created if missing)."""

    def __init__(self, root, depth_factor: float = DEPTH_FACTOR):
        self.root = Path(root)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # e.g. a file of that name, or no permission
            raise DataError(f"cannot create the dataset folder ({exc.strerror or exc})",
                            self.root) from None
        self.depth_factor = float(depth_factor)
        # only in a dataset (a root without dataset.json holds nothing known to be a writer's)
        if (self.root / "dataset.json").is_file() and (
                any(self.root.glob(".*.partial")) or any(self.root.glob(".*.old"))):
            with self._locked():
                self._clean_up_stopped_writers()

    def _clean_up_stopped_writers(self) -> None:
        """(Under the dataset lock; only in a root that is a dataset of this format, and only
        for names of this writer's own making.) A writer killed outright (SIGKILL, a power
        cut) leaves its staging folder ``.NAME.hHOST-pidP.*.partial``: removed once process P
        of this host is gone (another host's, or one without that form, is left alone). An
        overwrite killed between its two renames leaves a listed sequence NAME as
        ``.NAME.<32 hex>.old``: put back if NAME is missing (with a warning), removed if NAME
        is in place. (Both renames run under the same lock, so a live writer is never caught
        between them.)"""
        import re
        import warnings
        try:
            listed = self._index()["sequences"]
        except DataError:
            return  # not a dataset of this format (refused when a sequence is written)
        for staging in self.root.glob(".*.partial"):
            match = re.search(r"\.h([A-Za-z0-9-]+)-pid([0-9]+)\.[^.]*\.partial$", staging.name)
            if staging.is_dir() and match and match.group(1) == _host() \
                    and not _process_alive(int(match.group(2))):
                shutil.rmtree(staging, ignore_errors=True)
        for old in self.root.glob(".*.old"):
            match = re.fullmatch(r"\.(.+)\.[0-9a-f]{32}\.old", old.name)
            if not (old.is_dir() and match and match.group(1) in listed):
                continue
            name = match.group(1)
            if (self.root / name).exists():
                shutil.rmtree(old, ignore_errors=True)
            else:
                os.replace(old, self.root / name)
                warnings.warn(f"{self.root / name}: an overwrite of this sequence was stopped "
                              f"before its new copy was in place; the old copy is put back")

    @contextmanager
    def _locked(self):
        with open(self.root / ".dataset.lock", "a+") as f:
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)

    def _index(self) -> dict:
        """The root's dataset.json (a new one if there is none), checked before any frame is
        written: a sequence is never put in place where it cannot be registered."""
        path = self.root / "dataset.json"
        if not path.is_file():
            return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "sequences": []}
        meta = _read_json(path)
        if not isinstance(meta, dict) or meta.get("format") != FORMAT_NAME:
            raise DataError(f"not a {FORMAT_NAME} dataset", path)
        seqs = meta.get("sequences")
        if not isinstance(seqs, list) or not all(isinstance(q, str) for q in seqs):
            raise DataError("'sequences' must be a list of folder names", path)
        return meta

    def register(self, name: str):
        """List sequence ``name`` (a folder already in place) in dataset.json, once. A sequence
        whose writer was stopped between putting the folder in place and this call is
        registered by calling it again (make_dataset's resume does)."""
        if not (self.root / name / "camera.json").is_file():
            raise DataError("cannot register a sequence without its folder and camera.json",
                            self.root / name)
        path = self.root / "dataset.json"
        with self._locked():
            meta = self._index()
            if name not in meta["sequences"]:
                meta["sequences"].append(name)
            image_io.write_text_atomic(path, json.dumps(meta, indent=2) + "\n")

    def write_sequence(self, name: str, frames: Iterable[Frame],
                       camera: Optional[PinholeCamera] = None, overwrite: bool = False) -> Path:
        """Write ``frames`` as sequence ``name``; returns the sequence folder."""
        if not name or "/" in name or name.startswith(".") or name in ("dataset.json",):
            raise DataError(f"invalid sequence name {name!r}")
        final = self.root / name
        if final.exists() and not overwrite:
            raise DataError("sequence already exists (pass overwrite=True to replace it)", final)
        self._index()
        # host and pid in its name tell a later writer whether this one still runs
        tmp = Path(tempfile.mkdtemp(prefix=f".{name}.h{_host()}-pid{os.getpid()}.",
                                    suffix=".partial", dir=str(self.root)))
        try:
            # mkdtemp makes it 0700: give the sequence a plain folder's mode (umask applied)
            umask = os.umask(0)
            os.umask(umask)
            os.chmod(tmp, 0o777 & ~umask)
            self._write_frames(tmp, name, frames, camera)
            with self._locked():  # never between the two renames: see _clean_up_stopped_writers
                if overwrite and final.exists():
                    trash = self.root / f".{name}.{uuid.uuid4().hex}.old"
                    os.replace(final, trash)
                    os.replace(tmp, final)
                    shutil.rmtree(trash, ignore_errors=True)
                else:
                    try:
                        os.replace(tmp, final)
                    except OSError as exc:  # a folder there now: another writer of that name
                        raise DataError(f"sequence was put in place by another writer while "
                                        f"this one wrote it ({exc.strerror or exc}); kept "
                                        f"theirs", final) from None
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        self.register(name)
        return final

    def _write_frames(self, out: Path, seq: str, frames: Iterable[Frame], camera):
        present = None
        poses, stamps = [], []
        n = 0
        for i, f in enumerate(frames):
            where = f"frame {i} ({f.source})"
            if camera is None:
                camera = f.camera
            if f.rgb.shape[:2] != camera.shape:
                raise DataError(f"{where}: size {f.rgb.shape[1]}x{f.rgb.shape[0]} differs from "
                                f"the sequence's {camera.width}x{camera.height}; all frames of "
                                f"a sequence must have one size")
            if f.camera != camera:
                raise DataError(f"{where}: camera {f.camera} differs from the sequence's "
                                f"{camera}; one camera per sequence")
            f.validate()
            have = {m: getattr(f, m) is not None for m in MODALITIES}
            have["poses"] = f.pose is not None
            if present is None:
                present = have
                for m in MODALITIES:
                    if have[m]:
                        (out / m).mkdir()
                (out / "rgb").mkdir()
            elif have != present:
                diff = [k for k in have if have[k] != present[k]]
                raise DataError(f"{where}: modalities {diff} present in some frames but not "
                                f"others; a modality is in every frame or in none")
            name = _frame_name(i)
            image_io.write_rgb(out / "rgb" / name, f.rgb)
            if f.depth is not None:
                image_io.write_depth_png(out / "depth" / name, f.depth, self.depth_factor)
            if f.labels is not None:
                image_io.write_labels(out / "labels" / name, f.labels)
            if f.instances is not None:
                image_io.write_instances(out / "instances" / name, f.instances)
            if f.pose is not None:
                poses.append(f"{i} " + " ".join(f"{v:.9g}" for v in pose_to_tum(f.pose)))
            stamps.append(f"{i} {f.timestamp:.9f}")
            n += 1
        if n == 0:
            raise DataError(f"empty sequence: no frames to write for sequence {seq!r}", self.root)
        image_io.write_text_atomic(out / "camera.json",
                                   json.dumps(camera_to_json(camera, self.depth_factor),
                                              indent=2) + "\n")
        if poses:
            image_io.write_text_atomic(out / "poses.txt", "# index tx ty tz qx qy qz qw "
                                       "(T_world_cam)\n" + "\n".join(poses) + "\n")
        image_io.write_text_atomic(out / "timestamps.txt",
                                   "# index seconds\n" + "\n".join(stamps) + "\n")
