"""Numerical guards: normalisation and powers that stay finite, in value and in gradient.

``torch.where`` does not stop a NaN or Inf produced by the branch it discards from reaching the gradient
(``0 * inf = nan`` in the backward of the discarded branch), so each risky op here is made safe on its own
input before any gating happens.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["length_floor", "log_floor", "safe_normalize", "safe_pow"]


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
    return v / torch.sqrt(v.square().sum(dim, keepdim=True).clamp_min(eps * eps))


def log_floor(dtype: torch.dtype) -> float:
    """The log of the smallest power result kept: about ``1.8e-35`` in float32, ``1e-304`` in float64.

    Powers that would fall below it are held at it instead of underflowing into subnormal numbers, which
    x86 CPUs process up to 100x slower (an image's unlit highlights are full of them). The difference is
    below any tolerance, and no gradient flows through the floor.
    """
    return 0.9 * math.log(torch.finfo(dtype).tiny)


def safe_pow(base: Tensor, exponent: Tensor | float, gate: Tensor) -> Tensor:
    """``base ** exponent`` where ``gate`` holds and 0 elsewhere, finite in value and gradient for exponents >= 0.

    The base is floored at ``sqrt(tiny)`` *before* the power, everywhere: the discarded branch of the final
    ``where`` then holds a finite power with finite derivatives (``e * base ** (e - 1) <= e / sqrt(tiny)``,
    ``base ** e * log(base)``), so no NaN leaks into the gradient through it, and exponents below 1 cannot
    overflow the derivative inside the gate. The floor changes values only for bases below about ``1e-19``
    (float32), and the clamp passes zero gradient to bases below it. Results are held at or above
    ``exp(log_floor)`` (see :func:`log_floor`).
    """
    floor = float(torch.finfo(base.dtype).tiny) ** 0.5
    # exp(e * log(b)) rather than pow(b, e): with a tensor exponent ATen's pow runs a scalar loop on CPU.
    log_power = (exponent * torch.log(base.clamp_min(floor))).clamp_min(log_floor(base.dtype))
    return torch.where(gate, torch.exp(log_power), 0.0)
