"""A checkpoint that records its training scenes is refused on a benchmark holding one of them."""
import json

import pytest

from harness_utils import make_3dmatch_root
from rgm_scene.checkpoint import load_checkpoint, trained_scenes
from rgm_scene.benchmark import BenchmarkRequest, run_benchmark
from rgm_scene.paths import default_checkpoint


def test_seen_scene_is_refused_before_any_work_and_labelled_when_allowed(tiny_setup, tmp_path):
    _, ckpt, _ = tiny_setup
    seen = trained_scenes(ckpt)
    assert seen and seen == load_checkpoint(ckpt)["trained_scenes"]
    root = tmp_path / "bench"
    make_3dmatch_root(root, scene=seen[0])
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=f"trained on 1 scene.*{seen[0]}.*--allow-seen-scenes"):
        run_benchmark(BenchmarkRequest("3DMatch", root, out, checkpoint=ckpt, num_corr=[50], device="cpu", progress=False))
    assert not out.exists()  # refused before the out folder and its lock
    res = run_benchmark(BenchmarkRequest("3DMatch", root, out, checkpoint=ckpt, num_corr=[50], device="cpu", progress=False,
                                         allow_seen_scenes=True))
    assert res["scored_on_trained_scenes"] == [seen[0]]
    assert json.loads((out / "results.json").read_text())["scored_on_trained_scenes"] == [seen[0]]


def test_unseen_scene_and_unrecorded_checkpoint_run(tiny_setup, tmp_path):
    _, ckpt, _ = tiny_setup
    root = tmp_path / "bench"
    make_3dmatch_root(root, scene="never-trained-on")
    res = run_benchmark(BenchmarkRequest("3DMatch", root, tmp_path / "out", checkpoint=ckpt, num_corr=[50], device="cpu",
                                         progress=False))
    assert res["scored_on_trained_scenes"] == []
    # the width-16 checkpoint predates the record: nothing to refuse
    assert trained_scenes(default_checkpoint().with_name("synthmatch_w16.pt")) == []


def test_shipped_checkpoint_saw_only_synthmatch_training_rooms():
    """The width-32 default records its 180 SynthMatch training rooms, so no val or test scene (nor a
    real 3DMatch one) is refused for it."""
    seen = trained_scenes(default_checkpoint())
    assert seen == [f"synth-train-{k:03d}" for k in range(180)]
