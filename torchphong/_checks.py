"""Shape, dtype and device checks shared by every public entry point, and the value checks that cost no sync.

The checks of the shading forward look only at tensor metadata (shape, dtype, device), never at values, so they
cost no host sync and do not break a ``torch.compile`` graph. Tensor *values* are checked only where
:func:`values_readable` says that reading them is free: on CPU, outside any trace (the policy is written down
in the README, "Layouts and broadcasting"). Messages always name the argument, the expected layout and what was
given, in the style of kornia's ``KORNIA_CHECK_SHAPE``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import torch
from torch import Tensor

__all__ = [
    "first_line",
    "check_tensor",
    "check_shape",
    "check_broadcast_dim",
    "one_or",
    "common_batch",
    "check_same_dtype_device",
    "compute_dtype",
    "format_shape",
    "values_readable",
    "check_finite_number",
    "first_bad",
]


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


def _tracing() -> bool:
    return (torch.jit.is_tracing() or torch.compiler.is_compiling() or torch.compiler.is_exporting()
            or torch.onnx.is_in_onnx_export())


def values_readable(t: Tensor) -> bool:
    """Whether ``t``'s values can be read for a check at no cost to the caller's device pipeline or trace.

    True for a plain CPU tensor outside ``torch.jit`` tracing, ``torch.compile``, ``torch.export`` and ONNX
    export: reading it is a memory read, not a device sync, and no graph records a data-dependent branch.
    False on accelerators (reading would wait for the device), under those traces (the value is symbolic, and a
    constructor runs during export too), and for tensor subclasses and functorch wrappers (fake, functional or
    batched tensors), whose values are not there to read.

    Example:
        >>> values_readable(torch.zeros(2)), values_readable(torch.zeros(2, device="meta"))
        (True, False)
    """
    if t.device.type != "cpu" or type(t) not in (Tensor, torch.nn.Parameter) or _tracing():
        return False
    wrapped = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", None)
    return not (wrapped is not None and wrapped(t))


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
