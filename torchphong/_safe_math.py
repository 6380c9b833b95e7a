"""Numerical guards: normalisation and powers that stay finite, in value and in gradient.

``torch.where`` does not stop a NaN or Inf produced by the branch it discards from reaching the gradient
(``0 * inf = nan`` in the backward of the discarded branch), so each risky op here is made safe on its own
input before any gating happens.

Floors are :func:`floor_at` rather than ``clamp_min``, and gates are products with a 0/1 mask rather than
``torch.where``: on CPU, ``torch.where`` (which ``clamp_min``'s backward also uses) runs about 30x slower than a
multiplication over the same elements, and these ops run once per pixel and light.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["floor_at", "zero_below", "length_floor", "log_floor", "safe_normalize", "safe_pow"]


def _exporting() -> bool:
    # ONNX has no threshold with a non-zero threshold: exported graphs keep clamp/where, which it does have.
    return torch.onnx.is_in_onnx_export() or torch.jit.is_tracing()


def floor_at(x: Tensor, floor: float) -> Tensor:
    """``max(x, floor)``, with zero gradient at and below ``floor``.

    The value of ``clamp_min``, through ``threshold``, whose backward is a mask (``clamp_min``'s is a
    ``torch.where``, much slower on CPU).
    """
    return x.clamp_min(floor) if _exporting() else F.threshold(x, floor, floor)


def zero_below(x: Tensor, floor: float) -> Tensor:
    """``x`` where ``x > floor``, else 0 (value and gradient)."""
    return torch.where(x > floor, x, 0.0) if _exporting() else F.threshold(x, floor, 0.0)


def length_floor(dtype: torch.dtype) -> float:
    """Smallest vector length treated as non-zero: machine epsilon of ``dtype``.

    Below it a vector counts as zero-length; its normalised form is then (numerically) zero and its
    gradients stay bounded by ``1 / eps``.
    """
    return float(torch.finfo(dtype).eps)


def safe_normalize(v: Tensor, dim: int) -> Tensor:
    """``v / |v|`` along ``dim``; a zero vector maps to a zero vector (finite value and gradient).

    ``sqrt`` has an infinite derivative at 0; flooring its argument at ``eps**2`` makes the derivative finite,
    and the clamp itself passes zero gradient below the floor.
    """
    eps = length_floor(v.dtype)
    return v / torch.sqrt(floor_at(v.square().sum(dim, keepdim=True), eps * eps))


def log_floor(dtype: torch.dtype) -> float:
    """The log of the smallest power result kept: about ``1.8e-35`` in float32, ``1e-304`` in float64.

    Powers that would fall below it are held at it instead of underflowing into subnormal numbers, which
    x86 CPUs process up to 100x slower (an image's unlit highlights are full of them). The difference is
    below any tolerance, and no gradient flows through the floor.
    """
    return 0.9 * math.log(torch.finfo(dtype).tiny)


def safe_pow(base: Tensor, exponent: Tensor | float, gate: Tensor) -> Tensor:
    """``base ** exponent`` where ``gate`` is 1 and 0 where it is 0, finite in value and gradient for exponents >= 0.

    ``gate`` is a 0/1 tensor in the dtype of ``base`` (or bool). The base is floored at ``sqrt(tiny)``
    *before* the power, everywhere: the gated-off values are then finite powers with finite derivatives
    (``e * base ** (e - 1) <= e / sqrt(tiny)``, ``base ** e * log(base)``), so multiplying them by 0 gives 0 in
    value and gradient, and exponents below 1 cannot overflow the derivative inside the gate. The floor changes
    values only for bases below about ``1e-19`` (float32), and passes zero gradient to bases below it. Results
    are held at or above ``exp(log_floor)`` (see :func:`log_floor`).
    """
    floor = float(torch.finfo(base.dtype).tiny) ** 0.5
    # exp(e * log(b)) rather than pow(b, e): with a tensor exponent ATen's pow runs a scalar loop on CPU.
    log_power = floor_at(exponent * torch.log(floor_at(base, floor)), log_floor(base.dtype))
    return torch.exp(log_power) * gate
