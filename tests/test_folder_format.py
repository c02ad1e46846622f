"""The project folder format: round trip, optional modalities, atomic and refused writes."""
import json

import numpy as np
import pytest

from scenecode_graph.data.folder_format import FolderDataset, FolderSource, FolderWriter
from scenecode_graph.data.frame import Frame
from scenecode_graph.errors import DataError
from scenecode_graph.geometry import PinholeCamera, look_at

CAM = PinholeCamera(40.0, 41.0, 15.5, 11.5, 32, 24)


def make_frames(n, seed=0, cam=CAM, depth=True, labels=True, instances=True, pose=True):
    rng = np.random.default_rng(seed)
    h, w = cam.shape
    out = []
    for i in range(n):
        d = rng.uniform(0.3, 8.0, (h, w)).astype(np.float32)
        d[0, :3] = 0.0  # invalid pixels survive as 0
        out.append(Frame(
            rgb=rng.random((h, w, 3)).astype(np.float32), camera=cam,
            depth=d if depth else None,
            labels=rng.integers(0, 14, (h, w)).astype(np.uint8) if labels else None,
            instances=rng.integers(0, 3000, (h, w)).astype(np.int32) if instances else None,
            pose=look_at([0.1 * i, 0.2, 1.0], [1.0, 3.0, 0.5]) if pose else None,
            timestamp=0.25 * i, source=f"mem{i}"))
    return out


def test_round_trip_two_sequences(tmp_path):
    frames_a, frames_b = make_frames(3, 0), make_frames(2, 1)
    w = FolderWriter(tmp_path)
    assert w.write_sequence("a", frames_a) == tmp_path / "a"
    w.write_sequence("b", frames_b)
    meta = json.loads((tmp_path / "dataset.json").read_text())
    assert meta == {"format": "scenecode-folder", "version": 1, "sequences": ["a", "b"]}
    ds = FolderDataset(tmp_path)
    assert ds.sequences == ["a", "b"]
    assert len(list(ds)) == 5
    src = ds.sequence("a")
    assert len(src) == 3 and src.camera == CAM
    for orig, got in zip(frames_a, src):
        assert np.abs(got.rgb - orig.rgb).max() <= 0.5 / 255 + 1e-6
        assert np.abs(got.depth - orig.depth).max() <= 0.5 / 5000 + 1e-6
        assert np.all(got.depth[0, :3] == 0)
        np.testing.assert_array_equal(got.labels, orig.labels)
        np.testing.assert_array_equal(got.instances, orig.instances)
        assert got.pose.equals(orig.pose, 1e-6)
        assert got.timestamp == pytest.approx(orig.timestamp)
    assert len(list((tmp_path).glob(".*partial"))) == 0


def test_optional_modalities_absent(tmp_path):
    frames = make_frames(2, depth=False, labels=False, instances=False, pose=False)
    FolderWriter(tmp_path).write_sequence("rgb_only", frames)
    seq = tmp_path / "rgb_only"
    assert not (seq / "depth").exists() and not (seq / "poses.txt").exists()
    f = FolderSource(seq)[1]
    assert f.depth is None and f.labels is None and f.instances is None and f.pose is None
    assert f.rgb.shape == (24, 32, 3)


def test_changing_frame_size_is_refused_and_leaves_nothing(tmp_path):
    w = FolderWriter(tmp_path)
    w.write_sequence("good", make_frames(1))
    big = make_frames(1, cam=PinholeCamera(40.0, 41.0, 15.5, 11.5, 40, 30))
    with pytest.raises(DataError, match="frame 1 .*size 40x30 differs .* 32x24"):
        w.write_sequence("bad", make_frames(1) + big)
    assert not (tmp_path / "bad").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".") and
            p.name != ".dataset.lock"] == []
    assert FolderDataset(tmp_path).sequences == ["good"]


def test_interrupted_write_leaves_no_half_sequence(tmp_path):
    def frames():
        yield from make_frames(2)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        FolderWriter(tmp_path).write_sequence("s", frames())
    assert not (tmp_path / "s").exists() and not (tmp_path / "dataset.json").exists()
    assert [p for p in tmp_path.iterdir() if p.name.endswith(".partial")] == []


def test_two_writers_of_one_new_name_keep_the_first_and_say_so(tmp_path):
    """The second writer finds the name taken only at its rename: a DataError naming the
    sequence, the first writer's frames kept, no temp folder left."""
    first, second = FolderWriter(tmp_path), FolderWriter(tmp_path)

    def frames_while_the_other_finishes():
        yield from make_frames(1)
        first.write_sequence("s", make_frames(3))  # lands while the second is still writing
        yield from make_frames(1)

    with pytest.raises(DataError, match=r"s: sequence was put in place by another writer"):
        second.write_sequence("s", frames_while_the_other_finishes())
    assert len(FolderDataset(tmp_path).sequence("s")) == 3
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".s.")] == []


def test_a_writer_cleans_up_what_killed_writers_left(tmp_path):
    """SIGKILL leaves a staging folder, or (an overwrite stopped between its two renames) the
    old sequence set aside: the next writer removes the staging folders of writers that are
    gone (not those of one still writing), puts back an old copy whose sequence is missing
    and removes one whose sequence is in place."""
    import os
    FolderWriter(tmp_path).write_sequence("a", make_frames(2))
    FolderWriter(tmp_path).write_sequence("b", make_frames(2))
    from scenecode_graph.data.folder_format import _host
    here = _host()
    dead = tmp_path / f".c.h{here}-pid999999999.x1.partial"  # no such process
    alive = tmp_path / f".c.h{here}-pid{os.getpid()}.x2.partial"  # a writer still at work
    elsewhere = tmp_path / ".c.hotherhost-pid999999999.x3.partial"  # pids of another host
    unknown = tmp_path / ".c.x4.partial"  # not of this writer's making
    for folder in (dead, alive, elsewhere, unknown):
        (folder / "rgb").mkdir(parents=True)
    os.replace(tmp_path / "a", tmp_path / f".a.{'0' * 32}.old")  # killed between the renames
    (tmp_path / f".b.{'1' * 32}.old").mkdir()  # killed after them, before the old copy went
    (tmp_path / f".notes.{'2' * 32}.old").mkdir()  # no sequence of that name: not ours
    with pytest.warns(UserWarning, match="a: an overwrite of this sequence was stopped"):
        FolderWriter(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")
                  and p.is_dir()) == sorted([alive.name, elsewhere.name, unknown.name,
                                             f".notes.{'2' * 32}.old"])
    assert len(FolderDataset(tmp_path).sequence("a")) == 2  # put back whole
    assert len(FolderDataset(tmp_path).sequence("b")) == 2


def test_a_writer_in_a_folder_that_is_not_a_dataset_touches_no_hidden_folder(tmp_path):
    """Pointed at a home folder by mistake, the writer leaves its hidden folders alone, even
    ones whose names look like a writer's."""
    import os
    from scenecode_graph.data.folder_format import _host
    for name in (".config.bak.old", f".vim.{'0' * 32}.old",
                 f".c.h{_host()}-pid999999999.x.partial"):
        (tmp_path / name).mkdir()
    (tmp_path / "vim").mkdir()
    before = sorted(os.listdir(tmp_path))
    FolderWriter(tmp_path)
    assert sorted(os.listdir(tmp_path)) == before


def test_existing_sequence_is_kept_unless_overwrite(tmp_path):
    w = FolderWriter(tmp_path)
    w.write_sequence("s", make_frames(3))
    with pytest.raises(DataError, match="already exists"):
        w.write_sequence("s", make_frames(1))
    w.write_sequence("s", make_frames(1), overwrite=True)
    assert len(FolderDataset(tmp_path).sequence("s")) == 1
    assert FolderDataset(tmp_path).sequences == ["s"]


def test_modality_in_some_frames_only_is_refused(tmp_path):
    frames = make_frames(1) + make_frames(1, depth=False)
    with pytest.raises(DataError, match=r"frame 1 .*\['depth'\]"):
        FolderWriter(tmp_path).write_sequence("s", frames)


def test_depth_beyond_uint16_range_is_refused(tmp_path):
    frames = make_frames(1)
    frames[0].depth[5, 5] = 14.0
    with pytest.raises(DataError, match="exceeds the uint16 range"):
        FolderWriter(tmp_path).write_sequence("s", frames)


def test_synthetic_sequence_round_trips_through_the_folder_format(tmp_path):
    from scenecode_graph.data.sources import open_source
    synth = open_source("synthetic", None, seed=3, num_frames=2, width=32, height=24)
    FolderWriter(tmp_path).write_sequence("synth", synth)
    back = open_source("folder", tmp_path, sequence="synth")
    assert len(back) == 2
    for a, b in zip(synth, back):
        assert np.abs(a.depth - b.depth).max() <= 0.5 / 5000 + 1e-6
        np.testing.assert_array_equal(a.labels, b.labels)
        assert a.pose.equals(b.pose, 1e-6) and b.camera == a.camera


def test_a_sequence_folder_gets_a_plain_folders_mode(tmp_path):
    # mkdtemp's 0700 used to stay on the sequence folder: a shared dataset was unreadable
    import os
    import stat
    umask = os.umask(0o022)
    try:
        FolderWriter(tmp_path).write_sequence("a", make_frames(1, 0))
    finally:
        os.umask(umask)
    assert stat.S_IMODE((tmp_path / "a").stat().st_mode) == 0o755
