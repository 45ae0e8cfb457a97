"""The repo's scripts (train.py, eval.py, bench/*.py: not package modules) imported as modules, for the tests."""
import importlib.util
import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_script(name: str, *path: str):
    """The script at ``ROOT/path`` imported as module ``name``."""
    spec = importlib.util.spec_from_file_location(name, os.path.join(ROOT, *path))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
