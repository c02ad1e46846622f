"""Logging a run to rerun (rerun-sdk 0.41): frames, keyframes, point cloud, the factor graph.

``RerunLogger(target)`` with target
  * ``'save:FILE.rrd'``: record to a file. The stream goes to a hidden temp file beside it that
    replaces FILE.rrd on ``close()``, so an interrupted run never leaves half an .rrd there: a
    recording that is never closed (an exception, Ctrl-C) is kept at exit as
    FILE.partial.rrd, with a warning, and FILE.rrd stays as it was;
  * ``'spawn'``: start a viewer and stream to it;
  * ``'connect'`` or ``'connect:URL'``: stream to a running viewer (default
    ``rerun+http://127.0.0.1:9876/proxy``); a warning at the start says when no viewer answers;
  * ``None``: every method does nothing (the API can always be called).

Entities. ``world`` is the estimate's frame: SLAM puts its first keyframe at the identity, so
world is that camera's frame, x right, y down, z forward (declared RDF, so the viewer's "up" is
the first camera's up); the ground truth, which lives in the dataset's own world, is drawn
through the estimate of the first frame logged with both poses, f (``T_est(f) T_gt(f)^-1
T_gt(i)``; the ground truth of frames before f is not drawn), so the two strips start together
and can be compared by eye (the benchmarks' ATE aligns them properly)::

  /                                   AnnotationContext: the 13 classes' names and colours (static)
  world/camera                        Transform3D T_world_cam of the current frame    [frame]
  world/camera/image                  Pinhole, with .../rgb Image
  world/keyframes/kf_N                Transform3D of keyframe N (re-logged when optimised)
  world/keyframes/kf_N/image          Pinhole, with .../rgb Image, .../depth DepthImage (metres,
                                      back-projects in 3-D), .../labels SegmentationImage
  maps/kf_N/entropy                   Image, float32 nats (the values show on hover)
  maps/kf_N/depth_std                 DepthImage, float32 metres, colour-mapped
  world/trajectory/frames             LineStrips3D of camera centres as tracked (white)
  world/trajectory/optimised          ... following the map, re-drawn after each update (orange)
  world/trajectory/keyframes          ... of the keyframes (yellow)
  world/trajectory/ground_truth       ... of the ground truth where frames carry it (grey)
  world/points/rgb, world/points/class     a point cloud by image colour / by class
                                      (``log_point_cloud``; run_sequence does not call it: each
                                      keyframe's DepthImage is drawn back-projected in 3-D)
  factor_graph                        GraphNodes + GraphEdges (see ``log_graph``)
  factor_errors/NAME                  Scalars, one series per NAME  [optimiser_iteration]
                                      (run_sequence and two_view: STAGE/total and
                                      STAGE/KIND, each stage's error in all and by factor
                                      type, ``log_stage_errors``; fuse_labels: METHOD, each
                                      code-fusion solve's error)
  scalars/NAME                        Scalars (tracking quality, timings, ...)
  fusion/rgb, fusion/METHOD/labels    fuse_labels: the reference image, each method's labels
  fusion/METHOD/entropy               over it, and its entropy (``log_fused_labels``)

Timelines: ``frame`` (set by ``log_frame``/``set_frame``) and ``optimiser_iteration`` (set only
for the factor errors, then disabled again so frame data does not carry a stale iteration; one
counter over the run where ``log_factor_errors`` gets no iteration, as ``log_stage_errors``
logs, else the iteration given, as fuse_labels logs each solve's).

The factor graph is drawn as a bipartite graph, the usual factor-graph picture: rerun's
GraphEdges join exactly two nodes while a factor may join several variables, so each factor is
a node of its own (small, coloured by its type and labelled by it, with its error where
known, e.g. 'photometric 41.2'; its id, shown on hover, names its variables) with an edge to
each of its variables. Variables are the larger nodes 'x3', 'd3', 's3' (pose, depth code,
semantic code of keyframe 3), placed in rows by kind and in columns by keyframe index.
"""
from __future__ import annotations

import atexit
import os
import warnings
from pathlib import Path
from typing import Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

import gtsam
import numpy as np
import rerun as rr

from .atomic import nearest_existing, replace_durably
from .classes import CLASS_COLOURS, CLASS_NAMES
from .errors import DataError
from .geometry import PinholeCamera
from .keys import describe
from .outputs import make_temp_beside, partial_recording_path

FRAME = "frame"
IMAGE_PLANE_DISTANCE = 0.05  # metres
ITERATION = "optimiser_iteration"
_VAR_ROWS = {"x": 0, "d": 1, "s": 2}
_VAR_COLOURS = {"x": (66, 133, 244), "d": (52, 168, 83), "s": (251, 188, 5)}
_FACTOR_COLOURS = [(219, 68, 55), (171, 71, 188), (0, 172, 193), (255, 112, 67),
                   (124, 179, 66), (92, 107, 192), (141, 110, 99), (120, 144, 156)]

Node = Union[str, Tuple[str, str]]
# (factor id, factor type, variable ids), or with a 4th element: the factor's error, shown in
# its label
Factor = Union[Tuple[str, str, Sequence[str]], Tuple[str, str, Sequence[str], float]]


def _entity_path(name) -> str:
    """'geometry/total' -> entity parts 'geometry', 'total', each escaped ('joint photometric'
    stays one part)."""
    return "/".join(rr.escape_entity_path_part(p) for p in str(name).split("/") if p)


def _split_symbol(node_id: str) -> Tuple[str, int]:
    """'x3' -> ('x', 3); anything else -> ('?', -1)."""
    if len(node_id) > 1 and node_id[0].isalpha() and node_id[1:].isdigit():
        return node_id[0], int(node_id[1:])
    return "?", -1


def graph_elements(graph: gtsam.NonlinearFactorGraph,
                   factor_types: Optional[Sequence[str]] = None,
                   values: Optional[gtsam.Values] = None) -> Tuple[List[str], List[Factor]]:
    """Variables and factors of a gtsam graph in ``log_graph``'s form.

    ``factor_types[i]`` names factor i's type (CustomFactors all share one C++ class, so the
    builder that made them knows their type best); default: the factor's class name. A
    factor's id is its type and variables, e.g. 'photometric(x3,x5,d3)' (a pairwise dense
    factor's depth code is that of the keyframe it warps from), so the same factor keeps its
    id from one update's graph to the next; a second factor of the same type and variables
    gets '#2' appended (then the ids of such twins follow their order in the graph). With
    ``values`` each factor also carries its error there (gtsam's 0.5 |whitened r|^2, robust
    loss applied), which ``log_graph`` shows in its label; a factor with a variable that
    ``values`` lacks carries none (logging must not stop a run).
    """
    nodes: Dict[str, None] = {}
    factors: List[Factor] = []
    seen: Dict[str, int] = {}
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:  # removed factors leave a null slot
            continue
        names = [describe(k) for k in f.keys()]
        for n in names:
            nodes.setdefault(n)
        kind = factor_types[i] if factor_types is not None else type(f).__name__
        fid = f"{kind}({','.join(names)})"
        seen[fid] = seen.get(fid, 0) + 1
        if seen[fid] > 1:
            fid += f"#{seen[fid]}"
        known = values is not None and all(values.exists(k) for k in f.keys())
        factors.append((fid, kind, names, float(f.error(values))) if known else
                       (fid, kind, names))
    return list(nodes), factors


def read_rrd_entities(path: Union[str, Path]) -> Dict[str, set]:
    """Entity path -> component column names in a saved .rrd (for checks and tests)."""
    from rerun.chunk import RrdReader
    if not Path(path).is_file():
        raise DataError("file not found", path)
    out: Dict[str, set] = {}
    for chunk in RrdReader(str(path)).stream():
        cols = set(chunk.to_record_batch().schema.names)
        out.setdefault(chunk.entity_path, set()).update(cols)
    return out


def command_target(option: Optional[str], default_file: Union[str, Path]) -> Optional[str]:
    """A command's ``--rerun``: not given -> ``save:default_file`` (a recording beside the
    command's other outputs); ``off`` -> None (no recording); anything else as given."""
    if option is None:
        return f"save:{Path(default_file)}"
    return None if option == "off" else option


def parse_target(target: str) -> Tuple[str, Optional[str]]:
    """(``save``, file) | (``spawn``, None) | (``connect``, URL or None) from a target string;
    a DataError names a malformed one (callers can check before they start any work)."""
    if target.startswith("save:"):
        if not target[5:]:
            raise DataError(f"rerun target {target!r}: give a file, e.g. save:run.rrd")
        return "save", str(Path(target[5:]).expanduser())  # no shell expands '~' after 'save:'
    if target == "spawn":
        return "spawn", None
    if target == "connect" or target.startswith("connect:"):
        return "connect", target[8:] or None
    raise DataError(f"unknown rerun target {target!r}: use save:FILE.rrd, spawn, "
                    f"connect or connect:URL")


def is_recording(path: Path) -> bool:
    """Whether ``path`` starts as a rerun .rrd file does (its "RRF" magic)."""
    try:
        with open(path, "rb") as f:
            return f.read(3) == b"RRF"
    except OSError:
        return False


def viewer_executable() -> Optional[str]:
    """The rerun viewer that ``spawn`` starts: the one rerun-sdk installed beside this Python
    (found also when the virtual environment is not activated, e.g. ``.venv/bin/python -m
    ...``), else ``rerun`` on the PATH; None if there is none."""
    import shutil
    import sys
    beside = Path(sys.executable).parent / "rerun"
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    return shutil.which("rerun")


def _viewer_for(target: str) -> str:
    """``viewer_executable``, or a DataError naming the target when there is none."""
    viewer = viewer_executable()
    if viewer is None:
        raise DataError(f"rerun target {target!r}: no rerun viewer found (neither beside "
                        f"this Python nor on the PATH); use save:FILE.rrd and open it later")
    return viewer


def check_target(target: str, out: Optional[Union[str, Path]] = None,
                 outputs: Sequence[str] = (), command: Optional[str] = None) -> None:
    """``parse_target``; for spawn a viewer to start; for save a folder that exists or can be
    made, and no folder in the way of the file: a DataError before the caller starts any work
    or removes anything. ``outputs`` (fnmatch patterns relative to the ``command``'s ``out``
    folder: its other outputs) are refused as the file too, and so are the folder's lock and
    the command's marker: the recording is moved into place when the run ends, so it would
    replace one of them."""
    kind, where = parse_target(target)
    if kind == "spawn":
        _viewer_for(target)
    if kind != "save":
        return
    final = Path(where)
    if out is not None:
        _check_not_an_output(target, final, Path(out), outputs, command)
    if final.is_dir():
        raise DataError(f"rerun target {target!r}: {final} is a folder, not a file")
    if final.is_file() and final.stat().st_size and not is_recording(final):
        raise DataError(f"rerun target {target!r}: {final} exists and is not a rerun "
                        f"recording; it would be replaced: choose another file, or move it")
    folder = nearest_existing(final.parent)
    if not folder.is_dir() or not os.access(folder, os.W_OK | os.X_OK):
        raise DataError(f"rerun target {target!r}: cannot write into {final.parent} "
                        f"({folder} is {'not a folder' if not folder.is_dir() else 'read-only'})")


def _check_not_an_output(target: str, final: Path, out: Path, outputs: Sequence[str],
                         command: Optional[str]) -> None:
    from fnmatch import fnmatchcase
    from .outputs import LOCK_NAME, marker_name
    try:  # the file itself is what is replaced, not what a link there points to
        inside = (final.parent.resolve() / final.name).relative_to(out.resolve()).as_posix()
    except ValueError:
        return  # not in the command's folder
    reserved = (*outputs, LOCK_NAME) + ((marker_name(command),) if command else ())
    for pattern in reserved:
        if fnmatchcase(inside, pattern):
            raise DataError(f"rerun target {target!r}: {final} is one of this command's own "
                            f"outputs in {out} ({pattern}); the recording would replace it: "
                            f"choose another file, e.g. save:{out / 'recording.rrd'}")


DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"


def viewer_reachable(url: Optional[str], timeout: float = 1.0) -> bool:
    """Whether anything accepts a TCP connection at the viewer URL's host and port (default
    ``DEFAULT_VIEWER_URL``): rerun's connect returns at once and only fails when the run ends,
    so this lets a run say at its start that nobody is listening."""
    import socket
    from urllib.parse import urlsplit
    parts = urlsplit(url or DEFAULT_VIEWER_URL)
    try:
        port = parts.port or (443 if parts.scheme.endswith("https") else 9876)
        with socket.create_connection((parts.hostname or "127.0.0.1", port), timeout=timeout):
            return True
    except (OSError, ValueError):
        return False


SPAWN_WAIT_S = 5.0  # how long a spawned viewer may take to answer


def _wait_for_viewer(seconds: float) -> bool:
    """Whether the viewer at ``DEFAULT_VIEWER_URL`` answers within ``seconds``."""
    import time
    end = time.monotonic() + seconds
    while True:
        if viewer_reachable(None, timeout=0.5):
            return True
        if time.monotonic() >= end:
            return False
        time.sleep(0.2)


class RerunLogger:
    """See the module docstring. All methods are no-ops when the target is None."""

    def __init__(self, target: Optional[str], app_id: str = "scenecode_graph",
                 recording_id: Optional[str] = None):
        self.target = target
        self.rec: Optional[rr.RecordingStream] = None
        self._final: Optional[Path] = None
        self._intended: Optional[Path] = None  # a save target's file, before any fallback
        self._tmp: Optional[str] = None
        self._iteration = -1
        self._traj: Dict[str, List[np.ndarray]] = {"frames": [], "ground_truth": []}
        self._gt_to_world: Optional[gtsam.Pose3] = None  # T_est(0) T_gt(0)^-1, at the first
        # frame that has both
        self._kf_pos: Dict[int, np.ndarray] = {}
        # what does not change is logged once, not with every frame or map update (the size
        # of the recording): the camera's Pinhole until it changes, each keyframe's image
        self._pinholes: Dict[str, PinholeCamera] = {}
        self._kf_images: set = set()
        self._fusion_image = False  # label fusion's reference image (log_fused_labels)
        self._factor_colour: Dict[str, Tuple[int, int, int]] = {}
        if target is None:
            return
        kind, where = parse_target(target)
        rec = rr.RecordingStream(app_id, recording_id=recording_id)
        if kind == "save":
            final = Path(where)
            try:
                fd, self._tmp = make_temp_beside(final)
            except OSError as exc:
                raise DataError(f"rerun target {target!r}: cannot write beside {final} "
                                f"({exc})") from None
            os.close(fd)
            self._final = self._intended = final
            rec.save(self._tmp)
        elif kind == "spawn":
            viewer = _viewer_for(target)
            try:
                # on DEFAULT_VIEWER_URL's port, where the wait below and the connect look
                from urllib.parse import urlsplit
                rr.spawn(executable_path=viewer, recording=rec, connect=False,
                         port=urlsplit(DEFAULT_VIEWER_URL).port)
            except RuntimeError as exc:
                raise DataError(f"rerun target {target!r}: could not start the viewer "
                                f"{viewer} ({exc})") from None
            # a viewer that starts and exits at once (no display) raises nothing: without
            # this the run went on, and its recording was lost when it ended
            if not _wait_for_viewer(SPAWN_WAIT_S):
                raise DataError(f"rerun target {target!r}: the viewer {viewer} started but "
                                f"does not answer at {DEFAULT_VIEWER_URL} after {SPAWN_WAIT_S:g} "
                                f"s (it may have exited: a viewer needs a display); use "
                                f"save:FILE.rrd and open it later")
            rec.connect_grpc(DEFAULT_VIEWER_URL)
        else:
            if not viewer_reachable(where):
                warnings.warn(f"rerun target {target!r}: no viewer answers at "
                              f"{where or DEFAULT_VIEWER_URL} (start one with `rerun`); the run "
                              f"goes on, and its recording is lost unless a viewer starts")
            rec.connect_grpc(where)
        self.rec = rec
        rec.log("/", rr.AnnotationContext(
            [rr.AnnotationInfo(id=i, label=name, color=tuple(int(c) for c in CLASS_COLOURS[i]))
             for i, name in enumerate(CLASS_NAMES)]), static=True)
        rec.log("world", rr.ViewCoordinates.RDF, static=True)  # the first camera's axes
        atexit.register(self._close_unfinished)

    @property
    def enabled(self) -> bool:
        return self.rec is not None

    @property
    def temp_file(self) -> Optional[str]:
        """A save target's recording while it is written (moved into place by ``close``)."""
        return self._tmp

    # -- time --------------------------------------------------------------------------------
    def set_frame(self, index: int) -> None:
        if self.rec is not None:
            self.rec.set_time(FRAME, sequence=int(index))

    # -- cameras and images -----------------------------------------------------------------
    def _log_pose(self, path: str, pose: gtsam.Pose3) -> None:
        self.rec.log(path, rr.Transform3D(translation=np.asarray(pose.translation(), float),
                                          mat3x3=pose.rotation().matrix()))

    def _log_pinhole(self, path: str, camera: PinholeCamera) -> None:
        if self._pinholes.get(path) == camera:
            return
        self._pinholes[path] = camera
        # the frustum drawn 5 cm deep: rerun's 1 m default hides keyframes ~10 cm apart
        self.rec.log(path, rr.Pinhole(image_from_camera=camera.K, width=int(camera.width),
                                      height=int(camera.height),
                                      image_plane_distance=IMAGE_PLANE_DISTANCE))

    @staticmethod
    def _rgb8(rgb: np.ndarray) -> np.ndarray:
        rgb = np.asarray(rgb)
        if rgb.dtype == np.uint8:
            return rgb
        return (np.clip(np.nan_to_num(rgb), 0, 1) * 255 + 0.5).astype(np.uint8)

    def _log_strip(self, name: str, points: List[np.ndarray], colour) -> None:
        if len(points) >= 2:
            self.rec.log(f"world/trajectory/{name}",
                         rr.LineStrips3D([np.asarray(points)], colors=[colour], radii=[0.005]))

    def log_trajectory(self, name: str, poses: List[gtsam.Pose3],
                       colour=(255, 120, 0)) -> None:
        """A whole trajectory at the current time, replacing the previous one of that name
        (e.g. the map-following trajectory, re-logged whenever mapping moves keyframes)."""
        if self.rec is None:
            return
        self._log_strip(name, [np.asarray(p.translation(), float) for p in poses], colour)

    def log_frame(self, index: int, frame, pose: Optional[gtsam.Pose3]) -> None:
        """A tracked frame: image, estimated pose T_world_cam, ground-truth trajectory if known."""
        if self.rec is None:
            return
        self.set_frame(index)
        if pose is not None:
            self._log_pose("world/camera", pose)
            self._traj["frames"].append(np.asarray(pose.translation(), float))
            self._log_strip("frames", self._traj["frames"], (255, 255, 255))
        self._log_pinhole("world/camera/image", frame.camera)
        self.rec.log("world/camera/image/rgb", rr.Image(self._rgb8(frame.rgb)))
        gt = getattr(frame, "pose", None)
        if gt is not None:
            if self._gt_to_world is None and pose is not None:
                self._gt_to_world = pose.compose(gt.inverse())
            if self._gt_to_world is not None:
                self._traj["ground_truth"].append(
                    np.asarray(self._gt_to_world.compose(gt).translation(), float))
                self._log_strip("ground_truth", self._traj["ground_truth"], (128, 128, 128))

    def log_keyframe(self, kf_id: int, rgb: np.ndarray, camera: PinholeCamera,
                     pose: gtsam.Pose3, depth: Optional[np.ndarray] = None,
                     labels: Optional[np.ndarray] = None, entropy: Optional[np.ndarray] = None,
                     depth_std: Optional[np.ndarray] = None) -> None:
        """A keyframe's image, pose and maps (call again after optimisation to update its pose
        and maps; its image is logged the first time only)."""
        if self.rec is None:
            return
        base = f"world/keyframes/kf_{int(kf_id)}"
        self.log_keyframe_pose(kf_id, pose)
        self._log_pinhole(f"{base}/image", camera)
        if int(kf_id) not in self._kf_images:  # a keyframe's image never changes
            self._kf_images.add(int(kf_id))
            self.rec.log(f"{base}/image/rgb", rr.Image(self._rgb8(rgb)))
        if depth is not None:
            d = np.asarray(depth, np.float32)
            d = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
            self.rec.log(f"{base}/image/depth", rr.DepthImage(d, meter=1.0))
        if labels is not None:
            self.rec.log(f"{base}/image/labels",
                         rr.SegmentationImage(np.asarray(labels, np.uint8), opacity=0.5))
        # the values themselves (readable on hover), not colour-mapped pictures like the PNGs
        if entropy is not None:
            self.rec.log(f"maps/kf_{int(kf_id)}/entropy",
                         rr.Image(np.asarray(entropy, np.float32), color_model="L"))
        if depth_std is not None:
            s = np.asarray(depth_std, np.float32)
            self.rec.log(f"maps/kf_{int(kf_id)}/depth_std",
                         rr.DepthImage(np.where(np.isfinite(s), s, 0).astype(np.float32),
                                       meter=1.0, colormap="inferno"))

    def log_fused_labels(self, method: str, rgb: np.ndarray, labels: np.ndarray,
                         entropy: np.ndarray) -> None:
        """A label-fusion method's result in the reference view: ``fusion/rgb`` (the reference
        image, logged once), ``fusion/METHOD/labels`` (class ids 1..13) drawn over it, and
        ``fusion/METHOD/entropy`` (float32 nats, the values on hover)."""
        if self.rec is None:
            return
        if not self._fusion_image:
            self.rec.log("fusion/rgb", rr.Image(self._rgb8(rgb)))
            self._fusion_image = True
        name = _entity_path(method)
        self.rec.log(f"fusion/{name}/labels",
                     rr.SegmentationImage(np.asarray(labels, np.uint8), opacity=0.5))
        self.rec.log(f"fusion/{name}/entropy",
                     rr.Image(np.asarray(entropy, np.float32), color_model="L"))

    def log_keyframe_pose(self, kf_id: int, pose: gtsam.Pose3) -> None:
        """Update a keyframe's pose (and the keyframe trajectory), e.g. after mapping."""
        if self.rec is None:
            return
        self._log_pose(f"world/keyframes/kf_{int(kf_id)}", pose)
        self._kf_pos[int(kf_id)] = np.asarray(pose.translation(), float)
        self._log_strip("keyframes", [self._kf_pos[k] for k in sorted(self._kf_pos)],
                        (255, 200, 0))

    # -- 3-D map -----------------------------------------------------------------------------
    def log_point_cloud(self, points: np.ndarray, colours: Optional[np.ndarray] = None,
                        class_ids: Optional[np.ndarray] = None) -> None:
        """Nx3 world points, coloured by image (Nx3 float [0,1] or uint8) and by class id."""
        if self.rec is None:
            return
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        keep = np.isfinite(pts).all(1)
        pts = pts[keep]
        if colours is not None:
            col = np.asarray(colours).reshape(-1, 3)[keep]
            self.rec.log("world/points/rgb", rr.Points3D(pts, colors=self._rgb8(col),
                                                         radii=[0.01]))
        if class_ids is not None:
            ids = np.asarray(class_ids).reshape(-1)[keep].astype(np.uint16)
            self.rec.log("world/points/class", rr.Points3D(pts, class_ids=ids, radii=[0.01]))
        if colours is None and class_ids is None:
            self.rec.log("world/points/rgb", rr.Points3D(pts, radii=[0.01]))

    # -- factor graph ------------------------------------------------------------------------
    def _type_colour(self, kind: str) -> Tuple[int, int, int]:
        if kind not in self._factor_colour:
            self._factor_colour[kind] = _FACTOR_COLOURS[len(self._factor_colour)
                                                        % len(_FACTOR_COLOURS)]
        return self._factor_colour[kind]

    def log_graph(self, nodes: Iterable[Node], edges: Iterable[Factor]) -> None:
        """Variables ('x3' or ('x3', label)) and factors ((id, type, [variable ids]), or
        (id, type, [variable ids], error): labelled 'type error', e.g. 'photometric 41.2').

        Variables that factors name but ``nodes`` does not are added. See the module docstring
        for the drawing (one node per factor, edges to its variables).
        """
        if self.rec is None:
            return
        var_ids: List[str] = []
        var_labels: Dict[str, str] = {}
        for n in nodes:
            nid, label = (n, n) if isinstance(n, str) else (str(n[0]), str(n[1]))
            if nid not in var_labels:
                var_ids.append(nid)
            var_labels[nid] = label
        factors = []
        for edge in edges:
            fid, kind, vs = edge[:3]
            label = str(kind) if len(edge) < 4 else f"{kind} {float(edge[3]):.3g}"
            factors.append((str(fid), str(kind), [str(v) for v in vs], label))
        for _, _, vs, _ in factors:
            for v in vs:
                if v not in var_labels:
                    var_ids.append(v)
                    var_labels[v] = v
        pos: Dict[str, np.ndarray] = {}
        for v in var_ids:
            ch, idx = _split_symbol(v)
            pos[v] = np.array([120.0 * max(idx, 0), 150.0 * _VAR_ROWS.get(ch, 3)])
        ids, labels, colours, radii, positions, links = [], [], [], [], [], []
        for v in var_ids:
            ids.append(v)
            labels.append(var_labels[v])
            colours.append(_VAR_COLOURS.get(_split_symbol(v)[0], (200, 200, 200)))
            radii.append(14.0)
            positions.append(pos[v])
        # factors sharing the same variables are fanned out so they do not sit on each other
        seen: Dict[Tuple[str, ...], int] = {}
        for fid, kind, vs, label in factors:
            if fid in var_labels:
                raise DataError(f"factor id {fid!r} is also a variable id")
            sig = tuple(sorted(vs))
            k = seen.get(sig, 0)
            seen[sig] = k + 1
            centre = np.mean([pos[v] for v in vs], axis=0) if vs else np.zeros(2)
            offset = np.array([18.0 * k, 55.0 + 18.0 * k]) if len(vs) == 1 else \
                np.array([0.0, 30.0 + 18.0 * k])
            ids.append(fid)
            labels.append(label)
            colours.append(self._type_colour(kind))
            radii.append(6.0)
            positions.append(centre + offset)
            links.extend((fid, v) for v in vs)
        self.rec.log("factor_graph",
                     rr.GraphNodes(ids, labels=labels, colors=colours, radii=radii,
                                   positions=np.asarray(positions, np.float32), show_labels=True),
                     rr.GraphEdges(links, graph_type="undirected"))

    def log_factor_graph(self, graph: gtsam.NonlinearFactorGraph,
                         values: Optional[gtsam.Values] = None) -> None:
        """``graph`` drawn by ``log_graph``, its factors named by type where the graph records
        them (graph_builder.KeyframeGraph), each with its error at ``values`` if given."""
        if self.rec is None:  # the errors are not computed for nothing
            return
        kinds = ([graph.kind(i) for i in range(graph.size())] if hasattr(graph, "kind")
                 else None)
        self.log_graph(*graph_elements(graph, kinds, values))

    def log_stage_errors(self, stage: str, iteration: int, values: gtsam.Values, error: float,
                         graph: gtsam.NonlinearFactorGraph) -> None:
        """A mapping.StageCallback: the stage's error at one optimiser iteration, in all and by
        factor type (``factor_errors/STAGE/total``, ``factor_errors/STAGE/KIND``), at the next
        step of the run's one iteration counter (not the stage's own ``iteration``)."""
        if self.rec is None:
            return
        from .graph_builder import errors_by_kind
        parts = errors_by_kind(graph, values)
        self.log_factor_errors(None, {f"{stage}/total": error,
                                      **{f"{stage}/{k}": e for k, e in parts.items()}})

    def log_factor_errors(self, iteration: Optional[int], errors: Mapping[str, float]) -> None:
        """Each factor's error at an optimiser iteration (None: the next of a global counter)."""
        if self.rec is None:
            return
        self._iteration = self._iteration + 1 if iteration is None else int(iteration)
        self.rec.set_time(ITERATION, sequence=self._iteration)
        for name, err in errors.items():  # '/' in a name makes a hierarchy, as in log_scalar
            self.rec.log(f"factor_errors/{_entity_path(name)}", rr.Scalars(float(err)))
        self.rec.disable_timeline(ITERATION)

    def log_scalar(self, name: str, value: float) -> None:
        """A scalar series at the current time; '/' in ``name`` makes a hierarchy."""
        if self.rec is None:
            return
        self.rec.log(f"scalars/{_entity_path(name)}", rr.Scalars(float(value)))

    # -- end ---------------------------------------------------------------------------------
    def close(self) -> Optional[Path]:
        """Flush and finish; for save: targets, move the complete .rrd into place."""
        if self.rec is None:
            return None
        rec = self.rec
        try:
            rec.flush()
        except RuntimeError as err:  # spawn / connect: no viewer reachable
            if self._tmp is not None:
                # still open: the caller's exit (``__exit__``, atexit) keeps what was written
                # as FILE.partial.rrd and says so
                raise
            warnings.warn(f"rerun target {self.target!r}: the recording could not be delivered "
                          f"({err}); everything else is unaffected")
        self.rec = None
        atexit.unregister(self._close_unfinished)
        rec.disconnect()
        if self._tmp is not None:
            replace_durably(self._tmp, self._final)
            self._tmp = None
            return self._final
        return None

    def _close_unfinished(self) -> None:
        """At exit without ``close()``: a save target's recording is incomplete, so it goes to
        FILE.partial.rrd (kept for a look at what happened) and FILE.rrd is left alone. Said
        once it is there; if even that fails (the flush fails again), the logger is given up,
        what reached the disk is moved there all the same, and the error is raised."""
        if self.rec is None:
            return
        if self._tmp is None:  # spawn / connect: nothing to keep
            self.close()
            return
        self._final = partial = partial_recording_path(self._intended)
        try:
            self.close()
        except BaseException:
            rec, self.rec = self.rec, None
            atexit.unregister(self._close_unfinished)
            try:
                rec.disconnect()
            except Exception:  # already failing: the move below is what matters
                pass
            if self._tmp is not None and os.path.exists(self._tmp):
                os.replace(self._tmp, partial)
            self._tmp = None
            raise
        warnings.warn(f"rerun recording not finished (the run did not end normally): kept "
                      f"as {partial}")

    def __enter__(self) -> "RerunLogger":
        return self

    def __exit__(self, exc_type, *exc) -> None:
        if exc_type is None:
            self.close()
            return
        try:
            self._close_unfinished()
        except Exception as err:  # the run's own exception is the one to see
            where = (f"; what reached the disk is in {self._final}"
                     if self._final is not None and self._final.exists() else "")
            warnings.warn(f"rerun target {self.target!r}: the unfinished recording could not "
                          f"be finished ({err}){where}")
