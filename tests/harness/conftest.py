"""One tiny SynthMatch dataset and one tiny trained checkpoint for every harness test module, and
two fold files of that checkpoint on a two-scene 3DMatch-layout root."""
import pytest

from harness_utils import fold_checkpoint, make_3dmatch_root, make_tiny_data, tiny_config_file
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


@pytest.fixture(scope="session")
def two_folds(tiny_setup, tmp_path_factory):
    """(checkpoint, a two-scene root, fold A, fold B): fold files with the checkpoint's weights,
    each recording the other scene as trained on (fold A scores scene-a, fold B scene-b)."""
    _, ckpt, _ = tiny_setup
    tmp = tmp_path_factory.mktemp("folds")
    root = tmp / "bench"
    make_3dmatch_root(root, scene="scene-a", seed=1)
    make_3dmatch_root(root, scene="scene-b", seed=2, pairs=((0, 2), (1, 3)))
    fold_a = fold_checkpoint(ckpt, tmp / "fold_a.pt", ["scene-b"])
    fold_b = fold_checkpoint(ckpt, tmp / "fold_b.pt", ["scene-a"])
    return ckpt, root, fold_a, fold_b
