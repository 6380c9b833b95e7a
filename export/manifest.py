"""The release set of shading graphs and its manifest: what ``export_models.py`` writes into ``export/models/``.

A release exports every model of :data:`STANDARD_MODELS` at each opset and dtype, validates each file in
onnxruntime and records, per file, its options, opset, interface, versions, size, sha256 and measured parity in
``manifest.json``. This is release tooling, not library API: it is built on ``torchphong.onnx``'s public
functions and its interface spec.

    >>> import tempfile, pytest
    >>> _ = pytest.importorskip("onnxruntime")
    >>> manifest = export_standard_set(tempfile.mkdtemp(), opsets=(18,), dtypes=(torch.float32,),
    ...                                models=STANDARD_MODELS[:1], threads=1)
    >>> manifest["passed"], manifest["models"][0]["file"]
    (True, 'phong-opset18-float32.onnx')
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from torchphong import __version__
from torchphong._checks import format_shape
from torchphong.onnx import TOLERANCES, ParityReport, export, load, validate
from torchphong.onnx._optional import require
from torchphong.onnx.exporter import check_opset
from torchphong.onnx.interface import DYNAMIC_AXES, INPUTS, META_PREFIX, OUTPUTS, dtype_name, proto_dims
from torchphong.onnx.runtime import check_path
from torchphong.shading import LAMBDA_FORMS

__all__ = ["STANDARD_MODELS", "manifest_entry", "export_standard_set"]

# The standard set a release exports: every model, each lambda form, two values of squarings.
_STANDARD_SQUARINGS = (3, 6)
STANDARD_MODELS: tuple[dict[str, Any], ...] = (
    {"model": "phong", "squarings": 3, "lambda_form": "dot"},
    {"model": "blinn-phong", "squarings": 3, "lambda_form": "dot"},
    *({"model": "phong-fast", "squarings": n, "lambda_form": lf} for lf in LAMBDA_FORMS for n in _STANDARD_SQUARINGS),
)
"""Model options of the standard set (:func:`export_standard_set`): 2 + 3 x 2 = 8 shading graphs."""


def _versions() -> dict[str, str]:
    onnx, ort = require()
    return {"torchphong": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": ort.__version__, "numpy": np.__version__, "python": platform.python_version()}


def _interface_json(proto: Any) -> dict[str, Any]:
    onnx, _ = require()

    def entry(vi: Any) -> dict[str, Any]:
        dims = proto_dims(vi) or ()
        return {"name": vi.name, "shape": list(dims),
                "dtype": onnx.TensorProto.DataType.Name(vi.type.tensor_type.elem_type).lower()}

    return {"inputs": [entry(i) for i in proto.graph.input], "outputs": [entry(o) for o in proto.graph.output]}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def manifest_entry(path: str | os.PathLike, report: ParityReport | None, root: str | os.PathLike | None = None
                   ) -> dict[str, Any]:
    """One file's manifest record: options, opset, interface, versions, size, sha256 and measured parity.

    Args:
        path: the ``.onnx`` file (any graph: its own inputs and outputs are recorded).
        report: its parity report, or ``None`` when it was not checked.
        root: record ``file`` relative to this folder.

    Returns:
        A JSON-ready dict.
    """
    path = Path(path)
    proto = load(path)
    meta: dict[str, Any] = {}
    for p in proto.metadata_props:
        key = p.key[len(META_PREFIX):] if p.key.startswith(META_PREFIX) else p.key
        try:
            meta[key] = json.loads(p.value)
        except ValueError:
            meta[key] = p.value
    option_keys = ("model", "squarings", "lambda_form", "two_sided", "dtype")
    return {
        "file": str(path.relative_to(root)) if root is not None else str(path),
        "options": {k: meta[k] for k in option_keys if k in meta},
        "metadata": {k: v for k, v in meta.items() if k not in option_keys},
        "opset": {o.domain: o.version for o in proto.opset_import}.get("", 0),
        **_interface_json(proto),
        "size_bytes": path.stat().st_size,
        "sha256": _sha256(path),
        "versions": _versions(),
        "parity": None if report is None else report.to_dict(),
    }


def export_standard_set(
    directory: str | os.PathLike,
    *,
    opsets: Sequence[int] = (17, 18),
    dtypes: Sequence[torch.dtype] = (torch.float32, torch.float16),
    models: Sequence[Mapping[str, Any]] = STANDARD_MODELS,
    check: bool = True,
    threads: int | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Export the standard set of shading graphs into ``directory`` with ``manifest.json`` and a parity report.

    Every combination of ``models`` x ``opsets`` x ``dtypes`` is written as
    ``<model>[-n<squarings>-<lambda_form>]-opset<k>-<dtype>.onnx`` and (with ``check``) validated; the
    manifest records each file's options, opset, inputs and outputs with their shapes, versions and measured
    parity; ``parity_report.txt`` holds every file's table.

    Args:
        directory: the folder to write (created).
        opsets, dtypes, models: what to export.
        check: validate each file in onnxruntime.
        threads: onnxruntime intra-op threads.
        progress: called with each file's name and verdict.

    Returns:
        The manifest (as written to ``directory/manifest.json``); ``manifest["passed"]`` is the overall verdict.
    """
    root = check_path(directory, "directory")
    root.mkdir(parents=True, exist_ok=True)
    for o in opsets:
        check_opset(o, "opsets")
    for d in dtypes:
        dtype_name(d)
    entries, tables = [], []
    for opts in models:
        for opset in opsets:
            for dtype in dtypes:
                stem = opts["model"]
                if opts["model"] == "phong-fast":
                    stem += f"-n{opts['squarings']}-{opts['lambda_form']}"
                if opts.get("two_sided"):
                    stem += "-two-sided"
                path = root / f"{stem}-opset{opset}-{dtype_name(dtype)}.onnx"
                export(path, opts["model"], opts["squarings"], opts["lambda_form"],
                       two_sided=bool(opts.get("two_sided", False)), opset=opset, dtype=dtype)
                report = validate(path, threads=threads) if check else None
                entries.append(manifest_entry(path, report, root))
                if report is not None:
                    tables.append(f"== {path.name}\n{report.table()}\n")
                if progress is not None:
                    verdict = "" if report is None else (" pass" if report.passed else " FAIL")
                    progress(f"{path.name}{verdict}")
    manifest = {
        "interface": {"inputs": {p.name: format_shape(p.dims) for p in INPUTS},
                      "outputs": {p.name: format_shape(p.dims) for p in OUTPUTS},
                      "dynamic_axes": {k: {str(a): n for a, n in v.items()} for k, v in DYNAMIC_AXES.items()}},
        "versions": _versions(),
        "tolerances": {dtype_name(d): t for d, t in TOLERANCES.items()},
        "passed": all(e["parity"] is None or e["parity"]["passed"] for e in entries),
        "models": entries,
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    if tables:
        (root / "parity_report.txt").write_text("\n".join(tables))
    return manifest
