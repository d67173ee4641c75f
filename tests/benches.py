"""A bench script (``bench/NAME.py``, not a package) loaded as a module for the tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[1]


def load_bench(name: str, module: str | None = None) -> ModuleType:
    """``bench/<name>.py`` as the module ``module`` (default ``<name>_bench``), registered in
    ``sys.modules`` (its dataclasses and worker processes look it up there)."""
    module = module or f"{name}_bench"
    spec = importlib.util.spec_from_file_location(module, ROOT / "bench" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[module] = mod
    spec.loader.exec_module(mod)
    return mod
