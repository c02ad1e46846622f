"""Microsoft 7-Scenes / KinectFusion-style sequence folders.

A sequence folder (e.g. ``chess/seq-01``) holds, per frame ``XXXXXX`` (six digits, sorted):
  * ``frame-XXXXXX.color.png`` or ``frame-XXXXXX.color.jpg``  colour image;
  * ``frame-XXXXXX.depth.png``  uint16 millimetres; 0 and 65535 are invalid (-> 0);
  * ``frame-XXXXXX.pose.txt``   4x4 camera-to-world matrix (T_world_cam), four lines of four
    numbers; a rotation that is not orthonormal is refused.
Depth and pose files are optional for the whole sequence (present for all frames or none).
Default intrinsics are fx = fy = 585, cx = 320, cy = 240 at 640x480: the dataset's cameras are
not calibrated, and its page gives these as the defaults KinectFusion used for the depth camera.
7-Scenes depth is not registered to colour (the two Kinect cameras differ), so using them for
the colour image as well is an approximation; pass a ``PinholeCamera`` to override.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import DataError
from ..geometry import PinholeCamera, pose_from_matrix
from . import image_io
from .frame import Frame, FrameSource

DEFAULT_CAMERA = PinholeCamera(585.0, 585.0, 320.0, 240.0, 640, 480)
DEPTH_FACTOR = 1000.0
INVALID_DEPTH = (0, 65535)
_COLOR = re.compile(r"^frame-(\d{6})\.color\.(png|jpg|jpeg)$", re.IGNORECASE)


def read_pose_matrix(path: Path):
    """4x4 camera-to-world text matrix to Pose3, naming the line of a malformed row."""
    rows = []
    for lineno, text in enumerate(image_io.read_text_lines(path), 1):
        if not text.strip():
            continue
        rows.append(image_io.parse_floats(text.split(), path, lineno, count=4))
        if len(rows) == 4:
            break
    if len(rows) != 4:
        raise DataError(f"expected 4 rows of 4 numbers, got {len(rows)}", path)
    M = np.array(rows)
    if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6):
        raise DataError(f"last row must be 0 0 0 1, got {M[3].tolist()}", path, 4)
    return pose_from_matrix(M, str(path))


class SevenScenesSource(FrameSource):
    def __init__(self, seq_dir, camera: Optional[PinholeCamera] = None):
        self.dir = Path(seq_dir)
        self.name = str(self.dir)
        if not self.dir.is_dir():
            raise DataError("sequence folder not found", self.dir)
        self.camera = camera or DEFAULT_CAMERA
        frames = {}
        for p in self.dir.iterdir():
            m = _COLOR.match(p.name)
            if m:
                if m.group(1) in frames:
                    raise DataError(f"frame {m.group(1)} has two colour images", p)
                frames[m.group(1)] = p
        if not frames:
            raise DataError("empty sequence: no frame-XXXXXX.color.png|jpg files", self.dir)
        self.ids = sorted(frames)
        self.color = [frames[k] for k in self.ids]
        self.has_depth = self._all_or_none("depth.png")
        self.has_pose = self._all_or_none("pose.txt")

    def _all_or_none(self, suffix: str) -> bool:
        exist = [(self.dir / f"frame-{k}.{suffix}").is_file() for k in self.ids]
        if any(exist) and not all(exist):
            k = self.ids[exist.index(False)]
            raise DataError(f"file not found (other frames have a .{suffix})",
                            self.dir / f"frame-{k}.{suffix}")
        return all(exist)

    def __len__(self):
        return len(self.ids)

    def _load(self, i: int) -> Frame:
        k = self.ids[i]
        rgb = image_io.read_rgb(self.color[i])
        image_io.check_same_size(self.camera.shape, rgb, "colour image", self.color[i],
                                 reference="the camera's size")
        depth = pose = None
        if self.has_depth:
            path = self.dir / f"frame-{k}.depth.png"
            depth = image_io.read_depth(path, DEPTH_FACTOR, INVALID_DEPTH)
            image_io.check_same_size(rgb.shape, depth, "depth", path)
        if self.has_pose:
            pose = read_pose_matrix(self.dir / f"frame-{k}.pose.txt")
        return Frame(rgb=rgb, camera=self.camera, depth=depth, pose=pose, timestamp=float(int(k)),
                     source=str(self.color[i]))
