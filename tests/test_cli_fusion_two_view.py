"""fuse_labels and two_view CLIs: outputs and clear errors (an untrained model: shapes, not
quality)."""
import json
import warnings

import cv2
import gtsam
import numpy as np
import pytest

from scenecode_graph import fuse_labels, two_view
from scenecode_graph.data.folder_format import FolderWriter
from scenecode_graph.data.frame import Frame
from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.label_fusion import METHODS


def test_fuse_labels_writes_every_method(tmp_path, untrained_model_path):
    out = tmp_path / "fusion"
    rc = fuse_labels.main(["--dataset", "synthetic", "--frames", "0", "1", "2", "--model",
                           str(untrained_model_path), "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "fusion.json").read_text())
    assert set(summary["methods"]) == set(METHODS)
    assert summary["config"] == {"prior_sigma": 0.1, "semantic_huber": 2.0,
                                 "label_prior_sigma": 0.2, "pairing": "reference"}
    for m in METHODS:
        assert (out / f"labels_{m}.png").is_file() and (out / f"entropy_{m}.png").is_file()
        assert 0 <= summary["methods"][m]["miou"] <= 1
    # the scores are those of the written labels against the reference view's ground truth
    from scenecode_graph.data.image_io import read_labels
    from scenecode_graph.data.synthetic import held_out_seed
    from scenecode_graph.metrics import SemanticAccumulator
    reference = SyntheticSequence(seed=held_out_seed(0), num_frames=50)[0].resized(128, 96)
    for m in METHODS:
        acc = SemanticAccumulator()
        acc.update(reference.labels, read_labels(out / f"labels_{m}.png"))
        assert summary["methods"][m]["miou"] == pytest.approx(acc.scores()["miou"], abs=1e-12)
    # (without the prior an untrained model's system can be near undetermined: a fault may
    # appear, and is recorded; the test below checks that plumbing)
    assert set(summary["faults"]) <= set(METHODS)


def test_fuse_labels_records_its_run_to_rerun(tmp_path, untrained_model_path, capsys):
    """By default OUT/fusion.rrd: every view as a keyframe, each method's labels and entropy
    in the reference view, each code-fusion solve's errors per iteration, and code fusion's
    graph, whose factors' errors sum to the code solve's final error; --rerun off records
    nothing, and one of the run's own outputs is refused as the target before any work."""
    from rerun.chunk import RrdReader
    from scenecode_graph.rerun_log import read_rrd_entities
    out = tmp_path / "fusion"
    args = ["--frames", "0", "2", "--model", str(untrained_model_path), "--out", str(out)]
    assert fuse_labels.main(args) == 0
    rrd = out / "fusion.rrd"
    entities = read_rrd_entities(rrd)
    for path in ("/world/keyframes/kf_0/image/rgb", "/world/keyframes/kf_1/image/depth",
                 "/world/keyframes/kf_1/image/labels", "/fusion/rgb", "/fusion/code/labels",
                 "/fusion/multiplication/entropy", "/fusion/single/labels",
                 "/factor_errors/code", "/factor_errors/code_no_prior", "/factor_graph"):
        assert path in entities, (path, sorted(entities))
    chunks = list(RrdReader(str(rrd)).stream())
    graph = [c.to_record_batch() for c in chunks if c.entity_path == "/factor_graph"][-1]
    labels = [lab for lab in graph.column("GraphNodes:labels").to_pylist()[-1] if " " in lab]
    assert sorted(lab.split(" ")[0] for lab in labels) == ["code_prior", "code_prior",
                                                         "semantic_fixed", "semantic_fixed"]
    errors = [c.to_record_batch() for c in chunks if c.entity_path == "/factor_errors/code"]
    series = [v[0] for b in errors for v in b.column("Scalars:scalars").to_pylist()]
    assert len(series) >= 2 and series[-1] < series[0]  # LM lowered it
    assert sum(float(lab.split(" ")[1]) for lab in labels) == pytest.approx(series[-1],
                                                                             rel=1e-2)
    first = (out / "fusion.json").read_bytes()
    assert fuse_labels.main(args + ["--rerun", f"save:{out / 'fusion.json'}"]) == 2
    assert "is one of this command's own outputs" in capsys.readouterr().err
    assert (out / "fusion.json").read_bytes() == first
    # ... before any work: the model is not even loaded
    missing = ["--frames", "0", "2", "--model", str(tmp_path / "none.pt"), "--out", str(out)]
    assert fuse_labels.main(missing + ["--rerun", f"save:{out / 'labels_code.png'}"]) == 2
    assert "is one of this command's own outputs" in capsys.readouterr().err
    off = tmp_path / "off"
    assert fuse_labels.main(args[:-1] + [str(off), "--rerun", "off"]) == 0
    assert not list(off.glob("*.rrd")) and (off / "fusion.json").is_file()


def test_fuse_labels_records_each_code_fusion_solves_faults(tmp_path, untrained_model_path,
                                                           monkeypatch):
    from scenecode_graph import label_fusion
    real_solve = label_fusion.solve

    def reporting(graph, values, config):  # a fault named by the graph's size
        result = real_solve(graph, values, config)
        result.faults.append(f"test fault, {graph.size()} factors")
        return result
    monkeypatch.setattr(label_fusion, "solve", reporting)
    out = tmp_path / "fusion"
    assert fuse_labels.main(["--frames", "0", "1", "--model", str(untrained_model_path),
                             "--out", str(out)]) == 0
    faults = json.loads((out / "fusion.json").read_text())["faults"]
    # 2 views: 2 semantic factors, and 2 code priors where the method has them
    assert faults == {"code": ["test fault, 4 factors"], "code_no_prior": ["test fault, 2 factors"],
                      "code_label_prior": ["test fault, 6 factors"],
                      "code_all_pairs": ["test fault, 4 factors"]}


def test_fuse_labels_into_a_folder_in_use_is_refused(tmp_path, untrained_model_path, capsys):
    from scenecode_graph.outputs import output_folder_lock
    out = tmp_path / "fusion"
    out.mkdir()
    (out / "fusion.json").write_text("the running run's")
    with output_folder_lock(out, "fuse_labels"):
        rc = fuse_labels.main(["--frames", "0", "1", "--model", str(untrained_model_path),
                               "--out", str(out)])
    assert rc == 2 and "another run (fuse_labels, pid" in capsys.readouterr().err
    assert (out / "fusion.json").read_text() == "the running run's"
    assert sorted(p.name for p in out.iterdir()) == [".scenecode_graph.lock", "fusion.json"]
    with output_folder_lock(out, "run_sequence"):  # another command's run: refused as well
        rc = fuse_labels.main(["--frames", "0", "1", "--model", str(untrained_model_path),
                               "--out", str(out)])
    assert rc == 2 and "another run (run_sequence, pid" in capsys.readouterr().err


def test_fuse_labels_keeps_files_it_did_not_write_and_a_rerun_replaces_its_own(
        tmp_path, untrained_model_path, capsys, monkeypatch):
    """A folder holding a fusion.json that no fuse_labels run wrote is refused, untouched (it
    used to be overwritten without a word). A rerun removes the last run's files before it
    writes, so a run that stops part way never leaves the last run's fusion.json beside its
    own PNGs, looking complete."""
    from scenecode_graph import outputs
    args = ["--frames", "0", "1", "--model", str(untrained_model_path)]
    out = tmp_path / "mine"
    out.mkdir()
    (out / "fusion.json").write_text('{"my": "own results"}')
    assert fuse_labels.main(args + ["--out", str(out)]) == 2
    assert "which no fuse_labels run wrote there" in capsys.readouterr().err
    assert (out / "fusion.json").read_text() == '{"my": "own results"}'
    # a run from before the markers is known by its summary, and replaced
    (out / "fusion.json").write_text('{"frames": [0, 1], "config": {}, "methods": {}}')
    assert fuse_labels.main(args + ["--out", str(out)]) == 0
    assert (out / ".fuse_labels").is_file() and (out / "labels_code.png").is_file()
    out = tmp_path / "fusion"
    assert fuse_labels.main(args + ["--out", str(out)]) == 0
    assert (out / "fusion.json").is_file()
    written = []

    def stops_after_one(path, *a, **k):
        if written:
            raise OSError("disk full")
        written.append(path)
    monkeypatch.setattr(outputs, "write_entropy_png", stops_after_one)
    with pytest.raises(OSError, match="disk full"), pytest.warns(
            UserWarning, match="rerun recording not finished"):
        fuse_labels._main(args + ["--out", str(out)])
    assert not (out / "fusion.json").exists()  # incomplete, and it shows
    assert (out / "fusion.partial.rrd").is_file() and not (out / "fusion.rrd").exists()
    monkeypatch.undo()
    assert fuse_labels.main(args + ["--out", str(out)]) == 0
    assert json.loads((out / "fusion.json").read_text())["frames"] == [0, 1]
    assert (out / "fusion.rrd").is_file() and not (out / "fusion.partial.rrd").exists()
    # another command's files in the same folder are not taken for this one's
    (out / ".two_view").write_text("two_view's marker")
    for name in ("labels_a.png", "labels_a_colour.png", "two_view.json"):
        (out / name).write_text("two_view's")
    assert fuse_labels.main(args + ["--out", str(out)]) == 0
    assert (out / "labels_a.png").read_text() == "two_view's"
    assert (out / "labels_a_colour.png").read_text() == "two_view's"


def test_fuse_labels_refuses_frames_without_depth_or_pose(tmp_path, untrained_model_path, capsys):
    frames = [Frame(f.rgb, f.camera, labels=f.labels) for f in
              SyntheticSequence(seed=2, num_frames=2, width=128, height=96)]
    seq = FolderWriter(tmp_path / "d").write_sequence("s", frames)
    rc = fuse_labels.main(["--dataset", "folder", "--path", str(seq), "--frames", "0", "1",
                           "--model", str(untrained_model_path), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "needs a depth image and a pose" in err and "000000.png" in err
    assert not (tmp_path / "o").exists()  # refused before the output folder is made


def test_fuse_labels_refuses_a_non_positive_prior(tmp_path, untrained_model_path, capsys):
    with pytest.raises(SystemExit) as exc:
        fuse_labels.main(["--frames", "0", "1", "--label-prior-sigma", "0", "--model",
                          str(untrained_model_path), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    assert "argument --label-prior-sigma: must be a finite value > 0, got 0" in \
        capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_fuse_labels_semantic_huber_zero_means_quadratic(tmp_path, untrained_model_path):
    out = tmp_path / "fusion"
    assert fuse_labels.main(["--frames", "0", "1", "--semantic-huber", "0", "--model",
                             str(untrained_model_path), "--out", str(out)]) == 0
    assert json.loads((out / "fusion.json").read_text())["config"]["semantic_huber"] is None


def test_fuse_labels_refuses_a_negative_huber_threshold(tmp_path, untrained_model_path, capsys):
    with pytest.raises(SystemExit) as exc:
        fuse_labels.main(["--frames", "0", "1", "--semantic-huber", "-1", "--model",
                          str(untrained_model_path), "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "argument --semantic-huber: must be a finite value >= 0, got -1" in err
    assert not (tmp_path / "o").exists()


def _two_images(tmp_path):
    """Frames 0 and 2 of a small synthetic walk, as PNG files: two_view's input."""
    seq = SyntheticSequence(seed=4, num_frames=3, width=160, height=120, baseline="small")
    paths = []
    for i in (0, 2):
        p = tmp_path / f"im{i}.png"
        cv2.imwrite(str(p), (seq[i].rgb[..., ::-1] * 255).astype(np.uint8))
        paths.append(str(p))
    return paths


def test_two_view_cli_from_two_image_files(tmp_path, untrained_model_path):
    paths = _two_images(tmp_path)
    out = tmp_path / "tv"
    rc = two_view.main(paths + ["--model", str(untrained_model_path), "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "two_view.json").read_text())
    assert np.allclose(np.array(summary["T_ba_matrix"])[3], [0, 0, 0, 1])
    from networks import load_model
    cfg = load_model(untrained_model_path).config
    for view in "ab":  # the codes, the rest of the result
        assert len(summary["codes"][view]["depth"]) == cfg.code_size
        assert len(summary["codes"][view]["semantic"]) == cfg.code_size
    assert any(v != 0 for v in summary["codes"]["a"]["depth"])  # optimised from zero
    for name in ("depth_a.png", "depth_b.png", "labels_a.png", "labels_b.png"):
        assert (out / name).is_file()
    # the recording: both views, every stage's errors, the graph with its factors' errors
    from rerun.chunk import RrdReader
    from scenecode_graph.rerun_log import read_rrd_entities
    entities = read_rrd_entities(out / "two_view.rrd")
    for path in ("/world/keyframes/kf_0/image/rgb", "/world/keyframes/kf_1/image/depth",
                 "/world/keyframes/kf_1/image/labels", "/factor_graph",
                 "/factor_errors/geometry/photometric", "/factor_errors/semantics/total",
                 "/factor_errors/joint/semantic"):
        assert path in entities, (path, sorted(entities))
    graph = [c.to_record_batch() for c in RrdReader(str(out / "two_view.rrd")).stream()
             if c.entity_path == "/factor_graph"][-1]
    labels = [lab for lab in graph.column("GraphNodes:labels").to_pylist()[-1] if " " in lab]
    joint = summary["stages"]["joint"]
    assert sum(float(lab.split(" ")[1]) for lab in labels) == pytest.approx(joint[-1], rel=1e-2)
    assert not list(out.glob(".*.tmp")) and not (out / "two_view.partial.rrd").exists()
    off = tmp_path / "off"
    assert two_view.main(paths + ["--model", str(untrained_model_path), "--out", str(off),
                                  "--rerun", "off"]) == 0
    assert not list(off.glob("*.rrd")) and (off / "two_view.json").is_file()


def test_two_view_keeps_files_it_did_not_write_and_a_rerun_replaces_its_own(
        tmp_path, untrained_model_path, capsys):
    paths = _two_images(tmp_path)
    out = tmp_path / "tv"
    out.mkdir()
    (out / "depth_a.png").write_bytes(b"a user's own depth image")
    args = paths + ["--model", str(untrained_model_path), "--out", str(out)]
    assert two_view.main(args) == 2
    assert "which no two_view run wrote there" in capsys.readouterr().err
    assert (out / "depth_a.png").read_bytes() == b"a user's own depth image"
    (out / "depth_a.png").unlink()
    assert two_view.main(args) == 0
    first = (out / "two_view.json").read_bytes()
    (out / ".two_view.json.abc.tmp").write_text("a killed run's")
    assert two_view.main(args) == 0  # its own files: replaced, its temp files removed
    assert (out / "two_view.json").read_bytes() == first  # (deterministic)
    assert not (out / ".two_view.json.abc.tmp").exists()
    # a recording named as one of its own outputs would replace it at the end: refused first
    for own in ("two_view.json", "labels_b_colour.png", ".scenecode_graph.lock"):
        assert two_view.main(args + ["--rerun", f"save:{out / own}"]) == 2
        assert "is one of this command's own outputs" in capsys.readouterr().err
        assert (out / "two_view.json").read_bytes() == first
    fresh = tmp_path / "fresh"  # also before the first run has written it
    assert two_view.main(args[:-1] + [str(fresh), "--rerun",
                                      f"save:{fresh / 'two_view.json'}"]) == 2
    assert not (fresh / "two_view.json").exists()


def test_two_view_reports_a_failed_alignment_and_views_that_do_not_overlap(
        tmp_path, untrained_model_path, monkeypatch):
    import gtsam
    from networks import load_model
    from scenecode_graph.tracking import Tracker
    model = load_model(untrained_model_path)
    seq = SyntheticSequence(seed=4, num_frames=2, width=128, height=96, baseline="small")
    real_track = Tracker.track

    def fails(self, *args):
        result = real_track(self, *args)
        result.ok = False
        return result
    monkeypatch.setattr(Tracker, "track", fails)
    with pytest.warns(UserWarning, match="alignment failed"):
        result = two_view.two_view_sfm(model, seq[0], seq[1])
    assert result.faults[0] == ("the coarse-to-fine alignment failed; the schedule started "
                                "from the identity motion")
    assert result.kmap.pose(1).equals(gtsam.Pose3(), 1e-2)  # the identity start, not the track
    # turned away by 180 degrees: nothing of one view lands in the other
    turned = gtsam.Pose3(gtsam.Rot3.Ry(np.pi), np.zeros(3))
    with pytest.warns(UserWarning, match="may not overlap"):
        result = two_view.two_view_sfm(model, seq[0], seq[1], initial_T_ba=turned, align=False)
    assert "only 0 % of a view lands in the other" in result.faults[-1]
    # and the stages' own faults: with no overlap, x1 is left undetermined
    assert any(f.startswith("geometry: indeterminate system") for f in result.faults[:-1])
    out = tmp_path / "tv"
    out.mkdir()
    two_view.write_two_view_outputs(out, result)
    assert json.loads((out / "two_view.json").read_text())["faults"] == result.faults


@pytest.mark.parametrize("value", ["0", "180", "-10"])
def test_two_view_refuses_a_field_of_view_outside_0_180(value, capsys):
    with pytest.raises(SystemExit):
        two_view.main(["a.png", "b.png", "--hfov", value])
    assert "argument --hfov: must be in (0, 180) degrees" in capsys.readouterr().err


def test_fuse_labels_refuses_a_frame_index_out_of_range(tmp_path, untrained_model_path, capsys):
    rc = fuse_labels.main(["--frames", "0", "3", "60", "--model", str(untrained_model_path),
                           "--out", str(tmp_path / "o")])
    assert rc == 2
    assert "frame index 60 is out of range: the sequence has 50 frames" in capsys.readouterr().err


def test_two_view_refuses_images_of_different_sizes(tmp_path, untrained_model_path, capsys):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(a), np.zeros((96, 128, 3), np.uint8))
    cv2.imwrite(str(b), np.zeros((80, 100, 3), np.uint8))
    rc = two_view.main([str(a), str(b), "--model", str(untrained_model_path), "--out",
                        str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert f"{b}: is 100x80, {a} is 128x96" in err and "same camera" in err


def test_two_view_refuses_an_out_that_is_a_file_before_any_work(tmp_path, untrained_model_path,
                                                                 capsys, monkeypatch):
    a = tmp_path / "a.png"
    cv2.imwrite(str(a), np.zeros((96, 128, 3), np.uint8))
    (tmp_path / "afile").write_text("x")
    monkeypatch.setattr(two_view, "two_view_sfm", lambda *args: pytest.fail("work was done"))
    rc = two_view.main([str(a), str(a), "--model", str(untrained_model_path), "--out",
                        str(tmp_path / "afile")])
    assert rc == 2 and "afile: --out is a file, not a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one camera model or the other, not both
        two_view.main([str(a), str(a), "--hfov", "50", "--intrinsics", "1", "1", "1", "1"])
    assert "not allowed with argument" in capsys.readouterr().err
    # a rerun target that cannot be written: refused before the work, and nothing made
    (tmp_path / "old").mkdir()
    for target, named in (("bogus", "unknown rerun target"),
                          (f"save:{tmp_path / 'afile' / 'x.rrd'}", "not a folder")):
        rc = two_view.main([str(a), str(a), "--model", str(untrained_model_path), "--out",
                            str(tmp_path / "old"), "--rerun", target])
        assert rc == 2 and named in capsys.readouterr().err
    assert not list((tmp_path / "old").iterdir())


def test_fuse_labels_refuses_a_path_without_its_dataset(tmp_path, capsys):
    assert fuse_labels.main(["--path", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "--path is not used with --dataset synthetic" in capsys.readouterr().err


def test_fuse_labels_refuses_a_repeated_frame(capsys):
    with pytest.raises(SystemExit):
        fuse_labels.main(["--frames", "0", "2", "0"])
    assert "--frames: index 0 is given more than once" in capsys.readouterr().err


def test_fuse_labels_refuses_a_source_without_poses_before_loading_a_model(tmp_path, capsys):
    # NYUv2's labelled set is single images: it used to fail at the first view, after the
    # model had loaded, with "needs a depth image and a pose for every frame"
    with pytest.raises(SystemExit) as exc:
        fuse_labels.main(["--dataset", "nyuv2", "--path", str(tmp_path / "nyu.mat"),
                          "--frames", "0", "1", "--model", str(tmp_path / "no_model.pt"),
                          "--out", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--dataset nyuv2: its frames are single images without camera poses" in err
    assert "synthetic | folder | tum | 7scenes | scenenet" in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("intrinsics, message", [
    (["525", "525", "319.5", "239.5"], "principal point (319.5, 239.5) lies outside the 128x96"),
    (["-1", "1", "1", "1"], "--intrinsics: invalid camera intrinsics fx=-1.0"),
])
def test_two_view_refuses_intrinsics_that_do_not_fit_the_image(
        tmp_path, untrained_model_path, capsys, intrinsics, message):
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    for path in (a, b):
        cv2.imwrite(str(path), np.zeros((96, 128, 3), np.uint8))
    rc = two_view.main([str(a), str(b), "--intrinsics", *intrinsics, "--model",
                        str(untrained_model_path), "--out", str(tmp_path / "o")])
    assert rc == 2
    err = capsys.readouterr().err
    assert message in err and str(a) in err
    assert not (tmp_path / "o").exists()


def test_two_view_starts_from_the_given_motion_and_writes_it(monkeypatch, tmp_path):
    import networks
    from scenecode_graph import two_view
    from scenecode_graph.oracle import OracleDecoder
    seq = SyntheticSequence(seed=4, num_frames=2, width=64, height=48, baseline="small")
    monkeypatch.setattr(networks, "precompute",
                        lambda model, frames, levels: [OracleDecoder(levels=levels)(f)
                                                       for f in frames])
    monkeypatch.setattr(two_view, "optimise_map", lambda *a, **k: [])
    T_ba = gtsam.Pose3(gtsam.Rot3.Rz(0.2), np.array([0.1, -0.05, 0.02]))
    result = two_view.two_view_sfm(None, seq[0], seq[1], initial_T_ba=T_ba, align=False)
    assert result.T_ba.equals(T_ba, 1e-9)
    # two_view.json holds that motion (not its inverse) and the map's codes
    two_view.write_two_view_outputs(tmp_path, result)
    summary = json.loads((tmp_path / "two_view.json").read_text())
    np.testing.assert_allclose(summary["T_ba_matrix"], T_ba.matrix(), atol=1e-12)
    np.testing.assert_allclose(summary["T_ba_translation_m"], [0.1, -0.05, 0.02], atol=1e-12)
    assert summary["T_ba_rotation_deg"] == pytest.approx(np.rad2deg(0.2))
    for i, view in enumerate("ab"):
        assert summary["codes"][view]["depth"] == result.kmap.depth_code(i).tolist()
        assert summary["codes"][view]["semantic"] == result.kmap.semantic_code(i).tolist()


def test_two_view_warns_of_a_principal_point_far_from_the_centre():
    # intrinsics for twice the image's size put it at the corner: inside, but suspicious
    with pytest.warns(UserWarning, match=r"principal point \(319.5, 239.5\) is far from the "
                                         r"centre of the 320x240 image"):
        cam = two_view.intrinsics_camera([525, 525, 319.5, 239.5], 320, 240, "a.png")
    assert cam.cx == 319.5
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a central one: no warning
        two_view.intrinsics_camera([262.5, 262.5, 159.5, 119.5], 320, 240, "a.png")


def test_two_view_aligns_with_points_leaving_the_view_free_unless_told(monkeypatch,
                                                                        untrained_model_path):
    """The alignment starts from the identity, where the out-of-view charge did worse on
    training-range pairs (benchmarks/README.md): two_view_sfm's default alignment has it off
    whatever TrackingConfig's default; a caller's config is used as given."""
    from networks import load_model
    from scenecode_graph.tracking import Tracker, TrackingConfig
    seen = []
    real = Tracker.__init__

    def spy(self, config=TrackingConfig()):
        seen.append(config.out_of_view_cost)
        real(self, config)
    monkeypatch.setattr(Tracker, "__init__", spy)
    model = load_model(untrained_model_path)
    seq = SyntheticSequence(seed=4, num_frames=2, width=128, height=96, baseline="small")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the untrained model's alignment may fail
        two_view.two_view_sfm(model, seq[0], seq[1])
        two_view.two_view_sfm(model, seq[0], seq[1],
                              tracking=TrackingConfig(out_of_view_cost=2.0))
    assert seen == [0.0, 2.0] and two_view.ALIGNMENT.out_of_view_cost == 0.0
