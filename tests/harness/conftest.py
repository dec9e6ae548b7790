"""One tiny SynthMatch dataset and one tiny trained checkpoint for every harness test module."""
import pytest

from harness_utils import make_tiny_data, tiny_config_file
from rgm_scene.config import load_config
from rgm_scene.train import train


@pytest.fixture(scope="session")
def tiny_setup(tmp_path_factory):
    """(SynthMatch root, checkpoint path, its config): one training step of the tiny config."""
    tmp = tmp_path_factory.mktemp("tiny")
    root = make_tiny_data(tmp / "synth")
    cfg = load_config(tiny_config_file(tmp, root, train={"epochs": 1, "max_steps_per_epoch": 1}))
    train(cfg, progress=False, log=lambda *_: None)
    return root, tmp / "train" / "last.pt", cfg


@pytest.fixture(scope="session")
def setup(tiny_setup):
    """tiny_setup under the name the benchmark tests use (a module may define its own ``setup``)."""
    return tiny_setup
