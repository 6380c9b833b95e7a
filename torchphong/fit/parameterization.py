"""Unconstrained parameters for positive quantities.

The reflection constants are ``softplus(theta)``: always positive, close to linear above about 0.5 (so steps
in ``theta`` are steps in ``k``), with a gradient that vanishes only as ``k`` goes to 0. Shininess is
``exp(theta)``: alpha spans orders of magnitude (1 to 1000) and a relative change is what matters, so it is
fitted in log space. Light gains are ``exp(theta - mean(theta))`` over the lights, which fixes their
geometric mean at 1: an overall light scale cannot be told apart from the material's.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["to_positive", "from_positive", "to_alpha", "from_alpha", "to_gain", "POSITIVE_FLOOR"]

# Closed-form starts may put a constant at exactly 0; the parameter starts just above (softplus never reaches 0).
POSITIVE_FLOOR = 1e-4


def to_positive(theta: Tensor) -> Tensor:
    """``softplus(theta)`` > 0."""
    return F.softplus(theta)


def from_positive(k: Tensor) -> Tensor:
    """Inverse of :func:`to_positive`, ``log(expm1(k))``, with ``k`` floored at :data:`POSITIVE_FLOOR`.

    Example:
        >>> k = torch.tensor([0.001, 0.5, 3.0], dtype=torch.float64)
        >>> torch.allclose(to_positive(from_positive(k)), k)
        True
    """
    k = k.clamp_min(POSITIVE_FLOOR)
    # log(expm1(k)) = k + log(1 - exp(-k)): the second form does not overflow for large k.
    return k + torch.log(-torch.expm1(-k))


def to_alpha(theta: Tensor) -> Tensor:
    return theta.exp()


def from_alpha(alpha: Tensor) -> Tensor:
    return alpha.clamp_min(1e-6).log()


def to_gain(theta: Tensor) -> Tensor:
    """``(M, 3)`` log gains -> gains with geometric mean 1 over the ``M`` lights, per channel."""
    return (theta - theta.mean(0, keepdim=True)).exp()
