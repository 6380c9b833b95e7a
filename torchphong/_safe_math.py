"""Numerical guards: normalisation and powers that stay finite, in value and in gradient.

``torch.where`` does not stop a NaN or Inf produced by the branch it discards from reaching the gradient
(``0 * inf = nan`` in the backward of the discarded branch), so each risky op here is made safe on its own
input before any gating happens.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["length_floor", "safe_length", "safe_normalize", "safe_pow"]


def length_floor(dtype: torch.dtype) -> float:
    """Smallest vector length treated as non-zero: machine epsilon of ``dtype``.

    Below it a vector counts as zero-length; its normalised form is then (numerically) zero and its
    gradients stay bounded by ``1 / eps``.
    """
    return float(torch.finfo(dtype).eps)


def safe_length(v: Tensor, dim: int) -> tuple[Tensor, Tensor]:
    """Return ``(length, squared_length)`` of ``v`` along ``dim``, with the length floored at ``eps``.

    ``sqrt`` has an infinite derivative at 0; flooring its argument makes the derivative finite, and the
    clamp itself passes zero gradient below the floor.
    """
    eps = length_floor(v.dtype)
    sq = (v * v).sum(dim, keepdim=True)
    return torch.sqrt(sq.clamp_min(eps * eps)), sq


def safe_normalize(v: Tensor, dim: int) -> Tensor:
    """``v / |v|`` along ``dim``; a zero vector maps to a zero vector (finite value and gradient)."""
    length, _ = safe_length(v, dim)
    return v / length


def safe_pow(base: Tensor, exponent: Tensor | float, gate: Tensor) -> Tensor:
    """``base ** exponent`` where ``gate`` holds and 0 elsewhere, finite in value and gradient.

    Outside the gate the base is replaced by 1 before the power (``1 ** e = 1``, ``d/de = log(1) = 0``);
    inside it the base is floored at ``sqrt(tiny)`` so that ``e * base ** (e - 1)`` cannot overflow for
    exponents below 1. The floor changes values only for bases below about ``1e-19`` (float32).
    """
    floor = float(torch.finfo(base.dtype).tiny) ** 0.5
    safe_base = torch.where(gate, base.clamp_min(floor), torch.ones_like(base))
    return torch.where(gate, safe_base.pow(exponent), torch.zeros_like(base))
