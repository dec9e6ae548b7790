"""Issue 13's usability items: the commands' logging (progress on stderr, results on stdout,
--quiet), the progress bars, rgm-register --show, and the speed benchmarks without ../shared."""
import logging

import pytest

from harness_utils import tiny_config_file
from rgm_scene.cli import benchmark_main, train_main
from rgm_scene.logs import PACKAGES, command_logging, level_of

SPLIT = "Synth3DMatch"


@pytest.fixture(scope="module")
def setup(tiny_setup):
    return tiny_setup


def test_command_logging_format_levels_and_cleanup(capsys):
    before = {name: (logging.getLogger(name).level, list(logging.getLogger(name).handlers)) for name in PACKAGES}
    with command_logging("prog"):
        logging.getLogger("rgm_scene.some.module").info("step 1 of 2")
        logging.getLogger("kpconv.other").warning("careful")
        logging.getLogger("rgm_scene.x").debug("not shown at INFO")
        logging.getLogger("elsewhere").warning("another package: not the command's to show")
    captured = capsys.readouterr()
    assert captured.err == "step 1 of 2\nprog: warning: careful\n" and captured.out == ""
    with command_logging("prog", level_of(quiet=True)):
        logging.getLogger("rgm_scene.x").info("hidden by --quiet")
        logging.getLogger("rgm_scene.x").error("shown")
    with command_logging("prog", level_of(verbose=True)):
        logging.getLogger("kpconv.x").debug("shown by --verbose")
    assert capsys.readouterr().err == "prog: error: shown\nprog: debug: shown by --verbose\n"
    # nothing is left behind: commands called in one process do not stack handlers
    assert before == {name: (logging.getLogger(name).level, list(logging.getLogger(name).handlers))
                      for name in PACKAGES}
    assert level_of() == logging.INFO


def test_quiet_and_verbose_exclude_each_other(capsys):
    with pytest.raises(SystemExit) as stop:
        benchmark_main(["--split", SPLIT, "--out", "nowhere", "--quiet", "--verbose"])
    err = capsys.readouterr().err.strip().splitlines()
    assert stop.value.code == 2 and len(err) == 1 and "--quiet" in err[0] and err[0].startswith("rgm-benchmark: error:")


def test_benchmark_prints_the_table_on_stdout_and_progress_on_stderr(setup, tmp_path, capsys):
    root, ckpt, cfg = setup
    args = ["--split", SPLIT, "--data-root", str(root), "--checkpoint", str(ckpt), "--device", "cpu",
            "--config", str(tiny_config_file(tmp_path, root)), "--out", str(tmp_path / "o"), "--max-pairs", "2"]
    benchmark_main(args + ["--no-progress"])
    first = capsys.readouterr()
    assert first.out.startswith(f"RGM on {SPLIT}") and "Seconds per pair" in first.out
    assert "inference: 2 pairs run, 0 from cache" in first.err and "RGM on" not in first.err
    benchmark_main(args + ["--quiet"])   # from the cache: the same table, nothing on stderr
    again = capsys.readouterr()
    assert again.err == "" and again.out.splitlines()[:3] == first.out.splitlines()[:3]


def test_train_prints_the_checkpoint_and_logs_epochs(setup, tmp_path, capsys):
    root, _, _ = setup
    cfg = tiny_config_file(tmp_path, root, train={"epochs": 1, "max_steps_per_epoch": 1})
    train_main(["--config", str(cfg)])
    captured = capsys.readouterr()
    assert captured.out == f"checkpoint: {tmp_path / 'train' / 'last.pt'}\n"
    (epoch_line,) = [line for line in captured.err.splitlines() if line.startswith("epoch=0 ")]
    assert "val_loss=" in epoch_line
