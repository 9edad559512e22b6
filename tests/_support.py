"""Helpers shared by the tests: loading a demo script as a module, a directory shared by all ranks."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def load_demo(name: str):
    """Import ``demos/<name>.py`` (its case definitions) without copying code into the tests."""
    module_name = f"demos_{name}"
    if module_name in sys.modules:
        return sys.modules[module_name]
    spec = importlib.util.spec_from_file_location(module_name, ROOT / "demos" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[module_name] = module  # dataclasses look their module up while the class is built
    spec.loader.exec_module(module)
    return module


def shared_dir(comm, tmp_path: Path) -> Path:
    """Rank 0's temporary directory, the same path on every rank."""
    return Path(comm.bcast(str(tmp_path), root=0))
