"""The plain per-agent torch MADDPG of ``benchmarks/reference_maddpg.py``, loaded once for the learner tests."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

REF_PATH = Path(__file__).resolve().parents[2] / "benchmarks" / "reference_maddpg.py"


def reference_module() -> ModuleType:
    """``benchmarks/reference_maddpg.py`` as a module (benchmarks/ is not a package)."""
    if "reference_maddpg" in sys.modules:
        return sys.modules["reference_maddpg"]
    spec = importlib.util.spec_from_file_location("reference_maddpg", REF_PATH)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["reference_maddpg"] = mod
    spec.loader.exec_module(mod)
    return mod
