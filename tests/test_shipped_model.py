"""The shipped default model: loads safely, is small, and runs the default job end to end."""
import json

from networks import DEFAULT_MODEL, load_model
from scenecode_graph import run_sequence


def test_shipped_model_loads_and_is_small():
    model = load_model()
    assert DEFAULT_MODEL.stat().st_size <= 25 * 2 ** 20
    assert (model.config.width, model.config.height, model.config.code_size) == (128, 96, 32)
    assert (DEFAULT_MODEL.parent / "default.md").is_file()  # the model card


def test_default_run_sequence_on_a_short_sequence(tmp_path):
    rc = run_sequence.main(["--frames", "8", "--out", str(tmp_path), "--quiet"])
    assert rc == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["frames_per_second"] > 0
    assert metrics["miou_zero_code"] is not None and metrics["ate_rmse_m"] is not None
