"""The multitask CVAE of SceneCode (section 3), its training and the Jacobian precompute.

``load_model(path=None)`` gives a model in eval mode (None: the shipped default);
``precompute(model, images, levels)`` gives per-image, per-level ``LinearDecoding``s.
"""
from __future__ import annotations

from pathlib import Path

from scenecode_graph.errors import ModelError

from .config import NetworkConfig, TrainConfig
from .cvae import SceneCodeNet
from .metrics import evaluate
from .precompute import precompute

DEFAULT_MODEL = Path(__file__).resolve().parent.parent / "scenecode_graph" / "models" / "default.pt"


def load_model(path=None) -> SceneCodeNet:
    """Model in eval mode from a checkpoint (or a training run's folder: its ``model.pt``); the
    config JSON beside it (same stem), if present, must agree with the checkpoint's own."""
    from .checkpoint import load_checkpoint

    path = DEFAULT_MODEL if path is None else Path(path)
    if path.is_dir():  # a training run's folder: its final model
        if not (path / "model.pt").is_file():
            hint = (f" (is its training still running? {path / 'checkpoint.pt'} holds the "
                    "latest weights)" if (path / "checkpoint.pt").is_file() else
                    " or checkpoint.pt: not a training run's folder")
            raise ModelError(f"{path}: a folder without model.pt{hint}")
        path = path / "model.pt"
    if not path.is_file():
        hint = (" (the shipped default model has not been trained yet: run "
                "`python -m scenecode_graph.train` and copy its model.pt/model.json there)"
                if path == DEFAULT_MODEL else "")
        raise ModelError(f"{path}: model file not found{hint}")
    cfg_path = path.with_suffix(".json")
    # the config beside the model (model.pt -> model.json); a JSON passed as the model is no
    # model, and read_checkpoint says so, not the config reader
    expected = (NetworkConfig.load(cfg_path) if cfg_path != path and cfg_path.is_file()
                else None)
    model, _ = load_checkpoint(path, expected)
    return model


__all__ = ["NetworkConfig", "TrainConfig", "SceneCodeNet", "load_model", "precompute", "evaluate",
           "DEFAULT_MODEL"]
