"""Load a script from tools/ as a module, for the tests of the evaluation and benchmark tools."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

TOOLS = Path(__file__).resolve().parents[2] / "tools"


def load_tool(name: str, module_name: str | None = None) -> ModuleType:
    """tools/<name>.py as module `module_name` (default: `name`), registered in sys.modules."""
    spec = importlib.util.spec_from_file_location(module_name or name, TOOLS / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses resolve their annotations through sys.modules
    spec.loader.exec_module(module)
    return module
