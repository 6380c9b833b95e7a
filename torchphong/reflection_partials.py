r"""Partial derivatives of the per-light factors with respect to the per-pixel quantities they read.

Where only per-pixel inputs require grad (normals, material maps, shininess), the forward pass can carry,
summed over lights, the derivatives of the light it sums with respect to :math:`\hat N`,
:math:`\hat N\cdot\hat V` and :math:`\alpha`; the backward pass then needs no per-light work at all
(``torchphong/_execution.py``, "tiles carrying Jacobians"). This module holds those derivatives, one function
per factor of :mod:`torchphong.reflection`, each returning the factor's value bit for bit as that module forms
it. The formulas are in ``docs/model.md`` ("Derivatives").

The slopes are the ones autograd forms from the same arithmetic: ``max(0, x)`` and every floor pass slope 1
above and 0 at or below their threshold, and the 0/1 gates are constants. One difference, far below any
tolerance: below the floor ``exp(log_floor)`` that a power is held at, the held value (``1.8e-35`` in float32)
still passes its own slope, where autograd passes 0.
"""

from __future__ import annotations

from typing import NamedTuple

from torch import Tensor

from ._safe_math import base_floor, positive_step, safe_pow_parts
from .reflection import (
    LightGeometry,
    Surface,
    fast_lambda,
    fast_specular_powers,
    half_scale,
    reflection_dot_view,
    specular_gate,
)

__all__ = ["SpecularPartials", "diffuse_slope", "power_slope", "specular_partials"]


class SpecularPartials(NamedTuple):
    r"""The specular factor and its partial derivatives, every field ``(B, M, P)``.

    ``value`` is :func:`~torchphong.reflection.specular_factor`'s, bit for bit. ``d_n_dot_l``, ``d_n_dot_v`` and
    ``d_shininess`` are its derivatives with respect to :math:`\hat L\cdot\hat N`, :math:`\hat N\cdot\hat V` and
    :math:`\alpha`, each holding the other two (and :math:`\hat L\cdot\hat V`, :math:`|\hat L|`, :math:`|\hat V|`)
    fixed; ``None`` where not asked for.
    """

    value: Tensor
    d_n_dot_l: Tensor | None
    d_n_dot_v: Tensor | None
    d_shininess: Tensor | None


def diffuse_slope(n_dot_l: Tensor) -> Tensor:
    r"""Derivative of :math:`\max(0, \hat L\cdot\hat N)`: 1 where it is positive, else 0; ``(B, M, P)``."""
    return positive_step(n_dot_l)


def power_slope(power: Tensor, exponent: Tensor, floored: Tensor, base: Tensor) -> Tensor:
    """Derivative of :func:`~torchphong._safe_math.safe_pow` with respect to its base, from its parts.

    ``power``, ``floored`` as :func:`~torchphong._safe_math.safe_pow_parts` returns them for ``base``:
    :math:`e\\,b^{e-1}` inside the gate, 0 outside it and where the base is at or under its floor (``1e-19`` in
    float32), finite everywhere (``floored`` is at least the floor).
    """
    return power * exponent / floored * positive_step(base - base_floor(base.dtype))


def specular_partials(model: str, squarings: int, lambda_form: str, geometry: LightGeometry, surf: Surface,
                      shininess: Tensor, normal: bool, alpha: bool) -> SpecularPartials:
    """The specular factor of ``model`` with the partial derivatives asked for.

    Args:
        model, squarings, lambda_form: as :func:`~torchphong.reflection.specular_factor`.
        geometry, surf, shininess: as :func:`~torchphong.reflection.specular_factor`.
        normal: form ``d_n_dot_l`` and ``d_n_dot_v``.
        alpha: form ``d_shininess``.

    Returns:
        :class:`SpecularPartials`.
    """
    if model == "blinn-phong":
        # N.H = (L.N + N.V) s with s = 1/|L + V| independent of both: the same slope for the two of them.
        scale = half_scale(geometry, surf)
        base = (geometry.n_dot_l + surf.n_dot_v) * scale
        value, floored, log_base = safe_pow_parts(base, shininess, specular_gate(geometry.n_dot_l, base))
        d_base = power_slope(value, shininess, floored, base) * scale if normal else None
        return SpecularPartials(value, d_base, d_base, value * log_base if alpha else None)
    r_dot_v = reflection_dot_view(geometry, surf)
    gate = specular_gate(geometry.n_dot_l, r_dot_v)
    if model == "phong":
        value, floored, log_base = safe_pow_parts(r_dot_v, shininess, gate)
        d_rv = power_slope(value, shininess, floored, r_dot_v) if normal else None
        d_alpha = value * log_base if alpha else None
    else:
        lam = fast_lambda(lambda_form, r_dot_v, geometry, surf)
        value, factors = fast_specular_powers(lam, shininess, squarings, gate)
        # (1 - alpha lam / g)^g: d/d lam = -alpha b^(g-1), d/d alpha = -lam b^(g-1), b^(g-1) = prod(factors).
        slope = factors[0]
        for f in factors[1:]:
            slope = slope * f
        slope = slope * gate
        d_lam = slope * shininess  # -d value / d lam
        # d lam / d (R.V): -1 for "dot" and "difference", -R.V for "cross".
        d_rv = (d_lam * r_dot_v if lambda_form == "cross" else d_lam) if normal else None
        d_alpha = -(slope * lam) if alpha else None
    # R.V = 2 (L.N)(N.V) - L.V.
    d_nl = d_rv * (2.0 * surf.n_dot_v) if normal else None
    d_nv = d_rv * (2.0 * geometry.n_dot_l) if normal else None
    return SpecularPartials(value, d_nl, d_nv, d_alpha)
