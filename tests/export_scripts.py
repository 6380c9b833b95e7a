"""The scripts of export/ (a folder of scripts, not a package) as importable modules, for the tests that call
their functions directly."""

from __future__ import annotations

import importlib.util
import types
from pathlib import Path

__all__ = ["EXPORT", "export_script"]

EXPORT = Path(__file__).resolve().parents[1] / "export"


def export_script(file_name: str, module_name: str) -> types.ModuleType:
    """``export/<file_name>`` imported as a module named ``module_name`` (not entered in ``sys.modules``)."""
    spec = importlib.util.spec_from_file_location(module_name, EXPORT / file_name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
