"""The repository's command-line scripts (train.py, eval.py) loaded as modules, so a test can
call their main() or parser in-process. Each call loads a fresh module."""

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load_script(name: str):
    """ROOT/name (e.g. "train.py") as a new module object."""
    spec = importlib.util.spec_from_file_location(Path(name).stem + "_script", ROOT / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
