"""Checkpoints: written atomically, read with ``torch.load(weights_only=True)`` (never unpickling
arbitrary code), checked against the expected config field by field.

A checkpoint is a dict of plain types and tensors:
  format   "scenecode-graph/1"
  config   NetworkConfig as a dict
  model    the state dict
  train    (training checkpoints only) optimizer state, step, epoch, RNG states, history
"""
from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Optional

import torch

from scenecode_graph.errors import ModelError
from scenecode_graph.outputs import atomic_open

from .config import NetworkConfig

FORMAT = "scenecode-graph/1"
# fields that change the weights' shapes or the meaning of the outputs (uncertainty_eps: the
# floor of b, which the depth loss reads and the network outputs)
ARCH_FIELDS = ("backbone", "code_size", "num_classes", "decoder_width", "recognition_width",
               "width", "height", "proximity_a", "uncertainty_eps")


def save_checkpoint(path, model, train_state: Optional[dict] = None) -> None:
    """Write model (+ training state) to ``path`` atomically (temp file, then os.replace)."""
    module = getattr(model, "module", model)  # unwrap DistributedDataParallel
    data = {"format": FORMAT, "config": module.config.to_dict(),
            "model": {k: v.detach().cpu() for k, v in module.state_dict().items()}}
    if train_state is not None:
        data["train"] = train_state
    with atomic_open(path, "wb") as f:
        torch.save(data, f)


class DamagedCheckpoint(ModelError):
    """A checkpoint file that cannot be read back (truncated, corrupt)."""


def read_checkpoint(path) -> dict:
    """The checkpoint dict; ModelError for a missing, corrupt, truncated or foreign file."""
    path = Path(path)
    if not path.is_file():
        raise ModelError(f"{path}: checkpoint not found")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip: anything else is not ours
        raise DamagedCheckpoint(f"{path}: corrupt or truncated checkpoint, or no checkpoint at "
                                f"all (not a PyTorch zip archive; a model is a model.pt, a "
                                f"training run's folder or its checkpoint.pt)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # torch's own message advises weights_only=False, which would run the file's code
        raise DamagedCheckpoint(f"{path}: corrupt or truncated checkpoint, or one that would "
                                f"need unpickling code (it may hold objects other than "
                                f"tensors and plain data, and is not loaded)") from None
    except Exception as e:  # torch raises many types for damaged zip/pickle data
        raise DamagedCheckpoint(f"{path}: corrupt or truncated checkpoint ({type(e).__name__}: "
                                f"{str(e).splitlines()[0] if str(e) else ''})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise ModelError(
            f"{path}: not a scenecode-graph checkpoint (format "
            f"{data.get('format') if isinstance(data, dict) else type(data).__name__!r})")
    for key in ("config", "model"):
        if key not in data:
            raise ModelError(f"{path}: checkpoint has no {key!r} entry")
    return data


def check_config(found: NetworkConfig, expected: NetworkConfig, where: str) -> None:
    for name in ARCH_FIELDS:
        a, b = getattr(found, name), getattr(expected, name)
        if a != b:
            raise ModelError(f"{where}: checkpoint has {name}={a!r} but the config asks for "
                             f"{name}={b!r}")


def load_state(model, data: dict, where: str) -> None:
    """Load a state dict, naming the first parameter whose shape differs."""
    module = getattr(model, "module", model)
    own = module.state_dict()
    state = data["model"]
    missing = sorted(set(own) - set(state))
    extra = sorted(set(state) - set(own))
    if missing or extra:
        raise ModelError(f"{where}: architecture mismatch (missing {missing[:3]}, "
                         f"unexpected {extra[:3]})")
    for k, v in state.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise ModelError(f"{where}: architecture mismatch at {k}: checkpoint "
                             f"{tuple(v.shape)} vs model {tuple(own[k].shape)}")
    module.load_state_dict(state)


def load_checkpoint(path, expected: Optional[NetworkConfig] = None):
    """(model in eval mode, checkpoint dict). ``expected`` config is checked when given."""
    from .cvae import SceneCodeNet

    data = read_checkpoint(path)
    config = NetworkConfig.from_dict(data["config"], f"{path} (config)")
    if expected is not None:
        check_config(config, expected, str(path))
    model = SceneCodeNet(config)
    load_state(model, data, str(path))
    return model.eval(), data
