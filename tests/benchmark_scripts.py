"""benchmarks/<name>.py imported as a module for the tests (the scripts are not a package). Beside
tests/conftest.py, so every test folder imports it."""
import importlib.util
import sys
from pathlib import Path

BENCHMARKS = Path(__file__).resolve().parents[1] / "benchmarks"


def load_script(name: str):
    """A fresh import of benchmarks/<name>.py, registered in sys.modules (its dataclasses look their
    module up there)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module
