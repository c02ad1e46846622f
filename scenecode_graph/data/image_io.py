"""Reading and writing colour images, depth maps, label and instance images, with clear errors.

Every loader goes through these functions so that a missing, corrupt or out-of-range file gives
a ``DataError`` naming the file, never a bare OpenCV ``None`` or a silently wrong array.

Depth files come in two kinds:
  * 16-bit integer PNGs (uint16; other integer types are refused): ``metres = value /
    depth_factor``; values listed in ``invalid`` (0 by default, 65535 for Kinect-style files)
    become 0 = invalid;
  * float files (``.npy``, or float32 TIFF read by OpenCV): already metres; NaN, infinite or
    negative values are refused, as they are not a documented "invalid" marker. OpenEXR files
    decode only where OpenCV was built with it and the environment sets
    ``OPENCV_IO_ENABLE_OPENEXR=1`` (opencv-python-headless 5.1 has no EXR codec): convert them
    to ``.npy`` or float TIFF.
Writers encode in memory and replace the target atomically (temp file in the same folder, then
``os.replace``), so a reader never sees half a file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Iterable, Optional, Union

import numpy as np

from ..classes import NUM_CLASSES
from ..atomic import atomic_write_bytes
from ..errors import DataError

PathLike = Union[str, Path]


def _cv2():
    import cv2
    return cv2


def _read_raw(path: PathLike, flags) -> np.ndarray:
    path = Path(path)
    if not path.is_file():
        raise DataError("is a folder, not an image file" if path.is_dir() else "file not found",
                        path)
    data = np.fromfile(str(path), dtype=np.uint8)
    img = _cv2().imdecode(data, flags) if data.size else None
    if img is None:
        if path.suffix.lower() == ".exr":
            raise DataError("cannot decode OpenEXR with this OpenCV (no EXR codec, or "
                            "OPENCV_IO_ENABLE_OPENEXR unset): convert it to .npy or float TIFF",
                            path)
        raise DataError("cannot decode image (corrupt or not an image file)", path)
    return img


def read_rgb(path: PathLike) -> np.ndarray:
    """Colour image (PNG, JPEG, ...) as HxWx3 float32 RGB in [0, 1]."""
    cv2 = _cv2()
    img = _read_raw(path, cv2.IMREAD_UNCHANGED)
    if img.ndim == 2:
        if img.dtype == np.uint16:  # what depth maps are; grey 16-bit cameras are rare
            import warnings
            warnings.warn(f"{path}: a 16-bit single-channel image, read as a grey colour "
                          "image: is it a depth map?", stacklevel=2)
        img = np.repeat(img[..., None], 3, axis=2)
    elif img.shape[2] == 4:
        img = img[..., :3]
    elif img.shape[2] != 3:
        raise DataError(f"colour image has {img.shape[2]} channels", path)
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(img.dtype)
    if scale is None:
        raise DataError(f"colour image has unsupported pixel type {img.dtype}", path)
    return (img[..., ::-1].astype(np.float32) / np.float32(scale))


def read_depth(path: PathLike, depth_factor: float = 5000.0,
               invalid: Iterable[int] = (0,)) -> np.ndarray:
    """Depth map in metres (HxW float32, 0 = invalid); see the module docstring for the kinds."""
    path = Path(path)
    if path.suffix.lower() == ".npy":
        if not path.is_file():
            raise DataError("file not found", path)
        try:
            raw = np.load(str(path), allow_pickle=False)
        except (ValueError, OSError) as e:
            raise DataError(f"cannot read depth array ({e})", path) from None
    else:
        cv2 = _cv2()
        raw = _read_raw(path, cv2.IMREAD_ANYDEPTH | cv2.IMREAD_UNCHANGED)
    if raw.ndim == 3 and raw.shape[2] == 1:
        raw = raw[..., 0]
    if raw.ndim != 2:
        raise DataError(f"depth must be a single-channel image, got shape {raw.shape}", path)
    if np.issubdtype(raw.dtype, np.floating):
        if np.isnan(raw).any():
            raise DataError("depth contains NaN", path)
        if np.isinf(raw).any():
            raise DataError("depth contains infinite values", path)
        if (raw < 0).any():
            raise DataError(f"depth contains negative values (min {raw.min():.3g})", path)
        return raw.astype(np.float32)
    if raw.dtype != np.uint16:
        # An 8-bit depth PNG is almost always a visualisation, not data: scaling it would be wrong.
        raise DataError(f"integer depth must be 16-bit (uint16), got {raw.dtype}", path)
    bad = np.isin(raw, np.asarray(list(invalid), dtype=np.int64))
    depth = raw.astype(np.float32) / np.float32(depth_factor)
    depth[bad] = 0.0
    return depth


def read_labels(path: PathLike, max_id: int = NUM_CLASSES) -> np.ndarray:
    """Single-channel label image as HxW uint8, refusing ids above ``max_id``."""
    raw = _read_raw(path, _cv2().IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise DataError(f"label image must be single-channel, got shape {raw.shape}", path)
    if not np.issubdtype(raw.dtype, np.integer):
        raise DataError(f"label image has non-integer pixel type {raw.dtype}", path)
    if raw.size and int(raw.max()) > max_id:
        found = np.unique(raw[raw > max_id])
        listed = ", ".join(str(int(v)) for v in found[:8]) + (" ..." if len(found) > 8 else "")
        raise DataError(f"label ids outside the class map 0..{max_id} (found {listed}): map "
                        f"your classes to these ids, and any other value (an 'ignore' 255, a "
                        f"class not among them) to 0, unknown", path)
    return raw.astype(np.uint8)


def read_instances(path: PathLike) -> np.ndarray:
    """Single-channel (uint8/uint16) instance image as HxW int32."""
    raw = _read_raw(path, _cv2().IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise DataError(f"instance image must be single-channel, got shape {raw.shape}", path)
    if not np.issubdtype(raw.dtype, np.integer):
        raise DataError(f"instance image has non-integer pixel type {raw.dtype}", path)
    return raw.astype(np.int32)


def check_same_size(image_shape, other: np.ndarray, what: str, path: PathLike,
                    reference: str = "its colour image"):
    """Refuse an image whose size differs from ``reference`` (by default the frame's colour
    image; for a colour image, the camera's size)."""
    h, w = image_shape[:2]
    if other.shape[:2] != (h, w):
        raise DataError(f"{what} is {other.shape[1]}x{other.shape[0]} but {reference} is "
                        f"{w}x{h}", path)


# -- writing ---------------------------------------------------------------------------------
def write_bytes_atomic(path: PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (``scenecode_graph.atomic``)."""
    return atomic_write_bytes(path, data)


def _write_png(path: PathLike, img: np.ndarray) -> Path:
    ok, buf = _cv2().imencode(".png", img)
    if not ok:
        raise DataError("cannot encode PNG", path)
    return write_bytes_atomic(path, buf.tobytes())


def write_rgb(path: PathLike, rgb: np.ndarray) -> Path:
    """HxWx3 float RGB in [0, 1] (or uint8) to an 8-bit PNG."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8:
        if not np.all(np.isfinite(rgb)):
            raise DataError("rgb contains NaN or infinite values", path)
        rgb = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    return _write_png(path, np.ascontiguousarray(rgb[..., ::-1]))


def write_depth_png(path: PathLike, depth: np.ndarray, depth_factor: float = 5000.0) -> Path:
    """HxW metres (0 = invalid) to a uint16 PNG of ``round(depth * depth_factor)``."""
    depth = np.asarray(depth, dtype=np.float64)
    if np.isnan(depth).any() or (depth < 0).any():
        raise DataError("depth to write contains NaN or negative values", path)
    q = np.rint(depth * depth_factor)
    if q.size and q.max() > 65535:
        raise DataError(f"depth {depth.max():.3f} m exceeds the uint16 range at depth factor "
                        f"{depth_factor} (max {65535 / depth_factor:.3f} m)", path)
    return _write_png(path, q.astype(np.uint16))


def write_labels(path: PathLike, labels: np.ndarray, max_id: int = NUM_CLASSES) -> Path:
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() > max_id):
        raise DataError(f"label ids outside 0..{max_id} (found {labels.min()}..{labels.max()})",
                        path)
    return _write_png(path, labels.astype(np.uint8))


def write_instances(path: PathLike, instances: np.ndarray) -> Path:
    instances = np.asarray(instances)
    if instances.size and (instances.min() < 0 or instances.max() > 65535):
        raise DataError(f"instance ids outside 0..65535 (found {instances.min()}.."
                        f"{instances.max()})", path)
    return _write_png(path, instances.astype(np.uint16))


def write_text_atomic(path: PathLike, text: str) -> Path:
    return write_bytes_atomic(path, text.encode("utf-8"))


def read_text_lines(path: PathLike) -> list:
    """Lines of a text file, raising DataError when it is missing or not text (a UTF-8 byte
    order mark, which some editors write, is dropped)."""
    path = Path(path)
    if not path.is_file():
        raise DataError("file not found", path)
    try:
        return path.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError as e:
        raise DataError(f"not a UTF-8 text file ({e.reason} at byte {e.start})", path) from None


def parse_floats(fields, path: PathLike, line: int, count: Optional[int] = None):
    """Fields of a text line as floats, naming the file and line when one is not a number."""
    if count is not None and len(fields) != count:
        raise DataError(f"expected {count} values, got {len(fields)}", path, line)
    try:
        vals = [float(x) for x in fields]
    except ValueError:
        raise DataError(f"not a number in {' '.join(fields)!r}", path, line) from None
    if not all(np.isfinite(vals)):
        raise DataError("NaN or infinite value", path, line)
    return vals
