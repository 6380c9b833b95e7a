r"""The graph interface of an exported shading graph: one spec of its inputs and output, and the checks built on it.

Deployed code binds to this interface, so it is written once, as :data:`INPUTS` and :data:`OUTPUTS` (with
:class:`Port`, :data:`VISIBILITY` and :func:`dtype_name`, in :mod:`torchphong._graph_ports`, below this package
and :mod:`torchphong.testing`, and re-exported here); everything else is derived from them: :data:`INPUT_NAMES`
(the graph's and :class:`~torchphong.onnx.ShadingGraph`'s argument order), :data:`DYNAMIC_AXES` (the ONNX axis
names), :func:`check_interface` (a file's inputs and output), :func:`check_inputs` (tensors fed to
:func:`~torchphong.onnx.validate`) and :func:`interface_table` (the table in ``docs/onnx.md``, which a test compares
with this spec).

Shape symbols: ``B``, ``H``, ``W`` and ``M`` (batch, height, width, lights) are shared by every input that uses
them; ``M`` may be 0. Lower-case axes are the input's own and broadcast: ``b`` is 1 or ``B``, ``c`` 1 or 3,
``h`` 1 or ``H``, ``w`` 1 or ``W``; in the file they are dynamic axes named after the input
(``material_diffuse_batch``, ``material_diffuse_channels``, ...). ``T``, every port's dtype, is float32, or
float16 for a float16 export. The model options (``model``, ``squarings``, ``lambda_form``, ``two_sided``) are
not inputs: they are baked into the graph and recorded in its metadata under :data:`META_PREFIX`.

Example:
    >>> INPUT_NAMES[:3]
    ('normal', 'position', 'camera_position')
    >>> INPUTS[15]
    Port(name='material_shininess', shape=('b', 1, 'h', 'w'), meaning='`alpha >= 0`', dtype='T')
    >>> INPUTS[15].dims
    ('material_shininess_batch', 1, 'material_shininess_height', 'material_shininess_width')
    >>> DYNAMIC_AXES["light_position"]
    {0: 'B', 1: 'M'}
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from .._checks import check_broadcast_dim, format_shape
from .._graph_ports import INPUT_NAMES, INPUTS, OUTPUT_NAMES, OUTPUTS, OWN_AXES, VISIBILITY, Port, dtype_name
from ._optional import require

__all__ = [
    "Port",
    "INPUTS",
    "OUTPUTS",
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "DYNAMIC_AXES",
    "VISIBILITY",
    "interface_ports",
    "dynamic_axes",
    "OPSETS",
    "DEFAULT_OPSET",
    "META_PREFIX",
    "dtype_name",
    "interface_table",
    "bind_inputs",
    "input_signature",
    "check_inputs",
    "GraphInfo",
    "proto_dims",
    "check_interface",
]

SHARED_AXES: dict[str, int] = {"B": 1, "H": 1, "W": 1, "M": 0}
"""The shared axis symbols and the least size each may have."""

_PORTS: dict[str, Port] = {p.name: p for p in (*INPUTS, VISIBILITY, *OUTPUTS)}

DYNAMIC_AXES: dict[str, dict[int, str]] = {
    p.name: {i: d for i, d in enumerate(p.dims) if isinstance(d, str)} for p in (*INPUTS, *OUTPUTS)
}
"""``torch.onnx.export``'s ``dynamic_axes`` for the interface: every named axis of every input and output."""


def interface_ports(visibility: bool = False) -> tuple[Port, ...]:
    """The inputs of a graph exported with or without ``visibility``, in argument order.

    Example:
        >>> len(interface_ports()), interface_ports(visibility=True)[-1].name
        (18, 'light_visibility')
    """
    return (*INPUTS, VISIBILITY) if visibility else INPUTS


def dynamic_axes(visibility: bool = False) -> dict[str, dict[int, str]]:
    """:data:`DYNAMIC_AXES`, with those of :data:`VISIBILITY` when ``visibility``.

    Example:
        >>> dynamic_axes(visibility=True)["light_visibility"]
        {0: 'light_visibility_batch', 1: 'M', 2: 'H', 3: 'W'}
    """
    axes = dict(DYNAMIC_AXES)
    if visibility:
        axes[VISIBILITY.name] = {i: d for i, d in enumerate(VISIBILITY.dims) if isinstance(d, str)}
    return axes

OPSETS: tuple[int, ...] = (17, 18, 19, 20)
"""ONNX opsets export supports (and validate accepts): the TorchScript exporter stops at 20."""
DEFAULT_OPSET = 18

META_PREFIX = "torchphong."
"""Prefix of the metadata keys torchphong writes (``torchphong.model``, ``torchphong.version``, ...)."""


def interface_table() -> str:
    """The interface as a Markdown table, one row per input and output: the table of ``docs/onnx.md``, verbatim.

    Returns:
        The table's lines, joined by newlines (no trailing newline).

    Example:
        >>> print(interface_table())
        | input | shape | dtype | notes |
        | --- | --- | --- | --- |
        | `normal` | `(B, 3, H, W)` | `T` | world frame, any length (normalised inside) |
        ...
        | output `image` | `(B, 3, H, W)` | `T` | linear radiance, not clamped |
    """
    rows = ["| input | shape | dtype | notes |", "| --- | --- | --- | --- |"]
    for label, port in [*((f"`{p.name}`", p) for p in INPUTS), *((f"output `{p.name}`", p) for p in OUTPUTS)]:
        rows.append(f"| {label} | `{format_shape(port.shape)}` | `{port.dtype}` | {port.meaning} |")
    return "\n".join(rows)


def input_signature(self_parameter: bool = False, visibility: bool = False) -> inspect.Signature:
    """The signature ``(normal, position, ..., mask)`` of a module whose ``forward`` takes the graph inputs.

    Args:
        self_parameter: start with ``self`` (for a ``forward`` method's ``__signature__``).
        visibility: end with ``light_visibility``.

    Example:
        >>> list(input_signature().parameters)[-2:]
        ['ambient_light', 'mask']
    """
    kind = inspect.Parameter.POSITIONAL_OR_KEYWORD
    params = [inspect.Parameter(p.name, kind, annotation="Tensor") for p in interface_ports(visibility)]
    if self_parameter:
        params.insert(0, inspect.Parameter("self", kind))
    return inspect.Signature(params, return_annotation="Tensor")


_SIGNATURES = {False: input_signature(), True: input_signature(visibility=True)}


def bind_inputs(args: Sequence[Tensor], kwargs: Mapping[str, Tensor], visibility: bool = False) -> dict[str, Tensor]:
    """Graph inputs given positionally (in :data:`INPUT_NAMES` order) and by name, as one dict by name.

    ``visibility``: the inputs of a graph with :data:`VISIBILITY` (then required, after ``mask``).

    Raises:
        TypeError: a missing, repeated or unknown input, as for a Python call.

    Example:
        >>> x = bind_inputs([torch.zeros(1)] * 17, {"mask": torch.ones(1)})
        >>> list(x)[0], x["mask"]
        ('normal', tensor([1.]))
    """
    return dict(_SIGNATURES[bool(visibility)].bind(*args, **kwargs).arguments)


def check_inputs(inputs: Mapping[str, Tensor], dtype: torch.dtype, where: str,
                 visibility: bool | None = None) -> None:
    """Check a set of graph inputs against the interface: names, dtype, shapes with broadcasting.

    Args:
        inputs: input name -> tensor, exactly :data:`INPUT_NAMES` (and ``light_visibility`` for a graph with it).
        dtype: the graph's dtype, which every tensor must have.
        where: how to name the set in messages.
        visibility: whether the graph takes :data:`VISIBILITY`; ``None``: whether ``inputs`` has it.

    Raises:
        ValueError: missing or unexpected names, or a shape that is not the spec's (named axes must agree
            across inputs; an input's own axes must be 1 or the shared size).
        TypeError: a value that is not a tensor, or of another dtype.

    Example:
        >>> from torchphong.testing import example_inputs
        >>> x = example_inputs(2, 3, 4, 5)
        >>> check_inputs(x, torch.float32, "x")
        >>> check_inputs({**x, "light_diffuse": torch.rand(2, 4, 3)}, torch.float32, "x")
        Traceback (most recent call last):
        ...
        ValueError: x: light_diffuse: expected shape (B, M, 3) with M=5, got (2, 4, 3)
    """
    if not isinstance(inputs, Mapping):
        raise TypeError(f"{where}: expected a mapping of input name -> tensor, got {type(inputs).__name__}")
    if visibility is None:
        visibility = VISIBILITY.name in inputs
    ports = interface_ports(visibility)
    names = [p.name for p in ports]
    missing = [n for n in names if n not in inputs]
    extra = [n for n in inputs if n not in names]
    if missing or extra:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + \
                ([f"unexpected {', '.join(map(str, extra))}"] if extra else [])
        raise ValueError(f"{where}: not the shading graph's inputs: {'; '.join(parts)}")
    sizes: dict[str, int] = {}
    # Shared axes first (normal binds B, H, W; light_position binds M), so that the own axes of the material
    # and mask inputs are checked against known sizes.
    for port in sorted(ports, key=lambda p: p.broadcasts):
        name, t = port.name, inputs[port.name]
        if not isinstance(t, Tensor):
            raise TypeError(f"{where}: {name}: expected a torch.Tensor, got {type(t).__name__}")
        if t.dtype != dtype:
            raise TypeError(f"{where}: {name}: expected dtype {dtype} (the graph's), got {t.dtype}")
        shape, spec = tuple(t.shape), port.dims
        bad = ValueError(f"{where}: {name}: expected shape {format_shape(spec)}, got {shape}")
        if len(shape) != len(spec):
            raise bad
        for s, d in zip(port.shape, shape):
            if isinstance(s, int):
                if d != s:
                    raise bad
            elif s in OWN_AXES:
                target = OWN_AXES[s][1]
                allowed = {1, sizes[target] if isinstance(target, str) else target}
                if d not in allowed:
                    raise ValueError(f"{where}: {name}: expected shape {format_shape(spec)} with each axis 1 or "
                                     f"{'/'.join(str(a) for a in sorted(allowed - {1})) or 1}, got {shape}")
            else:
                check_broadcast_dim(f"{where}: {name}", s, d, sizes, spec, shape, allow_one=False)
                if d < SHARED_AXES[s]:
                    raise ValueError(f"{where}: {name}: axis {s} must be >= {SHARED_AXES[s]}, got {shape}")


def proto_dims(value_info: Any) -> tuple[int | str | None, ...] | None:
    """An ONNX ``ValueInfoProto``'s shape: fixed sizes, axis names, ``None`` for unnamed axes; ``None`` if unknown."""
    tt = value_info.type.tensor_type
    if not tt.HasField("shape"):
        return None
    return tuple(d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in tt.shape.dim)


@dataclass(frozen=True)
class GraphInfo:
    """What :func:`.check_interface` reads from a file with the interface."""

    dtype: torch.dtype
    opset: int
    metadata: dict[str, str]
    visibility: bool = False
    """Whether the graph takes :data:`.VISIBILITY` (its input ``light_visibility``)."""


def _fmt_dims(dims: Sequence[int | str | None]) -> str:
    return format_shape(["?" if d is None else d for d in dims])


def check_interface(proto: Any, where: str = "model") -> GraphInfo:
    """Check that an ``onnx.ModelProto`` has the shading interface: names, ranks, fixed sizes, dynamic axes.

    Args:
        proto: from :func:`~torchphong.onnx.load`.
        where: how to name the model in messages (usually its path).

    Returns:
        The graph's dtype, opset and metadata, and whether it has the optional input :data:`.VISIBILITY`.

    Raises:
        ValueError: missing or unexpected inputs or outputs, a wrong rank or fixed size, an axis that should be
            dynamic but is fixed, mixed dtypes, custom-domain ops, or an opset outside :data:`.OPSETS`.

    Example:
        >>> import os, tempfile, pytest
        >>> _ = pytest.importorskip("onnxruntime")
        >>> from torchphong.onnx import export, load
        >>> path = export(os.path.join(tempfile.mkdtemp(), "phong.onnx"))
        >>> check_interface(load(path)).dtype
        torch.float32
    """
    onnx, _ = require()
    opsets = {o.domain: o.version for o in proto.opset_import}
    custom = sorted(d for d in opsets if d not in ("", "ai.onnx"))
    if custom:
        raise ValueError(f"{where}: uses custom op domains {custom}; the shading graph uses standard ONNX ops only")
    opset = opsets.get("", opsets.get("ai.onnx", 0))
    if opset not in OPSETS:
        raise ValueError(f"{where}: opset {opset} is outside the supported range {OPSETS[0]}..{OPSETS[-1]}")
    graph = proto.graph
    init = {t.name for t in graph.initializer}
    given = [i for i in graph.input if i.name not in init]
    names = [i.name for i in given]
    visibility = VISIBILITY.name in names
    expected = [p.name for p in interface_ports(visibility)]
    missing = [n for n in expected if n not in names]
    extra = [n for n in names if n not in expected]
    if missing or extra:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + \
                ([f"unexpected {', '.join(extra)}"] if extra else [])
        raise ValueError(f"{where}: graph inputs are not the torchphong shading interface: {'; '.join(parts)}")
    outs = [o.name for o in graph.output]
    if outs != list(OUTPUT_NAMES):
        raise ValueError(f"{where}: expected one graph output 'image', got {outs}")
    elem_types = set()
    for vi in [*given, *graph.output]:
        spec = _PORTS[vi.name].dims
        elem_types.add(vi.type.tensor_type.elem_type)
        dims = proto_dims(vi)
        if dims is None or len(dims) != len(spec):
            raise ValueError(f"{where}: {vi.name}: expected shape {format_shape(spec)}, got "
                             f"{'unknown rank' if dims is None else _fmt_dims(dims)}")
        for axis, (s, d) in enumerate(zip(spec, dims)):
            if isinstance(s, int) and d != s:
                raise ValueError(f"{where}: {vi.name}: expected shape {format_shape(spec)}, got {_fmt_dims(dims)}")
            if isinstance(s, str) and isinstance(d, int):
                raise ValueError(f"{where}: {vi.name}: axis {axis} ({s}) is fixed to {d}; expected a "
                                 f"dynamic axis, shape {format_shape(spec)}")
    # Every port is "T": one dtype for all, one of the exportable ones.
    codes = {onnx.TensorProto.FLOAT: torch.float32, onnx.TensorProto.FLOAT16: torch.float16}
    if len(elem_types) != 1 or next(iter(elem_types)) not in codes:
        kinds = sorted(onnx.TensorProto.DataType.Name(t) for t in elem_types)
        raise ValueError(f"{where}: expected every input and the output in one dtype, FLOAT or FLOAT16, got {kinds}")
    meta = {p.key: p.value for p in proto.metadata_props}
    recorded = meta.get(f"{META_PREFIX}visibility")
    if recorded is not None and recorded != ("true" if visibility else "false"):
        raise ValueError(f"{where}: metadata {META_PREFIX}visibility is {recorded} but the graph "
                         f"{'has' if visibility else 'has no'} input {VISIBILITY.name}")
    return GraphInfo(codes[next(iter(elem_types))], opset, meta, visibility)
