r"""The Phong reflection model, one function per physical quantity (see ``docs/model.md``).

The bottom layer of the shading core: :mod:`torchphong.kernel` sums these over the lights of a tile, and
``torchphong/_execution.py`` decides how a call is cut into tiles. Every execution path (eager tiles, the
compiled kernel, the exported ONNX graph, the twice-differentiable pass) calls these same functions. Each
function is branch-free on tensor values, so it traces, compiles and exports as written.

Each specular model is a value function and, beside it, the same value with its partial derivatives with
respect to :math:`\hat L\cdot\hat N`, :math:`\hat N\cdot\hat V` and :math:`\alpha` (for the backward that
carries them); :data:`SPECULAR_MODELS` is the one table that :func:`specular_factor` and
:func:`specular_partials` dispatch on. A new model is a pair of functions and an entry there
(``torchphong.MODELS`` lists the table's names), and its description in ``docs/model.md``.

Layout: pixels are flattened, ``P = H * W`` (or a tile of them). Per-pixel vectors are ``(B, 3, P)``,
per-light rows ``(B, M, k)``, per-light per-pixel scalars ``(B, M, P)`` and vectors ``(B, M, 3, P)``. Any
batch size may be 1 and broadcasts. All vectors are in the one world frame of the G-buffer.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import torch
from torch import Tensor

from ._safe_math import (
    base_floor,
    ceil_at,
    floor_at,
    length_floor,
    log_floor,
    normalize_floored,
    overflow_scale,
    positive_step,
    safe_normalize,
    safe_pow,
    safe_pow_parts,
    zero_below,
)

__all__ = [
    "Surface",
    "LightGeometry",
    "coordinate_scale",
    "surface",
    "light_geometry",
    "attenuation",
    "spot_factor",
    "diffuse_factor",
    "reflection_dot_view",
    "normal_dot_half",
    "half_scale",
    "specular_gate",
    "phong_specular",
    "blinn_phong_specular",
    "fast_lambda",
    "fast_specular",
    "fast_specular_powers",
    "SpecularPartials",
    "SpecularModel",
    "SPECULAR_MODELS",
    "specular_model",
    "specular_factor",
    "specular_partials",
    "diffuse_slope",
    "power_slope",
]


class Surface(NamedTuple):
    """What the model needs of each pixel: unit normal and view vectors, and the point itself.

    ``normal`` and ``view`` are ``(B, 3, P)`` unit vectors (zero where the input's length is at most eps, see
    :func:`~torchphong._safe_math.length_floor`);
    ``n_dot_v`` is ``(B, 1, P)``; ``view_sq`` ``(B, 1, P)`` is :math:`|\\hat V|^2`, 1 or 0. ``position`` is the
    points divided by ``scale`` ``(B, 1, 1)`` (detached), as the camera and the lights: see
    :func:`coordinate_scale`. ``flip`` ``(B, 1, P)`` is the two-sided flip (1 or -1) that ``normal`` and ``n_dot_v``
    include, ``None`` for one-sided shading.
    """

    normal: Tensor
    view: Tensor
    position: Tensor
    n_dot_v: Tensor
    view_sq: Tensor
    scale: Tensor
    flip: Tensor | None = None


class LightGeometry(NamedTuple):
    r"""Where each light is seen from each pixel, every field ``(B, M, P)`` except ``to_light``.

    ``to_light`` ``(B, M, 3, P)`` is the vector L toward the light divided by ``scale`` (zero when the light sits
    on the point); ``scale`` (``(B, 1, 1)``, detached) is 1 unless some coordinate of the batch element's points
    or lights exceeds ``2^60``, where it keeps :math:`|L|^2` from overflowing (see :func:`coordinate_scale`).
    ``length`` is ``|to_light|`` floored at eps, ``inv_length`` its reciprocal and ``length_sq`` ``|to_light|^2``:
    what the unit vector :math:`\hat L` needs, free of the scale. ``n_dot_l`` and ``l_dot_v`` are the dot
    products of :math:`\hat L`. :attr:`distance` is the distance to a point light (meaningless for directional
    lights).
    """

    to_light: Tensor
    inv_length: Tensor
    length: Tensor
    length_sq: Tensor
    scale: Tensor
    n_dot_l: Tensor
    l_dot_v: Tensor

    @property
    def distance(self) -> Tensor:
        """:math:`|L|`, with :math:`|L|` floored at eps; ``(B, M, P)``."""
        return self.length * self.scale

    @property
    def l_sq(self) -> Tensor:
        r""":math:`|\hat L|^2`: 1, or 0 when the light sits on the point."""
        return self.length_sq * self.inv_length.square()


def _dot3(a: Tensor, b: Tensor) -> Tensor:
    """``a . b`` over the axis of length 3 just before the pixels: ``(..., 3, P)`` tensors (broadcasting) to
    ``(..., P)``, for the per-pixel ``(B, 3, P)`` vectors and the per-light ``(B, M, 3, P)`` ones alike.

    The three products are summed as they are formed (``addcmul``), instead of forming the ``(..., 3, P)``
    product and reducing it: one pass over each plane and no 3-plane temporary, about 2.5x faster on CPU for
    the per-light vectors, the largest tensors of a call. Autograd, the compiler and the ONNX exporter take it
    as they take the plain form.
    """
    ax, ay, az = a.unbind(-2)
    bx, by, bz = b.unbind(-2)
    return torch.addcmul(torch.addcmul(ax * bx, ay, by), az, bz)


def _largest_abs(t: Tensor, dims: tuple[int, ...]) -> Tensor:
    """``max |t|`` over the finite values of ``t`` along ``dims`` (detached), 0 where there are none; 0 for an
    empty ``t`` (no lights, an empty tile), where amax raises.

    NaN and Inf count as 0 (``nan_to_num``, one pass, exported as ``IsNaN``, ``IsInf`` and ``Where``): a
    reduction would otherwise return them, each runtime in its own way (torch's ``amax`` propagates NaN,
    onnxruntime's reductions need not). The branch is on the size, not on values: a traced graph records the reduction,
    which ONNX defines as the lowest float (harmless beside the other operand of the maximum) over an empty set.
    """
    t = t.detach()
    if t.numel() == 0:
        return t.new_zeros([n for d, n in enumerate(t.shape) if d not in dims])
    t = torch.nan_to_num(t, 0.0, 0.0, 0.0)
    return torch.maximum(t.amax(dims), -t.amin(dims))  # two reads, where abs() would also write a copy


def coordinate_scale(position: Tensor, camera: Tensor | None, light_position: Tensor) -> Tensor:
    """The number that every point, the camera and every light of a batch element are divided by before a
    difference of two of them is squared; ``(B, 1, 1)``, detached.

    A squared length overflows float32 from 1.8e19 on. One scale per batch element, from its largest finite
    coordinate, costs per-pixel work only, where a scale per light and pixel would cost a pass over
    ``(B, M, 3, P)``. It is 1 (the same bits as without it) up to coordinates of ``2^60``; above, a difference
    divided by it is at most ``2^61`` and squares finitely, and a light or the camera counts as on the point
    only when it is closer than about ``1e-25`` times the largest coordinate (``docs/tensors.md``, "Numerics").
    NaN and Inf coordinates are left out: they make the pixels they reach NaN, and the others keep the scale
    of the finite coordinates.

    Args:
        position: ``(B, 3, P)`` the surface points.
        camera: ``(B, 3, 1)`` the camera position, or ``None`` for a view direction.
        light_position: ``(B, M, 4)`` the lights (directions too: their ``xyz`` is formed into the same vector).
    """
    largest = torch.maximum(_largest_abs(position, (1, 2)), _largest_abs(light_position[..., :3], (1, 2)))
    if camera is not None:
        largest = torch.maximum(largest, _largest_abs(camera, (1, 2)))
    return overflow_scale(largest, 2.0 ** 60)[:, None, None]


def surface(normal: Tensor, position: Tensor, view: Tensor, *, view_is_direction: bool, two_sided: bool,
            scale: Tensor | None = None) -> Surface:
    """Unit normal and view vectors of each pixel.

    Args:
        normal: ``(B, 3, P)`` any length; normals of length at most eps (machine epsilon of the dtype) count
            as zero (the pixel gets no direct light), as do view vectors that short.
        position: ``(B, 3, P)`` the surface points.
        view: ``(B, 3, 1)`` the camera position, or with ``view_is_direction`` ``(B, 3, 1 or P)`` the
            direction toward the viewer.
        two_sided: flip normals that face away from the viewer, so that both sides of a surface are lit.
        scale: ``(B, 1, 1)`` :func:`coordinate_scale` of the call's points, camera and lights; default 1.

    Returns:
        :class:`Surface`. Normals and view directions are normalised one by one, safe up to the float range
        (:func:`~torchphong._safe_math.safe_normalize`); the points and the camera are divided by ``scale``
        before their difference is formed, as the lights are in :func:`light_geometry`. This runs per tile,
        where the data is in cache: the same passes over the whole image before tiling cost twice as much.
    """
    n = safe_normalize(normal, dim=1)
    if scale is None:
        scale = position.new_ones(1, 1, 1)
    inv_scale = scale.reciprocal()
    scaled = position * inv_scale
    v = safe_normalize(view, dim=1) if view_is_direction else normalize_floored(view * inv_scale - scaled, dim=1)
    n_dot_v = _dot3(n, v).unsqueeze(1)
    flip = None
    if two_sided:
        # A 0/1 flip rather than sign(): sign() would give 0 at N.V = 0 and kill the pixel.
        flip = 1.0 - 2.0 * (n_dot_v < 0).to(n_dot_v.dtype)
        n, n_dot_v = n * flip, n_dot_v * flip
    return Surface(n, v, scaled, n_dot_v, v.square().sum(1, keepdim=True), scale, flip)


def light_geometry(light_position: Tensor, surf: Surface) -> LightGeometry:
    """The unit vector toward each light, its distance and its dot products with N and V.

    Args:
        light_position: ``(B, M, 4)`` homogeneous: ``w = 1`` a point at ``xyz``, ``w = 0`` a direction.
        surf: the pixels, from :func:`surface` given these lights (or more).

    Returns:
        :class:`LightGeometry`. ``L = xyz - w P``: the vector to a point light, or the constant direction,
        without a branch; its length is taken from ``L`` itself, so a light on the point gives ``L = 0``
        exactly rather than a cancellation residue.
    """
    xyz, w = light_position[..., :3, None], light_position[..., 3:, None]  # (B, M, 3, 1), (B, M, 1, 1)
    # Points and lights in units of the surface's scale (1 up to coordinates of 2^60: see coordinate_scale).
    # w P is exact for w in {0, 1}, so the bits are those of the subtraction. (Two ops: an addcmul with two
    # per-light operands runs a slower broadcasting loop, 1.3x the time of the pair on CPU.)
    to_light = xyz * surf.scale.reciprocal()[..., None] - w * surf.position[:, None]
    length_sq = _dot3(to_light, to_light)  # (B, M, 3, P) -> (B, M, P)
    eps = length_floor(to_light.dtype)
    # Flooring the squared length keeps sqrt's derivative finite; the floor passes zero gradient below it.
    length = floor_at(length_sq, eps * eps).sqrt()
    inv_length = length.reciprocal()
    # Dot products of the unnormalised L, scaled after the sum: one (B, M, P) product instead of a (B, M, 3, P)
    # one to normalise L.
    return LightGeometry(
        to_light=to_light,
        inv_length=inv_length,
        length=length,
        length_sq=length_sq,
        scale=surf.scale,
        n_dot_l=_dot3(to_light, surf.normal[:, None]) * inv_length,
        l_dot_v=_dot3(to_light, surf.view[:, None]) * inv_length,
    )


def attenuation(coefficients: Tensor, geometry: LightGeometry, is_point: Tensor) -> Tensor:
    """:math:`1 / (c + l d + q d^2)` for point lights, 1 for directional ones.

    Args:
        coefficients: ``(B, M, 3)`` ``(c, l, q)``.
        geometry: the lights seen from the pixels; :math:`d` is :attr:`LightGeometry.distance`.
        is_point: ``(B, M, 1)`` bool, ``w != 0``.

    Returns:
        ``(B, M, P)``. Directional lights get neutral coefficients per light (not per pixel), so the same
        formula gives exactly 1 for them. Finite for every finite input: the denominator is floored at eps,
        and where it exceeds the float range the attenuation is 0 (its true value is then below ``1 / max``)
        and passes zero gradient. Gradients are finite wherever their true value is in the float range.
    """
    point = is_point.to(geometry.length.dtype)
    big = torch.finfo(point.dtype).max
    c = point * coefficients[..., 0:1] + (1.0 - point)
    # In the units of the coordinate scale s, d = s |L / s|: c + (l s + q s s |L / s|) |L / s|, with l s and
    # q s s per light. Formed from d itself, the distance would overflow past the float range (a light at 3e38
    # in float32), and 0 * inf would make the pixel NaN even for l = q = 0. (l s, then times s: a zero
    # coefficient stays zero where s s would overflow.) For s = 1 these are the bits of c + (l + q d) d.
    lin = ceil_at(point * coefficients[..., 1:2] * geometry.scale, big)
    quad = ceil_at(point * coefficients[..., 2:3] * geometry.scale * geometry.scale, big)
    # Horner's form, c + (l + q d) d: q d^2 would overflow even where it is small (q = 1e-38), and it saves a
    # square. The inner factor is held finite (as are l s and q s s): where the denominator overflows, its
    # gradient is 0, and 0 times an infinite factor would be NaN.
    # (addcmul for the outer step only: with two per-light operands it runs a slower broadcasting loop.)
    denominator = torch.addcmul(c, ceil_at(lin + quad * geometry.length, big), geometry.length)
    return floor_at(denominator, torch.finfo(point.dtype).eps).reciprocal()


def spot_factor(geometry: LightGeometry, direction: Tensor, cos_cutoff: Tensor, exponent: Tensor,
                is_point: Tensor) -> Tensor:
    r"""The spot cone: :math:`\max(0, -\hat L\cdot\hat S)^e` inside the cone (boundary included), 0 outside.

    Args:
        geometry: the lights seen from the pixels.
        direction: ``(B, M, 3)`` the spot axis :math:`S`, any length; zero (a vector that normalises to zero):
            no spot (factor 1), whatever the cutoff and exponent.
        cos_cutoff: ``(B, M)`` cosine of the half-angle; -1 for no cone.
        exponent: ``(B, M)`` ``e >= 0`` (negative values count as 0); :math:`0^0 = 1`.
        is_point: ``(B, M, 1)`` bool: directional lights are never spots (factor 1).

    Returns:
        ``(B, M, P)``.
    """
    s_hat = safe_normalize(direction, dim=-1)
    # 1 for a point light with an axis, 0 for a directional light or a zero axis: one number per light, so that
    # "no spot" costs no per-pixel work. Without it a zero axis gives cos = 0, dark under any exponent or cutoff
    # above 0.
    # The squared length from the three components (_dot3), not a sum over the last axis: with no lights, that
    # axis reduction of an empty tensor keeps its input's shape in onnxruntime 1.31 (node and web).
    axis_sq = _dot3(s_hat[..., None], s_hat[..., None])  # (B, M, 1)
    spot = is_point.to(geometry.length.dtype) * positive_step(axis_sq)
    s_hat = s_hat * spot
    cos_angle = -_dot3(geometry.to_light, s_hat[..., None]) * geometry.inv_length
    e = torch.relu(exponent[..., None]) * spot
    # Lights that are no spot: cutoff -2, so that cos = 0 >= cutoff and 0^0 = 1 leave them unchanged.
    cutoff = spot * cos_cutoff[..., None] - 2.0 * (1.0 - spot)
    positive = positive_step(cos_angle)
    in_cone = safe_pow(cos_angle, e, positive) + (1.0 - positive) * (e == 0).to(e.dtype)
    return in_cone * (1.0 - positive_step(cutoff - cos_angle))  # cos >= cutoff: the boundary is inside


def diffuse_factor(n_dot_l: Tensor) -> Tensor:
    r""":math:`\max(0, \hat L\cdot\hat N)`, ``(B, M, P)``."""
    return torch.relu(n_dot_l)


def reflection_dot_view(geometry: LightGeometry, surf: Surface) -> Tensor:
    r""":math:`\hat R\cdot\hat V` with :math:`\hat R = 2(\hat L\cdot\hat N)\hat N - \hat L`, without forming R.

    :math:`\hat R\cdot\hat V = 2(\hat L\cdot\hat N)(\hat N\cdot\hat V) - \hat L\cdot\hat V`; ``(B, M, P)``.
    """
    return geometry.n_dot_l * (2.0 * surf.n_dot_v) - geometry.l_dot_v


def normal_dot_half(geometry: LightGeometry, surf: Surface) -> Tensor:
    r""":math:`\hat N\cdot\hat H` with :math:`\hat H = (\hat L+\hat V)/|\hat L+\hat V|`, without forming H.

    :math:`|\hat L+\hat V|^2 = |\hat L|^2 + |\hat V|^2 + 2\hat L\cdot\hat V`, floored at eps squared when L and V
    are opposite; ``(B, M, P)``.
    """
    return (geometry.n_dot_l + surf.n_dot_v) * half_scale(geometry, surf)


def half_scale(geometry: LightGeometry, surf: Surface) -> Tensor:
    r""":math:`1/|\hat L+\hat V|`, with the squared length floored at eps squared; ``(B, M, P)``."""
    h_sq = geometry.l_sq + surf.view_sq + 2.0 * geometry.l_dot_v
    eps = torch.finfo(h_sq.dtype).eps
    return torch.rsqrt(floor_at(h_sq, eps * eps))


def specular_gate(n_dot_l: Tensor, dot: Tensor) -> Tensor:
    """1 where the light is in front of the surface and the model's own dot product is positive, else 0.

    The specular term counts only where :math:`\\hat L\\cdot\\hat N > 0` and ``dot`` (R.V, or N.H) ``> 0``, for
    shininess 0 too. A 0/1 factor in the dtype of ``dot``.
    """
    return positive_step(torch.minimum(n_dot_l, dot))


def phong_specular(r_dot_v: Tensor, shininess: Tensor, gate: Tensor) -> Tensor:
    r""":math:`\max(0, \hat R\cdot\hat V)^\alpha` where ``gate`` is 1; ``shininess`` ``(B, 1, P)`` or ``(B, 1, 1)``."""
    return safe_pow(r_dot_v, shininess, gate)


def blinn_phong_specular(n_dot_h: Tensor, shininess: Tensor, gate: Tensor) -> Tensor:
    r""":math:`\max(0, \hat N\cdot\hat H)^\alpha` where ``gate`` is 1."""
    return safe_pow(n_dot_h, shininess, gate)


def fast_lambda(form: str, r_dot_v: Tensor, geometry: LightGeometry, surf: Surface) -> Tensor:
    r"""The :math:`\lambda` of the fast approximation, in one of three forms, ``(B, M, P)``.

    - ``"dot"``: :math:`1 - \hat R\cdot\hat V`.
    - ``"difference"``: :math:`(\hat R-\hat V)\cdot(\hat R-\hat V)/2 = (|\hat R|^2 + |\hat V|^2)/2 - \hat R\cdot\hat V`
      with :math:`|\hat R| = |\hat L|`.
    - ``"cross"``: :math:`(\hat R\times\hat V)\cdot(\hat R\times\hat V)/2
      = (|\hat R|^2|\hat V|^2 - (\hat R\cdot\hat V)^2)/2` by Lagrange's identity.

    All three agree for unit vectors; they differ in how they respond to vectors that are not quite unit.
    """
    if form == "dot":
        return 1.0 - r_dot_v
    if form == "difference":
        return 0.5 * (geometry.l_sq + surf.view_sq) - r_dot_v
    return 0.5 * (geometry.l_sq * surf.view_sq - r_dot_v.square())


def fast_specular(lam: Tensor, shininess: Tensor, squarings: int, gate: Tensor) -> Tensor:
    r""":math:`\max(0, 1 - \beta\lambda)^\gamma` with :math:`\gamma = 2^n`, :math:`\beta = \alpha/\gamma`, by squaring.

    Args:
        lam: ``(B, M, P)`` :math:`\lambda`.
        shininess: :math:`\alpha`, ``(B, 1, P)`` or ``(B, 1, 1)``.
        squarings: ``n``.
        gate: see :func:`specular_gate`.
    """
    return fast_specular_powers(lam, shininess, squarings, gate)[0]


def fast_specular_powers(lam: Tensor, shininess: Tensor, squarings: int,
                         gate: Tensor) -> tuple[Tensor, list[Tensor]]:
    r""":func:`fast_specular` (bit for bit) and the factors of its slope.

    The factors are the clamped base and its squarings before the last, :math:`b, b^2, \dots, b^{\gamma/2}`;
    their product :math:`b^{\gamma-1}` is the derivative of :math:`b^\gamma/\gamma` with respect to the
    unclamped base (for :math:`\gamma = 1`, the one factor is the 0/1 step of the clamp).
    """
    base = 1.0 - shininess * (2.0 ** -squarings) * lam
    # max(0, .) then a floor, so that the squarings end at exp(log_floor) rather than in subnormals.
    # (Bases in (0, floor] become 0 rather than the floor: the same to well below any tolerance.)
    base = zero_below(base, math.exp(log_floor(base.dtype) * 2.0 ** -squarings))
    powers = [base]
    for _ in range(squarings):
        base = base.square()  # square(), not base * base: inlined by a compiler, x * x evaluates x twice
        powers.append(base)
    return base * gate, powers[:-1] if squarings else [positive_step(base)]


class SpecularPartials(NamedTuple):
    r"""A specular factor and its partial derivatives, every field ``(B, M, P)``.

    ``value`` is bit for bit the factor's value function's. ``d_n_dot_l``, ``d_n_dot_v`` and ``d_shininess`` are
    its derivatives with respect to :math:`\hat L\cdot\hat N`, :math:`\hat N\cdot\hat V` and :math:`\alpha`,
    each holding the other two (and :math:`\hat L\cdot\hat V`, :math:`|\hat L|`, :math:`|\hat V|`) fixed;
    ``None`` where not asked for. The slopes are those autograd forms from the same arithmetic: ``max(0, x)``
    and every floor pass slope 1 above and 0 at or below their threshold, and 0/1 gates are constants (below
    the floor ``exp(log_floor)`` that a power is held at, the held value still passes its own slope, where
    autograd passes 0: far below any tolerance).
    """

    value: Tensor
    d_n_dot_l: Tensor | None
    d_n_dot_v: Tensor | None
    d_shininess: Tensor | None


def diffuse_slope(n_dot_l: Tensor) -> Tensor:
    r"""Derivative of :func:`diffuse_factor` with respect to :math:`\hat L\cdot\hat N`: 1 where it is positive,
    else 0; ``(B, M, P)``."""
    return positive_step(n_dot_l)


def power_slope(power: Tensor, exponent: Tensor, floored: Tensor, base: Tensor) -> Tensor:
    """Derivative of :func:`~torchphong._safe_math.safe_pow` with respect to its base, from its parts.

    ``power``, ``floored`` as :func:`~torchphong._safe_math.safe_pow_parts` returns them for ``base``:
    :math:`e\\,b^{e-1}` inside the gate, 0 outside it and where the base is at or under its floor (``1e-19`` in
    float32), finite everywhere (``floored`` is at least the floor).
    """
    return power * exponent / floored * positive_step(base - base_floor(base.dtype))


def _reflection_partials(d_rv: Tensor | None, geometry: LightGeometry, surf: Surface) -> tuple[Tensor | None, ...]:
    r"""Slopes through :math:`\hat R\cdot\hat V = 2(\hat L\cdot\hat N)(\hat N\cdot\hat V) - \hat L\cdot\hat V`:
    from ``d S / d (R.V)`` to ``(d S / d (L.N), d S / d (N.V))``."""
    if d_rv is None:
        return None, None
    return d_rv * (2.0 * surf.n_dot_v), d_rv * (2.0 * geometry.n_dot_l)


# Each specular model is a value function and, beside it, a function giving the same value with its partials.
# Both take ``(geometry, surf, shininess, squarings, lambda_form)``; the partials function also takes
# ``normal`` (form d_n_dot_l and d_n_dot_v) and ``alpha`` (form d_shininess).


def _phong_value(geometry: LightGeometry, surf: Surface, shininess: Tensor, squarings: int,
                 lambda_form: str) -> Tensor:
    r_dot_v = reflection_dot_view(geometry, surf)
    return phong_specular(r_dot_v, shininess, specular_gate(geometry.n_dot_l, r_dot_v))


def _phong_partials(geometry: LightGeometry, surf: Surface, shininess: Tensor, squarings: int, lambda_form: str,
                    normal: bool, alpha: bool) -> SpecularPartials:
    r_dot_v = reflection_dot_view(geometry, surf)
    value, floored, log_base = safe_pow_parts(r_dot_v, shininess, specular_gate(geometry.n_dot_l, r_dot_v))
    d_rv = power_slope(value, shininess, floored, r_dot_v) if normal else None
    return SpecularPartials(value, *_reflection_partials(d_rv, geometry, surf), value * log_base if alpha else None)


def _blinn_phong_value(geometry: LightGeometry, surf: Surface, shininess: Tensor, squarings: int,
                       lambda_form: str) -> Tensor:
    n_dot_h = normal_dot_half(geometry, surf)
    return blinn_phong_specular(n_dot_h, shininess, specular_gate(geometry.n_dot_l, n_dot_h))


def _blinn_phong_partials(geometry: LightGeometry, surf: Surface, shininess: Tensor, squarings: int,
                          lambda_form: str, normal: bool, alpha: bool) -> SpecularPartials:
    # N.H = (L.N + N.V) s with s = 1/|L + V| independent of both: the same slope for the two of them.
    scale = half_scale(geometry, surf)
    n_dot_h = (geometry.n_dot_l + surf.n_dot_v) * scale
    value, floored, log_base = safe_pow_parts(n_dot_h, shininess, specular_gate(geometry.n_dot_l, n_dot_h))
    d_base = power_slope(value, shininess, floored, n_dot_h) * scale if normal else None
    return SpecularPartials(value, d_base, d_base, value * log_base if alpha else None)


def _fast_value(geometry: LightGeometry, surf: Surface, shininess: Tensor, squarings: int,
                lambda_form: str) -> Tensor:
    r_dot_v = reflection_dot_view(geometry, surf)
    gate = specular_gate(geometry.n_dot_l, r_dot_v)
    return fast_specular(fast_lambda(lambda_form, r_dot_v, geometry, surf), shininess, squarings, gate)


def _fast_partials(geometry: LightGeometry, surf: Surface, shininess: Tensor, squarings: int, lambda_form: str,
                   normal: bool, alpha: bool) -> SpecularPartials:
    r_dot_v = reflection_dot_view(geometry, surf)
    gate = specular_gate(geometry.n_dot_l, r_dot_v)
    lam = fast_lambda(lambda_form, r_dot_v, geometry, surf)
    value, factors = fast_specular_powers(lam, shininess, squarings, gate)
    # (1 - alpha lam / g)^g: d/d lam = -alpha b^(g-1), d/d alpha = -lam b^(g-1), b^(g-1) = prod(factors).
    slope = factors[0]
    for f in factors[1:]:
        slope = slope * f
    slope = slope * gate
    d_rv = None
    if normal:
        # d lam / d (R.V): -1 for "dot" and "difference", -R.V for "cross".
        d_lam = slope * shininess
        d_rv = d_lam * r_dot_v if lambda_form == "cross" else d_lam
    return SpecularPartials(value, *_reflection_partials(d_rv, geometry, surf), -(slope * lam) if alpha else None)


class SpecularModel(NamedTuple):
    """One specular model: its value function and its value-with-partials function (see above)."""

    value: Callable[..., Tensor]
    partials: Callable[..., SpecularPartials]


#: The specular models by name, the one table that :func:`specular_factor` and :func:`specular_partials`
#: dispatch on; ``torchphong.MODELS`` is its names.
SPECULAR_MODELS: dict[str, SpecularModel] = {
    "phong": SpecularModel(_phong_value, _phong_partials),
    "blinn-phong": SpecularModel(_blinn_phong_value, _blinn_phong_partials),
    "phong-fast": SpecularModel(_fast_value, _fast_partials),
}


def specular_model(model: str) -> SpecularModel:
    """The entry of :data:`SPECULAR_MODELS` for ``model``; ``ValueError`` for a name it does not hold."""
    entry = SPECULAR_MODELS.get(model)
    if entry is None:
        raise ValueError(f"model: expected one of {', '.join(map(repr, SPECULAR_MODELS))}, got {model!r}")
    return entry


def specular_factor(model: str, squarings: int, lambda_form: str, geometry: LightGeometry, surf: Surface,
                    shininess: Tensor) -> Tensor:
    """The specular factor of ``model`` (a key of :data:`SPECULAR_MODELS`), ``(B, M, P)``.

    ``squarings`` and ``lambda_form`` are read by ``"phong-fast"`` only; ``shininess`` is ``(B, 1, P)`` or
    ``(B, 1, 1)``.
    """
    return specular_model(model).value(geometry, surf, shininess, squarings, lambda_form)


def specular_partials(model: str, squarings: int, lambda_form: str, geometry: LightGeometry, surf: Surface,
                      shininess: Tensor, normal: bool, alpha: bool) -> SpecularPartials:
    """The specular factor of ``model`` with the partial derivatives asked for.

    Args:
        model, squarings, lambda_form, geometry, surf, shininess: as :func:`specular_factor`.
        normal: form ``d_n_dot_l`` and ``d_n_dot_v``.
        alpha: form ``d_shininess``.

    Returns:
        :class:`SpecularPartials`; its ``value`` is :func:`specular_factor`'s, bit for bit.
    """
    return specular_model(model).partials(geometry, surf, shininess, squarings, lambda_form, normal, alpha)
