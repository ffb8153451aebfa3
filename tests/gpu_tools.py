"""The tools of deploy/gpu, loaded from their files for the tests (they are scripts, not a package)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load(name: str):
    """deploy/gpu/NAME.py as a module."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "deploy" / "gpu" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
