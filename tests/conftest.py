"""Shared fixtures."""
import pytest
import torch

from networks import NetworkConfig, SceneCodeNet
from networks.checkpoint import save_checkpoint


@pytest.fixture(scope="session")
def untrained_model_path(tmp_path_factory):
    """An untrained default-config model: for CLI plumbing tests (shapes, files, errors), where
    the shipped model's quality does not matter (``--oracle`` replaces its predictions)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "model.pt"
    save_checkpoint(path, SceneCodeNet(NetworkConfig()).eval())
    return path
