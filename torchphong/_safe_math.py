"""Numerical guards: normalisation and powers that stay finite, in value and in gradient.

``torch.where`` does not stop a NaN or Inf produced by the branch it discards from reaching the gradient
(``0 * inf = nan`` in the backward of the discarded branch), so each risky op here is made safe on its own
input before any gating happens.

Every guard is written with ops that are fast on CPU, differentiable twice and exported to ONNX
(``hardtanh`` as a floor, products with a 0/1 mask), so that the eager, compiled and exported paths run the same
arithmetic: on CPU, ``torch.where`` (which ``clamp_min``'s backward also uses) runs about 30x slower than a
multiplication over the same elements, and these ops run once per pixel and light.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["floor_at", "ceil_at", "zero_below", "positive_step", "length_floor", "log_floor", "overflow_scale",
           "safe_normalize", "normalize_floored", "safe_normalize_vjp", "safe_pow", "safe_pow_parts", "base_floor"]


def floor_at(x: Tensor, floor: float) -> Tensor:
    """``max(x, floor)`` exactly, with zero gradient at and below ``floor``; NaN stays NaN.

    ``hardtanh(x, floor, inf)``: one op, exported as ONNX ``Clip``, whose backward is a mask as ``relu``'s is;
    ``clamp_min``'s backward runs a ``torch.where`` (about 2.5x slower here) and passes gradient at the floor
    itself, and the earlier ``floor + relu(x - floor)`` took three passes.
    """
    return torch.nn.functional.hardtanh(x, floor, math.inf)


def ceil_at(x: Tensor, ceiling: float) -> Tensor:
    """``min(x, ceiling)`` exactly, with zero gradient at and above ``ceiling`` (``+inf`` included); NaN stays NaN.

    :func:`floor_at`'s mirror image, also one ``hardtanh`` (ONNX ``Clip``). Held at the largest finite float, a
    product that overflowed becomes finite again, so that the zero gradient a later op sends back through it
    meets a finite factor (``0 * inf`` would be NaN).
    """
    return torch.nn.functional.hardtanh(x, -math.inf, ceiling)


def positive_step(x: Tensor) -> Tensor:
    """1 where ``x > 0``, else 0, in the dtype of ``x``; no gradient (it is piecewise constant).

    Clamped to ``[0, 1]`` then rounded up: two float ops, where a comparison and a cast from bool run about
    4x slower on CPU (bool results are not vectorised). A NaN stays NaN, as its pixel does anyway.
    """
    return torch.ceil(torch.clamp(x.detach(), 0.0, 1.0))


def zero_below(x: Tensor, floor: float) -> Tensor:
    """``x`` where ``x > floor``, else 0 (value and gradient)."""
    return x * positive_step(x - floor)


def length_floor(dtype: torch.dtype) -> float:
    """The length at and below which a vector counts as zero: machine epsilon of ``dtype``.

    :func:`safe_normalize` and :func:`normalize_floored` map a vector whose squared length is at most
    ``eps**2`` to exactly zero, with zero gradient, and every longer one to a unit vector: there is no range
    in which a vector is normalised to something shorter than 1. (``2.2e-16`` in float64, ``1.2e-7`` in
    float32; of the vector as given, or after the overflow scale of :func:`safe_normalize` for vectors longer
    than ``2^32``.)
    """
    return float(torch.finfo(dtype).eps)


# Vectors whose largest component exceeds this are scaled down before their squared length is taken: in float32
# a squared length overflows from |v| = 1.8e19 on. Below it nothing is scaled, so ordinary inputs give the
# same bits as without the guard; above it the scaled vector's largest component is this, so its squared length
# (at most 3 * 2^64) cannot overflow and it is never near the eps floor.
_SCALE_FROM = 2.0 ** 32


def overflow_scale(largest: Tensor, scale_from: float = _SCALE_FROM) -> Tensor:
    """The divisor that keeps a vector's squared length finite: 1 up to ``scale_from``, ``largest / scale_from`` above.

    ``largest`` is (an upper bound of) the vector's largest absolute component. The scale is detached: every
    quantity it is used for (a unit vector, a cosine, ``scale * |v / scale|``) is the same function of ``v``
    for any constant scale, so treating it as a constant gives the exact first and second derivatives, and
    costs nothing in the backward.
    """
    return torch.clamp_min(largest.detach() * (1.0 / scale_from), 1.0)


def safe_normalize(v: Tensor, dim: int) -> Tensor:
    """``v / |v|`` along ``dim``; a vector of length at most eps (:func:`length_floor`) maps to a zero vector
    with zero gradient, every other finite vector to a unit vector (finite value and gradient).

    Vectors whose largest component exceeds ``2^32`` are first divided by it over ``2^32``
    (:func:`overflow_scale`), so that every finite vector up to the float range normalises to a unit vector:
    ``(0, 0, 2e19)`` would otherwise square to infinity in float32 and normalise to zero. Below ``2^32`` the
    result is bit for bit :func:`normalize_floored`'s.
    """
    return normalize_floored(v / _normalize_scale(v, dim), dim)


def _normalize_scale(v: Tensor, dim: int) -> Tensor:
    return overflow_scale(v.detach().abs().amax(dim, keepdim=True))


def safe_normalize_vjp(v: Tensor, grad: Tensor, dim: int) -> Tensor:
    """The gradient of :func:`safe_normalize` ``(v, dim)`` with respect to ``v``, given ``grad`` for its result.

    What autograd forms from the same arithmetic, without its graph: ``(g - u (u . g)) / |v|`` for the unit
    vector ``u``, and 0 where the vector counts as zero (length at most eps: there ``u`` is 0, which drops the
    radial part, and the gate drops the rest); the overflow scale is a constant. ``grad`` may have a larger
    batch than ``v`` (it broadcasts; sum the result to ``v``'s shape).
    """
    scale = _normalize_scale(v, dim)
    unit, kept, length = _normalize_parts(v / scale, dim)
    along = (unit * grad).sum(dim, keepdim=True)
    return (grad - unit * along) / (length * scale) * kept


def normalize_floored(v: Tensor, dim: int) -> Tensor:
    """``v / |v|`` along ``dim`` for vectors whose squared length is finite (see :func:`safe_normalize`).

    A vector whose squared length is at most ``eps**2`` (:func:`length_floor`) maps to exactly zero: the
    quotient is multiplied by a 0/1 gate (a constant). Flooring the length at eps keeps the quotient and
    ``sqrt``'s derivative finite where the gate is 0 (``sqrt`` has an infinite derivative at 0); the floor
    passes zero gradient at and below it, so the gate and the floor agree on which vectors are zero.
    Without the gate, a vector of length ``l < eps`` would become one of length ``l / eps`` and be partly lit.
    """
    return _normalize_parts(v, dim)[0]


def _normalize_parts(v: Tensor, dim: int) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`normalize_floored` with what its derivative needs: ``(unit, gate, floored length)``; the gate is 1
    where the vector counts as non-zero, else 0."""
    floor = length_floor(v.dtype) ** 2
    sq = v.square().sum(dim, keepdim=True)
    length = torch.sqrt(floor_at(sq, floor))
    kept = positive_step(sq - floor)
    # Multiplied after the quotient, so that kept vectors get the bits of the plain v / |v|.
    return v / length * kept, kept, length


def log_floor(dtype: torch.dtype) -> float:
    """The log of the smallest power result kept: about ``1.8e-35`` in float32, ``1e-304`` in float64.

    Powers that would fall below it are held at it instead of underflowing into subnormal numbers, which
    x86 CPUs process up to 100x slower (an image's unlit highlights are full of them). The difference is
    below any tolerance, and no gradient flows through the floor.
    """
    return 0.9 * math.log(torch.finfo(dtype).tiny)


def safe_pow(base: Tensor, exponent: Tensor | float, gate: Tensor) -> Tensor:
    """``base ** exponent`` where ``gate`` is 1 and 0 where it is 0, finite in value and gradient for exponents >= 0.

    ``gate`` is a 0/1 tensor in the dtype of ``base``. The base is floored at ``sqrt(tiny)`` *before* the
    power, everywhere: the gated-off values are then finite powers with finite derivatives
    (``e * base ** (e - 1) <= e / sqrt(tiny)``, ``base ** e * log(base)``), so multiplying them by 0 gives 0 in
    value and gradient, and exponents below 1 cannot overflow the derivative inside the gate. The floor changes
    values only for bases below about ``1e-19`` (float32), and passes zero gradient to bases below it. Results
    are held at or above ``exp(log_floor)`` (see :func:`log_floor`).
    """
    return safe_pow_parts(base, exponent, gate)[0]


def safe_pow_parts(base: Tensor, exponent: Tensor | float, gate: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """:func:`safe_pow` with what its derivatives need: ``(power, floored base, log of the floored base)``.

    The power is bit for bit :func:`safe_pow`'s. Its derivatives are then ``power * exponent / floored``
    (times ``positive_step(base - base_floor(dtype))``) with respect to the base and ``power * log`` with respect
    to the exponent, as autograd forms them except below ``exp(log_floor)``, where the held value (``1.8e-35``
    in float32) still passes its own tiny slope.
    """
    # exp(e * log(b)) rather than pow(b, e): with a tensor exponent ATen's pow runs a scalar loop on CPU.
    floored = floor_at(base, base_floor(base.dtype))
    log_base = torch.log(floored)
    log_power = floor_at(exponent * log_base, log_floor(base.dtype))
    return torch.exp(log_power) * gate, floored, log_base


def base_floor(dtype: torch.dtype) -> float:
    """The floor :func:`safe_pow` puts under its base: ``sqrt(tiny)``, about ``1e-19`` in float32."""
    return float(torch.finfo(dtype).tiny) ** 0.5
