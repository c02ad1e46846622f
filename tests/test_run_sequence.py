"""The run_sequence CLI end to end: outputs, the .rrd read back, and faults in the input."""
import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from scenecode_graph import run_sequence
from scenecode_graph.data.folder_format import FolderWriter
from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.errors import DataError
from scenecode_graph.rerun_log import read_rrd_entities

METRICS = {"ate_rmse_m", "ate_rmse_sim3_m", "depth_abs_rel_zero_code", "depth_abs_rel_optimised",
           "miou_zero_code", "miou_fused", "frames_per_second", "final_refinement_seconds"}


def test_oracle_run_writes_every_output_and_a_readable_rrd(tmp_path, untrained_model_path,
                                                          capsys):
    out = tmp_path / "out"
    rrd = tmp_path / "run.rrd"
    rc = run_sequence.main(["--oracle", "--frames", "14", "--model", str(untrained_model_path),
                            "--out", str(out), "--rerun", f"save:{rrd}", "--quiet",
                            "--no-final-refinement"])
    assert rc == 0
    traj = [line for line in (out / "trajectory.txt").read_text().splitlines()
            if not line.startswith("#")]
    assert len(traj) == 14
    # the summary says which rule made each keyframe: one count per keyframe listed
    import re
    listed = len((out / "keyframes.txt").read_text().splitlines()) - 1
    made = re.search(r"keyframes (\d+) \(first 1((?:, [a-z_]+ \d+)*)\)", capsys.readouterr().out)
    assert made and int(made.group(1)) == listed > 1
    assert 1 + sum(int(n) for n in re.findall(r"\d+", made.group(2))) == listed
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) == METRICS
    assert metrics["final_refinement_seconds"] is None  # turned off
    assert metrics["miou_fused"] > metrics["miou_zero_code"]
    assert metrics["depth_abs_rel_optimised"] < metrics["depth_abs_rel_zero_code"]
    assert metrics["ate_rmse_m"] < 0.1
    # what the run was: every option (defaults included) and the config they made
    record = json.loads((out / "run.json").read_text())
    from scenecode_graph.slam import SlamConfig
    assert record["options"]["frames"] == 14 and record["options"]["oracle"] is True
    # options left unset are recorded as what the run took, not as null
    assert (record["options"]["seed"], record["options"]["baseline"]) == (0, "small")
    assert record["options"]["rerun"] == f"save:{rrd}"
    assert record["options"]["keyframe_min_zncc"] == SlamConfig().keyframe_min_zncc
    assert record["frames"] == {"first": 0, "last": 13, "stride": 1, "count": 14}
    assert record["options"]["final_refinement"] is False
    assert record["options"]["model"] == record["model"] == str(untrained_model_path)
    assert record["config"]["window"] == SlamConfig().window
    assert record["config"]["tracking"]["keep_better_start"] is False
    assert record["config"]["mapping"]["stages"] == list(SlamConfig().mapping.stages)
    kf_files = sorted(p.name for p in (out / "keyframes").iterdir())
    for suffix in ("depth", "labels", "labels_colour", "entropy", "depth_std"):
        assert f"kf_000000_{suffix}.png" in kf_files
    entities = {p.lstrip("/"): cols for p, cols in read_rrd_entities(rrd).items()}
    for path in ("world/camera", "world/camera/image/rgb", "world/keyframes/kf_0/image/depth",
                 "world/keyframes/kf_0/image/labels", "maps/kf_0/entropy", "maps/kf_0/depth_std",
                 "factor_graph", "world/trajectory/frames", "world/trajectory/optimised"):
        assert path in entities, path
    assert "factor_errors/geometry/total" in entities  # STAGE/total, as the README says
    for kind in ("photometric", "geometric", "code_prior"):  # and STAGE/KIND
        assert f"factor_errors/geometry/{kind}" in entities, sorted(entities)
    # each mapping update's errors are at the frame of its graph and maps, not the one before
    from rerun.chunk import RrdReader
    frames = {"/factor_graph": set(), "/factor_errors/joint/total": set()}
    for chunk in RrdReader(str(rrd)).stream():
        if chunk.entity_path in frames:
            frames[chunk.entity_path] |= set(chunk.to_record_batch().column("frame").to_pylist())
    assert None not in frames["/factor_errors/joint/total"]
    assert frames["/factor_errors/joint/total"] == frames["/factor_graph"] != set()
    # the graph view labels each factor with its error at the update's result: at the last
    # update they add up to the joint stage's final error (labels have 3 significant digits)
    graph_chunks = [c.to_record_batch() for c in RrdReader(str(rrd)).stream()
                    if c.entity_path == "/factor_graph"]
    last = graph_chunks[-1]
    labels = [lab for lab in last.column("GraphNodes:labels").to_pylist()[-1] if " " in lab]
    kinds = {lab.split(" ")[0] for lab in labels}
    assert {"photometric", "geometric", "semantic", "code_prior"} <= kinds, kinds
    joint = [c.to_record_batch() for c in RrdReader(str(rrd)).stream()
             if c.entity_path == "/factor_errors/joint/total"]
    final_error = joint[-1].column("Scalars:scalars").to_pylist()[-1][0]
    assert sum(float(lab.split(" ")[1]) for lab in labels) == pytest.approx(final_error,
                                                                           rel=1e-2)
    assert not list(tmp_path.glob(".*")), "no temporary files left behind"
    # nor where the atomic writers put theirs, beside their files; the lock file and the
    # run's marker stay
    assert sorted(p.name for p in out.glob(".*")) == [".run_sequence", ".scenecode_graph.lock"]
    assert not list((out / "keyframes").glob(".*"))


def test_the_incremental_backend_runs_end_to_end_with_its_own_uncertainty(tmp_path,
                                                                          untrained_model_path,
                                                                          monkeypatch):
    from scenecode_graph import uncertainty
    calls = []
    real = uncertainty.update_uncertainty

    def spy(kmap, graph, indices, level=0, marginals=None):
        calls.append(marginals)
        ok = real(kmap, graph, indices, level, marginals)
        assert all(ok.values())  # iSAM2 holds no keyframe fixed: every map is updated
        for i in ok:
            std = kmap[i].depth_std
            assert np.isfinite(std).all() and np.median(std) > 1e-4
        return ok
    monkeypatch.setattr(uncertainty, "update_uncertainty", spy)
    out = tmp_path / "out"
    rc = run_sequence.main(["--oracle", "--frames", "14", "--model", str(untrained_model_path),
                            "--out", str(out), "--rerun", "off", "--quiet",
                            "--no-final-refinement", "--backend", "isam2"])
    assert rc == 0
    assert calls and all(m is not None for m in calls)  # from iSAM2, not a Marginals rebuild
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["ate_rmse_m"] < 0.1
    assert metrics["depth_abs_rel_optimised"] < metrics["depth_abs_rel_zero_code"]
    keyframes = (out / "keyframes.txt").read_text().splitlines()[1:]
    for line in keyframes:
        assert (out / "keyframes" / f"kf_{int(line.split()[0]):06d}_depth_std.png").exists()


def test_final_refinement_moves_the_keyframes_and_writes_what_it_moved(tmp_path,
                                                                       untrained_model_path):
    def run(name, *extra):
        out = tmp_path / name
        rc = run_sequence.main(["--oracle", "--frames", "14", "--model",
                                str(untrained_model_path), "--out", str(out), "--rerun", "off",
                                "--quiet", *extra])
        assert rc == 0
        keyframes = [line.split() for line in (out / "keyframes.txt").read_text().splitlines()
                     if not line.startswith("#")]
        return json.loads((out / "metrics.json").read_text()), keyframes

    plain, kf_plain = run("plain", "--no-final-refinement")
    rrd = tmp_path / "refined.rrd"
    refined, kf_refined = run("refined", "--rerun", f"save:{rrd}")  # the default
    # the recording keeps the online map up to the last frame (13), the refined one after it
    from rerun.chunk import RrdReader
    frames = sorted({t for ch in RrdReader(str(rrd)).stream()
                     if ch.entity_path == "/world/trajectory/optimised"
                     for t in ch.to_record_batch().column("frame").to_pylist()})
    assert frames[-1] == 14 and frames[-2] <= 13
    assert set(refined) == METRICS
    assert plain["final_refinement_seconds"] is None and refined["final_refinement_seconds"] > 0
    assert len(kf_refined) == len(kf_plain) >= 2
    # the first keyframe holds the gauge; the others were moved, and keyframes.txt says so
    def pose_of(line):  # keyframes.txt: index, frame, timestamp, tx ty tz qx qy qz qw
        return np.array([float(v) for v in line[3:10]])

    assert kf_refined[0][:3] == kf_plain[0][:3]
    assert np.allclose(pose_of(kf_refined[0]), pose_of(kf_plain[0]), atol=1e-6)  # gauge prior
    assert any(not np.allclose(pose_of(a), pose_of(b), atol=1e-4)
               for a, b in zip(kf_refined[1:], kf_plain[1:]))
    assert refined["ate_rmse_m"] < 0.1


def _write_folder(root: Path, n=6, still=False, truth=True):
    """A folder sequence of ``n`` frames (``still``: all at the first pose; ``truth=False``:
    no depth or labels)."""
    seq = SyntheticSequence(seed=3, num_frames=n, width=128, height=96, baseline="small")
    if still:
        seq.poses = [seq.poses[0]] * n
    frames = list(seq)
    if not truth:
        from dataclasses import replace
        frames = [replace(f, depth=None, labels=None, instances=None) for f in frames]
    return FolderWriter(root).write_sequence("seq", frames), frames


def _run_folder(seq: Path, out: Path, model_path):
    """run_sequence on a folder sequence with the oracle: (exit status, warning messages)."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = run_sequence.main(["--dataset", "folder", "--path", str(seq), "--oracle", "--model",
                                str(model_path), "--out", str(out), "--quiet"])
    return rc, [str(w.message) for w in caught]


def test_unreadable_frame_is_skipped_with_a_warning(tmp_path, untrained_model_path):
    seq, _ = _write_folder(tmp_path / "data")
    (seq / "rgb" / "000002.png").write_bytes(b"not a png")
    rc, messages = _run_folder(seq, tmp_path / "out", untrained_model_path)
    assert rc == 0
    assert any("frame 2 skipped" in m and "000002.png" in m for m in messages)
    traj = (tmp_path / "out" / "trajectory.txt").read_text().splitlines()
    assert len([line for line in traj if not line.startswith("#")]) == 5


def test_a_sequence_whose_frames_cannot_be_read_is_refused_before_the_old_run_goes(
        tmp_path, untrained_model_path, capsys):
    seq, _ = _write_folder(tmp_path / "data")
    out = tmp_path / "out"
    assert _run_folder(seq, out, untrained_model_path)[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    assert {"metrics.json", "trajectory.txt", "run.rrd"} <= set(before)
    for png in sorted((seq / "rgb").glob("*.png"))[1:]:
        png.write_bytes(b"not a png")  # all but the first frame unreadable
    rc, _ = _run_folder(seq, out, untrained_model_path)
    err = capsys.readouterr().err
    assert rc == 2 and "only 1 of the 6 frames could be read (the first that could not: " \
        "frame 1: " in err and "000001.png" in err
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before


def test_frames_that_fail_only_during_the_run_still_stop_it(tmp_path, untrained_model_path,
                                                             monkeypatch, capsys):
    """The up-front check reads two frames; should the rest fail while the run reads them,
    the run still ends with the count, not with a trajectory of one frame."""
    seq, _ = _write_folder(tmp_path / "data")
    for png in sorted((seq / "rgb").glob("*.png"))[1:]:
        png.write_bytes(b"not a png")
    monkeypatch.setattr(run_sequence, "check_readable", lambda *args, **kwargs: None)
    rc, messages = _run_folder(seq, tmp_path / "out", untrained_model_path)
    assert rc == 2 and sum("skipped" in m for m in messages) == 5
    assert "only 1 of the 6 frames could be read (5 skipped" in capsys.readouterr().err


def test_an_error_during_the_run_keeps_its_recording_apart(tmp_path, untrained_model_path,
                                                           monkeypatch):
    """What a run recorded before an error is kept as run.partial.rrd at once (not at
    interpreter exit), and nothing passes for a complete recording."""
    from scenecode_graph.slam import SemanticSlam
    seq, _ = _write_folder(tmp_path / "data")
    process = SemanticSlam.process

    def failing(self, frame):
        if frame.index == 3:
            raise DataError("a fault in frame 3", "somewhere")
        return process(self, frame)
    monkeypatch.setattr(SemanticSlam, "process", failing)
    rc, messages = _run_folder(seq, tmp_path / "out", untrained_model_path)
    assert rc == 2
    assert any("kept as" in m and "run.partial.rrd" in m for m in messages)
    assert (tmp_path / "out" / "run.partial.rrd").is_file()
    assert not (tmp_path / "out" / "run.rrd").exists()


def test_frame_of_another_size_is_skipped_with_a_warning_naming_it(tmp_path,
                                                                   untrained_model_path):
    import cv2
    seq, _ = _write_folder(tmp_path / "data")
    for sub in ("rgb", "depth", "labels"):  # a consistent frame, just twice the size
        p = seq / sub / "000003.png"
        if p.exists():
            im = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(p), cv2.resize(im, (256, 192), interpolation=cv2.INTER_NEAREST))
    rc, messages = _run_folder(seq, tmp_path / "out", untrained_model_path)
    assert rc == 0
    assert any("frame 3 skipped" in m and "000003.png" in m
               and "colour image is 256x192 but the size in camera.json is 128x96" in m
               for m in messages), messages
    traj = (tmp_path / "out" / "trajectory.txt").read_text().splitlines()
    assert len([line for line in traj if not line.startswith("#")]) == 5
    assert json.loads((tmp_path / "out" / "metrics.json").read_text())["ate_rmse_m"] is not None


def test_a_camera_that_never_moves_still_gets_its_metrics(tmp_path, untrained_model_path,
                                                          capsys):
    """All estimated positions coincide: the Sim3 alignment has no scale, so that ATE is null
    and the summary says why; the run (exit 0) writes metrics.json and everything else."""
    seq, _ = _write_folder(tmp_path / "data", n=4, still=True)
    rc, _ = _run_folder(seq, tmp_path / "out", untrained_model_path)
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert set(metrics) == METRICS
    assert metrics["ate_rmse_sim3_m"] is None
    assert metrics["ate_rmse_m"] == pytest.approx(0.0, abs=1e-6)
    assert metrics["miou_fused"] is not None and metrics["depth_abs_rel_optimised"] is not None
    assert "ate_rmse_sim3_m n/a: similarity alignment needs at least two distinct estimated " \
        "positions" in captured.out
    traj = (tmp_path / "out" / "trajectory.txt").read_text().splitlines()
    assert len([line for line in traj if not line.startswith("#")]) == 4


def test_oracle_on_a_sequence_without_truth_is_refused_before_the_old_run_goes(
        tmp_path, untrained_model_path, capsys):
    seq, _ = _write_folder(tmp_path / "data", truth=False)
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("from an earlier run")
    rc, _ = _run_folder(seq, out, untrained_model_path)
    err = capsys.readouterr().err
    assert rc == 2
    assert "--oracle needs ground-truth depth and labels, and frame 0" in err
    assert "has no depth and no labels" in err and str(seq) in err
    assert (out / "metrics.json").read_text() == "from an earlier run"


@pytest.mark.parametrize("options, message", [
    (["--start", "100"], "--start 100 is past the end of the sequence, which has 6 frames "
                         "(0..5)"),
    (["--start", "6"], "--start 6 is past the end of the sequence"),
    (["--start", "4", "--end", "2"], "--end 2 must be after --start 4"),
    (["--start", "3", "--end", "3"], "--end 3 must be after --start 3"),
])
def test_an_empty_frame_range_is_refused_by_its_options(options, message, tmp_path,
                                                        untrained_model_path, capsys):
    out = tmp_path / "out"
    rc = run_sequence.main(["--frames", "6", *options, "--model", str(untrained_model_path),
                            "--out", str(out), "--quiet"])
    assert rc == 2 and f"synthetic: {message}" in capsys.readouterr().err
    assert not out.exists()  # refused before any work


def test_missing_frame_in_a_folder_is_a_clear_error(tmp_path, untrained_model_path, capsys):
    seq, _ = _write_folder(tmp_path / "data")
    (seq / "rgb" / "000004.png").unlink()
    rc = run_sequence.main(["--dataset", "folder", "--path", str(seq), "--model",
                            str(untrained_model_path), "--out", str(tmp_path / "out"), "--quiet"])
    assert rc == 2
    assert "000004.png" in capsys.readouterr().err


def test_too_short_a_sequence_is_refused_clearly(tmp_path, untrained_model_path, capsys):
    seq, _ = _write_folder(tmp_path / "data", n=2)
    rc = run_sequence.main(["--dataset", "folder", "--path", str(seq), "--end", "1", "--model",
                            str(untrained_model_path), "--out", str(tmp_path / "out"), "--quiet"])
    assert rc == 2
    assert "has 1 usable frame(s) (frames 0..0, stride 1); at least two are needed" in \
        capsys.readouterr().err


def test_unknown_format_and_missing_path_are_refused(tmp_path, untrained_model_path, capsys):
    with pytest.raises(SystemExit):
        run_sequence.main(["--dataset", "bogus"])
    rc = run_sequence.main(["--dataset", "tum", "--model", str(untrained_model_path), "--quiet"])
    assert rc == 2 and "needs --path" in capsys.readouterr().err
    rc = run_sequence.main(["--dataset", "tum", "--path", str(tmp_path / "nowhere"), "--model",
                            str(untrained_model_path), "--quiet"])
    assert rc == 2 and "nowhere" in capsys.readouterr().err


def test_options_of_another_source_are_refused_not_dropped(tmp_path, untrained_model_path,
                                                           capsys):
    """A --path without --dataset would run the built-in room; --frames with a folder would be
    ignored: both are refused, naming the options, before any work."""
    seq, _ = _write_folder(tmp_path / "data")
    out = tmp_path / "out"
    common = ["--model", str(untrained_model_path), "--out", str(out), "--quiet"]
    assert run_sequence.main(["--path", str(seq), *common]) == 2
    err = capsys.readouterr().err
    assert "--path is not used with --dataset synthetic (the default without --dataset): " \
        "pass --dataset folder|tum|7scenes|scenenet with it" in err
    assert run_sequence.main(["--dataset", "folder", "--path", str(seq), "--frames", "3",
                              "--baseline", "large", *common]) == 2
    assert "--frames, --baseline: for --dataset synthetic only, not folder" in \
        capsys.readouterr().err
    assert not out.exists()
    (tmp_path / "notes.txt").write_text("a user's file")  # --out on a file: named as --out,
    assert run_sequence.main(["--out", str(tmp_path / "notes.txt"), *common[:2]]) == 2
    assert "notes.txt: --out is a file, not a folder" in capsys.readouterr().err  # not rerun


def test_options_change_only_what_they_name_in_the_library_config():
    from scenecode_graph.slam import SlamConfig
    assert run_sequence.slam_config(run_sequence.parse_args([])) == SlamConfig()
    assert run_sequence.parse_args([]).final_refinement  # on unless turned off
    assert not run_sequence.parse_args(["--no-final-refinement"]).final_refinement
    cfg = run_sequence.slam_config(run_sequence.parse_args(
        ["--solver", "isam2", "--window", "3", "--mapping-level", "2", "--rgbd",
         "--link-neighbours", "3", "--backend", "isam2"]))
    default = SlamConfig()
    assert (cfg.mapping.solver.method, cfg.window, cfg.mapping.graph.level, cfg.rgbd,
            cfg.link_neighbours, cfg.backend) == ("isam2", 3, 2, True, 3, "isam2")
    assert default.backend == "window"
    assert cfg.mapping.graph.semantic == default.mapping.graph.semantic  # stride kept
    assert cfg.mapping.solver.max_iterations == default.mapping.solver.max_iterations
    assert cfg.tracking == default.tracking  # the tracker only where an option names it
    kbs = run_sequence.slam_config(run_sequence.parse_args(["--keep-better-start"]))
    assert kbs.tracking.keep_better_start and not default.tracking.keep_better_start
    assert kbs == replace(default, tracking=replace(default.tracking, keep_better_start=True))
    assert run_sequence.slam_config(run_sequence.parse_args([])) == default
    zncc = run_sequence.slam_config(run_sequence.parse_args(["--keyframe-min-zncc", "0.75"]))
    assert zncc == replace(default, keyframe_min_zncc=0.75)


def test_the_default_run_records_to_rerun_beside_its_outputs():
    args = run_sequence.parse_args(["--out", "some/dir"])
    assert run_sequence.rerun_target(args) == f"save:{Path('some/dir') / 'run.rrd'}"
    assert run_sequence.rerun_target(run_sequence.parse_args(["--rerun", "off"])) is None
    assert run_sequence.rerun_target(run_sequence.parse_args(["--rerun", "spawn"])) == "spawn"


@pytest.mark.parametrize("option, value, message", [
    ("--window", "0", "must be >= 1, got 0"),
    ("--link-neighbours", "-1", "must be >= 1, got -1"),
    ("--stride", "0", "must be >= 1, got 0"),
    ("--start", "-3", "must be >= 0, got -3"),
    ("--end", "-3", "must be >= 1, got -3"),
    ("--end", "0", "must be >= 1, got 0"),
    ("--frames", "1", "must be >= 2, got 1"),
    ("--window", "two", "invalid int>=1 value: 'two'"),
    ("--keyframe-min-zncc", "1.5", "must be a finite value >= 0 and <= 1, got 1.5"),
    ("--keyframe-min-zncc", "nan", "must be a finite value >= 0 and <= 1, got nan"),
])
def test_out_of_range_options_are_refused_by_name(option, value, message, capsys):
    # before, --window 0 and --link-neighbours 0 ran silently without mapping, --stride 0 as 1
    with pytest.raises(SystemExit):
        run_sequence.parse_args([option, value])
    assert f"argument {option}: {message}" in capsys.readouterr().err


def test_a_mapping_level_the_keyframes_lack_is_refused_before_any_work(capsys):
    with pytest.raises(SystemExit):  # by the option's name, not SlamConfig's field
        run_sequence.parse_args(["--mapping-level", "7"])
    assert "argument --mapping-level: invalid choice: 7 (choose from 0, 1, 2, 3)" in \
        capsys.readouterr().err


def test_a_seed_past_the_held_out_rooms_is_refused_by_name(untrained_model_path, capsys):
    assert run_sequence.main(["--seed", "1000000", "--model", str(untrained_model_path)]) == 2
    assert "--seed is the held-out room's index i (seed 1,000,000 + i): held-out scene index " \
        "must be in 0..999999, got 1000000" in capsys.readouterr().err


def test_a_rerun_into_the_same_folder_replaces_the_previous_run(tmp_path, untrained_model_path,
                                                                  capsys, monkeypatch):
    out = tmp_path / "out"
    (out / "keyframes").mkdir(parents=True)
    stale = [out / "keyframes" / "kf_000099_depth.png", out / "metrics.json", out / "run.rrd",
             out / ".run.rrd.abc123.tmp"]
    for path in stale:
        path.write_text("from an earlier run")
    (out / "run.rrd").write_text("RRF2, a recording from an earlier run")  # (its magic)
    mine = out / "notes.txt"  # not this command's: kept
    mine.write_text("a user's file")
    # files of a run's names in a folder that no run marked are someone else's: refused
    rc = run_sequence.main(["--oracle", "--frames", "6", "--model", str(untrained_model_path),
                            "--out", str(out), "--rerun", "off", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and all(p.exists() for p in stale)
    assert "which no run_sequence run wrote there (no .run_sequence marker" in err
    # ... also with the default recording into the folder: refused before it opens
    rc = run_sequence.main(["--oracle", "--frames", "6", "--model", str(untrained_model_path),
                            "--out", str(out), "--quiet"])
    assert rc == 2 and all(p.exists() for p in stale)
    assert not (out / "run.partial.rrd").exists()
    assert [p.name for p in out.glob(".run.rrd.*.tmp")] == [".run.rrd.abc123.tmp"]  # planted
    capsys.readouterr()
    # a run from before the marker is known by its keyframes.txt
    (out / "keyframes.txt").write_text("# keyframe frame timestamp tx ty tz qx qy qz qw\n")
    stale.append(out / "keyframes.txt")
    # a malformed rerun target is refused before anything is removed
    rc = run_sequence.main(["--oracle", "--frames", "6", "--model", str(untrained_model_path),
                            "--out", str(out), "--rerun", "bogus", "--quiet"])
    assert rc == 2 and all(p.exists() for p in stale)
    # ... and so is one that cannot be written (a file where its folder should be)
    rc = run_sequence.main(["--oracle", "--frames", "6", "--model", str(untrained_model_path),
                            "--out", str(out), "--rerun", f"save:{mine}/run.rrd", "--quiet"])
    assert rc == 2 and all(p.exists() for p in stale)
    assert "not a folder" in capsys.readouterr().err
    # ... and so is one of the run's own outputs, which the recording would replace when it
    # is moved into place at the end (a keyframes.txt that does not exist yet, too)
    for own in ("metrics.json", "run.json", "keyframes.txt", "keyframes/kf_000_depth.png"):
        rc = run_sequence.main(["--oracle", "--frames", "6", "--model",
                                str(untrained_model_path), "--out", str(out), "--rerun",
                                f"save:{out / own}", "--quiet"])
        assert rc == 2 and all(p.exists() for p in stale)
        assert "is one of this command's own outputs" in capsys.readouterr().err
    # ... and so is a viewer to spawn that is not there, or one that cannot start (it used to
    # fail only after the old run had been removed)
    from scenecode_graph import rerun_log
    spawn = ["--oracle", "--frames", "6", "--model", str(untrained_model_path), "--out",
             str(out), "--rerun", "spawn", "--quiet"]
    monkeypatch.setattr(rerun_log, "viewer_executable", lambda: None)
    assert run_sequence.main(spawn) == 2 and all(p.exists() for p in stale)
    assert "no rerun viewer found" in capsys.readouterr().err

    def cannot_start(**kwargs):
        raise RuntimeError("Failed to find Rerun Viewer executable in PATH")
    monkeypatch.setattr(rerun_log, "viewer_executable", lambda: "/nowhere/rerun")
    monkeypatch.setattr(rerun_log.rr, "spawn", cannot_start)
    assert run_sequence.main(spawn) == 2 and all(p.exists() for p in stale)
    assert "could not start the viewer /nowhere/rerun" in capsys.readouterr().err
    # ... or one that starts and exits at once (no display): nothing ever answers. It used to
    # run on, and lose its recording at the end
    spawned = []
    monkeypatch.setattr(rerun_log.rr, "spawn", lambda **kwargs: spawned.append(kwargs))
    monkeypatch.setattr(rerun_log, "viewer_reachable", lambda url, timeout=1.0: False)
    monkeypatch.setattr(rerun_log, "SPAWN_WAIT_S", 0.3)
    assert run_sequence.main(spawn) == 2 and all(p.exists() for p in stale)
    assert "started but does not answer" in capsys.readouterr().err
    # started without connecting (the connect comes after the wait), on the port waited at
    assert [(k["connect"], k["port"]) for k in spawned] == [(False, 9876)]
    rc = run_sequence.main(["--oracle", "--frames", "6", "--model", str(untrained_model_path),
                            "--out", str(out), "--rerun", "off", "--quiet",
                            "--no-final-refinement"])
    assert rc == 0 and "replacing the previous run" in capsys.readouterr().out
    assert not any(p.exists() for p in stale[:1] + stale[2:4])  # metrics, keyframes: new
    assert json.loads((out / "metrics.json").read_text())["ate_rmse_m"] is not None
    assert mine.read_text() == "a user's file"
    listed = {line.split()[0] for line in (out / "keyframes.txt").read_text().splitlines()
              if not line.startswith("#")}
    pngs = {p.name[3:9].lstrip("0") or "0" for p in (out / "keyframes").glob("kf_*_depth.png")}
    assert pngs == listed


def test_a_second_run_into_a_folder_in_use_is_refused_and_touches_nothing(
        tmp_path, untrained_model_path, capsys):
    import os
    from scenecode_graph.outputs import output_folder_lock
    out = tmp_path / "out"
    out.mkdir()
    (out / "metrics.json").write_text("the running run's")
    (out / run_sequence.RUN_MARKER).write_text("the running run's marker")
    args = ["--oracle", "--frames", "6", "--model", str(untrained_model_path), "--out", str(out),
            "--rerun", "off", "--quiet", "--no-final-refinement"]
    with output_folder_lock(out, "run_sequence"):  # stands for a run still going
        assert run_sequence.main(args) == 2
        err = capsys.readouterr().err
        assert f"another run (run_sequence, pid {os.getpid()})" in err and str(out) in err
        assert (out / "metrics.json").read_text() == "the running run's"
    assert run_sequence.main(args) == 0  # the lock went with its holder


def test_a_run_holds_its_folder_for_the_whole_run(tmp_path, untrained_model_path,
                                                  monkeypatch, capsys):
    out = tmp_path / "out"
    args = ["--oracle", "--frames", "6", "--model", str(untrained_model_path), "--out", str(out),
            "--rerun", "off", "--quiet", "--no-final-refinement"]
    inner = []
    run_into = run_sequence.run_into

    def run_into_with_a_second_run(*a, **kw):  # another run starts while this one works
        inner.append(run_sequence.main(args))
        return run_into(*a, **kw)
    monkeypatch.setattr(run_sequence, "run_into", run_into_with_a_second_run)
    assert run_sequence.main(args) == 0
    assert inner == [2] and "another run (run_sequence" in capsys.readouterr().err


@pytest.mark.parametrize("signame", ["SIGTERM", "SIGINT"])
def test_a_signal_stops_a_run_with_one_line_and_its_files_whole(tmp_path, untrained_model_path,
                                                                signame):
    """SIGTERM (timeout, a job scheduler) unwinds like Ctrl-C: one line instead of a
    traceback, the trajectory written so far complete, the recording kept apart; and the
    process still ends by SIGTERM, as a scheduler or a shell loop expects."""
    import os
    import signal
    import subprocess
    import sys
    import time
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "scenecode_graph.run_sequence", "--oracle", "--frames", "200",
         "--model", str(untrained_model_path), "--out", str(out), "--quiet",
         "--no-final-refinement"], stderr=subprocess.PIPE, text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        # a shell's background job (CI) starts with SIGINT ignored, and Python then leaves it
        # ignored: the run gets the disposition a terminal's foreground command has
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    while not (out / "trajectory.txt").is_file() and time.time() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, "the run ended before it could be stopped"
    proc.send_signal(getattr(signal, signame))
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == -getattr(signal, signame)
    assert "interrupted: stopped before the end" in err and "Traceback" not in err
    rows = [line.split() for line in (out / "trajectory.txt").read_text().splitlines()
            if not line.startswith("#")]
    assert rows and all(len(r) == 8 for r in rows)  # whole lines only
    assert (out / "run.partial.rrd").is_file() and not (out / "run.rrd").exists()
    assert not (out / "metrics.json").exists()


def test_a_file_where_the_keyframes_folder_goes_is_refused_before_any_work(
        tmp_path, untrained_model_path, capsys):
    out = tmp_path / "o"
    out.mkdir()
    (out / "keyframes").write_text("a file")  # used to end in FileExistsError, after the run
    rc = run_sequence.main(["--oracle", "--frames", "6", "--model", str(untrained_model_path),
                            "--out", str(out), "--rerun", "off", "--quiet"])
    assert rc == 2
    assert "o/keyframes: is a file where the outputs' folder keyframes/ goes" in \
        capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["keyframes"]


def test_an_os_error_while_writing_is_one_line_naming_the_path(capsys):
    from scenecode_graph.errors import run_cli

    def body(_):
        raise FileExistsError(17, "File exists", "o/keyframes")
    assert run_cli(body) == 1
    assert capsys.readouterr().err == "error: o/keyframes: File exists\n"


def test_the_summary_counts_frames_lost_by_tracking():
    # a run whose tracker rejected 2 of 3 frames used to say "frames 3 (0 skipped on reading)"
    metrics = dict.fromkeys(["frames_per_second", "ate_rmse_m", "ate_rmse_sim3_m",
                             "depth_abs_rel_zero_code", "depth_abs_rel_optimised",
                             "miou_zero_code", "miou_fused"])
    text = run_sequence.summary(metrics, 3, 1, 0, "out", {"ate_rmse_m": "one frame tracked"},
                                lost=2)
    assert text.splitlines()[0].startswith("frames 3 (0 skipped on reading, 2 lost by "
                                           "tracking), keyframes 1")
    assert "ate_rmse_m n/a: one frame tracked" in text
    assert "ATE RMSE n/a (SE3), n/a (Sim3)" in text  # no unit on a missing value
    # and says which keyframe rule made each keyframe
    text = run_sequence.summary(metrics, 9, 3, 0, "out", made_by={"translation": 1, "first": 1,
                                                                  "zncc": 1})
    assert "keyframes 3 (first 1, translation 1, zncc 1), " in text.splitlines()[0]
    metrics.update(ate_rmse_m=0.1234, ate_rmse_sim3_m=0.1)
    assert "ATE RMSE 0.123 m (SE3), 0.100 m (Sim3)" in run_sequence.summary(metrics, 3, 1, 0,
                                                                           "out")
