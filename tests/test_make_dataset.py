import json
import subprocess
import sys

import numpy as np

from scenecode_graph.data.folder_format import FolderDataset
from scenecode_graph.data.synthetic import SyntheticSequence
from scenecode_graph.make_dataset import main


def test_make_dataset_end_to_end_reads_back(tmp_path):
    out = tmp_path / "ds"
    assert main(["--scenes", "2", "--frames", "3", "--out", str(out), "--width", "64",
                 "--height", "48", "--seed", "5"]) == 0
    ds = FolderDataset(out)
    assert ds.sequences == ["scene_0000005", "scene_0000006"]
    for seed, name in zip((5, 6), ds.sequences):
        src = ds.sequence(name)
        ref = SyntheticSequence(seed=seed, num_frames=3, width=64, height=48)
        assert len(src) == 3
        assert src.camera.width == 64 and abs(src.camera.fx - ref.camera.fx) < 1e-9
        for i in (0, 2):
            got, want = src[i], ref[i]
            assert np.abs(got.rgb - want.rgb).max() <= 1 / 255 + 1e-6      # 8-bit PNG
            np.testing.assert_allclose(got.depth, want.depth, atol=1.5 / 5000)  # 0.2 mm steps
            np.testing.assert_array_equal(got.labels, want.labels)
            np.testing.assert_array_equal(got.instances, want.instances)
            np.testing.assert_allclose(got.pose.matrix(), want.pose.matrix(), atol=1e-6)
    # a second run keeps what is there (resume) and adds the missing scene
    assert main(["--scenes", "3", "--frames", "3", "--out", str(out), "--width", "64",
                 "--height", "48", "--seed", "5"]) == 0
    assert FolderDataset(out).sequences == ["scene_0000005", "scene_0000006", "scene_0000007"]


def test_make_dataset_rejects_bad_arguments(tmp_path):
    r = subprocess.run([sys.executable, "-m", "scenecode_graph.make_dataset", "--scenes", "0",
                        "--frames", "2", "--out", str(tmp_path / "x")],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "--scenes" in r.stderr and ">= 1" in r.stderr


def test_a_kept_sequence_of_another_length_or_size_is_refused(tmp_path, capsys):
    out = tmp_path / "ds"
    args = ["--scenes", "1", "--out", str(out), "--width", "64", "--height", "48"]
    assert main(args + ["--frames", "2"]) == 0
    assert main(args + ["--frames", "3"]) == 2  # before: 'wrote 1 sequences', still 2 frames
    err = capsys.readouterr().err
    assert "scene_0000000" in err and "holds 2 frames at 64x48" in err and "--overwrite" in err
    assert len(FolderDataset(out).sequence("scene_0000000")) == 2  # nothing lost
    assert main(args + ["--frames", "3", "--overwrite"]) == 0
    assert len(FolderDataset(out).sequence("scene_0000000")) == 3
    assert main(args + ["--frames", "3"]) == 0  # the same request again: a resume
    assert "kept 1 sequence(s)" in capsys.readouterr().out
    # a refusal comes before anything is written: scene 1 is not added
    assert main(args[:1] + ["2"] + args[2:] + ["--frames", "4"]) == 2
    assert FolderDataset(out).sequences == ["scene_0000000"]


def test_bad_outputs_and_held_out_rooms_are_refused_before_rendering(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    assert main(["--scenes", "1", "--frames", "2", "--out", str(tmp_path / "afile")]) == 2
    assert "afile: --out is a file, not a folder for the outputs" in capsys.readouterr().err
    # the last training room is 999,999: one more would be a held-out (test) room
    assert main(["--scenes", "2", "--frames", "2", "--out", str(tmp_path / "ds"), "--seed",
                 "999999"]) == 2
    assert "reaches the held-out rooms" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
    # a dataset.json that is not an index: refused before a sequence is rendered into place
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "dataset.json").write_text(
        '{"format": "scenecode-folder", "version": 1}')
    assert main(["--scenes", "1", "--frames", "2", "--out", str(tmp_path / "bad"),
                 "--width", "32", "--height", "24"]) == 2
    assert "'sequences' must be a list" in capsys.readouterr().err
    assert sorted(p.name for p in (tmp_path / "bad").iterdir()) == ["dataset.json"]


def test_a_resume_registers_a_sequence_a_stopped_run_left_unlisted(tmp_path, capsys):
    """A stop between a sequence folder's rename and its listing leaves it on disk but not in
    dataset.json: the resume keeps the folder and lists it, instead of training without it."""
    out = tmp_path / "ds"
    args = ["--scenes", "2", "--frames", "2", "--out", str(out), "--width", "32",
            "--height", "24"]
    assert main(args) == 0
    index = json.loads((out / "dataset.json").read_text())
    index["sequences"] = ["scene_0000000"]  # what the stop left
    (out / "dataset.json").write_text(json.dumps(index))
    assert FolderDataset(out).sequences == ["scene_0000000"]
    assert main(args) == 0
    assert "kept 2 sequence(s)" in capsys.readouterr().out
    assert FolderDataset(out).sequences == ["scene_0000000", "scene_0000001"]


def test_a_negative_seed_is_refused(tmp_path, capsys):
    """seed -2 with --hold-out would be room 999,998, a training room, written as held-out."""
    assert main(["--scenes", "2", "--frames", "2", "--out", str(tmp_path / "ds"), "--seed",
                 "-2", "--hold-out"]) == 2
    assert "--seed must be >= 0, got -2" in capsys.readouterr().err
    assert not (tmp_path / "ds").exists()
