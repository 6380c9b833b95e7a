"""Every input check of the package: tensors, shading options, lights, materials, calls, cameras, G-buffer
sources and fits, and the one answer to "is a trace running?".

The checks of the shading forward look only at tensor metadata (shape, dtype, device), never at values, so they
cost no host sync and do not break a ``torch.compile`` graph. Tensor *values* are checked only where
:func:`values_readable` says that reading them is free: on CPU, outside any trace (the policy is written down
in ``docs/tensors.md``, "What is checked, and where"). Messages always name the argument, the expected layout
and what was given, in the style of kornia's ``KORNIA_CHECK_SHAPE``.

This is the lowest layer of the package: :class:`~torchphong.Lights`, :class:`~torchphong.Material` and
:class:`~torchphong.ShadingOptions` import it to check themselves, so the checks of those types take the object
(read by its fields) and never import its module at load time.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import torch
from kornia.geometry.camera import PinholeCamera
from torch import Tensor

from .reflection import SPECULAR_MODELS

__all__ = [
    # tensors and shapes
    "first_line",
    "format_shape",
    "check_tensor",
    "check_shape",
    "check_broadcast_dim",
    "one_or",
    "common_batch",
    "check_same_dtype_device",
    "compute_dtype",
    "check_finite_number",
    # tracing and value reads
    "tracing",
    "values_readable",
    "first_bad",
    # shading options
    "MODELS",
    "LAMBDA_FORMS",
    "MAX_SQUARINGS",
    "check_two_sided",
    "check_options",
    "check_shading_options",
    "check_keyword_names",
    "options_or_keywords",
    # lights
    "check_lights",
    "check_light_values",
    "check_spot_exponent",
    "check_lights_to_join",
    # materials
    "check_material",
    "check_constant_range",
    "check_map_shapes",
    # one shading call
    "check_mask_values",
    "check_visibility_values",
    "check_arguments",
    # cameras and G-buffer sources
    "check_image_size",
    "check_focal",
    "check_vectors",
    "check_look_at",
    "check_pose",
    "check_camera",
    "check_camera_layout",
    "camera_values_readable",
    "check_camera_values",
    "check_focal_lengths",
    "check_depth",
    "check_depth_mask",
    "check_backend",
    "check_choices",
    "check_materials",
    "check_mesh_material_value",
    "check_shadow_inputs",
    "check_bias",
    # fits
    "NAN_POLICIES",
    "check_choice",
    "check_steps",
    "check_observed",
    "check_mask",
    "check_visibility",
    "finite_weight",
]


# ------------------------------------------------------------------------------------------ tensors and shapes
def format_shape(spec: Sequence[object]) -> str:
    """A shape or shape spec as every message shows it: ``(B, 3, H, W)``.

    Example:
        >>> format_shape(("B", 3, "H", "W"))
        '(B, 3, H, W)'
    """
    return "(" + ", ".join(str(s) for s in spec) + ")"


def first_line(exc: BaseException, limit: int | None = None) -> str:
    """The first line of an exception's message (its type's name when the message is empty), for one-line errors
    that quote a library's own error; cut to ``limit`` characters when given."""
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0][:limit]


def check_tensor(x: object, name: str) -> Tensor:
    """Raise ``TypeError`` unless ``x`` is a floating point tensor."""
    if not isinstance(x, Tensor):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if not x.is_floating_point():
        raise TypeError(f"{name}: expected a floating point tensor, got dtype {x.dtype}")
    return x


def check_shape(x: Tensor, name: str, spec: Sequence[int | str], sizes: dict[str, int] | None = None) -> None:
    """Check ``x.shape`` against ``spec``.

    Integers in ``spec`` must match exactly. Strings are named sizes: the first tensor that uses a name binds
    it in ``sizes`` and later ones must agree. A name starting with ``B`` may also be ``1`` (it broadcasts).
    """
    if x.dim() != len(spec) or any(isinstance(s, int) and s != d for s, d in zip(spec, x.shape)):
        raise ValueError(f"{name}: expected shape {format_shape(spec)}, got {tuple(x.shape)}")
    if sizes is None:
        return
    for s, d in zip(spec, x.shape):
        if isinstance(s, str):
            check_broadcast_dim(name, s, d, sizes, spec, tuple(x.shape), allow_one=s.startswith("B"))


def check_broadcast_dim(
    name: str,
    symbol: str,
    size: int,
    sizes: dict[str, int],
    spec: Sequence[int | str],
    shape: tuple[int, ...],
    allow_one: bool,
) -> None:
    """Bind ``symbol`` to ``size`` in ``sizes``, or check it agrees (``1`` broadcasts when ``allow_one``)."""
    bound = sizes.get(symbol)
    if bound is None:
        sizes[symbol] = size
        return
    if size == bound or (allow_one and size == 1):
        return
    if allow_one and bound == 1:
        sizes[symbol] = size
        return
    raise ValueError(
        f"{name}: expected shape {format_shape(spec)} with {symbol}={bound}"
        f"{' (or 1)' if allow_one else ''}, got {shape}"
    )


def one_or(size: int, full: int) -> bool:
    """Whether ``size`` is 1 or ``full``: an axis that broadcasts to ``full``.

    Written as two comparisons, never ``size in (1, full)``: under ``torch.compile(dynamic=True)`` Dynamo finds a
    static size (an ``nn.Parameter``'s) not in a tuple holding an equal symbolic size (an input's), so a
    learnable texture would be refused with a message that contradicts itself.

    Example:
        >>> one_or(1, 4), one_or(4, 4), one_or(2, 4)
        (True, True, False)
    """
    return size == 1 or size == full


def common_batch(batches: dict[str, int]) -> int:
    """The broadcast batch size of named batch sizes, each of which must be 1 or the common size.

    The first name with a batch size other than 1 sets the size; a later one that disagrees is named.
    """
    size, first = 1, ""
    for name, b in batches.items():
        if b == 1 or b == size:
            continue
        if size != 1:
            raise ValueError(f"{name}: batch size {b} does not broadcast with {first} (batch size {size})")
        size, first = b, name
    return size


def check_same_dtype_device(tensors: Iterable[tuple[str, Tensor]], reference: str, dtype: torch.dtype,
                            device: torch.device) -> None:
    """All tensors must share ``dtype`` and ``device``, those of the tensor named ``reference``."""
    for name, t in tensors:
        if t.dtype != dtype:
            raise TypeError(f"{name}: expected dtype {dtype} (the dtype of {reference}), got {t.dtype}")
        if t.device != device:
            raise ValueError(f"{name}: expected device {device} (the device of {reference}), got {t.device}")


def compute_dtype(dtype: torch.dtype) -> torch.dtype:
    """Half precision inputs are computed in float32: the specular power underflows in float16."""
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def check_finite_number(value: float, name: str) -> float:
    """``float(value)``, or ``ValueError`` naming ``name`` if it is NaN or infinite (Python numbers are always checked).

    Example:
        >>> check_finite_number(2, "exponent")
        2.0
    """
    number = float(value)
    if not math.isfinite(number):
        raise ValueError(f"{name}: expected a finite number, got {number}")
    return number


# ------------------------------------------------------------------------------------ tracing and value reads
def tracing() -> bool:
    """Whether a trace is recording this call: ``torch.jit`` tracing, ``torch.compile``, ``torch.export`` or ONNX
    export. The one answer to that question in the package: value checks and the execution planner both ask it.

    Example:
        >>> tracing()
        False
    """
    return (torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.compiler.is_exporting()
            or torch.onnx.is_in_onnx_export())


# The name values_readable calls tracing by: patching it makes the value checks alone behave as under a trace.
_tracing = tracing


def values_readable(t: Tensor) -> bool:
    """Whether ``t``'s values can be read for a check at no cost to the caller's device pipeline or trace.

    True for a plain CPU tensor outside ``torch.jit`` tracing, ``torch.compile``, ``torch.export`` and ONNX
    export (:func:`tracing`): reading it is a memory read, not a device sync, and no graph records a
    data-dependent branch. False on accelerators (reading would wait for the device), under those traces (the
    value is symbolic, and a constructor runs during export too), and for tensor subclasses and functorch
    wrappers (fake, functional or batched tensors), whose values are not there to read.

    Example:
        >>> values_readable(torch.zeros(2)), values_readable(torch.zeros(2, device="meta"))
        (True, False)
    """
    if t.device.type != "cpu" or type(t) not in (Tensor, torch.nn.Parameter) or _tracing():
        return False
    wrapped = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", None)
    return not (wrapped is not None and wrapped(t))


def first_bad(bad: Tensor, values: Tensor) -> str | None:
    """``None`` if no element of the bool tensor ``bad`` is set, else ``"<value> at index (i, j, ...)"`` of the first.

    ``values`` broadcasts to ``bad``'s shape, possibly with trailing axes of its own (a row per element of
    ``bad``, shown whole); only for tensors :func:`values_readable` accepts.

    Example:
        >>> first_bad(torch.tensor([False, True]), torch.tensor([1.0, 0.5]))
        '0.5 at index (1,)'
    """
    if not bool(bad.any()):
        return None
    index = tuple(int(i) for i in bad.nonzero()[0])
    trailing = values.shape[bad.dim():] if values.dim() > bad.dim() else ()
    value = values.expand(*bad.shape, *trailing)[index]
    shown = value.tolist() if value.dim() else float(value)
    return f"{shown} at index {index}"


# ------------------------------------------------------------------------------------------- shading options
MODELS = tuple(SPECULAR_MODELS)  # ("phong", "blinn-phong", "phong-fast"): the models reflection.py defines
LAMBDA_FORMS = ("dot", "difference", "cross")
MAX_SQUARINGS = 16


def check_two_sided(two_sided: object) -> None:
    """``TypeError`` unless ``two_sided`` is a bool (a string such as ``"no"`` would otherwise count as True).

    Example:
        >>> check_two_sided("no")
        Traceback (most recent call last):
        ...
        TypeError: two_sided: expected a bool, got str
    """
    if not isinstance(two_sided, bool):
        raise TypeError(f"two_sided: expected a bool, got {type(two_sided).__name__}")


def check_options(model: str, squarings: int, lambda_form: str) -> None:
    """Validate the model options; raises ``ValueError`` naming the option.

    Example:
        >>> check_options("phong-fast", 17, "dot")
        Traceback (most recent call last):
        ...
        ValueError: squarings: expected an int in 0..16, got 17
    """
    if model not in MODELS:
        raise ValueError(f"model: expected one of {', '.join(repr(m) for m in MODELS)}, got {model!r}")
    if lambda_form not in LAMBDA_FORMS:
        raise ValueError(
            f"lambda_form: expected one of {', '.join(repr(m) for m in LAMBDA_FORMS)}, got {lambda_form!r}"
        )
    if isinstance(squarings, bool) or not isinstance(squarings, int):
        raise TypeError(f"squarings: expected an int, got {type(squarings).__name__}")
    if not 0 <= squarings <= MAX_SQUARINGS:
        raise ValueError(f"squarings: expected an int in 0..{MAX_SQUARINGS}, got {squarings}")


def check_shading_options(options: Any) -> None:
    """The checks of a :class:`~torchphong.ShadingOptions` when made: :func:`check_options` and
    :func:`check_two_sided` on its fields."""
    check_options(options.model, options.squarings, options.lambda_form)
    check_two_sided(options.two_sided)


def check_keyword_names(names: Iterable[str], fields: Sequence[str], caller: str) -> None:
    """``TypeError``, worded as Python's own, for the first of ``names`` that is not one of ``fields``."""
    for name in names:
        if name not in fields:
            raise TypeError(f"{caller}() got an unexpected keyword argument {name!r}")


def options_or_keywords(cls: type, fields: Sequence[str], options: Any, keywords: Mapping[str, Any], caller: str,
                        qualname: str, replace_hint: str) -> Any:
    """An options object (:class:`~torchphong.ShadingOptions`, :class:`~torchphong.fit.FitOptions`) of one call of
    ``caller``: ``options``, or ``cls(**keywords)`` from the option keywords given in its place. ``TypeError`` for
    a keyword that is none of ``fields`` (``cls``'s, passed in: ``dataclasses.fields`` breaks a ``torch.compile``
    graph around ``tp.shade``), an ``options`` that is not a ``cls`` (named ``qualname``), and for
    ``options`` and keywords together (one place for each setting; ``replace_hint``, formatted with the first
    keyword, says how to change a field of ``options``)."""
    check_keyword_names(keywords, fields, caller)
    if options is None:
        return cls(**keywords)
    if not isinstance(options, cls):
        raise TypeError(f"options: expected {qualname}, got {type(options).__name__}")
    if keywords:
        names = ", ".join(keywords)
        raise TypeError(f"{caller}: got options= and the keyword(s) {names}, which are fields of {cls.__name__}; "
                        f"give them in one place (e.g. {replace_hint.format(next(iter(keywords)))})")
    return options


# ---------------------------------------------------------------------------------------------------- lights
# (field name, trailing shape) of every field of a Lights; position is (B, M, 4), colours are (B, M, 3).
_LIGHT_FIELDS: tuple[tuple[str, tuple[int, ...]], ...] = (
    ("position", (4,)),
    ("diffuse", (3,)),
    ("specular", (3,)),
    ("ambient", (3,)),
    ("attenuation", (3,)),
    ("spot_direction", (3,)),
    ("spot_cos_cutoff", ()),
    ("spot_exponent", ()),
)


def check_lights(lights: Any) -> None:
    """The checks of a :class:`~torchphong.Lights` when made: every field's type, shape, dtype and device, batch
    sizes that broadcast, then :func:`check_light_values`.

    Example:
        >>> import torchphong as tp
        >>> lights = tp.Lights(torch.zeros(1, 2, 4), torch.ones(1, 2, 3), torch.ones(1, 2, 3))
        >>> check_lights(lights)
        >>> lights.specular = torch.ones(1, 3, 3)
        >>> check_lights(lights)
        Traceback (most recent call last):
        ...
        ValueError: lights.specular: expected shape (B, M, 3) with M=2, got (1, 3, 3)
    """
    pos = check_tensor(lights.position, "lights.position")
    check_shape(pos, "lights.position", ["B", "M", 4])
    sizes = {"B": pos.shape[0], "M": pos.shape[1]}
    given = []
    for name, tail in _LIGHT_FIELDS[1:]:
        value = getattr(lights, name)
        if value is None and name in ("diffuse", "specular"):
            raise TypeError(f"lights.{name}: expected a (B, M, 3) tensor, got None")
        if value is None:
            continue
        check_tensor(value, f"lights.{name}")
        check_shape(value, f"lights.{name}", ["B", "M", *tail], dict(sizes))
        given.append((f"lights.{name}", value))
    check_same_dtype_device(given, "lights.position", pos.dtype, pos.device)
    # Each field was checked against position's batch size, which may be 1: the others must also agree
    # among themselves (1, 4 and 2 do not broadcast), or shade would fail mid-computation.
    common_batch({name: t.shape[0] for name, t in lights.tensors()})
    check_light_values(lights)


def check_light_values(lights: Any) -> None:
    """Reject light values that can only be wrong, where reading them is free (``docs/tensors.md``).

    ``w`` must be 0 or 1; the attenuation of a point light must be ``>= 0`` and not all zero (else its
    denominator ``c + l d + q d^2`` reaches 0 and the light is scaled by ``1 / eps``); the cone's cosine must
    be in ``[-1, 1]``. NaN fails every one of these.
    """
    if not all(values_readable(t) for _, t in lights.tensors()):
        return
    with torch.no_grad():
        w = lights.position[..., 3]
        bad = first_bad(~((w == 0) | (w == 1)), w)
        if bad is not None:
            raise ValueError(f"lights.position: expected w = position[..., 3] to be 0 (directional) or 1 "
                             f"(point or spot), got {bad}")
        if lights.attenuation is not None:
            att = lights.attenuation
            negative = ~(att >= 0).all(-1)
            bad = first_bad(negative, att)
            if bad is None:
                bad = first_bad((att == 0).all(-1) & (w != 0), att)
            if bad is not None:
                raise ValueError(f"lights.attenuation: expected coefficients (c, l, q) >= 0, not all zero for "
                                 f"a point or spot light, got {bad}")
        if lights.spot_cos_cutoff is not None:
            cut = lights.spot_cos_cutoff
            bad = first_bad(~((cut >= -1) & (cut <= 1)), cut)
            if bad is not None:
                raise ValueError(f"lights.spot_cos_cutoff: expected a cosine in [-1, 1], got {bad}")


def check_spot_exponent(exponent: float, dtype: torch.dtype) -> float:
    """A spot light's exponent given as a Python number: finite, ``>= 0`` and within ``dtype``'s range; as a float.

    Example:
        >>> check_spot_exponent(2, torch.float32)
        2.0
        >>> check_spot_exponent(-1.0, torch.float32)
        Traceback (most recent call last):
        ...
        ValueError: exponent: expected >= 0, got -1.0
    """
    check_finite_number(exponent, "exponent")
    if float(exponent) < 0:
        raise ValueError(f"exponent: expected >= 0, got {exponent}")
    if float(exponent) > torch.finfo(dtype).max:  # torch.full would fail on it
        raise ValueError(f"exponent: expected at most {torch.finfo(dtype).max:.6g} (the "
                         f"{str(dtype).removeprefix('torch.')} range), got {exponent:.6g}")
    return float(exponent)


def check_lights_to_join(lights: Sequence[Any], kind: type) -> int:
    """Light sets for :meth:`~torchphong.Lights.cat`: at least one, each a ``kind`` (the ``Lights`` class), batch
    sizes that are 1 or the largest; the largest."""
    if len(lights) == 0:
        raise ValueError("lights: expected at least one Lights to concatenate, got an empty sequence")
    for i, item in enumerate(lights):
        if not isinstance(item, kind):
            raise TypeError(f"lights[{i}]: expected Lights, got {type(item).__name__}")
    batch = max(item.batch_size for item in lights)
    for i, item in enumerate(lights):
        if not one_or(item.batch_size, batch):
            raise ValueError(f"lights[{i}]: batch size {item.batch_size} does not match {batch}")
    return batch


# ------------------------------------------------------------------------------------------------- materials
_COLOUR_FIELDS = ("ambient", "diffuse", "specular", "emission")
_MATERIAL_FIELDS = ("ambient", "diffuse", "specular", "shininess", "emission")
_FLOAT64_MAX = torch.finfo(torch.float64).max


def check_material(material: Any) -> None:
    """The checks of a :class:`~torchphong.Material` when made: each field a float or a tensor of a layout that
    broadcasts; Python numbers finite, shininess ``>= 0``. Tensor values are data and are not read.

    Example:
        >>> import torchphong as tp
        >>> tp.Material(0.1, 0.5, 0.5, -1.0)
        Traceback (most recent call last):
        ...
        ValueError: material.shininess: expected >= 0, got -1.0
    """
    for name in _COLOUR_FIELDS:
        value = getattr(material, name)
        if value is None and name == "emission":
            continue
        _check_material_value(value, f"material.{name}", channels=3)
    _check_material_value(material.shininess, "material.shininess", channels=1)
    if not isinstance(material.shininess, Tensor) and float(material.shininess) < 0:
        raise ValueError(f"material.shininess: expected >= 0, got {material.shininess}")


def _check_material_value(value: object, name: str, channels: int) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float, Tensor)):
        raise TypeError(f"{name}: expected a float or a tensor, got {type(value).__name__}")
    if not isinstance(value, Tensor):
        # An int beyond the float64 range would overflow math.isfinite itself.
        if isinstance(value, int) and abs(value) > _FLOAT64_MAX:
            raise ValueError(f"{name}: expected a finite float, got an int beyond the float64 range")
        if not math.isfinite(value):
            raise ValueError(f"{name}: expected a finite float, got {value}")
        return
    if not value.is_floating_point():
        raise TypeError(f"{name}: expected a floating point tensor, got dtype {value.dtype}")
    layout = "(3,)" if channels == 3 else "()"
    ok = value.dim() == 0 or (value.dim() == 1 and channels == 3 and one_or(value.shape[0], 3))
    ok = ok or (value.dim() == 4 and one_or(value.shape[1], channels))
    if not ok:
        raise ValueError(
            f"{name}: expected a float, a {layout} tensor or a 4-D tensor broadcastable to "
            f"(B, {channels}, H, W), got shape {tuple(value.shape)}"
        )


def check_constant_range(material: Any, dtype: torch.dtype) -> None:
    """Raise ``ValueError`` naming the field for a Python number beyond ``dtype``'s finite range.

    ``dtype`` is the one the values are computed in (:func:`compute_dtype` of the inputs, or an exported
    graph's): a constant such as ``1e39`` fits a Python float but not float32, where it would become infinite
    or fail inside torch. A tensor field is data and is not checked.

    Example:
        >>> from torchphong import Material
        >>> check_constant_range(Material(0.1, 1e39, 0.5, 8.0), torch.float64)
        >>> check_constant_range(Material(0.1, 1e39, 0.5, 8.0), torch.float32)
        Traceback (most recent call last):
        ...
        ValueError: material.diffuse: expected a float of magnitude at most 3.40282e+38 (the float32 range), got 1e+39
    """
    largest = torch.finfo(dtype).max
    for name in _MATERIAL_FIELDS:
        value = getattr(material, name)
        if value is not None and not isinstance(value, Tensor) and abs(value) > largest:
            raise ValueError(f"material.{name}: expected a float of magnitude at most {largest:.6g} (the "
                             f"{str(dtype).removeprefix('torch.')} range), got {value:.6g}")


def check_map_shapes(material: Any, batch: int, height: int, width: int) -> None:
    """Raise ``ValueError`` naming the field for a 4-D field that does not broadcast to ``(batch, C, height, width)``.

    Example:
        >>> from torchphong import Material
        >>> check_map_shapes(Material(0.1, torch.rand(1, 3, 4, 5), 0.5, 8.0), 2, 4, 5)
        >>> check_map_shapes(Material(0.1, torch.rand(1, 3, 4, 6), 0.5, 8.0), 2, 4, 5)
        Traceback (most recent call last):
        ...
        ValueError: material.diffuse: expected a 4-D tensor broadcastable to ... = (2, 3, 4, 5), got shape (1, 3, 4, 6)
    """
    for name in _MATERIAL_FIELDS:
        value = getattr(material, name)
        if not isinstance(value, Tensor) or value.dim() != 4:
            continue
        b, _, h, w = value.shape
        if not (one_or(h, height) and one_or(w, width) and one_or(b, batch)):
            channels = 1 if name == "shininess" else 3
            raise ValueError(
                f"material.{name}: expected a 4-D tensor broadcastable to (B, {channels}, H, W) = "
                f"({batch}, {channels}, {height}, {width}), got shape {tuple(value.shape)}"
            )


# ------------------------------------------------------------------------------------------ one shading call
def check_mask_values(mask: Tensor) -> None:
    """A mask that is not bool must hold only 0 and 1, where its values can be read for free.

    A soft mask (coverage 0.5) or NaN would otherwise be taken as foreground in full; on accelerators and
    under tracing the values are not read and every non-zero value counts as foreground (``docs/tensors.md``).

    Example:
        >>> check_mask_values(torch.tensor([0.0, 0.5]))
        Traceback (most recent call last):
        ...
        ValueError: mask: expected a bool mask or the values 0 and 1, got 0.5 at index (1,)
    """
    if mask.dtype == torch.bool or not values_readable(mask):
        return
    bad = first_bad((mask != 0) & (mask != 1), mask)
    if bad is not None:
        raise ValueError(f"mask: expected a bool mask or the values 0 and 1, got {bad}")


def check_visibility_values(visibility: Tensor) -> None:
    """Visibility must lie in [0, 1] (NaN rejected), where its values can be read for free (as for the mask)."""
    if not values_readable(visibility):
        return
    bad = first_bad(~((visibility >= 0) & (visibility <= 1)), visibility)
    if bad is not None:
        raise ValueError(f"visibility: expected values in [0, 1], got {bad}")


def _argument_types() -> tuple[type, type, type]:
    """``(Lights, Material, ShadingOptions)``, looked up when a call is checked: their modules import this one."""
    from .lights import Lights
    from .material import Material
    from .shading import ShadingOptions
    return Lights, Material, ShadingOptions


def check_arguments(args: Sequence[Any]) -> int:
    """Check every input of one call (metadata, Python numbers and the values that are free to read), before any
    arithmetic; the broadcast batch size.

    ``args`` is a :class:`torchphong.shading.CallArguments`. The one copy of the checks behind
    :func:`~torchphong.shade`, :func:`~torchphong.shade_terms`, the compiled path and
    :func:`torchphong.onnx.inputs`, so that all of them refuse the same inputs with the same messages.
    """
    (normal, position, camera_position, lights, material, view_direction, ambient_light, mask, background,
     options, visibility) = args
    lights_type, material_type, options_type = _argument_types()
    if not isinstance(options, options_type):
        raise TypeError(f"options: expected torchphong.ShadingOptions, got {type(options).__name__}")
    check_tensor(normal, "normal")
    check_shape(normal, "normal", ["B", 3, "H", "W"])
    _, _, height, width = normal.shape
    check_tensor(position, "position")
    check_shape(position, "position", ["B", 3, height, width])
    if not isinstance(lights, lights_type):
        raise TypeError(f"lights: expected torchphong.Lights, got {type(lights).__name__}")
    if not isinstance(material, material_type):
        raise TypeError(f"material: expected torchphong.Material, got {type(material).__name__}")
    if (camera_position is None) == (view_direction is None):
        raise ValueError(
            "camera_position, view_direction: expected exactly one of them, got "
            + ("both" if camera_position is not None else "neither")
        )
    batches = {"normal": normal.shape[0], "position": position.shape[0], "lights": lights.batch_size}
    others: list[tuple[str, Tensor]] = [("position", position), *lights.tensors(), *material.tensors()]
    if camera_position is not None:
        check_tensor(camera_position, "camera_position")
        if camera_position.dim() == 1:
            check_shape(camera_position, "camera_position", [3])
        else:
            check_shape(camera_position, "camera_position", ["B", 3])
            batches["camera_position"] = camera_position.shape[0]
        others.append(("camera_position", camera_position))
    else:
        assert view_direction is not None
        check_tensor(view_direction, "view_direction")
        if view_direction.dim() == 2:
            check_shape(view_direction, "view_direction", ["B", 3])
        else:
            check_shape(view_direction, "view_direction", ["B", 3, height, width])
        batches["view_direction"] = view_direction.shape[0]
        others.append(("view_direction", view_direction))
    for name, value in (("ambient_light", ambient_light), ("background", background)):
        if value is None:
            continue
        check_tensor(value, name)
        if value.dim() == 1:
            check_shape(value, name, [3])
        else:
            check_shape(value, name, ["B", 3])
            batches[name] = value.shape[0]
        others.append((name, value))
    if mask is not None:
        if not isinstance(mask, Tensor):
            raise TypeError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
        check_shape(mask, "mask", ["B", 1, height, width])
        if mask.device != normal.device:
            raise ValueError(f"mask: expected device {normal.device} (the device of normal), got {mask.device}")
        check_mask_values(mask)
        batches["mask"] = mask.shape[0]
    for name, t in material.tensors():
        if t.dim() == 4:
            batches[name] = t.shape[0]
    if visibility is not None:
        check_tensor(visibility, "visibility")
        check_shape(visibility, "visibility", ["B", lights.num_lights, height, width])
        check_visibility_values(visibility)
        batches["visibility"] = visibility.shape[0]
        others.append(("visibility", visibility))
    check_same_dtype_device(others, "normal", normal.dtype, normal.device)
    batch = common_batch(batches)
    check_map_shapes(material, batch, height, width)
    check_constant_range(material, compute_dtype(normal.dtype))
    return batch


# ------------------------------------------------------------------------------- cameras and G-buffer sources
def check_image_size(height: int, width: int) -> None:
    """A positive image size (Python numbers)."""
    if int(height) <= 0 or int(width) <= 0:
        raise ValueError(f"height, width: expected a positive image size, got {height}x{width}")


def check_focal(fov_degrees: float | None, focal: float | None) -> None:
    """A positive ``focal`` length in pixels when given, else a vertical field of view in (0, 180) degrees."""
    if focal is not None:
        if not focal > 0:
            raise ValueError(f"focal: expected a positive focal length in pixels, got {focal}")
        return
    if fov_degrees is None or not 0 < fov_degrees < 180:
        raise ValueError(f"fov_degrees: expected a vertical field of view in (0, 180) degrees, got {fov_degrees}")


def check_vectors(t: Tensor, name: str, dtype: torch.dtype) -> None:
    """``(B, 3)`` coordinates, finite in ``dtype`` where their values can be read for free.

    Checked after the cast to ``dtype``: a float64 value beyond the float32 range becomes inf there, and a NaN
    would otherwise give a camera that silently sees nothing.
    """
    if t.dim() != 2 or t.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (3,) or (B, 3), got {tuple(t.shape)}")
    if values_readable(t) and not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name}: expected finite coordinates in {dtype}, got {t.tolist()}")


def check_look_at(eye: Tensor, target: Tensor, up: Tensor, forward: Tensor, right: Tensor,
                  dtype: torch.dtype) -> None:
    """A look-at that gives a camera: ``up`` not zero, ``target != eye``, axes that do not overflow ``dtype`` and
    ``up`` not parallel to ``forward = target - eye`` (``right = forward x up``); all ``(B, 3)``, checked where
    their values can be read for free."""
    if not all(values_readable(t) for t in (eye, target, up, forward, right)):
        return
    if bool((up.norm(dim=-1) == 0).any()):
        raise ValueError(f"up: expected a non-zero direction, got {up.tolist()}")
    if bool((forward.norm(dim=-1) == 0).any()):
        raise ValueError(f"eye, target: expected target != eye, got eye {eye.tolist()} and target "
                         f"{target.tolist()}")
    lengths = torch.stack([forward.norm(dim=-1), up.norm(dim=-1), right.norm(dim=-1)])
    if not bool(torch.isfinite(lengths).all()):
        raise ValueError(f"eye, target, up: the camera axes overflow {dtype} (coordinates too large), got eye "
                         f"{eye.tolist()}, target {target.tolist()} and up {up.tolist()}")
    # The sine of the angle between up and the view: below 1e-6 the right axis is rounding noise.
    if bool((lengths[2] <= 1e-6 * lengths[0] * lengths[1]).any()):
        raise ValueError(f"eye, target, up: expected up not parallel to target - eye, got up {up.tolist()} "
                         f"and target - eye {forward.tolist()}")


def check_pose(pose: object, convention: str) -> None:
    """A ``(4, 4)`` or ``(B, 4, 4)`` floating point camera-to-world pose, in the ``"opencv"`` or ``"opengl"`` axes."""
    if not isinstance(pose, Tensor) or not pose.is_floating_point():
        raise TypeError(f"pose: expected a floating point tensor, got {type(pose).__name__}")
    shape = (1, *pose.shape) if pose.dim() == 2 else tuple(pose.shape)
    if len(shape) != 3 or shape[-2:] != (4, 4):
        raise ValueError(f"pose: expected shape (4, 4) or (B, 4, 4), got {shape}")
    if convention not in ("opencv", "opengl"):
        raise ValueError(f"convention: expected 'opencv' or 'opengl', got {convention!r}")


def check_camera(camera: object, name: str = "camera") -> tuple[int, int]:
    """Check a kornia ``PinholeCamera`` for use as a G-buffer source and return its image size ``(H, W)``.

    Raises ``TypeError`` for another type and ``ValueError`` for intrinsics or extrinsics that are not
    ``(B, 4, 4)`` and, where the camera's values can be read for free (``camera_values_readable``), for
    what ``check_camera_values`` refuses. The image size is read in any case: it is the size of what the
    caller builds.

    Example:
        >>> from torchphong.camera import look_at
        >>> check_camera(look_at((0.0, 0.0, 3.0), height=32, width=48))
        (32, 48)
    """
    check_camera_layout(camera, name)
    assert isinstance(camera, PinholeCamera)
    if camera_values_readable(camera):
        return check_camera_values(camera, name)
    return int(camera.height[0].round()), int(camera.width[0].round())


def check_camera_layout(camera: object, name: str = "camera") -> None:
    """A kornia ``PinholeCamera`` with ``(B, 4, 4)`` intrinsics and extrinsics (metadata only)."""
    if not isinstance(camera, PinholeCamera):
        raise TypeError(f"{name}: expected a kornia.geometry.camera.PinholeCamera, got {type(camera).__name__}")
    if camera.intrinsics.dim() != 3:
        raise ValueError(f"{name}: expected (B, 4, 4) intrinsics, got {tuple(camera.intrinsics.shape)}")
    ext = camera.extrinsics
    if ext.dim() != 3 or ext.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected (B, 4, 4) extrinsics, got {tuple(ext.shape)}")


def camera_values_readable(camera: PinholeCamera) -> bool:
    """Whether every tensor of ``camera`` passes :func:`values_readable`."""
    return all(values_readable(t) for t in (camera.intrinsics, camera.extrinsics, camera.height, camera.width))


def check_camera_values(camera: PinholeCamera, name: str = "camera") -> tuple[int, int]:
    """The value checks of a camera whose layout passed :func:`check_camera_layout`; its image size ``(H, W)``.

    ``ValueError`` for a batch whose image sizes differ, a zero-size image, a non-positive focal length,
    non-finite intrinsics or extrinsics, or extrinsics that are not a world-to-camera rigid transform (a 3x3
    rotation, so also not singular and not a reflection, which would mirror the image, and the bottom row
    ``(0, 0, 0, 1)``: :func:`torchphong.camera.camera_position` and kornia's unprojection rely on it). Only for
    cameras :func:`camera_values_readable` accepts.
    """
    heights, widths = camera.height.round().long(), camera.width.round().long()
    if bool((heights != heights[0]).any()) or bool((widths != widths[0]).any()):
        raise ValueError(f"{name}: expected one image size for the whole batch, got heights "
                         f"{heights.tolist()} and widths {widths.tolist()}")
    h, w = int(heights[0]), int(widths[0])
    if h <= 0 or w <= 0:
        raise ValueError(f"{name}: expected a positive image size, got {h}x{w}")
    check_focal_lengths(camera.fx, camera.fy, name, finite=True)
    _check_extrinsics(camera, name)
    return h, w


def check_focal_lengths(fx: Tensor, fy: Tensor, name: str, finite: bool = False) -> None:
    """Positive focal lengths (NaN refused; infinite ones too when ``finite``); only for readable tensors.

    Example:
        >>> check_focal_lengths(torch.tensor([2.0]), torch.tensor([-2.0]), "camera")
        Traceback (most recent call last):
        ...
        ValueError: camera: expected positive focal lengths, got fx=[2.0] fy=[-2.0]
    """
    ok = bool(((fx > 0) & (fy > 0)).all())
    if ok and finite:
        ok = bool(torch.isfinite(fx).all() and torch.isfinite(fy).all())
    if not ok:
        raise ValueError(f"{name}: expected positive focal lengths, got fx={fx.tolist()} fy={fy.tolist()}")


def _rigid_tolerance(dtype: torch.dtype) -> float:
    """How far ``R R^T`` may be from the identity: lenient (a rotation once stored in bfloat16 passes), since the
    check is there for singular, scaled and garbage matrices, not to police rounding."""
    return max(2e-2, 32 * torch.finfo(dtype).eps)


def _check_extrinsics(camera: PinholeCamera, name: str) -> None:
    """Finite intrinsics, and extrinsics that are a rigid world-to-camera transform (:func:`check_camera_values`)."""
    if not bool(torch.isfinite(camera.intrinsics).all()):
        raise ValueError(f"{name}: expected finite intrinsics, got {camera.intrinsics.tolist()}")
    ext = camera.extrinsics
    if not bool(torch.isfinite(ext).all()):
        raise ValueError(f"{name}: expected finite extrinsics, got {ext.tolist()}")
    tol = _rigid_tolerance(ext.dtype)
    ext = ext.detach().double()
    rot = ext[:, :3, :3]
    eye = torch.eye(3, dtype=ext.dtype, device=ext.device)
    off = (rot @ rot.transpose(-1, -2) - eye).abs().amax((-2, -1))
    bottom = ext[:, 3] - torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=ext.dtype, device=ext.device)
    if bool((off > tol).any()) or bool((bottom.abs() > tol).any()):
        raise ValueError(f"{name}: expected world-to-camera extrinsics [R | t; 0 0 0 1] with R a rotation, got "
                         f"singular values of R {torch.linalg.svdvals(rot).tolist()} and bottom row "
                         f"{ext[:, 3].tolist()}")
    # R R^T = I holds for reflections too; det R = -1 would render the scene mirrored. Past the check above,
    # det R is within a few per cent of +1 or -1, so its sign alone decides.
    det = torch.linalg.det(rot)
    if bool((det < 0).any()):
        raise ValueError(f"{name}: expected world-to-camera extrinsics with R a rotation (det R = +1), got a "
                         f"reflection: det R = {[round(d, 4) for d in det.tolist()]}")


def check_depth(depth: object) -> None:
    """A ``(B, 1, H, W)`` floating point depth map with ``H, W >= 2``."""
    check_tensor(depth, "depth")
    check_shape(depth, "depth", ["B", 1, "H", "W"])
    _, _, h, w = depth.shape
    if h < 2 or w < 2:
        raise ValueError(f"depth: expected H, W >= 2 (normals need two tangent directions), got {h}x{w}")


def check_depth_camera(camera: object, batch: int, height: int, width: int) -> None:
    """The camera of a depth map ``(batch, 1, height, width)``: a ``PinholeCamera`` of its image size (checked
    as by :func:`check_camera`, values where they are free to read), or ``(B, 3, 3)`` / ``(B, 4, 4)``
    intrinsics (their focal lengths are the caller's to check, with :func:`check_focal_lengths`); batch 1 or
    ``batch``."""
    if isinstance(camera, PinholeCamera):
        check_camera_layout(camera)
        if camera_values_readable(camera):
            ch, cw = check_camera_values(camera)
            if (ch, cw) != (height, width):
                raise ValueError(f"camera: image size {ch}x{cw} does not match depth {height}x{width}")
        count = camera.intrinsics.shape[0]
    elif isinstance(camera, Tensor):
        check_tensor(camera, "camera")
        if camera.dim() != 3 or camera.shape[-2:] not in ((3, 3), (4, 4)):
            raise ValueError(f"camera: expected a PinholeCamera or (B, 3, 3) / (B, 4, 4) intrinsics, "
                             f"got shape {tuple(camera.shape)}")
        count = camera.shape[0]
    else:
        raise TypeError(f"camera: expected a PinholeCamera or an intrinsics tensor, got {type(camera).__name__}")
    if count not in (1, batch):
        raise ValueError(f"camera: batch size {count} does not match depth batch {batch}")


def check_depth_mask(mask: object, depth: Tensor) -> None:
    """``None``, or a tensor of ``depth``'s shape."""
    if mask is not None and (not isinstance(mask, Tensor) or mask.shape != depth.shape):
        raise ValueError(f"mask: expected a {tuple(depth.shape)} tensor, got "
                         f"{tuple(mask.shape) if isinstance(mask, Tensor) else type(mask).__name__}")


def check_backend(backend: str, backends: Sequence[str], embree: bool) -> str:
    """One of the ray casting ``backends``; ``"embree"`` only where ``embree`` (``embreex`` installed)."""
    if backend not in backends:
        raise ValueError(f"backend: expected one of {backends}, got {backend!r}")
    if backend == "embree" and not embree:
        raise ValueError("backend: 'embree' needs the embreex package (pip install 'torchphong[fast]'); "
                         "use backend='numpy' or 'auto'")
    return backend


def check_choices(values: Sequence[object], name: str, choices: Sequence[str]) -> None:
    """Every entry of ``values`` one of ``choices``; the first that is not is named ``name[i]``."""
    for i, value in enumerate(values):
        if value not in choices:
            raise ValueError(f"{name}[{i}]: expected one of {choices}, got {value!r}")


def check_materials(materials: Sequence[object], kind: type) -> None:
    """Every entry a ``kind`` (the ``Material`` class); the first that is not is named ``materials[i]``."""
    for i, m in enumerate(materials):
        if not isinstance(m, kind):
            raise TypeError(f"materials[{i}]: expected a torchphong.Material, got {type(m).__name__}")


def check_mesh_material_value(value: object, name: str, channels: int) -> None:
    """A per-mesh material constant: a float, or a 0-d, ``(1,)`` or ``(channels,)`` tensor."""
    if isinstance(value, Tensor) and (value.dim() > 1 or (value.dim() == 1 and value.shape[0] not in (1, channels))):
        raise ValueError(f"{name}: a per-mesh material value must be a float, a 0-d or a ({channels},) tensor, "
                         f"got shape {tuple(value.shape)}")


def check_shadow_inputs(gbuffer: object, lights: object, gbuffer_type: type, lights_type: type) -> int:
    """A ``gbuffer_type`` (``GBuffer``) and a ``lights_type`` (``Lights``) whose batch sizes broadcast; the
    broadcast batch size."""
    if not isinstance(gbuffer, gbuffer_type):
        raise TypeError(f"gbuffer: expected a torchphong.gbuffer.GBuffer, got {type(gbuffer).__name__}")
    if not isinstance(lights, lights_type):
        raise TypeError(f"lights: expected torchphong.Lights, got {type(lights).__name__}")
    b_g, b_l = gbuffer.position.shape[0], lights.batch_size
    if b_g != b_l and 1 not in (b_g, b_l):
        raise ValueError(f"lights: batch size {b_l} does not broadcast with the G-buffer's ({b_g})")
    return max(b_g, b_l)


def check_bias(bias: object) -> float:
    """A shadow-ray offset: a finite Python number ``>= 0``; as a float.

    Example:
        >>> check_bias(-1.0)
        Traceback (most recent call last):
        ...
        ValueError: bias: expected a finite number >= 0, got -1.0
    """
    if isinstance(bias, bool) or not isinstance(bias, (int, float)) or not (math.isfinite(bias) and bias >= 0):
        raise ValueError(f"bias: expected a finite number >= 0, got {bias!r}")
    return float(bias)


# ------------------------------------------------------------------------------------------------------ fits
NAN_POLICIES = ("raise", "mask")


def check_choice(value: object, name: str, choices: Sequence[str]) -> str:
    """``value`` if it is one of ``choices``, else ``ValueError`` naming ``name``.

    Example:
        >>> check_choice("mask", "nan_policy", NAN_POLICIES)
        'mask'
    """
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name}: expected one of {', '.join(repr(c) for c in choices)}, got {value!r}")
    return value


def check_steps(steps: object, name: str = "steps") -> None:
    """An int ``>= 0``."""
    if isinstance(steps, bool) or not isinstance(steps, int):
        raise TypeError(f"{name}: expected an int, got {type(steps).__name__}")
    if steps < 0:
        raise ValueError(f"{name}: expected >= 0, got {steps}")


def check_observed(observed: object, normal: object, position: object) -> tuple[int, int, int, int]:
    """``observed`` ``(B, 3, H, W)`` against the G-buffer ``(Bg, 3, H, W)`` with ``Bg`` 1 or ``B``.

    Returns ``(B, Bg, H, W)``.
    """
    check_tensor(observed, "observed")
    check_shape(observed, "observed", ["B", 3, "H", "W"])
    check_tensor(normal, "normal")
    check_shape(normal, "normal", ["B", 3, "H", "W"])
    check_tensor(position, "position")
    b, _, h, w = observed.shape
    bg, _, hg, wg = normal.shape
    if (hg, wg) != (h, w) or bg not in (1, b):
        raise ValueError(
            f"observed, normal: the images and the G-buffer must have the same shape: observed is "
            f"{tuple(observed.shape)}, normal is {tuple(normal.shape)} (expected ({b} or 1, 3, {h}, {w}))"
        )
    if tuple(position.shape) != tuple(normal.shape):
        raise ValueError(f"position: expected shape {tuple(normal.shape)} (that of normal), "
                         f"got {tuple(position.shape)}")
    if observed.dtype != normal.dtype or observed.device != normal.device:
        raise TypeError(f"observed: expected dtype {normal.dtype} on {normal.device} (those of normal), got "
                        f"{observed.dtype} on {observed.device}")
    return b, bg, h, w


def check_mask(mask: object, batch: int, height: int, width: int, device: torch.device) -> Tensor | None:
    """A fit's mask: ``(1 or B, 1, H, W)`` bool or 0/1 -> bool expanded to ``(B, 1, H, W)``."""
    if mask is None:
        return None
    if not isinstance(mask, Tensor):
        raise TypeError(f"mask: expected a torch.Tensor, got {type(mask).__name__}")
    if mask.dim() != 4 or mask.shape[1] != 1 or tuple(mask.shape[2:]) != (height, width) or \
            mask.shape[0] not in (1, batch):
        raise ValueError(f"mask: expected shape ({batch} or 1, 1, {height}, {width}), got {tuple(mask.shape)}")
    if mask.device != device:
        raise ValueError(f"mask: expected device {device}, got {mask.device}")
    return (mask != 0).expand(batch, 1, height, width)


def check_visibility(visibility: object, batch: int, num_lights: int, height: int, width: int, like: Tensor,
                     name: str = "visibility") -> Tensor | None:
    """A fit's ``(1 or B, M, H, W)`` per-light visibility in [0, 1] against ``batch`` images lit by
    ``num_lights`` lights, in the dtype and on the device of ``like`` (the G-buffer); returned as given (not
    detached, not copied).

    Raises:
        TypeError: not a floating point tensor, or another dtype than ``like``'s.
        ValueError: another shape or device, or values outside [0, 1] (NaN included) where they can be read
            for free (:func:`check_visibility_values`).
    """
    if visibility is None:
        return None
    check_tensor(visibility, name)
    shape = (batch, num_lights, height, width)
    if visibility.dim() != 4 or tuple(visibility.shape[1:]) != shape[1:] or visibility.shape[0] not in (1, batch):
        first = f"{batch} or 1" if batch > 1 else "1"
        raise ValueError(f"{name}: expected shape ({first}, {num_lights}, {height}, {width}) (batch of the images "
                         f"or 1, one channel per light, the images' H and W), got {tuple(visibility.shape)}")
    if visibility.device != like.device:
        raise ValueError(f"{name}: expected device {like.device}, got {visibility.device}")
    if visibility.dtype != like.dtype:
        raise TypeError(f"{name}: expected dtype {like.dtype} (that of the G-buffer), got {visibility.dtype}")
    check_visibility_values(visibility)
    return visibility


def finite_weight(observed: Tensor, valid: Tensor, nan_policy: str, name: str = "observed") -> Tensor:
    """``valid`` without the pixels whose observation is NaN or Inf in any channel.

    ``observed`` ``(N, C, H, W)``, ``valid`` ``(N, 1, H, W)`` bool. With ``nan_policy="raise"``, such a pixel
    among the ``valid`` ones is a ``ValueError`` on every device: unlike the shading checks, this one reads the
    values also where :func:`values_readable` says no, because a fit reads its loss every step anyway (one more
    read is no new host sync), and a fit is never traced. Only meta tensors, which hold no values, are not read.

    Example:
        >>> observed = torch.tensor([1.0, float("nan")]).view(2, 1, 1, 1)
        >>> finite_weight(observed, torch.ones(2, 1, 1, 1, dtype=torch.bool), "mask").flatten().tolist()
        [True, False]
    """
    finite = torch.isfinite(observed).all(1, keepdim=True)
    if nan_policy == "raise" and not observed.is_meta and not valid.is_meta:
        bad = int((valid & ~finite).sum())
        if bad:
            raise ValueError(
                f"{name}: {bad} pixel(s) to fit hold NaN or Inf; pass nan_policy='mask' to leave them out "
                f"(or exclude them with mask)"
            )
    return valid & finite
