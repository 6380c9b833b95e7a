"""Reading ONNX files with onnx and running them in onnxruntime on torch tensors.

Models are only ever read by onnx and onnxruntime, never unpickled. Errors name the file and the problem on
one line (onnx's and onnxruntime's own messages can run to pages).

Example:
    >>> import os, tempfile, pytest
    >>> _ = pytest.importorskip("onnxruntime")
    >>> from torchphong.onnx import example_inputs, export
    >>> path = export(os.path.join(tempfile.mkdtemp(), "phong.onnx"))
    >>> run(session(path), example_inputs(1, 4, 6, 2))["image"].shape
    torch.Size([1, 3, 4, 6])
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._checks import first_line, format_shape
from ._optional import require

__all__ = ["load", "session", "run", "to_numpy", "check_path", "check_proto"]


def check_path(path: object, name: str = "path") -> Path:
    """``path`` as a ``Path``, or ``TypeError`` naming the argument ``name``."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{name}: expected a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


def check_proto(onnx: Any, proto: Any, where: str) -> None:
    """Run the ONNX checker (``full_check``) and strict shape inference; ``ValueError`` naming ``where``."""
    try:
        onnx.checker.check_model(proto, full_check=True)
    except Exception as exc:
        raise ValueError(f"{where}: fails the ONNX checker: {first_line(exc, 300)}") from None
    try:
        onnx.shape_inference.infer_shapes(proto, check_type=True, strict_mode=True)
    except Exception as exc:
        raise ValueError(f"{where}: fails strict ONNX shape inference: {first_line(exc, 300)}") from None


def load(path: str | os.PathLike) -> Any:
    """Read an ONNX file with onnx (never pickle) and check it: checker (``full_check``) and strict shapes.

    Args:
        path: the ``.onnx`` file.

    Returns:
        The ``onnx.ModelProto``.

    Raises:
        FileNotFoundError: no such file. IsADirectoryError: a folder.
        ValueError: an empty, truncated or corrupt file, or one that fails the checks; the message names the
            file and the problem.
    """
    onnx, _ = require()
    path = check_path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, expected an .onnx file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file, not an ONNX model")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable ONNX model (corrupt or truncated?): {first_line(exc, 300)}") from None
    if not proto.HasField("graph") or not proto.opset_import:
        raise ValueError(f"{path}: not a readable ONNX model (corrupt or truncated?): no graph or no opset")
    check_proto(onnx, proto, str(path))
    return proto


_LEVELS = {False: "ORT_DISABLE_ALL", True: "ORT_ENABLE_ALL", "disabled": "ORT_DISABLE_ALL",
           "basic": "ORT_ENABLE_BASIC", "extended": "ORT_ENABLE_EXTENDED", "all": "ORT_ENABLE_ALL"}
_ORT_TYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(double)": np.float64,
              "tensor(bool)": np.bool_, "tensor(int64)": np.int64, "tensor(int32)": np.int32}


def session(
    path: str | os.PathLike,
    optimize: bool | str = True,
    *,
    threads: int | None = None,
    providers: Sequence[str] = ("CPUExecutionProvider",),
) -> Any:
    """Open an onnxruntime ``InferenceSession`` on an ONNX file.

    Args:
        path: the ``.onnx`` file.
        optimize: ``True`` for all of onnxruntime's graph optimizations (``ORT_ENABLE_ALL``), ``False`` for none
            (``ORT_DISABLE_ALL``); or ``"disabled"``, ``"basic"``, ``"extended"``, ``"all"``.
        threads: intra-op threads (``None``: onnxruntime's default, one per core).
        providers: execution providers, in order of preference.

    Returns:
        ``onnxruntime.InferenceSession``; run it with :func:`run`.

    Raises:
        FileNotFoundError: no such file. ValueError: onnxruntime cannot load it (its message, on one line).
    """
    _, ort = require()
    path = check_path(path)
    if not isinstance(optimize, (bool, str)) or optimize not in _LEVELS:
        raise ValueError(f"optimize: expected a bool or 'disabled', 'basic', 'extended', 'all', got {optimize!r}")
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ValueError(f"threads: expected None or an int >= 1, got {threads!r}")
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, expected an .onnx file")
    opts = ort.SessionOptions()
    opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, _LEVELS[optimize])
    opts.log_severity_level = 3  # errors only: onnxruntime's warnings would go to stderr, outside Python's control
    if threads is not None:
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), sess_options=opts, providers=list(providers))
    except Exception as exc:
        raise ValueError(f"{path}: onnxruntime cannot load it: {first_line(exc, 300)}") from None


def to_numpy(value: Tensor | np.ndarray) -> np.ndarray:
    """A C-contiguous host array of a tensor (any device, detached) or array, as onnxruntime wants its inputs.

    Example:
        >>> to_numpy(torch.arange(6.0).reshape(2, 3).t()).flags["C_CONTIGUOUS"]
        True
    """
    if isinstance(value, Tensor):
        value = value.detach().cpu().numpy()
    return np.ascontiguousarray(value)


def run(sess: Any, inputs: Mapping[str, Tensor | np.ndarray]) -> dict[str, Tensor]:
    """Run an onnxruntime session on torch tensors; returns its outputs as CPU torch tensors.

    Inputs are checked against the session's own input list first (names, dtype, rank and fixed sizes), so a
    mistake names the input instead of surfacing from inside onnxruntime; any graph works, not only the
    shading interface. Tensors on another device are copied to host memory.

    Args:
        sess: from :func:`session`.
        inputs: graph input name -> tensor (or numpy array); exactly the session's inputs.

    Returns:
        Output name -> tensor, in the graph's output order (``{"image": (B, 3, H, W)}`` for a shading graph).

    Raises:
        ValueError: missing or unexpected names, wrong rank or size, or onnxruntime failing on the values.
        TypeError: a value that is not a tensor or array, or of the wrong dtype.
    """
    if not isinstance(inputs, Mapping):
        raise TypeError(f"inputs: expected a mapping of input name -> tensor, got {type(inputs).__name__}")
    metas = sess.get_inputs()
    names = [meta.name for meta in metas]
    missing = [n for n in names if n not in inputs]
    extra = [n for n in inputs if n not in names]
    if missing or extra:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + \
                ([f"unexpected {', '.join(map(str, extra))}"] if extra else [])
        raise ValueError(f"inputs: do not match the graph's inputs: {'; '.join(parts)}")
    feed = {}
    for meta in metas:
        value = inputs[meta.name]
        if not isinstance(value, (Tensor, np.ndarray)):
            raise TypeError(f"{meta.name}: expected a torch.Tensor or numpy array, got {type(value).__name__}")
        arr = to_numpy(value)
        want = _ORT_TYPES.get(meta.type)
        if want is not None and arr.dtype != want:
            raise TypeError(f"{meta.name}: expected dtype {np.dtype(want).name} (graph type {meta.type}), "
                            f"got {arr.dtype.name}")
        shape = list(meta.shape)
        if arr.ndim != len(shape) or any(isinstance(s, int) and s != d for s, d in zip(shape, arr.shape)):
            want_shape = format_shape([s if isinstance(s, int) else (s or "?") for s in shape])
            raise ValueError(f"{meta.name}: expected shape {want_shape}, got {tuple(arr.shape)}")
        feed[meta.name] = arr
    try:
        outs = sess.run(None, feed)
    except Exception as exc:
        raise ValueError(f"onnxruntime: {first_line(exc, 300)}") from None
    return {o.name: torch.from_numpy(np.asarray(v)) for o, v in zip(sess.get_outputs(), outs)}
