"""Bad input gives a DataError naming the file (and line), never a bare traceback or wrong data."""
import json
import re

import cv2
import numpy as np
import pytest

from scenecode_graph.data.folder_format import FolderDataset, FolderSource, FolderWriter
from scenecode_graph.data.frame import Frame
from scenecode_graph.data.nyuv2 import NYUv2Source
from scenecode_graph.data.scenenet import SceneNetSource
from scenecode_graph.data.seven_scenes import SevenScenesSource
from scenecode_graph.data.tum import TUMSource
from scenecode_graph.errors import DataError
from test_folder_format import make_frames
from test_loaders import SMALL, write_7scenes, write_nyu, write_scenenet, write_tum


def raises_at(path, line=None, what=""):
    """pytest.raises for a DataError whose message starts with ``path[:line]: `` then ``what``."""
    where = str(path) if line is None else f"{path}:{line}"
    return pytest.raises(DataError, match=re.escape(where + ": ") + what)


@pytest.fixture
def folder_seq(tmp_path):
    return FolderWriter(tmp_path / "ds").write_sequence("s", make_frames(2))


def tum_lines(root, name):
    return (root / name).read_text().splitlines()


# -- images ----------------------------------------------------------------------------------
def test_missing_colour_image(tmp_path):
    write_tum(tmp_path, n=2)
    t, rel = tum_lines(tmp_path, "rgb.txt")[2].split()
    (tmp_path / rel).unlink()
    with raises_at(tmp_path / rel, what="file not found"):
        TUMSource(tmp_path, camera=SMALL)[1]


def test_missing_depth_image_of_one_frame(folder_seq):
    (folder_seq / "depth" / "000001.png").unlink()
    src = FolderSource(folder_seq)
    src[0]
    with raises_at(folder_seq / "depth" / "000001.png", what="file not found"):
        src[1]


def test_corrupt_image(folder_seq):
    path = folder_seq / "rgb" / "000000.png"
    path.write_bytes(b"\x89PNG\r\n\x1a\n this is not really a png")
    with raises_at(path, what="cannot decode image"):
        FolderSource(folder_seq)[0]


def test_depth_of_another_size_than_its_image(tmp_path):
    write_7scenes(tmp_path, n=1)
    path = tmp_path / "frame-000000.depth.png"
    cv2.imwrite(str(path), np.full((240, 320), 1000, np.uint16))
    with raises_at(path, what="depth is 320x240 but its colour image is 640x480"):
        SevenScenesSource(tmp_path)[0]


def test_nan_in_float_depth_file(tmp_path):
    write_tum(tmp_path, n=1)
    d = np.full(SMALL.shape, 1.5, np.float32)
    d[3, 4] = np.nan
    cv2.imwrite(str(tmp_path / "depth" / "float.tiff"), d)
    t = tum_lines(tmp_path, "depth.txt")[1].split()[0]
    (tmp_path / "depth.txt").write_text(f"{t} depth/float.tiff\n")
    with raises_at(tmp_path / "depth" / "float.tiff", what="depth contains NaN"):
        TUMSource(tmp_path, camera=SMALL)[0]


def test_negative_float_depth(tmp_path):
    write_tum(tmp_path, n=1)
    d = np.full(SMALL.shape, 1.5, np.float32)
    d[0, 0] = -0.25
    np.save(tmp_path / "depth" / "neg.npy", d)
    t = tum_lines(tmp_path, "depth.txt")[1].split()[0]
    (tmp_path / "depth.txt").write_text(f"{t} depth/neg.npy\n")
    with raises_at(tmp_path / "depth" / "neg.npy", what="depth contains negative values"):
        TUMSource(tmp_path, camera=SMALL)[0]


def test_8bit_depth_png_is_refused(folder_seq):
    path = folder_seq / "depth" / "000000.png"
    cv2.imwrite(str(path), np.full((24, 32), 7, np.uint8))
    with raises_at(path, what="integer depth must be 16-bit"):
        FolderSource(folder_seq)[0]


@pytest.mark.filterwarnings("ignore:.*mapped to the 13 classes by name")
def test_nan_depth_in_nyuv2_mat(tmp_path):
    write_nyu(tmp_path / "nyu.mat", n=1, depth_fill=np.nan)
    with raises_at(f"{tmp_path / 'nyu.mat'} (frame 0)", what="depth contains NaN"):
        NYUv2Source(tmp_path / "nyu.mat")[0]


# -- poses -----------------------------------------------------------------------------------
def test_rotation_not_orthonormal(tmp_path):
    write_7scenes(tmp_path, n=1)
    path = tmp_path / "frame-000000.pose.txt"
    path.write_text("1.2 0 0 0.5\n0 1 0 0\n0 0 1 0\n0 0 0 1\n")
    with raises_at(path, what="rotation is not orthonormal"):
        SevenScenesSource(tmp_path)[0]


def test_quaternion_not_unit_names_line(tmp_path):
    write_tum(tmp_path, n=1)
    lines = tum_lines(tmp_path, "groundtruth.txt")
    f = lines[3].split()
    lines[3] = " ".join(f[:4] + ["0.5", "0.5", "0.5", "0.9"])
    (tmp_path / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    with raises_at(tmp_path / "groundtruth.txt", 4, "quaternion is not unit length"):
        TUMSource(tmp_path, camera=SMALL)


# -- labels ----------------------------------------------------------------------------------
def test_label_id_outside_class_map(folder_seq):
    path = folder_seq / "labels" / "000000.png"
    lab = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    lab[2, 2], lab[3, 3] = 20, 255
    cv2.imwrite(str(path), lab)
    with raises_at(path, what=r"label ids outside the class map 0\.\.13 \(found 20, 255\): "
                              r"map your classes .* to 0, unknown"):
        FolderSource(folder_seq)[0]


def test_millimetre_depth_read_with_the_default_factor_warns_once(folder_seq):
    """Millimetre depth (Kinect, 7-Scenes) written into the folder format under the default
    factor 5000 reads 5 times too close: the first depth image of the sequence says so, and
    names the setting; depth in the right unit, or the factor 1000, reads without a warning."""
    import json
    import warnings
    with warnings.catch_warnings():  # metres (median about 4 m) under the default: silent
        warnings.simplefilter("error")
        FolderSource(folder_seq)[0]
    for name in ("000000.png", "000001.png"):
        path = folder_seq / "depth" / name
        metres = cv2.imread(str(path), cv2.IMREAD_UNCHANGED) / 5000.0
        cv2.imwrite(str(path), np.rint(metres * 1000).astype(np.uint16))  # millimetres
    with pytest.warns(UserWarning, match=r"000000.png: median depth 0\.\d\d m with "
                                         r"depth_factor 5000: .*\"depth_factor\": 1000") as seen:
        source = FolderSource(folder_seq)
        source[0], source[1]
    assert len(seen) == 1
    camera = json.loads((folder_seq / "camera.json").read_text())
    (folder_seq / "camera.json").write_text(json.dumps(dict(camera, depth_factor=1000)))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        depth = FolderSource(folder_seq)[0].depth
    assert np.median(depth[depth > 0]) > 1.0


def test_in_memory_frames_with_infinite_depth_or_fractional_labels(tmp_path):
    """Frames built in code (a ListSource, a user's loader) pass the checks the files do:
    0, not inf, marks invalid depth, and labels are integer ids, not 2.7."""
    rgb = np.zeros(SMALL.shape + (3,), np.float32)
    depth = np.full(SMALL.shape, 1.5, np.float32)
    depth[1, 1] = np.inf
    with pytest.raises(DataError, match=r"mine: depth contains infinite values \(use 0"):
        Frame(rgb, SMALL, depth=depth, source="mine").validate()
    labels = np.full(SMALL.shape, 2.7)
    with pytest.raises(DataError, match="mine: labels must be integer class ids, got float64"):
        Frame(rgb, SMALL, labels=labels, source="mine").validate()
    Frame(rgb, SMALL, depth=np.where(np.isinf(depth), 0, depth),
          labels=labels.astype(np.uint8), source="mine").validate()  # the fixed frame passes


@pytest.mark.filterwarnings("ignore:.*mapped to the 13 classes by name")
def test_nyuv2_raw_label_outside_names(tmp_path):
    labels = np.ones((1, 480, 640), np.uint16)
    labels[0, 200, 300] = 9  # only 5 names
    write_nyu(tmp_path / "nyu.mat", n=1, labels=labels)
    with raises_at(f"{tmp_path / 'nyu.mat'} (frame 0)", what=r"raw label ids 1\.\.9 outside"):
        NYUv2Source(tmp_path / "nyu.mat")[0]


def test_scenenet_instance_missing_from_mapping(tmp_path):
    write_scenenet(tmp_path, n=1)
    side = json.loads((tmp_path / "scenenet.json").read_text())
    del side["instance_to_class"]["7"]
    (tmp_path / "scenenet.json").write_text(json.dumps(side))
    with raises_at(tmp_path / "instance" / "0.png", what=r"instance ids \[7\] missing"):
        SceneNetSource(tmp_path)[0]


# -- empty sequences -------------------------------------------------------------------------
def test_empty_folder_sequence(folder_seq):
    for p in (folder_seq / "rgb").iterdir():
        p.unlink()
    with raises_at(folder_seq, what="empty sequence"):
        FolderSource(folder_seq)
    # frames of another format: the message names the expected names and what it found
    for name in ("000000.jpg", "000001.jpg"):
        (folder_seq / "rgb" / name).write_bytes(b"")
    with raises_at(folder_seq, what=r"empty sequence: no frames in rgb/, which should hold "
                                    r"000000\.png, 000001\.png, \.\.\. \(found 000000\.jpg, "
                                    r"000001\.jpg\)"):
        FolderSource(folder_seq)
    # three are all named, without a "..."; a fourth is left to the "..."
    for count, shown in ((3, r"000002\.jpg\)"), (4, r"000002\.jpg, \.\.\.\)")):
        (folder_seq / "rgb" / f"00000{count - 1}.jpg").write_bytes(b"")
        with raises_at(folder_seq,
                       what=r"empty sequence: .*\(found 000000\.jpg, 000001\.jpg, " + shown):
            FolderSource(folder_seq)


def test_empty_tum_sequence(tmp_path):
    write_tum(tmp_path, n=1)
    (tmp_path / "rgb.txt").write_text("# color images\n")
    with raises_at(tmp_path / "rgb.txt", what="empty sequence"):
        TUMSource(tmp_path, camera=SMALL)


def test_writing_no_frames(tmp_path):
    with pytest.raises(DataError, match="empty sequence"):
        FolderWriter(tmp_path).write_sequence("s", [])
    assert not (tmp_path / "s").exists()


# -- malformed text --------------------------------------------------------------------------
def test_malformed_tum_list_line(tmp_path):
    write_tum(tmp_path, n=3)
    lines = tum_lines(tmp_path, "rgb.txt")
    lines[2] = "1305031100.03x rgb/x.png"
    (tmp_path / "rgb.txt").write_text("\n".join(lines) + "\n")
    with raises_at(tmp_path / "rgb.txt", 3, "not a number"):
        TUMSource(tmp_path, camera=SMALL)


def test_malformed_poses_txt_line(folder_seq):
    path = folder_seq / "poses.txt"
    lines = path.read_text().splitlines()
    lines[2] = "1 0.0 0.0 0.0 0 0 1"  # seven fields
    path.write_text("\n".join(lines) + "\n")
    with raises_at(path, 3, r"expected 8 fields \(index and 7 values\), got 7"):
        FolderSource(folder_seq)


def test_malformed_7scenes_pose_row(tmp_path):
    write_7scenes(tmp_path, n=1)
    path = tmp_path / "frame-000000.pose.txt"
    lines = path.read_text().splitlines()
    lines[1] = "0 1 0"
    path.write_text("\n".join(lines) + "\n")
    with raises_at(path, 2, "expected 4 values, got 3"):
        SevenScenesSource(tmp_path)[0]


def test_invalid_camera_json(folder_seq):
    path = folder_seq / "camera.json"
    path.write_text('{"fx": 40.0,\n "fy": ,\n}')
    with raises_at(path, 2, "invalid JSON"):
        FolderSource(folder_seq)


def test_dataset_lists_missing_sequence(folder_seq):
    meta_path = folder_seq.parent / "dataset.json"
    meta = json.loads(meta_path.read_text())
    meta["sequences"].append("gone")
    meta_path.write_text(json.dumps(meta))
    with raises_at(meta_path, what="sequence 'gone' is listed but its folder is missing"):
        FolderDataset(folder_seq.parent)


def test_an_exr_that_opencv_cannot_decode_says_how_to_convert_it(tmp_path):
    path = tmp_path / "depth.exr"
    path.write_bytes(b"v/1\x01 not decodable here")
    from scenecode_graph.data.image_io import read_depth
    with raises_at(path, what="cannot decode OpenEXR with this OpenCV"):
        read_depth(path)


def test_a_depth_map_given_as_a_colour_image_is_questioned(tmp_path):
    from scenecode_graph.data.image_io import read_rgb
    path = tmp_path / "depth.png"
    cv2.imwrite(str(path), np.full((6, 8), 5000, np.uint16))
    with pytest.warns(UserWarning, match="depth.png: a 16-bit single-channel image, read as a "
                                         "grey colour image: is it a depth map"):
        assert read_rgb(path).shape == (6, 8, 3)


def test_a_commands_own_warnings_read_as_one_line():
    """Inside a CLI (run_cli) a UserWarning prints as ``warning: message``, without the
    source file and the line of code that warned; other categories keep Python's format, and
    the format is put back when the command ends."""
    import warnings
    from scenecode_graph.errors import run_cli
    before, seen = warnings.formatwarning, []

    def body(argv):
        seen.append(warnings.formatwarning("frame 3 skipped", UserWarning, "/x/run.py", 7))
        seen.append(warnings.formatwarning("overflow", RuntimeWarning, "/x/run.py", 7))
        return 0
    assert run_cli(body, []) == 0
    assert seen[0] == "warning: frame 3 skipped\n"
    assert "/x/run.py:7: RuntimeWarning: overflow" in seen[1]
    assert warnings.formatwarning is before


def test_a_folder_source_says_whether_the_path_is_missing_a_file_or_not_a_dataset(tmp_path):
    from scenecode_graph.data.sources import open_source
    (tmp_path / "afile").write_text("x")
    for path, message in ((tmp_path / "nothing", "no such folder"),
                          (tmp_path / "afile", "is a file, not a dataset root"),
                          (tmp_path, "neither a dataset root")):
        with pytest.raises(DataError, match=message) as err:
            open_source("folder", str(path))
        assert str(path) in str(err.value)


def test_an_image_path_that_is_a_folder_says_so(tmp_path):
    from scenecode_graph.data import image_io
    with pytest.raises(DataError, match="is a folder, not an image file"):
        image_io.read_rgb(tmp_path)
    with pytest.raises(DataError, match="file not found"):
        image_io.read_rgb(tmp_path / "missing.png")


def test_every_cli_help_names_its_defaults(capsys):
    """--help shows each option's default (the helps that name their own are left alone)."""
    from scenecode_graph import make_dataset, run_sequence, train
    with pytest.raises(SystemExit):
        train.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    for shown in ("--epochs EPOCHS (default: 15)", "--seed SEED (default: 0)",
                  "--backbone {resnet50,resnet34,resnet18,resnet_tiny} (default: resnet_tiny)"):
        assert shown in text
    with pytest.raises(SystemExit):
        run_sequence.parse_args(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "(default: outputs/run_sequence)" in text
    assert "--window WINDOW keyframes in the sliding window (default: 4)" in text
    assert text.count("default 60") == 1  # --frames names its own, once
    with pytest.raises(SystemExit):
        make_dataset.main(["--help"])
    assert "(default: 256)" in " ".join(capsys.readouterr().out.split())


def test_the_geometry_clis_run_numpys_blas_on_one_thread_unless_told():
    """run_sequence, fuse_labels and two_view set OPENBLAS_NUM_THREADS=1 before numpy loads
    (faster for the dense factors' small systems), unless the user set it; the package itself
    loads no numpy first, or the setting would come too late."""
    import os
    import subprocess
    import sys
    code = ("import sys, scenecode_graph; before = 'numpy' in sys.modules; "
            "import scenecode_graph.{m}, os; print(before, os.environ['OPENBLAS_NUM_THREADS'])")
    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    for module in ("run_sequence", "fuse_labels", "two_view"):
        out = subprocess.run([sys.executable, "-c", code.format(m=module)], env=env,
                             capture_output=True, text=True, check=True).stdout.split()
        assert out == ["False", "1"], module
    out = subprocess.run([sys.executable, "-c", code.format(m="run_sequence")],
                         env={**env, "OPENBLAS_NUM_THREADS": "2"}, capture_output=True,
                         text=True, check=True).stdout.split()
    assert out == ["False", "2"]
