"""benchmarks.label_fusion: worker processes change the speed, never the table."""
import json

import pytest

import benchmarks.common
from benchmarks import label_fusion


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
                                                 "code - single", "multiplication - single"}
    # all pairs differ from the reference pairs only from 3 views on
    assert "code_all_pairs" not in one["2"] and "code_all_pairs" in one["3"]
    assert {"code_all_pairs - code", "code_all_pairs - multiplication"} <= set(
        one["paired_bootstrap"]["4"])
    assert one["config"]["pairing"] == "reference"  # the `code` rows are the paper's pairing
    for name in ("one", "two"):  # the example figure, written by whichever process scored it
        assert (tmp_path / name / "label_fusion_figures" / "example_00.png").is_file()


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
    for n in ("2", "3", "4"):  # a prior this tight holds every code at zero: the single view
        assert data[n]["code"]["miou"] == pytest.approx(data[n]["single"]["miou"], abs=1e-9)
        assert data[n]["multiplication"]["miou"] != pytest.approx(data[n]["single"]["miou"])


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
])
def test_bad_methods_are_refused(capsys, extra, named):
    with pytest.raises(SystemExit):
        label_fusion.main(extra)
    assert named in capsys.readouterr().err
