"""Configuration of the multitask CVAE and of its training, with a JSON round trip.

The network config is stored beside every checkpoint; loading refuses a checkpoint whose
config differs in a field that changes the architecture (see ``checkpoint.py``).
"""
from __future__ import annotations

import json
import math
from dataclasses import MISSING, asdict, dataclass, fields

from scenecode_graph.classes import NUM_CLASSES
from scenecode_graph.errors import ModelError
from scenecode_graph.linear_decoding import PROXIMITY_A
from scenecode_graph.outputs import atomic_write_json

BACKBONES = ("resnet50", "resnet34", "resnet18", "resnet_tiny")


_KIND = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}


def _from_dict(cls, data: dict, source: str):
    if not isinstance(data, dict):
        raise ModelError(f"{source}: a {cls.__name__} must be a JSON object, got "
                         f"{type(data).__name__}")
    known = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ModelError(f"{source}: unknown {cls.__name__} field(s) {unknown}")
    for name, value in data.items():  # each value of its default's type (an int for a float)
        default = known[name].default
        if default is MISSING or default is None:
            continue
        want = (int, float) if isinstance(default, float) else type(default)
        if isinstance(value, bool) != isinstance(default, bool) or not isinstance(value, want):
            raise ModelError(f"{source}: {cls.__name__}.{name} must be "
                             f"{_KIND.get(type(default), type(default).__name__)}, got "
                             f"{value!r}")
    try:
        return cls(**data)
    except TypeError as e:
        raise ModelError(f"{source}: {e}") from None


@dataclass
class NetworkConfig:
    """Architecture: everything that decides the shapes of the weights and of the outputs."""

    backbone: str = "resnet_tiny"
    width: int = 128  # input and output resolution
    height: int = 96
    code_size: int = 32  # per task (depth and semantics); 0 = discriminative baseline
    num_classes: int = NUM_CLASSES
    decoder_width: int = 32  # channels of the RefineNet features the linear decoders read
    recognition_width: int = 16  # channels of the first recognition conv (doubled per stage)
    proximity_a: float = PROXIMITY_A
    uncertainty_eps: float = 1e-3  # floor of the proximity uncertainty b

    def __post_init__(self):
        self.validate()

    def validate(self):
        if self.backbone not in BACKBONES:
            raise ModelError(f"backbone {self.backbone!r} unknown; choose one of {BACKBONES}")
        if self.width % 32 or self.height % 32 or self.width <= 0 or self.height <= 0:
            raise ModelError(f"network size {self.width}x{self.height} must be positive "
                             f"multiples of 32")
        if self.code_size < 0:
            raise ModelError(f"code_size must be >= 0, got {self.code_size}")
        if self.num_classes < 2:
            raise ModelError(f"num_classes must be >= 2, got {self.num_classes}")
        if self.decoder_width < 1 or self.recognition_width < 1:
            raise ModelError("decoder_width and recognition_width must be >= 1")
        if not self.proximity_a > 0 or not self.uncertainty_eps > 0:
            raise ModelError("proximity_a and uncertainty_eps must be > 0")

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict, source: str = "config") -> "NetworkConfig":
        return _from_dict(NetworkConfig, data, source)

    def save(self, path) -> None:
        write_json_atomic(path, self.to_dict())

    @staticmethod
    def load(path) -> "NetworkConfig":
        return NetworkConfig.from_dict(read_json(path), str(path))


@dataclass
class TrainConfig:
    """How a model is trained (section 3.1); saved with checkpoints so a resume can check it."""

    epochs: int = 15
    batch_size: int = 8
    lr: float = 1e-4
    weight_decay: float = 1e-4
    kl_start_epoch: float = 2.0  # KL weight is 0 before this epoch (paper: 2)
    kl_ramp_epochs: float = 2.0  # then rises linearly to kl_weight over this many epochs
    kl_weight: float = 1.0
    flip: bool = True  # random horizontal flips
    jitter: float = 0.2  # brightness / contrast jitter amplitude (0 = off)
    seed: int = 0
    checkpoint_every: int = 50  # steps (plus one at the end of every epoch)
    # weight of the zero-code reconstruction loss (0 = the paper's losses only); see losses.py
    zero_code_weight: float = 0.0

    def __post_init__(self):
        if self.epochs < 1 or self.batch_size < 1:
            raise ModelError(f"epochs and batch_size must be >= 1 (got {self.epochs}, "
                             f"{self.batch_size})")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ModelError(f"lr (--lr) must be finite and > 0, got {self.lr}")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ModelError(f"weight_decay (--weight-decay) must be finite and >= 0, got "
                             f"{self.weight_decay}")
        if self.checkpoint_every < 1:
            raise ModelError(f"checkpoint_every must be >= 1, got {self.checkpoint_every}")
        # a negative KL or zero-code weight rewards what the loss should charge for
        for name in ("kl_start_epoch", "kl_ramp_epochs", "kl_weight", "zero_code_weight",
                     "jitter"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ModelError(f"TrainConfig: {name} must be finite and >= 0, got {value!r}")
        if self.jitter >= 1:  # brightness / contrast scaled by 1 +- jitter: 1 would zero them
            raise ModelError(f"TrainConfig: jitter must be below 1, got {self.jitter!r}")

    def kl_beta(self, epoch_progress: float) -> float:
        """KL weight at a (fractional) epoch: 0, then a linear ramp to ``kl_weight``."""
        if epoch_progress < self.kl_start_epoch:
            return 0.0
        if self.kl_ramp_epochs <= 0:
            return self.kl_weight
        return self.kl_weight * min(1.0, (epoch_progress - self.kl_start_epoch)
                                    / self.kl_ramp_epochs)

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_dict(data: dict, source: str = "config") -> "TrainConfig":
        return _from_dict(TrainConfig, data, source)


def write_json_atomic(path, data) -> None:
    atomic_write_json(path, data)


def read_json(path) -> dict:
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise ModelError(f"{path}: config file not found") from None
    except json.JSONDecodeError as e:
        raise ModelError(f"{path}:{e.lineno}: invalid JSON ({e.msg})") from None
    if not isinstance(data, dict):
        raise ModelError(f"{path}: expected a JSON object, got {type(data).__name__}")
    return data
