"""The optional dependencies of :mod:`torchphong.onnx`, imported on first use.

onnx and onnxruntime are the extra ``torchphong[onnx]``. Importing them only inside the functions that need
them keeps ``import torchphong`` (and :class:`~torchphong.onnx.ShadingGraph`, which is plain torch) working
without the extra; this is the one place that names the extra when it is missing.
"""

from __future__ import annotations

from typing import Any

__all__ = ["require"]


def require() -> tuple[Any, Any]:
    """The ``onnx`` and ``onnxruntime`` modules, or an ``ImportError`` that names the extra to install.

    Example:
        >>> import pytest
        >>> _ = pytest.importorskip("onnxruntime")
        >>> onnx, ort = require()
        >>> onnx.__name__, ort.__name__
        ('onnx', 'onnxruntime')
    """
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            f"torchphong.onnx needs onnx and onnxruntime ({exc.name} is missing): "
            "pip install 'torchphong[onnx]'"
        ) from None
    return onnx, onnxruntime
