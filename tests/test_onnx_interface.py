"""The ONNX graph interface is specified once (torchphong.onnx.interface); what is derived from it must agree.

No onnx or onnxruntime needed: these look at the spec, the ONNX docs page and ShadingGraph only."""

from __future__ import annotations

import inspect
import re
from pathlib import Path

import torch

import torchphong as tp
from torchphong.onnx import interface

PAGE = Path(__file__).resolve().parents[1] / "docs" / "onnx.md"  # the page with the interface table


def test_docs_table_is_the_spec():
    # The docs page's table is interface_table()'s output, verbatim; regenerate it from the spec when this fails.
    assert interface.interface_table() in PAGE.read_text()


def test_docs_table_rows():
    # Parsed back from the docs page: one row per port, in order, with the spec's shape and dtype.
    text = PAGE.read_text()
    rows = re.findall(r"^\| (?:output )?`(\w+)` \| `(\([^`]*\))` \| `(\w+)` \|", text, flags=re.MULTILINE)
    ports = [*interface.INPUTS, *interface.OUTPUTS]
    assert [r[0] for r in rows] == [p.name for p in ports]
    assert [r[1] for r in rows] == [tp._checks.format_shape(p.shape) for p in ports]
    assert [r[2] for r in rows] == [p.dtype for p in ports]


def test_names_and_axes_follow_the_spec():
    assert len(tp.onnx.INPUT_NAMES) == 18 and tp.onnx.OUTPUT_NAMES == ("image",)
    params = list(inspect.signature(tp.onnx.ShadingGraph().forward).parameters)
    assert params == list(tp.onnx.INPUT_NAMES)
    for port in (*interface.INPUTS, *interface.OUTPUTS):
        axes = tp.onnx.DYNAMIC_AXES[port.name]
        assert sorted(axes) == [i for i, s in enumerate(port.shape) if isinstance(s, str)]
    assert tp.onnx.DYNAMIC_AXES["material_diffuse"] == {0: "material_diffuse_batch", 1: "material_diffuse_channels",
                                                       2: "material_diffuse_height", 3: "material_diffuse_width"}
    assert tp.onnx.DYNAMIC_AXES["mask"] == {0: "mask_batch", 2: "H", 3: "W"}


def test_shading_graph_takes_positional_and_named_inputs():
    x = tp.onnx.example_inputs(2, 3, 4, 2)
    graph = tp.onnx.ShadingGraph("blinn-phong")
    by_name = graph(**x)
    torch.testing.assert_close(graph(*x.values()), by_name, rtol=0, atol=0)
    torch.testing.assert_close(graph(*list(x.values())[:10], **dict(list(x.items())[10:])), by_name, rtol=0, atol=0)


def test_example_inputs_fit_the_spec():
    for materials in ("per-pixel", "per-batch", "shared"):
        interface.check_inputs(tp.onnx.example_inputs(3, 4, 5, 6, materials=materials), torch.float32, "x")
