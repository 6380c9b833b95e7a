r"""ONNX export of the shading layer, and parity checks against onnxruntime.

An exported file computes exactly :func:`torchphong.shade` for one choice of ``model``, ``squarings``,
``lambda_form`` and ``two_sided`` (baked into the graph and recorded in its metadata); everything else is a graph
input. The interface is fixed, since deployed code binds to it (README, "ONNX export"):

========================= ==================== ==============================================
input                     shape                notes
========================= ==================== ==============================================
``normal``                ``(B, 3, H, W)``     any length (normalised inside)
``position``              ``(B, 3, H, W)``     world frame, like every position and direction
``camera_position``       ``(B, 3)``           the eye
``light_position``        ``(B, M, 4)``        ``w = 1`` point or spot, ``w = 0`` directional
``light_diffuse``         ``(B, M, 3)``        also ``light_specular``, ``light_ambient``
``light_attenuation``     ``(B, M, 3)``        ``(c, l, q)``; ``(1, 0, 0)``: none
``light_spot_direction``  ``(B, M, 3)``        any length; zero: no spot
``light_spot_cos_cutoff`` ``(B, M)``           -1: no cone
``light_spot_exponent``   ``(B, M)``           0: hard-edged cone
``material_ambient``      ``(b, c, h, w)``     also ``material_diffuse``, ``material_specular``,
                                               ``material_emission``; ``b`` is 1 or ``B``,
                                               ``c`` 1 or 3, ``h`` 1 or ``H``, ``w`` 1 or ``W``
``material_shininess``    ``(b, 1, h, w)``     ``>= 0``
``ambient_light``         ``(B, 3)``           global ambient intensity
``mask``                  ``(b, 1, H, W)``     0: background pixel (gets 0)
``image`` (output)        ``(B, 3, H, W)``     linear radiance, not clamped
========================= ==================== ==============================================

All inputs are float32 (float16 for a float16 export, which computes in float32 inside, as :func:`shade` does).
``B``, ``H``, ``W`` and ``M`` are dynamic: one file serves any batch, resolution and number of lights.

Exporter: the TorchScript-based ``torch.onnx.export(..., dynamo=False)``. The dynamo exporter
(``torch.export``) specialises ``B`` and ``M`` to the example's sizes, because :class:`~torchphong.Lights`
reads its sizes with ``int()``, and takes about 10x longer; the traced graph keeps every axis dynamic, has no
loop over lights (the shading runs all lights as one chunk while exporting) and passes the ONNX checker and
strict shape inference at opsets 17 to 20.

onnx and onnxruntime are the optional extra ``torchphong[onnx]``; they are imported on first use, so
``import torchphong`` works without them. Models are only ever read by onnx and onnxruntime (never pickle).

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

import dataclasses
import hashlib
import json
import math
import os
import platform
import tempfile
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from . import __version__
from .lights import Lights
from .material import Material
from .shading import LAMBDA_FORMS, MODELS, check_options, shade

__all__ = [
    "INPUT_NAMES",
    "OUTPUT_NAMES",
    "DYNAMIC_AXES",
    "OPSETS",
    "DEFAULT_OPSET",
    "TOLERANCES",
    "STANDARD_MODELS",
    "ShadingGraph",
    "example_inputs",
    "export",
    "export_module",
    "load",
    "check_interface",
    "session",
    "run",
    "compare",
    "validate",
    "export_standard_set",
    "manifest_entry",
    "ParityCase",
    "ParityReport",
]

INPUT_NAMES: tuple[str, ...] = (
    "normal",
    "position",
    "camera_position",
    "light_position",
    "light_diffuse",
    "light_specular",
    "light_ambient",
    "light_attenuation",
    "light_spot_direction",
    "light_spot_cos_cutoff",
    "light_spot_exponent",
    "material_ambient",
    "material_diffuse",
    "material_specular",
    "material_emission",
    "material_shininess",
    "ambient_light",
    "mask",
)
OUTPUT_NAMES: tuple[str, ...] = ("image",)

_MATERIAL_CHANNELS = {"material_ambient": 3, "material_diffuse": 3, "material_specular": 3,
                      "material_emission": 3, "material_shininess": 1}

# The interface, one entry per input: an int is a fixed size; a str a named size. "B", "H", "W", "M" are the
# shared axes; a name ending in "?" is the input's own axis, which must be 1 or the shared axis after "=".
_SPEC: dict[str, tuple[int | str, ...]] = {
    "normal": ("B", 3, "H", "W"),
    "position": ("B", 3, "H", "W"),
    "camera_position": ("B", 3),
    "light_position": ("B", "M", 4),
    **{f"light_{k}": ("B", "M", 3) for k in ("diffuse", "specular", "ambient", "attenuation", "spot_direction")},
    "light_spot_cos_cutoff": ("B", "M"),
    "light_spot_exponent": ("B", "M"),
    **{k: (f"{k}_batch?=B", f"{k}_channels?=C" if c == 3 else 1, f"{k}_height?=H", f"{k}_width?=W")
       for k, c in _MATERIAL_CHANNELS.items()},
    "ambient_light": ("B", 3),
    "mask": ("mask_batch?=B", 1, "H", "W"),
}
_OUTPUT_SPEC: tuple[int | str, ...] = ("B", 3, "H", "W")


def _axis_name(s: str) -> str:
    return s.split("?")[0]


DYNAMIC_AXES: dict[str, dict[int, str]] = {
    name: {i: _axis_name(s) for i, s in enumerate(spec) if isinstance(s, str)}
    for name, spec in {**_SPEC, "image": _OUTPUT_SPEC}.items()
}
"""``torch.onnx.export``'s ``dynamic_axes`` for the interface: every named axis of every input and output."""

OPSETS: tuple[int, ...] = (17, 18, 19, 20)
"""ONNX opsets export supports (and validate accepts): the TorchScript exporter stops at 20."""
DEFAULT_OPSET = 18

TOLERANCES: dict[torch.dtype, dict[str, float]] = {
    torch.float32: {"rtol": 1e-4, "atol": 1e-5},
    # Both sides compute in float32 and round to float16 once, so they differ by at most an ulp or two of the
    # result (2^-10 relative); atol covers subnormal results.
    torch.float16: {"rtol": 2e-3, "atol": 1e-4},
}
"""Parity tolerances of onnxruntime against torch, keyed by the exported dtype (``allclose`` semantics)."""

_DTYPES = {torch.float32: ("float32", np.float32, 1), torch.float16: ("float16", np.float16, 10)}

# The standard set a release exports: every model, each lambda form, two values of squarings.
_STANDARD_SQUARINGS = (3, 6)
STANDARD_MODELS: tuple[dict[str, Any], ...] = (
    {"model": "phong", "squarings": 3, "lambda_form": "dot"},
    {"model": "blinn-phong", "squarings": 3, "lambda_form": "dot"},
    *({"model": "phong-fast", "squarings": n, "lambda_form": lf} for lf in LAMBDA_FORMS for n in _STANDARD_SQUARINGS),
)
"""Model options of the standard set (:func:`export_standard_set`): 2 + 3 x 2 = 8 shading graphs."""

_META_PREFIX = "torchphong."


# --------------------------------------------------------------------------------------------- optional deps
def _require() -> tuple[Any, Any]:
    try:
        import onnx
        import onnxruntime
    except ImportError as exc:  # pragma: no cover - exercised only without the extra
        raise ImportError(
            f"torchphong.onnx needs onnx and onnxruntime ({exc.name} is missing): "
            "pip install 'torchphong[onnx]'"
        ) from None
    return onnx, onnxruntime


# --------------------------------------------------------------------------------------------- the graph
class ShadingGraph(nn.Module):
    r"""The exported graph as an ``nn.Module``: the interface's tensors in, :func:`~torchphong.shade` out.

    ``forward`` takes the inputs of :data:`INPUT_NAMES` (positionally or by name), builds the
    :class:`~torchphong.Lights` and :class:`~torchphong.Material` from them and returns ``shade(...)``, so it is
    also the torch side of every parity check. Use it inside a larger network to export that network with the
    shading in one graph.

    Args:
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        squarings: ``n`` for ``"phong-fast"``, 0..16.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"``.
        two_sided: flip normals that face away from the viewer.

    Example:
        >>> graph = ShadingGraph("phong-fast", squarings=2, lambda_form="cross")
        >>> graph(**example_inputs(batch=2, height=3, width=5, num_lights=4)).shape
        torch.Size([2, 3, 3, 5])
    """

    def __init__(self, model: str = "phong", squarings: int = 3, lambda_form: str = "dot",
                 two_sided: bool = False) -> None:
        super().__init__()
        check_options(model, squarings, lambda_form)
        if not isinstance(two_sided, bool):
            raise TypeError(f"two_sided: expected a bool, got {type(two_sided).__name__}")
        self.model = model
        self.squarings = squarings
        self.lambda_form = lambda_form
        self.two_sided = two_sided

    def options(self) -> dict[str, Any]:
        return {"model": self.model, "squarings": self.squarings, "lambda_form": self.lambda_form,
                "two_sided": self.two_sided}

    def forward(
        self,
        normal: Tensor,
        position: Tensor,
        camera_position: Tensor,
        light_position: Tensor,
        light_diffuse: Tensor,
        light_specular: Tensor,
        light_ambient: Tensor,
        light_attenuation: Tensor,
        light_spot_direction: Tensor,
        light_spot_cos_cutoff: Tensor,
        light_spot_exponent: Tensor,
        material_ambient: Tensor,
        material_diffuse: Tensor,
        material_specular: Tensor,
        material_emission: Tensor,
        material_shininess: Tensor,
        ambient_light: Tensor,
        mask: Tensor,
    ) -> Tensor:
        lights = Lights(light_position, light_diffuse, light_specular, light_ambient, light_attenuation,
                        light_spot_direction, light_spot_cos_cutoff, light_spot_exponent)
        material = Material(material_ambient, material_diffuse, material_specular, material_shininess,
                            material_emission)
        return shade(normal, position, camera_position, lights, material, ambient_light=ambient_light, mask=mask,
                     model=self.model, squarings=self.squarings, lambda_form=self.lambda_form,
                     two_sided=self.two_sided)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.options().items())


def example_inputs(
    batch: int = 2,
    height: int = 5,
    width: int = 7,
    num_lights: int = 3,
    *,
    materials: str = "per-pixel",
    edge_cases: bool = False,
    dtype: torch.dtype = torch.float32,
    seed: int = 0,
    max_shininess: float = 256.0,
) -> dict[str, Tensor]:
    r"""Random inputs of the graph interface, in :data:`INPUT_NAMES` order.

    Scenes mix point, directional and spot lights (with attenuation and ambient), place the camera in front
    of the surface and mask about a fifth of the pixels.

    Args:
        batch, height, width, num_lights: ``B``, ``H``, ``W`` (>= 1) and ``M`` (>= 0).
        materials: ``"per-pixel"`` (``(B, 3, H, W)`` maps), ``"per-batch"`` (``(B, 3, 1, 1)``) or ``"shared"``
            (batch 1, grey ``(1, 1, 1, 1)`` ambient and specular, ``(1, 3, H, W)`` diffuse, mask ``(1, 1, H, W)``).
        edge_cases: add the cases where the maths has guards: zero-length and back-facing normals, a light on a
            surface point, the camera on a surface point, grazing light, shininess 0, in (0, 1) and at the
            maximum, a spot exponent 0, an empty mask for one batch element (``B >= 2``).
        dtype: float32 or float16.
        seed: seed of a private generator (the global RNG is untouched).
        max_shininess: shininess is drawn log-uniformly in ``[0, max_shininess]``.

    Returns:
        A dict name -> tensor, ready for :class:`ShadingGraph` (``graph(**inputs)``) and :func:`run`.

    Example:
        >>> x = example_inputs(batch=3, height=4, width=6, num_lights=8, materials="per-batch")
        >>> x["light_position"].shape, x["material_diffuse"].shape
        (torch.Size([3, 8, 4]), torch.Size([3, 3, 1, 1]))
    """
    for name, value, low in (("batch", batch, 1), ("height", height, 1), ("width", width, 1),
                             ("num_lights", num_lights, 0)):
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"{name}: expected an int >= {low}, got {value!r}")
    if materials not in ("per-pixel", "per-batch", "shared"):
        raise ValueError(f"materials: expected 'per-pixel', 'per-batch' or 'shared', got {materials!r}")
    _dtype_info(dtype)
    b, h, w, m = batch, height, width, num_lights
    g = torch.Generator().manual_seed(seed)

    def rand(*shape: int) -> Tensor:
        return torch.rand(*shape, generator=g, dtype=torch.float64)

    def randn(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=g, dtype=torch.float64)

    normal = randn(b, 3, h, w)
    normal[:, 2] = normal[:, 2].abs() + 0.3
    normal = normal * (0.5 + rand(b, 1, h, w))
    position = rand(b, 3, h, w) * 2 - 1
    position[:, 2] *= 0.5
    camera = torch.cat([randn(b, 2) * 0.5, 3 + rand(b, 1)], dim=1)

    # Light kinds cycle point, directional, spot; spots aim roughly at the origin.
    xyz = randn(b, m, 3)
    xyz[..., 2] = xyz[..., 2].abs() + 1.0
    xyz = xyz * 2.5
    kind = torch.arange(m) % 3
    w_col = (kind != 1).to(torch.float64).expand(b, m)
    is_spot = (kind == 2).expand(b, m)
    light_position = torch.cat([xyz, w_col[..., None]], dim=-1)
    spot_direction = -xyz + 0.3 * randn(b, m, 3)
    cos_cutoff = torch.where(is_spot, torch.cos(torch.deg2rad(20 + 50 * rand(b, m))), torch.full((b, m), -1.0))
    exponent = torch.where(is_spot, 4 * rand(b, m), torch.zeros(b, m))
    attenuation = torch.cat([1 + rand(b, m, 1), 0.2 * rand(b, m, 1), 0.05 * rand(b, m, 1)], dim=-1)

    if materials == "per-pixel":
        c3, c1 = (b, 3, h, w), (b, 1, h, w)
        shapes = {"material_ambient": c3, "material_diffuse": c3, "material_specular": c3,
                  "material_emission": c3, "material_shininess": c1}
        mask_shape = (b, 1, h, w)
    elif materials == "per-batch":
        c3, c1 = (b, 3, 1, 1), (b, 1, 1, 1)
        shapes = {"material_ambient": c3, "material_diffuse": c3, "material_specular": c3,
                  "material_emission": c3, "material_shininess": c1}
        mask_shape = (b, 1, h, w)
    else:
        shapes = {"material_ambient": (1, 1, 1, 1), "material_diffuse": (1, 3, h, w),
                  "material_specular": (1, 1, 1, 1), "material_emission": (1, 3, 1, w),
                  "material_shininess": (1, 1, h, 1)}
        mask_shape = (1, 1, h, w)
    scale = {"material_ambient": 0.3, "material_diffuse": 1.0, "material_specular": 1.0,
             "material_emission": 0.05}
    mats = {k: scale[k] * rand(*s) for k, s in shapes.items() if k != "material_shininess"}
    # Log-uniform shininess, so that broad and tight highlights are both common.
    mats["material_shininess"] = torch.expm1(rand(*shapes["material_shininess"]) * math.log1p(max_shininess))
    mask = (rand(*mask_shape) > 0.2).to(torch.float64)

    x = {
        "normal": normal, "position": position, "camera_position": camera,
        "light_position": light_position, "light_diffuse": 0.2 + rand(b, m, 3),
        "light_specular": 0.2 + rand(b, m, 3), "light_ambient": 0.2 * rand(b, m, 3),
        "light_attenuation": attenuation, "light_spot_direction": spot_direction,
        "light_spot_cos_cutoff": cos_cutoff, "light_spot_exponent": exponent,
        **mats, "ambient_light": 0.1 * rand(b, 3), "mask": mask,
    }
    if edge_cases:
        _add_edge_cases(x)
    return {k: x[k].to(dtype).contiguous() for k in INPUT_NAMES}


def _add_edge_cases(x: dict[str, Tensor]) -> None:
    """Overwrite a few pixels and lights of ``x`` (float64, in place) with the guarded cases of the maths."""
    n, p = x["normal"].flatten(2), x["position"].flatten(2)  # views: (B, 3, P)
    b, _, pixels = n.shape
    m = x["light_position"].shape[1]
    k = 0

    def pixel() -> int:
        nonlocal k
        k += 1
        return (k - 1) % pixels

    n[:, :, pixel()] = 0.0                                     # zero-length normal
    n[:, :, pixel()] = torch.tensor([0.0, 0.0, -1.0])          # faces away from the camera
    i = pixel()                                                # camera exactly on a surface point
    if b >= 1:
        p[0, :, i] = x["camera_position"][0]
    i = pixel()                                                # light 0 exactly on a surface point
    if m >= 1:
        x["light_position"][:, 0, :3] = p[:, :, i]
        x["light_position"][:, 0, 3] = 1.0
    if m >= 2:                                                 # grazing directional light (L.N = 0 exactly)
        i = pixel()
        n[:, :, i] = torch.tensor([0.0, 0.0, 1.0])
        x["light_position"][:, 1] = torch.tensor([1.0, 0.0, 0.0, 0.0])
    if m >= 3:                                                 # spot with exponent 0 and a 45 degree cone
        x["light_spot_exponent"][:, 2] = 0.0
        x["light_spot_cos_cutoff"][:, 2] = math.cos(math.pi / 4)
    shin = x["material_shininess"].flatten(2)
    cols = shin.shape[-1]
    shin[..., 0] = 0.0                                         # shininess 0: 0^0 must not light the back
    shin[..., min(1, cols - 1)] = 0.5                          # below 1: the pow's derivative is unbounded at 0
    shin[..., min(2, cols - 1)] = 256.0
    if x["mask"].shape[0] >= 2:                                # a batch element with no foreground at all
        x["mask"][1] = 0.0


# --------------------------------------------------------------------------------------------- export
def _dtype_info(dtype: torch.dtype) -> tuple[str, type, int]:
    if dtype not in _DTYPES:
        raise ValueError(f"dtype: expected torch.float32 or torch.float16, got {dtype}")
    return _DTYPES[dtype]


def _check_opset(opset: object, what: str = "opset") -> int:
    if isinstance(opset, bool) or not isinstance(opset, int):
        raise TypeError(f"{what}: expected an int, got {type(opset).__name__}")
    if opset not in OPSETS:
        raise ValueError(f"{what}: expected an ONNX opset in {OPSETS[0]}..{OPSETS[-1]}, got {opset}")
    return opset


def _check_path(path: object, name: str = "path") -> Path:
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{name}: expected a str or os.PathLike, got {type(path).__name__}")
    return Path(path)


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
        path: the ``.onnx`` file to write (parent folders are created). Written to a temporary file first, so
            a failed export leaves no partial file.
        inputs: example inputs by graph input name, in forward's argument order. Use sizes that are not 1
            (and ``H != W``) for every axis that should stay dynamic, and full-size maps where a size-1 input
            must also be accepted: the trace records the general path, which broadcasts.
        output_names: the graph's output names.
        dynamic_axes: ``{input_or_output_name: {axis: name}}``; the default makes no axis dynamic. Merge
            :data:`DYNAMIC_AXES` for the shading inputs.
        opset: one of :data:`OPSETS`.
        metadata: extra ``metadata_props`` (string values) stored in the file, beside torchphong's version.
        doc_string: the graph's documentation string.

    Returns:
        The path written.

    Raises:
        ValueError: an opset outside :data:`OPSETS`, or a graph that fails the ONNX checker or strict shape
            inference (a bug: please report it).
    """
    onnx, _ = _require()
    path = _check_path(path)
    opset = _check_opset(opset)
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
    fd, tmp = tempfile.mkstemp(suffix=".onnx", dir=path.parent)
    os.close(fd)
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
        props = {f"{_META_PREFIX}version": __version__, **dict(metadata or {})}
        del proto.metadata_props[:]
        for k, v in props.items():
            proto.metadata_props.add(key=str(k), value=str(v))
        proto.doc_string = doc_string
        proto.producer_name = "torchphong"
        proto.producer_version = __version__
        _check_proto(onnx, proto, str(path))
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
) -> Path:
    r"""Export the shading layer with the fixed graph interface (module docstring, README "ONNX export").

    Args:
        path: the ``.onnx`` file to write; parent folders are created.
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        squarings: ``n`` for ``"phong-fast"`` (:math:`\gamma = 2^n`), 0..16.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"``.
        two_sided: flip normals that face away from the viewer.
        opset: ONNX opset, one of :data:`OPSETS` (17..20).
        dtype: ``torch.float32`` or ``torch.float16``: the dtype of every input and of the output. float16 graphs
            compute in float32 inside (as :func:`~torchphong.shade` does) and round once at the end.

    Returns:
        The path written. The options are stored in the file's metadata (``torchphong.model`` etc.), so
        :func:`validate` needs only the path.

    Example: see the module docstring.
    """
    check_options(model, squarings, lambda_form)
    opset = _check_opset(opset)
    dtype_name, _, _ = _dtype_info(dtype)
    graph = ShadingGraph(model, squarings, lambda_form, two_sided)
    # B=2, H=5 != W=7, M=3 and full-size material maps: nothing of size 1 that must stay dynamic.
    inputs = example_inputs(2, 5, 7, 3, dtype=dtype)
    meta = {f"{_META_PREFIX}{k}": json.dumps(v) for k, v in graph.options().items()}
    meta[f"{_META_PREFIX}dtype"] = json.dumps(dtype_name)
    meta[f"{_META_PREFIX}interface"] = json.dumps("shading-v1")
    doc = (f"torchphong {__version__} shading graph: model={model}, squarings={squarings}, "
           f"lambda_form={lambda_form}, two_sided={two_sided}, {dtype_name}. Inputs "
           + ", ".join(f"{k} {_fmt_spec(_SPEC[k])}" for k in INPUT_NAMES)
           + f"; output image {_fmt_spec(_OUTPUT_SPEC)}.")
    return export_module(graph, path, inputs, output_names=OUTPUT_NAMES, dynamic_axes=DYNAMIC_AXES, opset=opset,
                         metadata=meta, doc_string=doc)


def _fmt_spec(spec: Sequence[int | str]) -> str:
    return "(" + ", ".join(_axis_name(s) if isinstance(s, str) else str(s) for s in spec) + ")"


# --------------------------------------------------------------------------------------------- loading
def _first_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0][:300]


def _check_proto(onnx: Any, proto: Any, where: str) -> None:
    try:
        onnx.checker.check_model(proto, full_check=True)
    except Exception as exc:
        raise ValueError(f"{where}: fails the ONNX checker: {_first_line(exc)}") from None
    try:
        onnx.shape_inference.infer_shapes(proto, check_type=True, strict_mode=True)
    except Exception as exc:
        raise ValueError(f"{where}: fails strict ONNX shape inference: {_first_line(exc)}") from None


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
    onnx, _ = _require()
    path = _check_path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a folder, expected an .onnx file")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file, not an ONNX model")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as exc:
        raise ValueError(f"{path}: not a readable ONNX model (corrupt or truncated?): {_first_line(exc)}") from None
    if not proto.HasField("graph") or not proto.opset_import:
        raise ValueError(f"{path}: not a readable ONNX model (corrupt or truncated?): no graph or no opset")
    _check_proto(onnx, proto, str(path))
    return proto


def _proto_dims(value_info: Any) -> tuple[int | str | None, ...] | None:
    tt = value_info.type.tensor_type
    if not tt.HasField("shape"):
        return None
    return tuple(d.dim_value if d.HasField("dim_value") else (d.dim_param or None) for d in tt.shape.dim)


@dataclass(frozen=True)
class _GraphInfo:
    dtype: torch.dtype
    opset: int
    metadata: dict[str, str]


def check_interface(proto: Any, where: str = "model") -> _GraphInfo:
    """Check that an ``onnx.ModelProto`` has the shading interface: names, ranks, fixed sizes, dynamic axes.

    Args:
        proto: from :func:`load`.
        where: how to name the model in messages (usually its path).

    Returns:
        The graph's dtype, opset and metadata.

    Raises:
        ValueError: missing or unexpected inputs or outputs, a wrong rank or fixed size, an axis that should be
            dynamic but is fixed, mixed dtypes, custom-domain ops, or an opset outside :data:`OPSETS`.
    """
    onnx, _ = _require()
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
    missing = [n for n in INPUT_NAMES if n not in names]
    extra = [n for n in names if n not in _SPEC]
    if missing or extra:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + \
                ([f"unexpected {', '.join(extra)}"] if extra else [])
        raise ValueError(f"{where}: graph inputs are not the torchphong shading interface: {'; '.join(parts)}")
    outs = [o.name for o in graph.output]
    if outs != list(OUTPUT_NAMES):
        raise ValueError(f"{where}: expected one graph output 'image', got {outs}")
    elem_types = set()
    for vi, spec in [*((i, _SPEC[i.name]) for i in given), (graph.output[0], _OUTPUT_SPEC)]:
        elem_types.add(vi.type.tensor_type.elem_type)
        dims = _proto_dims(vi)
        if dims is None or len(dims) != len(spec):
            raise ValueError(f"{where}: {vi.name}: expected shape {_fmt_spec(spec)}, got "
                             f"{'unknown rank' if dims is None else _fmt_dims(dims)}")
        for axis, (s, d) in enumerate(zip(spec, dims)):
            if isinstance(s, int) and d != s:
                raise ValueError(f"{where}: {vi.name}: expected shape {_fmt_spec(spec)}, got {_fmt_dims(dims)}")
            if isinstance(s, str) and isinstance(d, int):
                raise ValueError(f"{where}: {vi.name}: axis {axis} ({_axis_name(s)}) is fixed to {d}; expected a "
                                 f"dynamic axis, shape {_fmt_spec(spec)}")
    codes = {onnx.TensorProto.FLOAT: torch.float32, onnx.TensorProto.FLOAT16: torch.float16}
    if len(elem_types) != 1 or next(iter(elem_types)) not in codes:
        kinds = sorted(onnx.TensorProto.DataType.Name(t) for t in elem_types)
        raise ValueError(f"{where}: expected every input and the output in one dtype, FLOAT or FLOAT16, got {kinds}")
    meta = {p.key: p.value for p in proto.metadata_props}
    return _GraphInfo(codes[next(iter(elem_types))], opset, meta)


def _fmt_dims(dims: Sequence[int | str | None]) -> str:
    return "(" + ", ".join("?" if d is None else str(d) for d in dims) + ")"


# --------------------------------------------------------------------------------------------- running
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
    _, ort = _require()
    path = _check_path(path)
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
        raise ValueError(f"{path}: onnxruntime cannot load it: {_first_line(exc)}") from None


def _to_numpy(value: Tensor | np.ndarray) -> np.ndarray:
    if isinstance(value, Tensor):
        value = value.detach().cpu().numpy()
    return np.ascontiguousarray(value)


def run(sess: Any, inputs: Mapping[str, Tensor | np.ndarray]) -> dict[str, Tensor]:
    """Run an onnxruntime session on torch tensors; returns its outputs as CPU torch tensors.

    Inputs are checked against the session's own input list first (names, dtype, rank and fixed sizes), so a
    mistake names the input instead of surfacing from inside onnxruntime. Tensors on another device are copied
    to host memory.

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
        arr = _to_numpy(value)
        want = _ORT_TYPES.get(meta.type)
        if want is not None and arr.dtype != want:
            raise TypeError(f"{meta.name}: expected dtype {np.dtype(want).name} (graph type {meta.type}), "
                            f"got {arr.dtype.name}")
        shape = list(meta.shape)
        if arr.ndim != len(shape) or any(isinstance(s, int) and s != d for s, d in zip(shape, arr.shape)):
            want_shape = "(" + ", ".join(str(s) if isinstance(s, int) else str(s or "?") for s in shape) + ")"
            raise ValueError(f"{meta.name}: expected shape {want_shape}, got {tuple(arr.shape)}")
        feed[meta.name] = arr
    try:
        outs = sess.run(None, feed)
    except Exception as exc:
        raise ValueError(f"onnxruntime: {_first_line(exc)}") from None
    return {o.name: torch.from_numpy(np.asarray(v)) for o, v in zip(sess.get_outputs(), outs)}


def _check_inputs(inputs: Mapping[str, Tensor], dtype: torch.dtype, where: str) -> None:
    """Check a set of graph inputs against the interface (names, shapes with broadcasting, dtype)."""
    if not isinstance(inputs, Mapping):
        raise TypeError(f"{where}: expected a mapping of input name -> tensor, got {type(inputs).__name__}")
    missing = [n for n in INPUT_NAMES if n not in inputs]
    extra = [n for n in inputs if n not in _SPEC]
    if missing or extra:
        parts = ([f"missing {', '.join(missing)}"] if missing else []) + \
                ([f"unexpected {', '.join(map(str, extra))}"] if extra else [])
        raise ValueError(f"{where}: not the shading graph's inputs: {'; '.join(parts)}")
    sizes: dict[str, int] = {}
    # Shared axes first (normal binds B, H, W; light_position binds M), then the per-input broadcast axes.
    order = sorted(INPUT_NAMES, key=lambda n: not all(not isinstance(s, str) or "?" not in s for s in _SPEC[n]))
    for name in order:
        t = inputs[name]
        spec = _SPEC[name]
        if not isinstance(t, Tensor):
            raise TypeError(f"{where}: {name}: expected a torch.Tensor, got {type(t).__name__}")
        if t.dtype != dtype:
            raise TypeError(f"{where}: {name}: expected dtype {dtype} (the graph's), got {t.dtype}")
        shape = tuple(t.shape)
        bad = ValueError(f"{where}: {name}: expected shape {_fmt_spec(spec)}, got {shape}")
        if len(shape) != len(spec):
            raise bad
        for s, d in zip(spec, shape):
            if isinstance(s, int):
                if d != s:
                    raise bad
            elif "?=" in s:
                shared = s.split("?=")[1]
                allowed = {1, sizes[shared]} if shared in sizes else {1, 3}
                if d not in allowed:
                    raise ValueError(f"{where}: {name}: expected shape {_fmt_spec(spec)} with each axis 1 or "
                                     f"{'/'.join(str(a) for a in sorted(allowed - {1})) or 1}, got {shape}")
            elif sizes.setdefault(s, d) != d:
                raise ValueError(f"{where}: {name}: expected shape {_fmt_spec(spec)} with {s}={sizes[s]}, got {shape}")
            elif d < (0 if s == "M" else 1):
                raise ValueError(f"{where}: {name}: axis {s} must be >= {0 if s == 'M' else 1}, got {shape}")


# --------------------------------------------------------------------------------------------- parity
@dataclass(frozen=True)
class ParityCase:
    """One comparison of onnxruntime against torch: one input set at one optimization level."""

    case: str
    shape: str
    model: str
    optimization: str
    max_abs_error: float
    max_rel_error: float
    finite: bool
    passed: bool


@dataclass
class ParityReport:
    """The result of :func:`compare` / :func:`validate`; ``str(report)`` is the table ``torchphong check`` prints.

    ``max_rel_error`` is ``max |ort - torch| / |torch|`` over elements with ``|torch| > atol`` (smaller ones
    are judged by ``atol``); a case passes when every element satisfies ``|ort - torch| <= atol + rtol |torch|``
    and onnxruntime's output has no NaN or Inf.
    """

    path: str
    dtype: str
    opset: int
    rtol: float
    atol: float
    cases: list[ParityCase] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.cases) and all(c.passed for c in self.cases)

    @property
    def max_abs_error(self) -> float:
        return max((c.max_abs_error for c in self.cases), default=0.0)

    @property
    def max_rel_error(self) -> float:
        return max((c.max_rel_error for c in self.cases), default=0.0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary and every case."""
        return {"path": self.path, "dtype": self.dtype, "opset": self.opset, "rtol": self.rtol, "atol": self.atol,
                "passed": self.passed, "max_abs_error": self.max_abs_error, "max_rel_error": self.max_rel_error,
                "cases": [dataclasses.asdict(c) for c in self.cases]}

    def table(self) -> str:
        head = ("case", "shape", "model", "ort opt", "max abs err", "max rel err", "result")
        rows = [(c.case, c.shape, c.model, c.optimization, f"{c.max_abs_error:.2e}", f"{c.max_rel_error:.2e}",
                 "pass" if c.passed else ("FAIL (non-finite)" if not c.finite else "FAIL")) for c in self.cases]
        widths = [max(len(r[i]) for r in (head, *rows)) for i in range(len(head))]
        fmt = "  ".join(f"{{:<{w}}}" for w in widths)
        lines = [fmt.format(*r).rstrip() for r in (head, tuple("-" * w for w in widths), *rows)]
        verdict = "PASS" if self.passed else "FAIL"
        lines.append(f"{verdict}: {sum(c.passed for c in self.cases)}/{len(self.cases)} cases within rtol "
                     f"{self.rtol:g}, atol {self.atol:g} ({self.dtype}, opset {self.opset}); max abs err "
                     f"{self.max_abs_error:.2e}, max rel err {self.max_rel_error:.2e}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


def _describe_shape(inputs: Mapping[str, Tensor]) -> str:
    b, _, h, w = inputs["normal"].shape if "normal" in inputs else next(iter(inputs.values())).shape
    text = f"B={b} H={h} W={w}"
    if "light_position" in inputs:
        text += f" M={inputs['light_position'].shape[1]}"
    return text


def _errors(out: Tensor, ref: Tensor, rtol: float, atol: float) -> tuple[float, float, bool, bool]:
    out64, ref64 = out.double(), ref.double()
    finite = bool(torch.isfinite(out64).all()) and bool(torch.isfinite(ref64).all())
    if out.shape != ref.shape:
        return math.inf, math.inf, finite, False
    diff = (out64 - ref64).abs()
    diff = torch.where(torch.isfinite(diff), diff, torch.full_like(diff, math.inf))
    big = ref64.abs() > atol
    rel = float((diff[big] / ref64.abs()[big]).max()) if bool(big.any()) else 0.0
    ok = finite and bool((diff <= atol + rtol * ref64.abs()).all())
    return float(diff.max()) if diff.numel() else 0.0, rel, finite, ok


def compare(
    module: nn.Module | Callable[..., Tensor],
    path: str | os.PathLike,
    input_sets: Sequence[Mapping[str, Tensor]],
    *,
    rtol: float,
    atol: float,
    optimize: Sequence[bool | str] = (False, True),
    case_names: Sequence[str] | None = None,
    model_name: str = "",
    threads: int | None = None,
) -> ParityReport:
    """Run an ONNX file in onnxruntime and ``module`` in torch on the same inputs, and compare every output.

    Args:
        module: the torch side, called as ``module(**inputs)``; returns a tensor or a tuple of tensors in the
            graph's output order.
        path: the ``.onnx`` file (checked with :func:`load`).
        input_sets: input dicts (name -> tensor) to run, each once per optimization level.
        rtol, atol: ``allclose`` tolerances.
        optimize: onnxruntime optimization levels (see :func:`session`): by default none, then all.
        case_names: a label per input set (default ``"set 0"``, ...).
        model_name: the model column of the report.
        threads: onnxruntime intra-op threads.

    Returns:
        :class:`ParityReport`, one case per input set and level.
    """
    proto = load(path)
    opset = {o.domain: o.version for o in proto.opset_import}.get("", 0)
    if case_names is None:
        case_names = [f"set {i}" for i in range(len(input_sets))]
    if len(case_names) != len(input_sets):
        raise ValueError(f"case_names: expected {len(input_sets)} names, got {len(case_names)}")
    refs = []
    with torch.no_grad():
        for x in input_sets:
            out = module(**x)
            refs.append(tuple(out) if isinstance(out, (tuple, list)) else (out,))
    elem = proto.graph.output[0].type.tensor_type.elem_type if proto.graph.output else 0
    report = ParityReport(str(path), "float16" if elem == 10 else "float32", opset, float(rtol), float(atol))
    for level in optimize:
        sess = session(path, optimize=level, threads=threads)
        label = {True: "all", False: "disabled"}.get(level, str(level)) if isinstance(level, bool) else str(level)
        for name, x, ref in zip(case_names, input_sets, refs):
            outs = list(run(sess, x).values())
            if len(outs) != len(ref):
                raise ValueError(f"{path}: the graph has {len(outs)} outputs, the module returned {len(ref)}")
            stats = [_errors(o, r, rtol, atol) for o, r in zip(outs, ref)]
            report.cases.append(ParityCase(
                case=name, shape=_describe_shape(x), model=model_name, optimization=label,
                max_abs_error=max(s[0] for s in stats), max_rel_error=max(s[1] for s in stats),
                finite=all(s[2] for s in stats), passed=all(s[3] for s in stats)))
    return report


# Default validation cases: (name, B, H, W, M, materials, edge_cases).
_CASES = (
    ("random, per-pixel materials", 1, 5, 7, 1, "per-pixel", False),
    ("random, per-batch materials", 3, 6, 4, 8, "per-batch", False),
    ("random, shared materials", 2, 3, 9, 3, "shared", False),
    ("edge cases", 3, 4, 6, 8, "per-pixel", True),
)


def _model_label(opts: Mapping[str, Any]) -> str:
    label = str(opts["model"])
    if opts["model"] == "phong-fast":
        label += f" n={opts['squarings']} {opts['lambda_form']}"
    return label + (" two-sided" if opts.get("two_sided") else "")


def _read_options(info: _GraphInfo, where: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    opts: dict[str, Any] = {}
    for key in ("model", "squarings", "lambda_form", "two_sided"):
        raw = info.metadata.get(f"{_META_PREFIX}{key}")
        if raw is not None:
            try:
                opts[key] = json.loads(raw)
            except ValueError:
                raise ValueError(f"{where}: metadata {_META_PREFIX}{key} is not valid JSON: {raw!r}") from None
    opts.update({k: v for k, v in overrides.items() if v is not None})
    opts.setdefault("two_sided", False)
    if "model" not in opts:
        raise ValueError(f"{where}: has no torchphong metadata naming its model; pass model= "
                         f"(and squarings=, lambda_form= for 'phong-fast')")
    if opts["model"] != "phong-fast":
        opts.setdefault("squarings", 3)
        opts.setdefault("lambda_form", "dot")
    for key in ("squarings", "lambda_form"):
        if key not in opts:
            raise ValueError(f"{where}: has no torchphong metadata for {key}; pass {key}=")
    if opts["model"] not in MODELS:
        raise ValueError(f"{where}: model: expected one of {', '.join(MODELS)}, got {opts['model']!r}")
    check_options(opts["model"], opts["squarings"], opts["lambda_form"])
    return opts


def validate(
    path: str | os.PathLike,
    *,
    shapes: Sequence[Sequence[int]] | None = None,
    inputs: Sequence[Mapping[str, Tensor]] | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    seed: int = 0,
    optimize: Sequence[bool | str] = (False, True),
    model: str | None = None,
    squarings: int | None = None,
    lambda_form: str | None = None,
    two_sided: bool | None = None,
    threads: int | None = None,
) -> ParityReport:
    """Check an exported shading graph against torchphong in onnxruntime, on random and edge-case inputs.

    The file is loaded with onnx and must pass the checker and strict shape inference and have the shading
    interface; its model options are read from its metadata (arguments override them, for files written by
    other tools). Then onnxruntime (CPU, with graph optimizations off and all on) runs each input set and its
    output is compared with :class:`ShadingGraph` in torch on the same inputs.

    Args:
        path: the ``.onnx`` file.
        shapes: ``(B, H, W, M)`` tuples of random scenes to run (``M`` may be 0); default: four cases covering
            B=1 and 3, H != W, M=1 and 8, per-pixel, per-batch and shared (batch-1) materials, shininess up to
            256, masked pixels and the edge cases of :func:`example_inputs`.
        inputs: your own input dicts instead (checked against the interface first).
        rtol, atol: default from :data:`TOLERANCES` for the graph's dtype.
        seed: seed of the random inputs.
        optimize: onnxruntime optimization levels to check.
        model, squarings, lambda_form, two_sided: override the file's metadata.
        threads: onnxruntime intra-op threads.

    Returns:
        :class:`ParityReport`; ``report.passed`` and ``print(report)``.

    Raises:
        FileNotFoundError, ValueError: a missing, corrupt or truncated file, a graph that is not the shading
            interface, an opset outside :data:`OPSETS`, or inputs of the wrong shape; the message names which.
    """
    path = _check_path(path)
    proto = load(path)
    info = check_interface(proto, str(path))
    opts = _read_options(info, str(path),
                         {"model": model, "squarings": squarings, "lambda_form": lambda_form, "two_sided": two_sided})
    dtype = info.dtype
    tol = TOLERANCES[dtype]
    rtol = tol["rtol"] if rtol is None else float(rtol)
    atol = tol["atol"] if atol is None else float(atol)
    if not (rtol >= 0 and atol >= 0):
        raise ValueError(f"rtol, atol: expected >= 0, got {rtol}, {atol}")
    if shapes is not None and inputs is not None:
        raise ValueError("shapes, inputs: expected at most one of them, got both")
    if inputs is not None:
        if isinstance(inputs, Mapping):
            inputs = [inputs]
        sets = list(inputs)
        if not sets:
            raise ValueError("inputs: expected at least one input set, got none")
        for i, x in enumerate(sets):
            _check_inputs(x, dtype, f"inputs[{i}]")
        names = [f"given set {i}" for i in range(len(sets))]
    elif shapes is not None:
        sets, names = [], []
        for i, s in enumerate(shapes):
            if (not isinstance(s, Sequence) or len(s) != 4
                    or any(isinstance(v, bool) or not isinstance(v, int) or v < (0 if j == 3 else 1)
                           for j, v in enumerate(s))):
                raise ValueError(f"shapes[{i}]: expected (B, H, W, M) with B, H, W >= 1 and M >= 0, got {s!r}")
            sets.append(example_inputs(*s, dtype=dtype, seed=seed + i))
            names.append("random, per-pixel materials")
        if not sets:
            raise ValueError("shapes: expected at least one (B, H, W, M), got none")
    else:
        sets = [example_inputs(b, h, w, m, materials=mat, edge_cases=edge, dtype=dtype, seed=seed + i)
                for i, (_, b, h, w, m, mat, edge) in enumerate(_CASES)]
        names = [c[0] for c in _CASES]
    graph = ShadingGraph(opts["model"], opts["squarings"], opts["lambda_form"], bool(opts["two_sided"]))
    return compare(graph, path, sets, rtol=rtol, atol=atol, optimize=optimize, case_names=names,
                   model_name=_model_label(opts), threads=threads)


# --------------------------------------------------------------------------------------------- release set
def _versions() -> dict[str, str]:
    onnx, ort = _require()
    return {"torchphong": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": ort.__version__, "numpy": np.__version__, "python": platform.python_version()}


def _interface_json(proto: Any) -> dict[str, Any]:
    onnx, _ = _require()

    def entry(vi: Any) -> dict[str, Any]:
        dims = _proto_dims(vi) or ()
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
    """One file's manifest record: options, opset, interface, versions, size, sha256 and measured parity."""
    path = Path(path)
    proto = load(path)
    meta: dict[str, Any] = {}
    for p in proto.metadata_props:
        key = p.key[len(_META_PREFIX):] if p.key.startswith(_META_PREFIX) else p.key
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

    Returns:
        The manifest (as written to ``directory/manifest.json``); ``manifest["passed"]`` is the overall verdict.
    """
    root = _check_path(directory, "directory")
    root.mkdir(parents=True, exist_ok=True)
    for o in opsets:
        _check_opset(o, "opsets")
    for d in dtypes:
        _dtype_info(d)
    entries, tables = [], []
    for opts in models:
        for opset in opsets:
            for dtype in dtypes:
                dname = _DTYPES[dtype][0]
                stem = opts["model"]
                if opts["model"] == "phong-fast":
                    stem += f"-n{opts['squarings']}-{opts['lambda_form']}"
                if opts.get("two_sided"):
                    stem += "-two-sided"
                path = root / f"{stem}-opset{opset}-{dname}.onnx"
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
        "interface": {"inputs": {k: _fmt_spec(v) for k, v in _SPEC.items()}, "outputs": {"image": _fmt_spec(
            _OUTPUT_SPEC)}, "dynamic_axes": {k: {str(a): n for a, n in v.items()} for k, v in DYNAMIC_AXES.items()}},
        "versions": _versions(),
        "tolerances": {_DTYPES[d][0]: t for d, t in TOLERANCES.items()},
        "passed": all(e["parity"] is None or e["parity"]["passed"] for e in entries),
        "models": entries,
    }
    (root / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    if tables:
        (root / "parity_report.txt").write_text("\n".join(tables))
    return manifest
