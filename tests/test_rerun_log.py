import gtsam
import numpy as np
import pytest

from scenecode_graph.data.frame import Frame
from scenecode_graph.errors import DataError
from scenecode_graph.geometry import PinholeCamera
from scenecode_graph.keys import D, X
from scenecode_graph.rerun_log import (RerunLogger, graph_elements, read_rrd_entities,
                                      viewer_reachable)


def _tiny_scene(log: RerunLogger):
    cam = PinholeCamera.from_fov(8, 6, 60.0)
    rng = np.random.default_rng(0)
    poses = [gtsam.Pose3(gtsam.Rot3.Rz(0.05 * i), np.array([0.1 * i, 0, 0])) for i in range(3)]
    for i, pose in enumerate(poses):
        frame = Frame(rgb=rng.random((6, 8, 3), dtype=np.float32), camera=cam, pose=pose, index=i)
        log.log_frame(i, frame, pose)
        log.log_scalar("tracking/inlier_ratio", 0.9)
    depth = np.full((6, 8), 2.0)
    depth[0, 0] = np.nan  # must not break the DepthImage
    labels = rng.integers(0, 14, size=(6, 8))
    log.log_keyframe(0, frame.rgb, cam, poses[0], depth=depth, labels=labels,
                     entropy=rng.random((6, 8)), depth_std=rng.random((6, 8)) * 0.1)
    pts = cam.backproject_image(np.full((6, 8), 2.0)).reshape(-1, 3)
    log.log_point_cloud(pts, colours=frame.rgb.reshape(-1, 3), class_ids=labels.reshape(-1))
    log.log_graph(["x0", ("x1", "pose 1"), "d0", "s0"],
                  [("f0", "prior", ["x0"]), ("f1", "photometric", ["x0", "x1", "d0"]),
                   ("f2", "zero_code", ["d0"]), ("f3", "semantic", ["x0", "x1", "s0", "s1"])])
    for it in range(3):
        log.log_factor_errors(it, {"f1 photometric": 10.0 / (it + 1), "f0 prior": 0.1})
    log.log_keyframe_pose(0, poses[0])


def test_saved_rrd_contains_the_entities(tmp_path):
    target = tmp_path / "run.rrd"
    with RerunLogger(f"save:{target}") as log:
        _tiny_scene(log)
        assert not target.exists()  # streamed to a temp file until complete
    ents = read_rrd_entities(target)
    want = {
        "/": "AnnotationContext:context",
        "/world/camera": "Transform3D:translation",
        "/world/camera/image": "Pinhole:image_from_camera",
        "/world/camera/image/rgb": "Image:buffer",
        "/world/keyframes/kf_0": "Transform3D:mat3x3",
        "/world/keyframes/kf_0/image/depth": "DepthImage:buffer",
        "/world/keyframes/kf_0/image/labels": "SegmentationImage:buffer",
        "/maps/kf_0/entropy": "Image:buffer",
        "/maps/kf_0/depth_std": "DepthImage:meter",
        "/world/points/rgb": "Points3D:colors",
        "/world/points/class": "Points3D:class_ids",
        "/world/trajectory/frames": "LineStrips3D:strips",
        "/world/trajectory/ground_truth": "LineStrips3D:strips",
        "/factor_graph": "GraphEdges:edges",
        "/scalars/tracking/inlier_ratio": "Scalars:scalars",
    }
    for path, column in want.items():
        assert path in ents, f"{path} missing from the .rrd ({sorted(ents)})"
        assert column in ents[path], f"{path} lacks {column}: {sorted(ents[path])}"
    assert "GraphNodes:node_ids" in ents["/factor_graph"]
    from rerun.chunk import RrdReader
    for ch in RrdReader(str(target)).stream():  # the maps' values, float32, not RGB pictures
        if ch.entity_path in ("/maps/kf_0/entropy", "/maps/kf_0/depth_std"):
            column = [n for n in ch.to_record_batch().schema.names if n.endswith(":buffer")][0]
            assert len(ch.to_record_batch().column(column).to_pylist()[0][0]) == 6 * 8 * 4
    errs = [p for p in ents if p.startswith("/factor_errors/")]
    assert len(errs) == 2 and all("optimiser_iteration" in ents[p] for p in errs)
    assert not list(tmp_path.glob("*.tmp"))


def test_graph_nodes_and_edges_are_bipartite(tmp_path):
    from rerun.chunk import RrdReader
    target = tmp_path / "g.rrd"
    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1)))
    graph.add(gtsam.BetweenFactorPose3(X(0), X(1), gtsam.Pose3(),
                                       gtsam.noiseModel.Isotropic.Sigma(6, 1)))
    graph.add(gtsam.PriorFactorVector(D(1), np.zeros(4), gtsam.noiseModel.Isotropic.Sigma(4, 1)))
    nodes, factors = graph_elements(graph, ["prior", "between", "zero_code"])
    assert nodes == ["x0", "x1", "d1"]
    assert factors[1] == ("between(x0,x1)", "between", ["x0", "x1"])
    log = RerunLogger(f"save:{target}")
    log.log_graph(nodes + [str("s1")], factors)
    assert log.close() == target
    batch = [c for c in RrdReader(str(target)).stream() if c.entity_path == "/factor_graph"]
    rb = batch[0].to_record_batch()
    node_ids = rb.column("GraphNodes:node_ids").to_pylist()[0]
    labels = rb.column("GraphNodes:labels").to_pylist()[0]
    edges = rb.column("GraphEdges:edges").to_pylist()[0]
    assert node_ids == ["x0", "x1", "d1", "s1", "prior(x0)", "between(x0,x1)", "zero_code(d1)"]
    assert labels[4:] == ["prior", "between", "zero_code"]
    pairs = {(e["first"], e["second"]) for e in edges}
    assert pairs == {("prior(x0)", "x0"), ("between(x0,x1)", "x0"), ("between(x0,x1)", "x1"),
                     ("zero_code(d1)", "d1")}


def test_graph_factors_carry_their_errors_and_keep_their_ids_across_graphs(tmp_path):
    from rerun.chunk import RrdReader
    unit = gtsam.noiseModel.Isotropic.Sigma(4, 1.0)

    def graph_of(n_priors):
        g = gtsam.NonlinearFactorGraph()
        for _ in range(n_priors):  # the same factor twice: told apart by '#2'
            g.add(gtsam.PriorFactorVector(D(1), np.zeros(4), unit))
        g.add(gtsam.PriorFactorVector(D(2), np.ones(4), unit))
        return g
    values = gtsam.Values()
    values.insert(D(1), np.full(4, 2.0))
    values.insert(D(2), np.ones(4))
    _, one = graph_elements(graph_of(1), ["code_prior"] * 2, values)
    _, two = graph_elements(graph_of(2), ["code_prior"] * 3, values)
    assert [f[0] for f in two] == ["code_prior(d1)", "code_prior(d1)#2", "code_prior(d2)"]
    assert one[-1][0] == two[-1][0] == "code_prior(d2)"  # its index moved, its id did not
    assert graph_elements(graph_of(1))[1][-1][0] == "PriorFactorVector(d2)"  # the class name
    # a variable missing from the values: the factor is drawn without an error, not a crash
    partial = gtsam.Values()
    partial.insert(D(2), np.ones(4))
    _, drawn = graph_elements(graph_of(1), values=partial)
    assert [len(f) for f in drawn] == [3, 4] and drawn[1][3] == 0.0
    # gtsam's error 0.5 |r|^2: r = 2 in each of 4 rows -> 8; the prior at its value -> 0
    assert [f[3] for f in two] == pytest.approx([8.0, 8.0, 0.0])
    target = tmp_path / "e.rrd"
    log = RerunLogger(f"save:{target}")
    log.log_graph([], two)
    log.close()
    rb = [c for c in RrdReader(str(target)).stream()
          if c.entity_path == "/factor_graph"][0].to_record_batch()
    labels = rb.column("GraphNodes:labels").to_pylist()[0]
    assert labels == ["d1", "d2", "code_prior 8", "code_prior 8", "code_prior 0"]


def test_disabled_and_bad_targets(tmp_path):
    off = RerunLogger(None)
    assert not off.enabled
    _tiny_scene(off)  # every call is a no-op
    assert off.close() is None
    with pytest.raises(DataError, match="unknown rerun target"):
        RerunLogger("bogus")
    with pytest.raises(DataError, match="give a file"):
        RerunLogger("save:")


def test_a_save_target_that_cannot_be_written_is_refused_before_any_work(tmp_path,
                                                                          monkeypatch):
    from scenecode_graph.rerun_log import check_target
    (tmp_path / "afile").write_text("x")
    for target, named in ((f"save:{tmp_path / 'afile' / 'run.rrd'}", "not a folder"),
                          (f"save:{tmp_path}", "is a folder, not a file")):
        with pytest.raises(DataError, match=named):
            check_target(target)
    check_target(f"save:{tmp_path / 'new' / 'deeper' / 'run.rrd'}")  # folders it can make
    assert not (tmp_path / "new").exists()  # a check writes nothing
    # an existing file is replaced only if it is a recording (a typo must not cost a PNG)
    (tmp_path / "photo.png").write_bytes(b"\x89PNG\r\n\x1a\n a user's picture")
    with pytest.raises(DataError, match="photo.png exists and is not a rerun recording"):
        check_target(f"save:{tmp_path / 'photo.png'}")
    with RerunLogger(f"save:{tmp_path / 'old.rrd'}") as log:
        _tiny_scene(log)
    check_target(f"save:{tmp_path / 'old.rrd'}")  # the last run's recording: replaced
    # a command's own outputs (patterns in its folder), present or not, and its lock
    out = tmp_path / "out"
    for name in ("summary.json", "keyframes/kf_003_rgb.png", ".scenecode_graph.lock"):
        with pytest.raises(DataError, match=f"one of this command's own outputs in {out}"):
            check_target(f"save:{out / name}", out, ("summary.json", "keyframes/kf_*.png"))
    with pytest.raises(DataError, match=r"own outputs in .* \(\.cmd\)"):
        check_target(f"save:{out / '.cmd'}", out, (), "cmd")  # the command's marker
    detour = f"save:{tmp_path / 'out' / '..' / 'out' / 'summary.json'}"
    with pytest.raises(DataError, match="own outputs"):
        check_target(detour, out, ("summary.json",))
    monkeypatch.chdir(tmp_path)  # a relative target against an absolute folder
    with pytest.raises(DataError, match="own outputs"):
        check_target("save:out/summary.json", out, ("summary.json",))
    check_target(f"save:{out / 'run.rrd'}", out, ("summary.json", "keyframes/kf_*.png"))
    check_target(f"save:{tmp_path / 'summary.json'}", out, ("summary.json",))  # elsewhere
    # a link named as an output is itself what the recording would replace
    out.mkdir()
    (out / "summary.json").symlink_to(tmp_path / "old.rrd")
    with pytest.raises(DataError, match="own outputs"):
        check_target(f"save:{out / 'summary.json'}", out, ("summary.json",))
    (tmp_path / "link.rrd").symlink_to(out / "run.rrd")  # and a link into the folder is not
    check_target(f"save:{tmp_path / 'link.rrd'}", out, ("run.rrd",))


def test_an_unfinished_recording_is_kept_apart_and_the_last_one_stays(tmp_path):
    final = tmp_path / "run.rrd"
    final.write_bytes(b"the last complete recording")
    with pytest.warns(UserWarning, match="kept as .*run.partial.rrd"):
        with pytest.raises(RuntimeError, match="interrupted"):
            with RerunLogger(f"save:{final}") as log:
                _tiny_scene(log)
                raise RuntimeError("interrupted")
    assert final.read_bytes() == b"the last complete recording"
    assert "/maps/kf_0/entropy" in read_rrd_entities(tmp_path / "run.partial.rrd")
    assert not list(tmp_path.glob(".run.rrd.*.tmp"))
    with RerunLogger(f"save:{final}") as log:  # a run that ends normally replaces it
        _tiny_scene(log)
    assert final.read_bytes() != b"the last complete recording"


def test_a_recording_that_fails_to_flush_at_the_end_is_kept_apart(tmp_path, monkeypatch):
    """A flush that fails in ``close`` (a full disk) leaves the logger open, so the exit keeps
    what was written as run.partial.rrd and says so (it used to drop it silently, leaving a
    hidden temp file)."""
    final = tmp_path / "run.rrd"
    with pytest.warns(UserWarning, match="kept as .*run.partial.rrd"):
        with pytest.raises(RuntimeError, match="disk full"):
            with RerunLogger(f"save:{final}") as log:
                _tiny_scene(log)
                flush, calls = log.rec.flush, []

                def fails_once(*args, **kwargs):
                    calls.append(1)
                    if len(calls) == 1:
                        raise RuntimeError("disk full")
                    return flush(*args, **kwargs)
                monkeypatch.setattr(log.rec, "flush", fails_once)
                log.close()
    assert not final.exists()
    assert "/maps/kf_0/entropy" in read_rrd_entities(tmp_path / "run.partial.rrd")
    assert not list(tmp_path.glob(".run.rrd.*.tmp"))


def test_a_recording_that_never_flushes_is_given_up_once_with_what_reached_the_disk(
        tmp_path, monkeypatch):
    """A flush that keeps failing: one warning says what happened and where the data went (it
    used to say "kept" and then "could not be kept", and atexit tried again), no temp file
    stays, and the exit hook is gone."""
    import atexit
    final = tmp_path / "run.rrd"
    registered = []
    monkeypatch.setattr(atexit, "register", lambda f: registered.append(f))
    monkeypatch.setattr(atexit, "unregister", lambda f: registered.remove(f))
    with pytest.warns(UserWarning) as caught:
        with pytest.raises(RuntimeError, match="disk full"):
            with RerunLogger(f"save:{final}") as log:
                _tiny_scene(log)

                def fails(*args, **kwargs):
                    raise RuntimeError("disk full")
                monkeypatch.setattr(log.rec, "flush", fails)
                log.close()
    messages = [str(w.message) for w in caught]
    assert len(messages) == 1 and "could not be finished (disk full)" in messages[0]
    assert f"what reached the disk is in {tmp_path / 'run.partial.rrd'}" in messages[0]
    assert (tmp_path / "run.partial.rrd").is_file() and not final.exists()
    assert not list(tmp_path.glob(".run.rrd.*.tmp")) and registered == []


def test_the_viewer_is_found_beside_this_python_even_off_the_path(tmp_path, monkeypatch):
    """``.venv/bin/python -m ...`` without an activated environment: the viewer rerun-sdk
    installed beside that Python is the one spawn starts; with none, spawn is refused."""
    import sys
    from scenecode_graph import rerun_log
    viewer = tmp_path / "rerun"
    viewer.write_text("#!/bin/sh\n")
    viewer.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(tmp_path / "python"))
    monkeypatch.setenv("PATH", "")
    assert rerun_log.viewer_executable() == str(viewer)
    rerun_log.check_target("spawn")
    viewer.unlink()
    assert rerun_log.viewer_executable() is None
    with pytest.raises(DataError, match="no rerun viewer found"):
        rerun_log.check_target("spawn")


def test_an_unreachable_viewer_warns_instead_of_failing_the_run():
    with pytest.warns(UserWarning, match="no viewer answers at rerun\\+http://127.0.0.1:1/"):
        logger = RerunLogger("connect:rerun+http://127.0.0.1:1/proxy")
    logger.log_factor_errors(0, {"total": 1.0})
    with pytest.warns(UserWarning, match="could not be delivered"):
        logger.close()


def test_viewer_reachable_finds_a_listening_port_and_not_a_closed_one():
    import socket
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        assert viewer_reachable(f"rerun+http://127.0.0.1:{port}/proxy")
    assert not viewer_reachable(f"rerun+http://127.0.0.1:{port}/proxy")  # closed now
    assert not viewer_reachable("rerun+http://127.0.0.1:notaport/proxy")


def test_what_does_not_change_is_logged_once(tmp_path):
    """Three frames with one camera: one Pinhole; a keyframe logged twice: its image once,
    its depth (which optimisation moves) twice."""
    from rerun.chunk import RrdReader
    target = tmp_path / "run.rrd"
    with RerunLogger(f"save:{target}") as log:
        _tiny_scene(log)
        cam = PinholeCamera.from_fov(8, 6, 60.0)
        log.log_keyframe(0, np.zeros((6, 8, 3), np.float32), cam, gtsam.Pose3(),
                         depth=np.full((6, 8), 2.5))
    rows = {}
    for ch in RrdReader(str(target)).stream():
        rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.to_record_batch().num_rows
    assert rows["/world/camera/image"] == 1 and rows["/world/camera/image/rgb"] == 3
    assert rows["/world/keyframes/kf_0/image/rgb"] == 1
    assert rows["/world/keyframes/kf_0/image/depth"] == 2


def _last_strip(path, entity):
    from rerun.chunk import RrdReader
    rows = [ch.to_record_batch().column("LineStrips3D:strips").to_pylist()
            for ch in RrdReader(str(path)).stream() if ch.entity_path == entity]
    return np.asarray(rows[-1][-1][0])


def test_ground_truth_is_drawn_in_the_estimates_frame(tmp_path):
    """SLAM's world is its first camera's frame; the dataset's is another. The ground-truth
    strip goes through the estimate's first pose, so a perfect estimate lies on it."""
    cam = PinholeCamera.from_fov(8, 6, 60.0)
    start = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, -0.2, 0.4), np.array([4.0, 1.2, 1.3]))
    gt = [start.compose(gtsam.Pose3(gtsam.Rot3.Rz(0.1 * i), np.array([0.1 * i, 0.02 * i, 0])))
          for i in range(4)]
    target = tmp_path / "run.rrd"
    with RerunLogger(f"save:{target}") as log:
        for i, pose in enumerate(gt):
            estimate = start.between(pose)  # the first camera at the identity, as in SLAM
            log.log_frame(i, Frame(rgb=np.zeros((6, 8, 3), np.float32), camera=cam, pose=pose,
                                   index=i), estimate)
    drawn = _last_strip(target, "/world/trajectory/ground_truth")
    tracked = _last_strip(target, "/world/trajectory/frames")
    np.testing.assert_allclose(drawn, tracked, atol=1e-6)
    np.testing.assert_allclose(tracked[-1], start.between(gt[-1]).translation(), atol=1e-6)
    assert np.linalg.norm(drawn[0]) < 1e-6  # not at the dataset's (4.0, 1.2, 1.3)


def test_a_save_target_expands_the_home_folder(monkeypatch, tmp_path):
    from scenecode_graph.rerun_log import parse_target
    monkeypatch.setenv("HOME", str(tmp_path))
    # after "save:" no shell expands "~": it used to make a folder named "~"
    assert parse_target("save:~/runs/x.rrd") == ("save", str(tmp_path / "runs" / "x.rrd"))
    assert parse_target("save:out/run.rrd") == ("save", "out/run.rrd")


def _last_transform(path, entity):
    """(R, t) of the last Transform3D logged at ``entity`` (rerun stores mat3x3 column-major)."""
    from rerun.chunk import RrdReader
    rows = [ch.to_record_batch() for ch in RrdReader(str(path)).stream()
            if ch.entity_path == entity]
    mat = np.asarray(rows[-1].column("Transform3D:mat3x3").to_pylist()[-1][0])
    t = np.asarray(rows[-1].column("Transform3D:translation").to_pylist()[-1][0])
    return mat.reshape(3, 3).T, t


def test_logged_poses_read_back_as_the_poses_given(tmp_path):
    """The camera and a keyframe, at poses whose rotation is not symmetric: a transposed
    rotation or an inverted pose would show here, not only in the viewer."""
    cam = PinholeCamera.from_fov(8, 6, 60.0)
    frame_pose = gtsam.Pose3(gtsam.Rot3.Ypr(0.7, -0.2, 0.4), np.array([4.0, 1.2, 1.3]))
    first = gtsam.Pose3(gtsam.Rot3.Ypr(-0.3, 0.5, 0.1), np.array([-1.0, 0.5, 2.0]))
    optimised = gtsam.Pose3(gtsam.Rot3.Ypr(0.2, 0.1, -0.6), np.array([0.3, -0.4, 0.9]))
    target = tmp_path / "run.rrd"
    with RerunLogger(f"save:{target}") as log:
        log.log_frame(0, Frame(rgb=np.zeros((6, 8, 3), np.float32), camera=cam, pose=frame_pose,
                               index=0), frame_pose)
        log.log_keyframe(0, np.zeros((6, 8, 3), np.float32), cam, first)
        log.log_keyframe_pose(0, optimised)  # re-logged when optimised: the last one counts
    for entity, pose in (("/world/camera", frame_pose), ("/world/keyframes/kf_0", optimised)):
        R, t = _last_transform(target, entity)
        np.testing.assert_allclose(R, pose.rotation().matrix(), atol=1e-6)
        np.testing.assert_allclose(t, pose.translation(), atol=1e-6)
