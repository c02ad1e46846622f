"""benchmarks.label_fusion: worker processes change the speed, never the table."""
import json

import numpy as np
import pytest

import benchmarks.common
from benchmarks import compare_label_fusion, label_fusion
from benchmarks.per_image import load_per_image, save_per_image
from scenecode_graph.errors import DataError
from scenecode_graph.metrics import mean_iou


def _run(tmp_path, name, *extra, model):
    label_fusion.main(["--references", "3", "--figures", "1", "--first-seed", "500000",
                       "--model", str(model), "--result-name", name,
                       "--out", str(tmp_path / name), *extra])
    data = json.loads((tmp_path / f"{name}.json").read_text())
    data.pop("seconds"), data.pop("command")
    return data


def test_jobs_give_the_same_table(tmp_path, monkeypatch, untrained_model_path):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    one = _run(tmp_path, "one", model=untrained_model_path)
    two = _run(tmp_path, "two", "--jobs", "2", model=untrained_model_path)
    assert one == two
    assert one["references"] == 3  # the second scene gives one reference, not two
    assert set(one["paired_bootstrap"]["2"]) == {"code - multiplication", "code - average",
                                                 "code - single", "multiplication - single",
                                                 "code - code_no_prior"}
    assert all("code_no_prior" in one[n] for n in ("2", "3", "4"))  # at every number of views
    # all pairs differ from the reference pairs only from 3 views on
    assert "code_all_pairs" not in one["2"] and "code_all_pairs" in one["3"]
    assert {"code_all_pairs - code", "code_all_pairs - multiplication"} <= set(
        one["paired_bootstrap"]["4"])
    assert one["config"]["pairing"] == "reference"  # the `code` rows are the paper's pairing
    for n in ("2", "3", "4"):  # element-wise fusion leaves the pixels no other view sees alone
        for m in ("multiplication", "average"):
            assert one[n][m]["miou_outside"] == pytest.approx(one[n]["single"]["miou_outside"],
                                                              abs=1e-9)
        assert one[n]["single"]["miou_overlap"] != one[n]["single"]["miou_outside"]
    for name in ("one", "two"):  # the example figure, written by whichever process scored it
        assert (tmp_path / name / f"{name}_figures" / "example_00.png").is_file()


def test_bad_jobs_or_huber_is_refused(capsys):
    with pytest.raises(SystemExit):
        label_fusion.main(["--jobs", "0"])
    assert "--jobs" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        label_fusion.main(["--semantic-huber", "-1"])
    assert "--semantic-huber" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        label_fusion.main(["--prior-sigma", "0"])
    err = capsys.readouterr().err
    assert "--prior-sigma" in err and "prior_sigma must be positive" in err


def test_bounds_fit_multiplication_at_every_number_of_views(tmp_path, monkeypatch,
                                                            untrained_model_path):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    label_fusion.main(["--references", "1", "--figures", "0", "--first-seed", "500000",
                       "--bounds", "--model", str(untrained_model_path), "--result-name", "b",
                       "--out", str(tmp_path / "b")])
    data = json.loads((tmp_path / "b.json").read_text())
    for n in ("2", "3", "4"):
        assert 0 <= data[n]["code_fit_multiplication"]["miou"] <= 100
    assert "code_fit_truth" in data["2"]
    assert "code_fit_truth" not in data["3"] and "code_fit_truth" not in data["4"]


def test_prior_sigma_reaches_code_fusion(tmp_path, monkeypatch, untrained_model_path):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    label_fusion.main(["--references", "1", "--figures", "0", "--first-seed", "500000",
                       "--prior-sigma", "1e-6", "--model", str(untrained_model_path),
                       "--result-name", "tight", "--out", str(tmp_path / "t")])
    data = json.loads((tmp_path / "tight.json").read_text())
    assert data["config"]["prior_sigma"] == 1e-6
    assert data["config"]["iterations"] == 6  # FusionConfig's
    for n in ("2", "3", "4"):  # a prior this tight holds every code at zero: the single view
        assert data[n]["code"]["miou"] == pytest.approx(data[n]["single"]["miou"], abs=1e-9)
        assert data[n]["multiplication"]["miou"] != pytest.approx(data[n]["single"]["miou"])


def test_iterations_reach_code_fusions_solver(tmp_path, monkeypatch, untrained_model_path):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    runs = {}
    for its in ("1", "6"):
        label_fusion.main(["--references", "1", "--figures", "0", "--first-seed", "500000",
                           "--methods", "single,code", "--iterations", its, "--model",
                           str(untrained_model_path), "--result-name", f"it{its}"])
        runs[its] = json.loads((tmp_path / f"it{its}.json").read_text())
    assert runs["1"]["config"]["iterations"] == 1
    assert runs["1"]["4"]["code"] != runs["6"]["4"]["code"]  # one step is not six
    assert runs["1"]["4"]["single"] == runs["6"]["4"]["single"]


def test_a_subset_of_methods_gives_the_same_rows(tmp_path, monkeypatch, untrained_model_path):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    full = _run(tmp_path, "full", "--figures", "0", model=untrained_model_path)
    part = _run(tmp_path, "part", "--figures", "0", "--methods", "code, multiplication",
                model=untrained_model_path)
    assert part["methods"] == ["single", "multiplication", "code"]
    for n in ("1", "2", "3", "4"):
        assert set(part[n]) == ({"single"} if n == "1" else {"single", "multiplication", "code"})
        for m in part[n]:
            assert part[n][m] == full[n][m]
    assert set(part["paired_bootstrap"]["3"]) == {"code - multiplication", "code - single",
                                                  "multiplication - single"}
    for n in ("2", "3", "4"):
        for name, row in part["paired_bootstrap"][n].items():
            assert row == full["paired_bootstrap"][n][name]


@pytest.mark.parametrize("extra, named", [
    (["--methods", "code,product"], "--methods 'code,product'"),
    (["--methods", "code"], "--figures needs the methods"),
    (["--methods", "code", "--figures", "0", "--bounds"], "add multiplication to --methods"),
    (["--motion-only", "--per-image"], "--motion-only renders and scores nothing"),
])
def test_bad_methods_are_refused(capsys, extra, named):
    with pytest.raises(SystemExit):
        label_fusion.main(extra)
    assert named in capsys.readouterr().err


def _per_image_run(tmp_path, name, *extra, model):
    label_fusion.main(["--references", "3", "--figures", "0", "--first-seed", "500000",
                       "--methods", "single,multiplication,average,code", "--per-image",
                       "--model", str(model), "--result-name", name, *extra])
    return json.loads((tmp_path / f"{name}.json").read_text())


def test_per_image_runs_compare_image_by_image(tmp_path, monkeypatch, untrained_model_path):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    loose = _per_image_run(tmp_path, "loose", model=untrained_model_path)
    tight = _per_image_run(tmp_path, "tight", "--prior-sigma", "1e-6", model=untrained_model_path)
    assert loose["per_image"] == "loose_per_image.npz"
    meta, seeds, stacks = load_per_image(tmp_path / "loose_per_image.npz")
    assert meta["references"] == 3 and meta["config"]["prior_sigma"] == 0.1
    assert seeds.tolist() == [500000, 500000, 500001]  # two references of the first scene
    for (n, m), stack in stacks.items():  # the per-image matrices sum to the table's rows
        assert 100 * mean_iou(stack.sum(0)) == pytest.approx(loose[str(n)][m]["miou"], abs=1e-9)

    result = compare_label_fusion.main(["loose", "tight", "--resamples", "200"])
    assert json.loads((tmp_path / "compare_loose_tight.json").read_text())["references"] == 3
    for n in ("2", "3", "4"):
        rows, contrasts = result["views"][n]["methods"], result["views"][n]["contrasts"]
        assert set(rows) == {"single", "multiplication", "average", "code"}
        for m in ("single", "multiplication", "average"):  # they do not use the prior
            assert rows[m]["miou_difference"] == 0.0 and rows[m]["ci95"] == [0.0, 0.0]
        # the tight prior holds the codes at zero: B's code fusion is the single view
        assert rows["code"]["miou_b"] == pytest.approx(tight[n]["single"]["miou"], abs=1e-9)
        assert rows["code"]["miou_a"] == pytest.approx(loose[n]["code"]["miou"], abs=1e-9)
        code_gain = rows["code"]["miou_b"] - rows["code"]["miou_a"]
        assert rows["code"]["miou_difference"] == pytest.approx(code_gain, abs=1e-9)
        # multiplication is the same in both runs, so the contrast is B's code minus A's
        assert contrasts["code - multiplication"]["miou_difference"] == pytest.approx(
            code_gain, abs=1e-9)
        lo, hi = contrasts["code - multiplication"]["ci95"]
        assert lo <= contrasts["code - multiplication"]["miou_difference"] <= hi
    assert set(result["views"]["1"]["methods"]) == {"single"}
    assert result["views"]["1"]["contrasts"] == {}

    # a run on other references is refused, naming both files
    _per_image_run(tmp_path, "other", "--first-seed", "500100", model=untrained_model_path)
    with pytest.raises(DataError, match="reference 0 is from scene seed 500000"):
        compare_label_fusion.compare(tmp_path / "loose_per_image.npz",
                                     tmp_path / "other_per_image.npz")
    # ... and so is one whose ground truth differs (the same seeds, other images)
    stacks[1, "single"][2, 3, 3] += 1
    save_per_image(tmp_path / "edited_per_image.npz",
                   {n: {m: list(stacks[n, m]) for (k, m) in stacks if k == n} for n in range(1, 5)},
                   seeds, meta)
    with pytest.raises(DataError, match=r"reference 2 \(scene seed 500001\) has different "
                                        r"ground truth.*--drop-mismatched"):
        compare_label_fusion.compare(tmp_path / "loose_per_image.npz",
                                     tmp_path / "edited_per_image.npz")
    # ... unless asked to leave such references out: the rest are compared as before
    dropped = compare_label_fusion.main(["loose", "edited", "--drop-mismatched",
                                         "--resamples", "200"])
    assert dropped["dropped"] == [{"reference": 2, "scene_seed": 500001}]
    assert dropped["references"] == 2 and dropped["scenes"] == 1
    first_two = 100 * mean_iou(stacks[2, "code"][:2].sum(0))
    assert dropped["views"]["2"]["methods"]["code"]["miou_a"] == pytest.approx(first_two)
    assert dropped["views"]["2"]["methods"]["code"]["miou_difference"] == 0.0
    assert result["dropped"] == []
    # a pair of runs that agree nowhere is still refused
    for stack in stacks.values():
        stack[:, 0, 0] += 1
    save_per_image(tmp_path / "everywhere_per_image.npz",
                   {n: {m: list(stacks[n, m]) for (k, m) in stacks if k == n} for n in range(1, 5)},
                   seeds, meta)
    with pytest.raises(DataError, match="at every reference"):
        compare_label_fusion.compare(tmp_path / "loose_per_image.npz",
                                     tmp_path / "everywhere_per_image.npz", drop_mismatched=True)


def test_compare_refuses_missing_or_foreign_files(tmp_path, capsys):
    with pytest.raises(SystemExit):
        compare_label_fusion.main([str(tmp_path / "none.npz"), str(tmp_path / "none.npz")])
    err = capsys.readouterr().err
    assert "none.npz: no such per-image file" in err
    (tmp_path / "text.npz").write_text("not an archive")
    with pytest.raises(DataError, match="text.npz: not a NumPy archive"):
        load_per_image(tmp_path / "text.npz")
    np.savez(tmp_path / "foreign.npz", x=np.zeros(3))
    with pytest.raises(DataError, match="foreign.npz: not a label-fusion per-image file"):
        load_per_image(tmp_path / "foreign.npz")


def test_motion_only_reports_the_baselines_fusion_uses(tmp_path, monkeypatch):
    from scenecode_graph.data.synthetic import SyntheticSequence
    from scenecode_graph.geometry import relative_pose
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    result = label_fusion.main(["--references", "3", "--first-seed", "500000", "--motion-only"])
    # its own file, never the Table-2 results' label_fusion.json
    assert json.loads((tmp_path / "label_fusion_motion.json").read_text())["references"] == 3
    assert not (tmp_path / "label_fusion.json").exists()
    # by hand: scene 0 (small baseline) gives references 0 and 5, scene 1 (default) reference 0
    seqs = [SyntheticSequence(seed=500000 + s, num_frames=10, baseline=b).poses
            for s, b in ((0, "small"), (1, "default"))]
    for k in (1, 2, 3):
        moves = [np.linalg.norm(relative_pose(seq[r], seq[r + k]).translation())
                 for seq, refs in zip(seqs, ((0, 5), (0,))) for r in refs]
        stats = result["reference_motion"][str(k)]["translation_m"]
        assert stats["max"] == pytest.approx(max(moves)) and stats["min"] == pytest.approx(
            min(moves))
    consecutive = [np.linalg.norm(relative_pose(seq[i], seq[i + 1]).translation())
                   for seq in seqs for i in range(9)]
    assert result["motion_statistics"]["translation_m"]["max"] == pytest.approx(max(consecutive))


def test_pooled_parts_give_the_whole_runs_comparisons(tmp_path, monkeypatch,
                                                       untrained_model_path):
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)

    def run(name, refs, seed, *extra):
        label_fusion.main(["--references", str(refs), "--first-seed", str(seed), "--figures",
                           "0", "--methods", "single,multiplication,code", "--per-image",
                           "--model", str(untrained_model_path), "--result-name", name, *extra])
        return json.loads((tmp_path / f"{name}.json").read_text())
    # scenes 500000-500003 with the baselines small, default, large, small; the second part
    # starts its own baseline cycle at small, so it is the whole run's fourth scene
    whole = run("whole", 8, 500000)
    run("part1", 6, 500000)
    run("part2", 2, 500003)
    pooled = compare_label_fusion.main(["--pool", "part1", "part2", "--result-name", "pooled"])
    assert pooled["references"] == 8 and pooled["scenes"] == 4
    for n in ("2", "3", "4"):
        for m in ("single", "multiplication", "code"):
            assert pooled["miou"][n][m] == pytest.approx(whole[n][m]["miou"], abs=1e-9)
        assert pooled["paired_bootstrap"][n] == whole["paired_bootstrap"][n]
    with pytest.raises(DataError, match="scene seed 500000 is in"):  # the same scene twice
        compare_label_fusion.pool([tmp_path / "whole_per_image.npz",
                                   tmp_path / "part1_per_image.npz"])
    with pytest.raises(DataError, match="scene seed 500003 is in .*part2.* and .*part2"):
        compare_label_fusion.pool([tmp_path / "part2_per_image.npz",  # one file named twice
                                   tmp_path / "part2_per_image.npz"])
    # a run recorded before a config key existed is the setting of that key's default
    from benchmarks.per_image import load_per_image, save_per_image
    meta, seeds, stacks = load_per_image(tmp_path / "part2_per_image.npz")
    for key in compare_label_fusion.CONFIG_DEFAULTS:
        del meta["config"][key]
    per_image = {}
    for (n, m), stack in stacks.items():
        per_image.setdefault(n, {})[m] = list(stack)
    save_per_image(tmp_path / "old_per_image.npz", per_image, seeds,
                   {k: v for k, v in meta.items() if k != "format"})
    assert compare_label_fusion.pool([tmp_path / "part1_per_image.npz",
                                      tmp_path / "old_per_image.npz"])["references"] == 8
    run("tight", 2, 500004, "--prior-sigma", "0.5")
    with pytest.raises(DataError, match="config is .*: pool runs of one model and setting"):
        compare_label_fusion.pool([tmp_path / "part1_per_image.npz",
                                   tmp_path / "tight_per_image.npz"])


def test_association_depth_reaches_code_fusion(tmp_path, monkeypatch, untrained_model_path):
    from scenecode_graph import label_fusion as fusion
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    seen = []
    real = fusion.FusionConfig.level_depth

    def recording(self, depth):
        seen.append(self.association_depth)
        return real(self, depth)
    monkeypatch.setattr(fusion.FusionConfig, "level_depth", recording)
    label_fusion.main(["--references", "1", "--figures", "0", "--first-seed", "500000",
                       "--methods", "code", "--association-depth", "block_median",
                       "--model", str(untrained_model_path), "--result-name", "median",
                       "--out", str(tmp_path / "m")])
    data = json.loads((tmp_path / "median.json").read_text())
    assert data["config"]["association_depth"] == "block_median"
    assert seen and set(seen) == {"block_median"}


@pytest.mark.parametrize("argv, message", [
    (["--pool", "a", "b", "--result-name", "p", "--drop-mismatched"],
     "--drop-mismatched is for comparing two runs on the same references"),
    (["a", "b", "--result-name", "../elsewhere"], "argument --result-name: '../elsewhere'"),
])
def test_compare_refuses_options_that_do_not_apply(capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        compare_label_fusion.main(argv)
    assert exc.value.code == 2 and message in capsys.readouterr().err


def record_inputs(monkeypatch, tmp_path) -> dict:
    """Record what score_scene hands on: the true frames of each reference ("frames"), the
    views the methods fuse ("fused") and the views the overlap split takes ("split"), each
    call's list appended."""
    monkeypatch.setattr(benchmarks.common, "RESULTS_DIR", tmp_path)
    seen = {"frames": [], "fused": [], "split": []}
    real_views = label_fusion.views_from_frames
    real_fuse, real_overlap = label_fusion.fuse_all, label_fusion.overlap_mask

    def views(model, frames):
        seen["frames"].append(list(frames))
        return real_views(model, frames)

    def fuse(views, config, methods):
        seen["fused"].append(list(views))
        return real_fuse(views, config, methods)

    def overlap(views, config):
        seen["split"].append(list(views))
        return real_overlap(views, config)
    monkeypatch.setattr(label_fusion, "views_from_frames", views)
    monkeypatch.setattr(label_fusion, "fuse_all", fuse)
    monkeypatch.setattr(label_fusion, "overlap_mask", overlap)
    return seen


def one_reference(model_path, tmp_path, *options) -> list:
    return ["--references", "1", "--figures", "0", "--first-seed", "500000", "--methods",
            "multiplication", "--model", str(model_path), "--out", str(tmp_path / "r"), *options]


def test_ray_length_as_depth_reaches_every_method(tmp_path, monkeypatch, untrained_model_path):
    """--ray-length-as-depth hands every method's association the pixel's distance from the
    camera centre in place of z: equal on the optical axis, longer towards the corners."""
    seen = record_inputs(monkeypatch, tmp_path)
    label_fusion.main(one_reference(untrained_model_path, tmp_path, "--ray-length-as-depth",
                                    "--result-name", "ray"))
    data = json.loads((tmp_path / "ray.json").read_text())
    assert data["config"]["ray_length_as_depth"] is True
    assert len(seen["fused"]) == 4  # 1 to 4 views of the one reference
    truth = [f.depth for f in seen["frames"][0]]
    fused = [v.depth for v in seen["fused"][-1]]
    cam = seen["fused"][-1][0].levels[0].camera
    assert len(fused) == 4
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    length = np.sqrt(((u - cam.cx) / cam.fx) ** 2 + ((v - cam.cy) / cam.fy) ** 2 + 1.0)
    assert length[0, 0] > 1.05  # a corner's ray is much longer than its z
    for t, f in zip(truth, fused):  # every view, by the same per-pixel factor
        np.testing.assert_allclose(f, t * length, rtol=1e-12)
    for t, d in zip(truth, seen["split"][-1]):  # the overlap split: the true depth
        np.testing.assert_array_equal(d.depth, t)


def test_pose_noise_moves_only_the_later_views_poses(tmp_path, monkeypatch, untrained_model_path):
    """--pose-noise hands the methods later views whose poses are off the truth by exactly the
    given rotation and translation (the reference's is exact), the same on every run; the
    overlap split keeps the true poses."""
    from scenecode_graph.geometry import relative_pose, rotation_angle_deg
    seen = record_inputs(monkeypatch, tmp_path)
    argv = one_reference(untrained_model_path, tmp_path, "--pose-noise", "2", "0.05")
    label_fusion.main(argv + ["--result-name", "noisy"])
    data = json.loads((tmp_path / "noisy.json").read_text())
    assert data["config"]["pose_noise"] == {"degrees": 2.0, "metres": 0.05}
    truth = [f.pose for f in seen["frames"][0]]
    fused = [v.pose for v in seen["fused"][-1]]
    assert len(fused) == 4 and fused[0].equals(truth[0], 1e-12)
    for t, f in zip(truth[1:], fused[1:]):
        error = relative_pose(t, f)
        assert rotation_angle_deg(error.rotation()) == pytest.approx(2.0, abs=1e-9)
        assert np.linalg.norm(f.translation() - t.translation()) == pytest.approx(0.05, abs=1e-12)
    assert len({tuple(np.round(f.translation(), 9)) for f in fused[1:]}) == 3  # not one offset
    for t, s in zip(truth, seen["split"][-1]):
        assert s.pose.equals(t, 1e-12)
    label_fusion.main(argv + ["--result-name", "again"])
    for a, b in zip(fused, seen["fused"][-1]):
        np.testing.assert_array_equal(a.matrix(), b.pose.matrix())
    again = json.loads((tmp_path / "again.json").read_text())
    assert again["4"]["multiplication"] == data["4"]["multiplication"]


@pytest.mark.parametrize("values", [["-1", "0"], ["1", "nan"], ["1"], ["200", "0"]])
def test_pose_noise_refuses_bad_values(capsys, values):
    with pytest.raises(SystemExit) as exc:
        label_fusion.main(["--pose-noise", *values])
    assert exc.value.code == 2 and "--pose-noise" in capsys.readouterr().err
