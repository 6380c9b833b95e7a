r"""ONNX export of the shading layer, and parity checks against onnxruntime.

An exported file computes exactly :func:`torchphong.shade` for one choice of ``model``, ``squarings``,
``lambda_form`` and ``two_sided`` (baked into the graph and recorded in its metadata); everything else is a graph
input. The interface is fixed, since deployed code binds to it: 18 inputs and one output, specified once in
``torchphong.onnx.interface`` (:data:`INPUTS`, :data:`OUTPUTS`; :func:`interface_table` prints it, and the
table in ``docs/onnx.md`` is that output). ``B``, ``H``, ``W`` and ``M`` are dynamic: one file serves any batch,
resolution and number of lights. All inputs are float32 (float16 for a float16 export, which computes in
float32 inside, as :func:`~torchphong.shade` does).

The package, one concept per module:

- ``interface``: the spec of the inputs and output, and the checks derived from it;
- ``exporter``: :class:`ShadingGraph`, :func:`export_module`, :func:`export`, opsets;
- ``runtime``: :func:`load`, :func:`session`, :func:`run`;
- ``feed``: :func:`inputs` (the graph's inputs from ``Lights``, ``Material`` and G-buffer
  tensors), :func:`save_inputs` and :func:`load_inputs` (a ``.npz`` of them);
- ``parity``: :func:`compare`, :func:`validate`, :func:`validate_many`, :class:`ParityReport`,
  :data:`TOLERANCES`, and the pluggable runtime (:class:`~torchphong.onnx.parity.ParityRuntime`);
- :mod:`~torchphong.onnx.js_runtime`: onnxruntime-node and onnxruntime-web (headless Chromium, through
  ``cdp`` and ``web_server``) as parity runtimes.

:func:`example_inputs` is :func:`torchphong.testing.example_inputs`, re-exported here. The release set with its
manifest (every model, opset and dtype) is written by ``export/export_models.py``, outside the library.

onnx and onnxruntime are the optional extra ``torchphong[onnx]``; they are imported on first use, so
``import torchphong`` (and :class:`ShadingGraph`, plain torch) works without them. Models are only ever read by
onnx and onnxruntime (never pickle).

Example:
    >>> import os, tempfile, pytest
    >>> _ = pytest.importorskip("onnxruntime")
    >>> path = export(os.path.join(tempfile.mkdtemp(), "phong.onnx"), model="phong", opset=18)
    >>> report = validate(path)
    >>> report.passed
    True
    >>> sess = session(path, optimize=True)
    >>> inputs = example_inputs(batch=1, height=4, width=6, num_lights=2)
    >>> run(sess, inputs)["image"].shape
    torch.Size([1, 3, 4, 6])
"""

from __future__ import annotations

from ..testing import example_inputs
from .exporter import ShadingGraph, export, export_module
from .feed import inputs, load_inputs, save_inputs
from .interface import (
    DEFAULT_OPSET,
    DYNAMIC_AXES,
    INPUT_NAMES,
    INPUTS,
    OPSETS,
    OUTPUT_NAMES,
    OUTPUTS,
    VISIBILITY,
    Port,
    check_interface,
    interface_table,
)
from .parity import TOLERANCES, ParityCase, ParityReport, compare, validate, validate_many
from .runtime import load, run, session

graph_inputs = inputs
"""Another name of :func:`inputs`."""

__all__ = [
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "INPUTS",
    "OUTPUTS",
    "VISIBILITY",
    "Port",
    "interface_table",
    "DYNAMIC_AXES",
    "OPSETS",
    "DEFAULT_OPSET",
    "TOLERANCES",
    "ShadingGraph",
    "example_inputs",
    "inputs",
    "graph_inputs",
    "save_inputs",
    "load_inputs",
    "export",
    "export_module",
    "load",
    "check_interface",
    "session",
    "run",
    "compare",
    "validate",
    "validate_many",
    "ParityCase",
    "ParityReport",
]
