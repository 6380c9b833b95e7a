r"""Writing the shading layer (or a network that contains it) as one checked ONNX graph.

Exporter: the TorchScript-based ``torch.onnx.export(..., dynamo=False)``. The dynamo exporter
(``torch.export``) specialises ``B`` and ``M`` to the example's sizes, because :class:`~torchphong.Lights`
reads its sizes with ``int()``, and takes about 10x longer; the traced graph keeps every axis dynamic, has no
loop over lights (the shading runs all lights as one chunk while exporting) and passes the ONNX checker and
strict shape inference at opsets 17 to 20.

Example:
    >>> import os, tempfile, pytest
    >>> _ = pytest.importorskip("onnxruntime")
    >>> path = export(os.path.join(tempfile.mkdtemp(), "fast.onnx"), "phong-fast", 4, "cross", opset=17)
    >>> path.name
    'fast.onnx'
"""

from __future__ import annotations

import json
import os
import secrets
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .. import __version__
from .._checks import check_options, check_two_sided, format_shape
from ..lights import Lights
from ..material import Material
from ..shading import shade
from ..testing import example_inputs
from ._optional import require
from .interface import (
    DEFAULT_OPSET,
    DYNAMIC_AXES,
    META_PREFIX,
    OPSETS,
    OUTPUT_NAMES,
    OUTPUTS,
    bind_inputs,
    dtype_name,
    dynamic_axes,
    input_signature,
    interface_ports,
)
from .runtime import check_path, check_proto

__all__ = ["ShadingGraph", "export_module", "export", "check_opset"]


class ShadingGraph(nn.Module):
    r"""The exported graph as an ``nn.Module``: the interface's tensors in, :func:`~torchphong.shade` out.

    ``forward`` takes the inputs of :data:`~torchphong.onnx.INPUT_NAMES` (positionally in that order, or by
    name), builds the :class:`~torchphong.Lights` and :class:`~torchphong.Material` from them and returns
    ``shade(...)``, a ``(B, 3, H, W)`` image, so it is also the torch side of every parity check. Use it inside
    a larger network to export that network with the shading in one graph.

    Args:
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        squarings: ``n`` for ``"phong-fast"``, 0..16.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"``.
        two_sided: flip normals that face away from the viewer.
        visibility: take one more input after ``mask``, :data:`~torchphong.onnx.VISIBILITY`
            (``light_visibility``, ``(b, M, H, W)``), passed to :func:`~torchphong.shade` as ``visibility``.

    Example:
        >>> graph = ShadingGraph("phong-fast", squarings=2, lambda_form="cross")
        >>> graph(**example_inputs(batch=2, height=3, width=5, num_lights=4)).shape
        torch.Size([2, 3, 3, 5])
        >>> ShadingGraph(visibility=True)(**example_inputs(2, 3, 5, 4, visibility=True)).shape
        torch.Size([2, 3, 3, 5])
    """

    def __init__(self, model: str = "phong", squarings: int = 3, lambda_form: str = "dot",
                 two_sided: bool = False, visibility: bool = False) -> None:
        super().__init__()
        check_options(model, squarings, lambda_form)
        check_two_sided(two_sided)
        if not isinstance(visibility, bool):
            raise TypeError(f"visibility: expected a bool, got {type(visibility).__name__}")
        self.model = model
        self.squarings = squarings
        self.lambda_form = lambda_form
        self.two_sided = two_sided
        self.visibility = visibility

    def options(self) -> dict[str, Any]:
        """The model options, as recorded in an exported file's metadata."""
        return {"model": self.model, "squarings": self.squarings, "lambda_form": self.lambda_form,
                "two_sided": self.two_sided}

    def forward(self, *args: Tensor, **kwargs: Tensor) -> Tensor:
        # The argument list is the interface's (see __signature__ below), so it cannot drift from INPUTS.
        x = bind_inputs(args, kwargs, self.visibility)
        lights = Lights(x["light_position"], x["light_diffuse"], x["light_specular"], x["light_ambient"],
                        x["light_attenuation"], x["light_spot_direction"], x["light_spot_cos_cutoff"],
                        x["light_spot_exponent"])
        material = Material(x["material_ambient"], x["material_diffuse"], x["material_specular"],
                            x["material_shininess"], x["material_emission"])
        return shade(x["normal"], x["position"], x["camera_position"], lights, material,
                     ambient_light=x["ambient_light"], mask=x["mask"], model=self.model, squarings=self.squarings,
                     lambda_form=self.lambda_form, two_sided=self.two_sided,
                     visibility=x.get("light_visibility"))

    # inspect.signature (help(), IDEs, and torch.onnx.export's argument matching) shows the named inputs (the
    # default graph's; with visibility=True, light_visibility follows mask).
    forward.__signature__ = input_signature(self_parameter=True)  # type: ignore[attr-defined]

    def extra_repr(self) -> str:
        extra = ", visibility=True" if self.visibility else ""
        return ", ".join(f"{k}={v!r}" for k, v in self.options().items()) + extra


def check_opset(opset: object, what: str = "opset") -> int:
    """``opset`` if it is one of :data:`~torchphong.onnx.OPSETS`; else ``TypeError`` / ``ValueError`` naming ``what``.

    Example:
        >>> check_opset(18)
        18
    """
    if isinstance(opset, bool) or not isinstance(opset, int):
        raise TypeError(f"{what}: expected an int, got {type(opset).__name__}")
    if opset not in OPSETS:
        raise ValueError(f"{what}: expected an ONNX opset in {OPSETS[0]}..{OPSETS[-1]}, got {opset}")
    return opset


def _new_temporary_file(path: Path) -> str:
    """Create an empty file beside ``path`` under a fresh name, for writing and then ``os.replace``-ing onto it.

    Opened with mode ``0o666`` and ``O_EXCL``, so the kernel applies the umask as for any new file (``0o644``
    under umask 022) and two writers never share a name. ``tempfile.mkstemp`` would make it ``0o600``, a mode
    the replaced file keeps: a deployment running as another user could not read the graph. Reading the umask
    to ``chmod`` afterwards would need ``os.umask`` to be set and restored, which is not thread-safe.
    """
    for _ in range(100):
        tmp = path.parent / f".{path.name}.{secrets.token_hex(8)}.tmp.onnx"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        os.close(fd)
        return str(tmp)
    raise FileExistsError(f"path: could not create a temporary file beside {str(path)!r}")


def export_module(
    module: nn.Module,
    path: str | os.PathLike,
    inputs: Mapping[str, Tensor],
    *,
    output_names: Sequence[str] = OUTPUT_NAMES,
    dynamic_axes: Mapping[str, Mapping[int, str]] | None = None,
    opset: int = DEFAULT_OPSET,
    metadata: Mapping[str, str] | None = None,
    doc_string: str = "",
) -> Path:
    r"""Export any ``nn.Module`` that ends in (or contains) the shading, as one checked ONNX graph.

    This is what :func:`export` does for :class:`ShadingGraph`; use it for a network that predicts material
    maps or normals and shades them. ``module(*inputs.values())`` must run, and its outputs are named
    ``output_names``.

    Args:
        module: the network; put into ``eval()`` mode for the trace and restored afterwards.
        path: the ``.onnx`` file to write (parent folders are created). Written to a temporary file first and
            moved into place, so a failed export leaves no partial file; the file gets the usual permissions of
            a new file (``0o666`` less the umask: ``0o644`` under umask 022).
        inputs: example inputs by graph input name, in forward's argument order. Use sizes that are not 1
            (and ``H != W``) for every axis that should stay dynamic, and full-size maps where a size-1 input
            must also be accepted: the trace records the general path, which broadcasts.
        output_names: the graph's output names.
        dynamic_axes: ``{input_or_output_name: {axis: name}}``; the default makes no axis dynamic. Merge
            :data:`~torchphong.onnx.DYNAMIC_AXES` for the shading inputs.
        opset: one of :data:`~torchphong.onnx.OPSETS`.
        metadata: extra ``metadata_props`` (string values) stored in the file, beside torchphong's version.
        doc_string: the graph's documentation string.

    Returns:
        The path written.

    Raises:
        ValueError: an opset outside :data:`~torchphong.onnx.OPSETS`, or a graph that fails the ONNX checker or
            strict shape inference (a bug: please report it).

    Example:
        >>> import os, tempfile, pytest
        >>> _ = pytest.importorskip("onnxruntime")
        >>> class Brighter(nn.Module):  # the shading, then a gain
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.shading = ShadingGraph("blinn-phong")
        ...     def forward(self, *x):
        ...         return 2 * self.shading(*x)
        >>> path = export_module(Brighter(), os.path.join(tempfile.mkdtemp(), "net.onnx"), example_inputs(),
        ...                      dynamic_axes=DYNAMIC_AXES)
        >>> path.suffix
        '.onnx'
    """
    onnx, _ = require()
    path = check_path(path)
    opset = check_opset(opset)
    if not isinstance(module, nn.Module):
        raise TypeError(f"module: expected a torch.nn.Module, got {type(module).__name__}")
    if not isinstance(inputs, Mapping) or not inputs:
        raise TypeError("inputs: expected a non-empty mapping of input name -> tensor")
    for name, t in inputs.items():
        if not isinstance(t, Tensor):
            raise TypeError(f"inputs[{name!r}]: expected a torch.Tensor, got {type(t).__name__}")
    path.parent.mkdir(parents=True, exist_ok=True)
    args = tuple(t.detach() for t in inputs.values())
    was_training = module.training
    tmp = _new_temporary_file(path)
    try:
        module.eval()
        with torch.no_grad(), warnings.catch_warnings():
            # The tracer warns at every Python-side shape check in shade (they run on the example, as intended)
            # and torch warns that this exporter is the legacy one: see the module docstring for the choice.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            warnings.simplefilter("ignore", FutureWarning)
            torch.onnx.export(module, args, tmp, dynamo=False, input_names=list(inputs),
                              output_names=list(output_names), dynamic_axes=dict(dynamic_axes or {}),
                              opset_version=opset, do_constant_folding=True)
        proto = onnx.load(tmp, load_external_data=False)
        props = {f"{META_PREFIX}version": __version__, **dict(metadata or {})}
        del proto.metadata_props[:]
        for k, v in props.items():
            proto.metadata_props.add(key=str(k), value=str(v))
        proto.doc_string = doc_string
        proto.producer_name = "torchphong"
        proto.producer_version = __version__
        check_proto(onnx, proto, str(path))
        onnx.save(proto, tmp)
        os.replace(tmp, path)
    finally:
        module.train(was_training)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def export(
    path: str | os.PathLike,
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    *,
    two_sided: bool = False,
    opset: int = DEFAULT_OPSET,
    dtype: torch.dtype = torch.float32,
    visibility: bool = False,
) -> Path:
    r"""Export the shading layer with the fixed graph interface (``torchphong.onnx.interface``).

    Args:
        path: the ``.onnx`` file to write; parent folders are created.
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        squarings: ``n`` for ``"phong-fast"`` (:math:`\gamma = 2^n`), 0..16.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"``.
        two_sided: flip normals that face away from the viewer.
        opset: ONNX opset, one of :data:`~torchphong.onnx.OPSETS` (17..20).
        dtype: ``torch.float32`` or ``torch.float16``: the dtype of every input and of the output. float16 graphs
            compute in float32 inside (as :func:`~torchphong.shade` does) and round once at the end.
        visibility: add a 19th input after ``mask``, ``light_visibility`` ``(b, M, H, W)`` (b is 1 or B) in
            [0, 1], multiplying each light's diffuse and specular light per pixel (shadows, see
            :func:`torchphong.gbuffer.visibility`). Recorded as ``torchphong.visibility`` in the metadata. The
            default graph keeps the 18 inputs of :data:`~torchphong.onnx.INPUTS`.

    Returns:
        The path written. The options are stored in the file's metadata (``torchphong.model`` etc.), so
        :func:`~torchphong.onnx.validate` needs only the path.

    Example: see the module docstring.
    """
    check_options(model, squarings, lambda_form)
    opset = check_opset(opset)
    name = dtype_name(dtype)
    graph = ShadingGraph(model, squarings, lambda_form, two_sided, visibility)
    # B=2, H=5 != W=7, M=3 and full-size material maps: nothing of size 1 that must stay dynamic.
    inputs = example_inputs(2, 5, 7, 3, dtype=dtype, visibility=visibility)
    meta = {f"{META_PREFIX}{k}": json.dumps(v) for k, v in graph.options().items()}
    meta[f"{META_PREFIX}dtype"] = json.dumps(name)
    meta[f"{META_PREFIX}interface"] = json.dumps("shading-v1")
    if visibility:
        # Only written when set: files of the default interface stay byte-for-byte what they were.
        meta[f"{META_PREFIX}visibility"] = json.dumps(True)
    doc = (f"torchphong {__version__} shading graph: model={model}, squarings={squarings}, "
           f"lambda_form={lambda_form}, two_sided={two_sided}, {name}. Inputs "
           + ", ".join(f"{p.name} {format_shape(p.dims)}" for p in interface_ports(visibility))
           + "; " + ", ".join(f"output {p.name} {format_shape(p.dims)}" for p in OUTPUTS) + ".")
    axes = DYNAMIC_AXES if not visibility else dynamic_axes(visibility)
    return export_module(graph, path, inputs, output_names=OUTPUT_NAMES, dynamic_axes=axes, opset=opset,
                         metadata=meta, doc_string=doc)
