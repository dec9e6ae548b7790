"""benchmarks/<name>.py imported as the module ``benchmarks.<name>`` for the tests (pytest.ini
puts the checkout on sys.path, as ``python -m benchmarks.<name>`` does). Beside tests/conftest.py,
so every test folder imports it."""
import importlib.util
import sys


def load_script(name: str):
    """A fresh module of ``benchmarks.<name>`` on each call (an earlier one, and what a test changed
    in it, is left as it was), registered in sys.modules (its dataclasses look their module up there)."""
    spec = importlib.util.find_spec(f"benchmarks.{name}")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module
