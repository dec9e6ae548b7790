"""The benchmark scripts are modules of the package ``benchmarks``: each runs as
``python -m benchmarks.<name>`` (its --help here, in-process through runpy) and none edits sys.path."""
import runpy
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
SCRIPTS = sorted(p.stem for p in (REPO / "benchmarks").glob("*.py") if not p.stem.startswith("_"))


def test_no_script_edits_sys_path():
    assert len(SCRIPTS) > 15
    edits = [name for name in SCRIPTS + ["_common", "__init__"]
             if "sys.path" in (REPO / "benchmarks" / f"{name}.py").read_text()]
    assert not edits


@pytest.mark.parametrize("name", SCRIPTS)
def test_script_runs_as_a_module(name, monkeypatch, capsys):
    monkeypatch.setattr(sys, "path", list(sys.path))
    monkeypatch.setattr(sys, "argv", [f"benchmarks.{name}", "--help"])
    monkeypatch.delitem(sys.modules, f"benchmarks.{name}", raising=False)   # another script may import it
    with pytest.raises(SystemExit) as stop:
        runpy.run_module(f"benchmarks.{name}", run_name="__main__", alter_sys=True)
    assert stop.value.code in (0, None) and "usage" in capsys.readouterr().out.lower()
