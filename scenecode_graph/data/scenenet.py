"""SceneNet RGB-D trajectories (McCormac et al., ICCV 2017) with a JSON side file.

A trajectory folder holds ``photo/N.jpg`` (colour), ``depth/N.png`` (uint16 millimetres, 0 =
invalid) and ``instance/N.png`` (uint16 instance ids), N = 0, 25, 50, ... The release keeps poses
and the instance -> class mapping in a protobuf whose ``.proto`` we do not parse; instead this
loader reads a side file, by default ``TRAJ/scenenet.json`` (convert the protobuf once with
SceneNet's own tools)::

    {
      "frames": [
        {"index": 0, "camera": [x, y, z], "lookat": [x, y, z], "timestamp": 0.0},
        {"index": 25,
         "shutter_open":  {"camera": [..], "lookat": [..], "timestamp": 0.5},
         "shutter_close": {"camera": [..], "lookat": [..], "timestamp": 0.52}},
        ...
      ],
      "instance_to_class": {"0": 0, "1": 12, "2": 5, ...}
    }

Assumptions, stated plainly:
  * poses are SceneNet's camera position and look-at point in a y-up world; the camera looks
    along ``lookat - camera`` with x = forward x up (right) and y down, exactly as
    pySceneNetRGBD's ``camera_to_world_with_pose``; a frame given with shutter open/close views
    uses the midpoint of the two (the image is rendered over the shutter interval);
  * ``instance_to_class`` maps every instance id that occurs in the instance images to an NYU13
    id (0..13, SceneNet's ``NYU_WNID_TO_CLASS`` order, which is this project's order); an id
    missing from it is an error, not "unknown";
  * SceneNet's depth is the **ray length** from the camera centre, not z; it is converted to z
    with ``z = r / |K^-1 [u, v, 1]|``;
  * intrinsics are SceneNet's 60 x 45 degree field of view at 320x240 (fx = 160 / tan 30 deg,
    fy = 120 / tan 22.5 deg, cx = 159.5, cy = 119.5 with the project's pixel-centre
    convention); images of another size get the same field of view.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from ..classes import NUM_CLASSES
from ..errors import DataError
from ..geometry import PinholeCamera, look_at
from . import image_io
from .frame import Frame, FrameSource

HFOV_DEG, VFOV_DEG = 60.0, 45.0
DEPTH_FACTOR = 1000.0
UP = (0.0, 1.0, 0.0)


def scenenet_camera(width: int = 320, height: int = 240) -> PinholeCamera:
    fx = 0.5 * width / np.tan(np.deg2rad(HFOV_DEG) / 2)
    fy = 0.5 * height / np.tan(np.deg2rad(VFOV_DEG) / 2)
    return PinholeCamera(fx, fy, (width - 1) / 2, (height - 1) / 2, width, height)


def ray_to_z(ray_depth: np.ndarray, camera: PinholeCamera) -> np.ndarray:
    """Convert ray length (distance to the camera centre) to z-depth."""
    norm = np.linalg.norm(camera.rays(), axis=-1)
    return (ray_depth / norm).astype(np.float32)


def _vec3(value, path, what):
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        v = None
    if v is None or v.shape != (3,) or not np.all(np.isfinite(v)):
        raise DataError(f"{what} must be three finite numbers, got {value!r}", path)
    return v


def _view(entry: dict, path, where):
    if "shutter_open" in entry:
        views = [entry["shutter_open"], entry.get("shutter_close", entry["shutter_open"])]
    else:
        views = [entry]
    cams, looks, stamps = [], [], []
    for v in views:
        if not isinstance(v, dict) or "camera" not in v or "lookat" not in v:
            raise DataError(f"{where}: needs 'camera' and 'lookat' (or shutter_open/close views "
                            f"with them)", path)
        cams.append(_vec3(v["camera"], path, f"{where} camera"))
        looks.append(_vec3(v["lookat"], path, f"{where} lookat"))
        stamp = v.get("timestamp", entry.get("timestamp", np.nan))
        try:
            stamps.append(float(stamp))
        except (TypeError, ValueError):
            raise DataError(f"{where}: timestamp must be a number, got {stamp!r}", path) from None
    cam, look = np.mean(cams, 0), np.mean(looks, 0)
    if np.linalg.norm(look - cam) < 1e-9:
        raise DataError(f"{where}: camera and lookat coincide", path)
    return look_at(cam, look, up=UP), float(np.mean(stamps))


class SceneNetSource(FrameSource):
    def __init__(self, traj_dir, side_file=None, camera: Optional[PinholeCamera] = None):
        self.dir = Path(traj_dir)
        self.name = str(self.dir)
        if not self.dir.is_dir():
            raise DataError("trajectory folder not found", self.dir)
        side = Path(side_file) if side_file is not None else self.dir / "scenenet.json"
        if not side.is_file():
            raise DataError("side file not found (poses and instance->class mapping; see "
                            "scenecode_graph/data/scenenet.py)", side)
        try:
            meta = json.loads(side.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DataError(f"invalid JSON ({getattr(e, 'msg', e)})", side,
                            getattr(e, "lineno", None)) from None
        frames = meta.get("frames") if isinstance(meta, dict) else None
        if not isinstance(frames, list):
            raise DataError("expected an object with a 'frames' list", side)
        if not frames:
            raise DataError("empty sequence: no frames", side)
        self.side = side
        self.camera = camera
        self.items = []
        for k, entry in enumerate(frames):
            where = f"frames[{k}]"
            if not isinstance(entry, dict) or not isinstance(entry.get("index"), int):
                raise DataError(f"{where}: needs an integer 'index'", side)
            pose, t = _view(entry, side, where)
            self.items.append((entry["index"], pose, float(entry["index"]) if np.isnan(t) else t))
        self.class_of = None
        if "instance_to_class" in meta:
            m = meta["instance_to_class"]
            if not isinstance(m, dict):
                raise DataError("'instance_to_class' must be an object", side)
            try:
                pairs = {int(a): int(b) for a, b in m.items()}
            except (TypeError, ValueError):
                raise DataError("'instance_to_class' keys and values must be integers",
                                side) from None
            bad = {a: b for a, b in pairs.items() if not 0 <= b <= NUM_CLASSES}
            if bad:
                raise DataError(f"instance_to_class values outside 0..{NUM_CLASSES}: "
                                f"{dict(list(bad.items())[:5])}", side)
            self.class_of = pairs

    def __len__(self):
        return len(self.items)

    def _load(self, i: int) -> Frame:
        n, pose, t = self.items[i]
        photo = self.dir / "photo" / f"{n}.jpg"
        rgb = image_io.read_rgb(photo)
        camera = self.camera or scenenet_camera(rgb.shape[1], rgb.shape[0])
        image_io.check_same_size(camera.shape, rgb, "colour image", photo,
                                 reference="the camera's size")
        depth = instances = labels = None
        dpath = self.dir / "depth" / f"{n}.png"
        if (self.dir / "depth").is_dir():
            ray = image_io.read_depth(dpath, DEPTH_FACTOR)
            image_io.check_same_size(rgb.shape, ray, "depth", dpath)
            depth = ray_to_z(ray, camera)
        ipath = self.dir / "instance" / f"{n}.png"
        if (self.dir / "instance").is_dir():
            instances = image_io.read_instances(ipath)
            image_io.check_same_size(rgb.shape, instances, "instance image", ipath)
            if self.class_of is not None:
                ids = np.unique(instances)
                missing = [int(x) for x in ids if int(x) not in self.class_of]
                if missing:
                    raise DataError(f"instance ids {missing[:10]} missing from instance_to_class "
                                    f"in {self.side}", ipath)
                lut = np.zeros(int(ids.max()) + 1, dtype=np.uint8)
                for x in ids:
                    lut[x] = self.class_of[int(x)]
                labels = lut[instances]
        return Frame(rgb=rgb, camera=camera, depth=depth, labels=labels, instances=instances,
                     pose=pose, timestamp=t, source=str(photo))
