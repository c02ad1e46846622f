import json

import gtsam
import numpy as np
import pytest

from scenecode_graph import atomic
from scenecode_graph import outputs as O
from scenecode_graph.classes import colourise
from scenecode_graph.data import image_io
from scenecode_graph.errors import DataError
from scenecode_graph.geometry import pose_from_tum


def _no_temp_files(folder):
    return [p.name for p in folder.iterdir() if p.name.endswith(".tmp")] == []


def test_exception_mid_write_keeps_old_file(tmp_path):
    target = tmp_path / "traj.txt"
    O.atomic_write_text(target, "old complete content\n")
    with pytest.raises(RuntimeError):
        with O.atomic_open(target) as f:
            f.write("half of the new")
            f.flush()
            raise RuntimeError("killed mid-write")
    assert target.read_text() == "old complete content\n"
    assert _no_temp_files(tmp_path)


def test_failing_writer_keeps_old_png_and_json(tmp_path, monkeypatch):
    png = tmp_path / "d.png"
    O.write_depth_png(png, np.full((3, 4), 1.0))
    before = png.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")
    monkeypatch.setattr(atomic.os, "fsync", boom)  # fails after the bytes went to the temp file
    with pytest.raises(OSError):
        O.write_depth_png(png, np.full((3, 4), 2.0))
    with pytest.raises(OSError):
        O.write_metrics_json(tmp_path / "metrics.json", {"ate_rmse_m": 0.1})
    assert png.read_bytes() == before
    assert not (tmp_path / "metrics.json").exists()
    assert _no_temp_files(tmp_path)


@pytest.mark.parametrize("writer", ["checkpoint", "per_image", "figure"])
def test_a_writer_that_fails_half_way_keeps_the_old_file_whole(writer, tmp_path, monkeypatch):
    """Checkpoints, per-image result files and figures: a write that stops half way (a full
    disk) leaves the last complete file byte for byte and no temp file. Each writer is
    stopped inside its own serialiser, after it has written part of the new file."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from benchmarks import common as bench_common
    from benchmarks import per_image
    from networks import checkpoint
    from networks.config import NetworkConfig
    from networks.cvae import SceneCodeNet

    model = SceneCodeNet(NetworkConfig(width=64, height=32, code_size=4, decoder_width=8,
                                       recognition_width=4))
    seeds, cms = [3], {2: {"single": [np.zeros((14, 14), np.int64)]}}
    write, module, name = {
        "checkpoint": (lambda p: checkpoint.save_checkpoint(p, model), checkpoint.torch, "save"),
        "per_image": (lambda p: per_image.save_per_image(p, cms, seeds, {}), per_image.np,
                      "savez_compressed"),
        "figure": (lambda p: bench_common.save_figure(plt.figure(), p), plt.Figure, "savefig"),
    }[writer]
    path = tmp_path / "file.png"
    write(path)
    before = path.read_bytes()

    def half_then_fail(*args, **kwargs):
        handle = next(a for a in args if hasattr(a, "write"))  # the open temp file
        handle.write(b"half of a new file")
        raise OSError("disk full")
    monkeypatch.setattr(module, name, half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        write(path)
    assert path.read_bytes() == before
    assert _no_temp_files(tmp_path)


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    poses = [gtsam.Pose3(gtsam.Rot3.Expmap(rng.normal(size=3)), rng.normal(size=3) * 3)
             for _ in range(6)]
    stamps = np.arange(6) * 0.033 + 1305031102.175
    path = O.write_tum_trajectory(tmp_path / "out" / "trajectory.txt", stamps, poses)
    lines = [line for line in path.read_text().splitlines() if not line.startswith("#")]
    assert len(lines) == 6
    for line, pose, t in zip(lines, poses, stamps):
        vals = [float(x) for x in line.split()]
        assert vals[0] == pytest.approx(t, abs=1e-6)
        assert pose_from_tum(vals[1:]).equals(pose, 1e-8)
    t2, p2 = O.read_tum_trajectory(path)
    assert np.allclose(t2, stamps, atol=1e-6)
    assert all(a.equals(b, 1e-8) for a, b in zip(p2, poses))


def test_tum_reader_names_file_and_line(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("# header\n0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0\n")
    with pytest.raises(DataError, match=r"bad.txt:3"):
        O.read_tum_trajectory(bad)
    with pytest.raises(DataError, match="timestamps"):
        O.write_tum_trajectory(tmp_path / "x.txt", [0.0], [])


def test_depth_png_scale_invalid_and_clip(tmp_path):
    d = np.array([[1.0, 0.0, np.nan], [2.5, 100.0, -1.0]])
    path = O.write_depth_png(tmp_path / "depth.png", d)
    back = image_io.read_depth(path, depth_factor=5000.0)
    assert back[0, 0] == pytest.approx(1.0) and back[1, 0] == pytest.approx(2.5)
    assert back[0, 1] == 0 and back[0, 2] == 0 and back[1, 2] == 0
    assert back[1, 1] == pytest.approx(65535 / 5000.0)


def test_label_pngs_raw_and_colour(tmp_path):
    lab = np.array([[0, 1, 13], [5, 12, 3]], np.uint8)
    raw, col = O.write_label_pngs(tmp_path / "kf_labels.png", lab)
    assert col.name == "kf_labels_colour.png"
    assert np.array_equal(image_io.read_labels(raw), lab)
    rgb = image_io.read_rgb(col)
    assert np.array_equal(np.rint(rgb * 255).astype(np.uint8), colourise(lab))
    with pytest.raises(DataError, match="0..13"):
        O.write_label_pngs(tmp_path / "x.png", np.array([[14]]))


def test_keyframe_pngs_and_colour_maps(tmp_path):
    ent = np.array([[0.0, O.MAX_ENTROPY], [np.nan, 1.0]])
    out = O.write_keyframe_pngs(tmp_path / "kf", 3, depth=np.ones((2, 2)),
                                labels=np.ones((2, 2), np.uint8), entropy=ent,
                                depth_std=np.array([[0.0, 0.1], [0.2, 0.3]]))
    assert sorted(out) == ["depth", "depth_std", "entropy", "labels", "labels_colour"]
    assert out["entropy"].name == "kf_000003_entropy.png"
    rgb = np.rint(image_io.read_rgb(out["entropy"]) * 255)
    assert rgb[1, 0].sum() == 0                        # NaN is black
    assert rgb[0, 1].sum() > rgb[0, 0].sum()           # magma: high entropy is brighter


def test_metrics_json_exact_keys(tmp_path):
    path = O.write_metrics_json(tmp_path / "metrics.json",
                                {"ate_rmse_m": np.float32(0.25), "miou_fused": float("nan"),
                                 "frames_per_second": 21})
    data = json.loads(path.read_text())
    assert list(data) == list(O.METRIC_KEYS)
    assert data["ate_rmse_m"] == pytest.approx(0.25)
    assert data["miou_fused"] is None and data["ate_rmse_sim3_m"] is None
    assert data["frames_per_second"] == 21.0
    with pytest.raises(DataError, match="unknown metrics"):
        O.write_metrics_json(tmp_path / "m2.json", {"ate": 1.0})


def test_atomic_write_json_is_strict(tmp_path):
    p = O.atomic_write_json(tmp_path / "r.json", {"a": np.arange(3), "b": {"c": np.inf},
                                                  "d": np.bool_(True)})
    assert json.loads(p.read_text()) == {"a": [0, 1, 2], "b": {"c": None}, "d": True}


def test_written_files_get_the_ordinary_mode(tmp_path):
    p = O.atomic_write_text(tmp_path / "sub" / "a.txt", "x")  # parent folders are made
    assert (p.stat().st_mode & 0o777) == O.FILE_MODE


def test_the_output_folder_lock_is_exclusive_and_released_on_error(tmp_path):
    from scenecode_graph.errors import DataError
    from scenecode_graph.outputs import output_folder_lock
    out = tmp_path / "new" / "folder"
    with output_folder_lock(out, "cmd") as held:
        assert held == out and out.is_dir()  # created
        with pytest.raises(DataError, match=r"another run \(cmd, pid \d+\)"):
            with output_folder_lock(out, "cmd"):
                pass
        with pytest.raises(DataError, match=r"another run \(cmd, pid"):  # any command's
            with output_folder_lock(out, "other"):
                pass
    (tmp_path / "afile").write_text("x")
    for bad, what in ((tmp_path / "afile", "is a file"),
                      (tmp_path / "afile" / "sub", "cannot be made: .*afile is a file")):
        with pytest.raises(DataError, match=f"--out {what}, not a folder for the outputs"):
            with output_folder_lock(bad, "cmd"):
                pass
    with pytest.raises(RuntimeError):
        with output_folder_lock(out, "cmd"):
            raise RuntimeError("the run failed")
    with output_folder_lock(out, "cmd"):  # free again after the failure
        pass


def test_the_output_folder_lock_names_an_unwritable_folder(tmp_path):
    from scenecode_graph.errors import DataError
    from scenecode_graph.outputs import output_folder_lock
    a_file = tmp_path / "results.txt"
    a_file.write_text("a user's file")
    with pytest.raises(DataError, match="results.txt: --out is a file, not a folder"):
        with output_folder_lock(a_file, "cmd"):
            pass
    assert a_file.read_text() == "a user's file"
