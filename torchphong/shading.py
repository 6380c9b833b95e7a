r"""Phong, Blinn-Phong and the fast Phong approximation on batched G-buffers.

The model (``shared/phong-reflection-model.txt``), per pixel and per RGB channel, with hats meaning unit
vectors, :math:`\hat V` toward the viewer, :math:`\hat L_m` toward light ``m``,
:math:`\hat R_m = 2(\hat L_m\cdot\hat N)\hat N - \hat L_m` and :math:`f_m` the light's attenuation times its
spot factor:

.. math::

    I = k_e + k_a \big(i_a + \sum_m f_m i_{m,a}\big)
        + \sum_m f_m \big(k_d \max(0, \hat L_m\cdot\hat N)\, i_{m,d} + k_s S_m i_{m,s}\big)

- ``"phong"``: :math:`S = \max(0, \hat R\cdot\hat V)^\alpha`.
- ``"blinn-phong"``: :math:`S = \max(0, \hat N\cdot\hat H)^\alpha`, :math:`\hat H = \mathrm{normalize}(\hat L+\hat V)`.
- ``"phong-fast"``: :math:`S = \max(0, 1 - \beta\lambda)^\gamma`, :math:`\gamma = 2^n` by squaring ``n`` times,
  :math:`\beta = \alpha/\gamma`, and :math:`\lambda = 1 - \hat R\cdot\hat V` (``"dot"``),
  :math:`(\hat R-\hat V)\cdot(\hat R-\hat V)/2` (``"difference"``) or
  :math:`(\hat R\times\hat V)\cdot(\hat R\times\hat V)/2` (``"cross"``).

In every model :math:`S = 0` unless :math:`\hat L\cdot\hat N > 0` and its own dot product (``R.V`` or
``N.H``) is positive, for :math:`\alpha = 0` too.

Layout: images are NCHW, ``(B, C, H, W)``. Internally pixels are flattened to ``(B, C, P)`` with
``P = H * W`` and per-light quantities are ``(B, M, P)``. The eager path works on pixel tiles and light chunks
small enough to stay in cache, so that memory does not grow with ``M``; under autograd it keeps no graph in
forward and recomputes each tile in backward (:class:`_TiledShading`), writing the tile's gradients into
full-size gradients allocated once.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from ._checks import check_same_dtype_device, check_shape, check_tensor, common_batch, compute_dtype
from ._safe_math import floor_at, length_floor, log_floor, safe_normalize, safe_pow, zero_below
from .lights import Lights
from .material import Material, material_to_pixels

__all__ = ["MODELS", "LAMBDA_FORMS", "ShadingTerms", "shade", "shade_terms", "PhongShading"]

MODELS = ("phong", "blinn-phong", "phong-fast")
LAMBDA_FORMS = ("dot", "difference", "cross")
MAX_SQUARINGS = 16

# Work is split into pixel tiles and light chunks so that each per-light intermediate holds at most this many
# elements (512 KiB in float32). Small intermediates stay in cache and are recycled by the allocator, where
# image-sized ones cost a fresh page-faulting allocation per op; memory then no longer grows with B*H*W*M.
_TILE_ELEMENTS = 1 << 17
# On a GPU the cost is kernel launches, not cache misses: tiles there only bound memory (64 MiB per plane).
_TILE_ELEMENTS_GPU = 1 << 24
# The compiled path fuses all per-light work into one loop over pixels: tiles there only bound memory.
_TILE_ELEMENTS_COMPILED = 1 << 24
_LIGHT_CHUNK = 8
_MIN_TILE_PIXELS = 512


class ShadingTerms(NamedTuple):
    """The four terms of the model, each ``(B, 3, H, W)``; their sum is the shaded image.

    ``ambient`` is :math:`k_a (i_a + \\sum_m f_m i_{m,a})`, ``diffuse`` and ``specular`` are the sums over
    lights, ``emission`` is :math:`k_e`. Background pixels (``mask == 0``) are 0 in every term.
    """

    ambient: Tensor
    diffuse: Tensor
    specular: Tensor
    emission: Tensor


def check_options(model: str, squarings: int, lambda_form: str) -> None:
    """Validate the model options; raises ``ValueError`` naming the option."""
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


# ---------------------------------------------------------------------------------------------- the maths
def _light_factors(
    n_aug: Tensor,
    v_aug: Tensor,
    p_aug: Tensor,
    ndv: Tensor,
    vsq: Tensor,
    p: Tensor,
    alpha: Tensor,
    l_pos: Tensor,
    l_att: Tensor | None,
    l_sdir: Tensor | None,
    l_scut: Tensor | None,
    l_sexp: Tensor | None,
    model: str,
    squarings: int,
    lambda_form: str,
) -> tuple[Tensor | None, Tensor, Tensor]:
    """The per-light factors of one chunk of lights over one tile of pixels.

    Args:
        n_aug: ``(B, 4, P)``: unit normal N (zero where the normal was zero) stacked on P.N.
        v_aug: ``(B, 4, P)``: unit view direction V stacked on P.V.
        p_aug: ``(B, 4, P)``: position P stacked on ones (only read by spot lights).
        ndv: ``(B, 1, P)`` N.V. vsq: ``(B, 1, P)`` |V|^2 (1, or 0 for a degenerate view).
        p: ``(B, 3, P)`` positions.
        alpha: ``(B, 1, P)`` or ``(B, 1, 1)`` shininess, >= 0.
        l_*: the chunk's light tensors, ``(B, Mc, 4)``, ``(B, Mc, 3)`` or ``(B, Mc)``; ``None`` for an optional
            field left at its default, whose arithmetic is then skipped.

    Returns:
        ``(f, diffuse, specular)``, each ``(B, Mc, P)``: attenuation times spot factor (``None`` when both are
        at their defaults), and the diffuse and specular factors with ``f`` applied.
    """
    xyz, w = l_pos[..., :3], l_pos[..., 3:4]  # (B, Mc, 3), (B, Mc, 1)
    is_point = w != 0
    # L = xyz - w * P is the vector to a point light (w=1) or the constant direction (w=0), branch-free.
    # Its length is computed from L itself (no cancellation); its dot products with N, V and the spot axis
    # are batched matmuls of per-light rows with per-pixel columns: L.N = [xyz, -w] @ [N; P.N].
    to_light = xyz[..., None] - w[..., None] * p[:, None]  # (B, Mc, 3, P)
    dist_sq = to_light.square().sum(2)  # (B, Mc, P)
    floor = length_floor(p.dtype)
    # Flooring the squared length keeps sqrt's derivative finite; the clamp passes zero gradient below it.
    dist = floor_at(dist_sq, floor * floor).sqrt()
    inv_dist = dist.reciprocal()
    fused = torch.compiler.is_compiling()
    if fused:
        # Under torch.compile the elementwise form fuses into one loop; matmuls would cut it into kernels
        # with (B, Mc, P) intermediates in memory between them.
        l_hat = to_light * inv_dist[:, :, None]
        ndl = (l_hat * n_aug[:, None, :3]).sum(2)
        ldv = (l_hat * v_aug[:, None, :3]).sum(2)
    else:
        rows = torch.cat([xyz, -w], dim=-1)  # (B, Mc, 4)
        ndl = _bmm(rows, n_aug) * inv_dist
        ldv = _bmm(rows, v_aug) * inv_dist

    # f_m = attenuation * spot. Directional lights get neutral coefficients per light (not per pixel), so
    # the per-pixel formulas give exactly 1 for them.
    f = None
    if l_att is not None:
        one, zero = torch.ones_like(w), torch.zeros_like(w)
        c = torch.where(is_point, l_att[..., 0:1], one)
        lin = torch.where(is_point, l_att[..., 1:2], zero)
        quad = torch.where(is_point, l_att[..., 2:3], zero)
        denom = c + lin * dist + quad * dist_sq
        f = floor_at(denom, torch.finfo(dist.dtype).eps).reciprocal()
    if l_sdir is not None:
        s_hat = safe_normalize(l_sdir, dim=-1) * is_point
        if fused:
            cos_spot = -(l_hat * s_hat[..., None]).sum(2)
        else:
            # -L.S = -(xyz.S) + w (P.S) = [w S, -xyz.S] @ [P; 1]
            spot_rows = torch.cat([w * s_hat, -(xyz * s_hat).sum(-1, keepdim=True)], dim=-1)
            cos_spot = _bmm(spot_rows, p_aug) * inv_dist
        exponent = (l_sexp[..., None] if l_sexp is not None else torch.zeros_like(w)).clamp_min(0.0) * is_point
        cutoff = l_scut[..., None] if l_scut is not None else torch.full_like(w, -1.0)
        cutoff = torch.where(is_point, cutoff, torch.full_like(w, -2.0))
        # max(0, cos)^e inside the cone (0^0 = 1), 0 outside it.
        in_cone = safe_pow(cos_spot, exponent, cos_spot > 0) + (cos_spot <= 0) * (exponent == 0)
        spot = in_cone * (cos_spot >= cutoff)
        f = spot if f is None else f * spot

    if model == "blinn-phong" or lambda_form != "dot":
        lsq = dist_sq * inv_dist * inv_dist  # |L_hat|^2: 1, or ~0 when the light sits on the surface point
    if model == "blinn-phong":
        h_sq = lsq + vsq + 2.0 * ldv  # |L + V|^2
        dot = (ndl + ndv) * torch.rsqrt(floor_at(h_sq, torch.finfo(h_sq.dtype).eps ** 2))  # N.H, no H
    else:
        dot = ndl * (2.0 * ndv) - ldv  # R.V = 2 (L.N)(N.V) - L.V, no R
    gate = ((ndl > 0) & (dot > 0)).to(dot.dtype)  # a 0/1 factor: see _safe_math on torch.where

    if model == "phong-fast":
        if lambda_form == "dot":
            lam = 1.0 - dot
        elif lambda_form == "difference":
            lam = 0.5 * (lsq + vsq) - dot  # (R - V).(R - V) / 2 with |R| = |L|
        else:
            lam = 0.5 * (lsq * vsq - dot.square())  # |R x V|^2 / 2 by Lagrange's identity
        base = 1.0 - alpha * (2.0 ** -squarings) * lam
        # max(0, .) then a floor so that the squarings end at exp(log_floor) rather than in subnormals.
        # (Bases in (0, floor] become 0 rather than the floor: the same to well below any tolerance.)
        base = zero_below(base, math.exp(log_floor(base.dtype) * 2.0 ** -squarings))
        for _ in range(squarings):
            base = base.square()  # not base * base: see compiled.py on inlining
        spec_factor = base * gate
    else:
        spec_factor = safe_pow(dot, alpha, gate)

    diffuse_factor = torch.relu(ndl)
    if f is not None:
        diffuse_factor, spec_factor = f * diffuse_factor, f * spec_factor
    return f, diffuse_factor, spec_factor


def _light_sums(n_aug: Tensor, v_aug: Tensor, p_aug: Tensor, ndv: Tensor, vsq: Tensor, p: Tensor, alpha: Tensor,
                l_pos: Tensor, l_dif: Tensor, l_spec: Tensor, l_amb: Tensor | None, *spot_and_att: Tensor | None,
                options: tuple[str, int, str]) -> tuple[Tensor | None, Tensor, Tensor]:
    """Sum one chunk of lights over one tile: ``(ambient, diffuse, specular)``, each ``(B, 3, P)``.

    Without material constants; ambient is ``None`` when the lights have no ambient intensity. ``spot_and_att``
    is ``(attenuation, spot_direction, spot_cos_cutoff, spot_exponent)``; see :func:`_light_factors`.
    """
    f, diffuse_factor, spec_factor = _light_factors(n_aug, v_aug, p_aug, ndv, vsq, p, alpha, l_pos, *spot_and_att,
                                                    *options)
    amb = None
    if l_amb is not None:
        # Channel mixing over the chunk: (B, 3, Mc) @ (B, Mc, P) -> (B, 3, P).
        amb = _mix(l_amb, f) if f is not None else l_amb.sum(1)[..., None]
    return amb, _mix(l_dif, diffuse_factor), _mix(l_spec, spec_factor)


def _mix(intensity: Tensor, factor: Tensor) -> Tensor:
    return _bmm(intensity.transpose(1, 2), factor)


def _bmm(a: Tensor, b: Tensor) -> Tensor:
    """Batched matmul with a batch size of 1 broadcast (``torch.matmul`` broadcasts too, but is far slower)."""
    if a.shape[0] != b.shape[0]:
        batch = max(a.shape[0], b.shape[0])
        a, b = a.expand(batch, *a.shape[1:]), b.expand(batch, *b.shape[1:])
    return torch.bmm(a, b)


class _Flat(NamedTuple):
    """Validated inputs in the flat pixel layout ``(b, C, P)`` or ``(b, C, 1)``, in the compute dtype.

    Optional inputs left at their defaults are ``None``, so that their arithmetic can be skipped.
    """

    n: Tensor
    p: Tensor
    view: Tensor
    view_is_direction: bool
    lights: tuple[Tensor | None, ...]
    ka: Tensor
    kd: Tensor
    ks: Tensor
    ke: Tensor | None
    alpha: Tensor
    ambient_light: Tensor | None
    mask: Tensor | None
    background: Tensor | None
    batch: int
    height: int
    width: int
    out_dtype: torch.dtype


def _prepare(
    normal: Tensor,
    position: Tensor,
    camera_position: Tensor | None,
    lights: Lights,
    material: Material,
    view_direction: Tensor | None,
    ambient_light: Tensor | None,
    mask: Tensor | None,
    background: Tensor | None,
) -> _Flat:
    """Check every input (metadata only, before any arithmetic) and flatten to ``(B, C, P)``."""
    check_tensor(normal, "normal")
    check_shape(normal, "normal", ["B", 3, "H", "W"])
    _, _, height, width = normal.shape
    check_tensor(position, "position")
    check_shape(position, "position", ["B", 3, height, width])
    if not isinstance(lights, Lights):
        raise TypeError(f"lights: expected torchphong.Lights, got {type(lights).__name__}")
    if not isinstance(material, Material):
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
        batches["mask"] = mask.shape[0]
    for name, t in material.tensors():
        if t.dim() == 4:
            batches[name] = t.shape[0]
    check_same_dtype_device(others, "normal", normal.dtype, normal.device)
    batch = common_batch(batches)

    cdt = compute_dtype(normal.dtype)
    pixels = height * width

    def flat(t: Tensor) -> Tensor:
        return t.to(cdt).reshape(t.shape[0], t.shape[1], pixels)

    def opt(t: Tensor | None) -> Tensor | None:
        return None if t is None else t.to(cdt)

    if camera_position is not None:
        view, view_is_direction = camera_position.to(cdt).reshape(-1, 3, 1), False
    else:
        vd = view_direction.to(cdt)
        view = vd.reshape(vd.shape[0], 3, 1) if vd.dim() == 2 else flat(vd)
        view_is_direction = True
    light_tensors = tuple(opt(getattr(lights, f)) for f in (
        "position", "diffuse", "specular", "ambient", "attenuation", "spot_direction", "spot_cos_cutoff",
        "spot_exponent"))
    n = flat(normal)
    ka, kd, ks, alpha = (
        material_to_pixels(getattr(material, name), f"material.{name}", ch, batch, height, width, n).to(cdt)
        for name, ch in (("ambient", 3), ("diffuse", 3), ("specular", 3), ("shininess", 1)))
    ke = None if material.emission is None else material_to_pixels(
        material.emission, "material.emission", 3, batch, height, width, n).to(cdt)
    ia = None if ambient_light is None else ambient_light.to(cdt).reshape(-1, 3, 1)
    bg = None if background is None else background.to(cdt).reshape(-1, 3, 1)
    m = None if mask is None else (mask != 0).reshape(mask.shape[0], 1, pixels)
    return _Flat(n, flat(position), view, view_is_direction, light_tensors, ka, kd, ks, ke, torch.relu(alpha),
                 ia, m, bg, batch, height, width, normal.dtype)


def _shade_tile(
    n: Tensor,
    p: Tensor,
    view: Tensor,
    ka: Tensor,
    kd: Tensor,
    ks: Tensor,
    ke: Tensor | None,
    alpha: Tensor,
    ia: Tensor | None,
    mask: Tensor | None,
    bg: Tensor | None,
    *lights: Tensor | None,
    view_is_direction: bool,
    model: str,
    squarings: int,
    lambda_form: str,
    two_sided: bool,
    light_chunk: int | None,
    split_terms: bool,
    batch: int,
) -> tuple[Tensor, ...]:
    """Shade one tile of pixels, ``(B, C, P_tile)`` in, ``(B, 3, P_tile)`` out.

    Returns the shaded image with the mask applied (one tensor), or with ``split_terms`` the four masked terms.
    """
    n = safe_normalize(n, dim=1)
    v = safe_normalize(view if view_is_direction else view - p, dim=1)
    ndv = (n * v).sum(1, keepdim=True)
    if two_sided:
        # Flip normals facing away from the viewer; sign() would give 0 at N.V = 0 and kill the pixel.
        flip = 1.0 - 2.0 * (ndv < 0).to(ndv.dtype)
        n, ndv = n * flip, ndv * flip
    vsq = v.square().sum(1, keepdim=True)
    options = (model, squarings, lambda_form)
    if torch.compiler.is_compiling():  # the fused form reads N, V and P directly
        return _finish_fused(n, v, p, ndv, vsq, alpha, lights, options, ka, kd, ks, ke, ia, mask, bg, batch,
                             split_terms)
    # Per-pixel columns for the per-light matmuls in _light_sums.
    # Normal, position and view may each have batch size 1 against the others.
    cols = (max(n.shape[0], p.shape[0], v.shape[0]), 3, n.shape[2])
    n_aug = torch.cat([n.expand(cols), (p * n).sum(1, keepdim=True).expand(cols[0], 1, -1)], dim=1)
    v_aug = torch.cat([v.expand(cols), (p * v).sum(1, keepdim=True).expand(cols[0], 1, -1)], dim=1)
    p_aug = torch.cat([p.expand(cols), p.new_ones(1, 1, 1).expand(cols[0], 1, cols[2])], dim=1) \
        if lights[5] is not None else p

    amb = dif = spec = None
    if light_chunk is None:  # all lights at once, unsliced (exported graphs keep M dynamic; M may be 0)
        parts: list[tuple[Tensor | None, ...]] = [lights]
    else:
        parts = [tuple(None if t is None else t[:, start:start + light_chunk] for t in lights)
                 for start in range(0, lights[0].shape[1], light_chunk)]
    for part in parts:
        a, d, s = _light_sums(n_aug, v_aug, p_aug, ndv, vsq, p, alpha, *part, options=options)
        if dif is None:
            amb, dif, spec = a, d, s
        else:
            amb = None if a is None else amb + a
            dif, spec = dif + d, spec + s
    if dif is None:  # M = 0: ambient light and emission only
        dif = spec = n.new_zeros(1, 3, 1)
    return _finish(ka, kd, ks, ke, ia, amb, dif, spec, mask, bg, (batch, 3, n.shape[2]), split_terms)


def _finish_fused(n: Tensor, v: Tensor, p: Tensor, ndv: Tensor, vsq: Tensor, alpha: Tensor,
                  lights: tuple[Tensor | None, ...], options: tuple[str, int, str], ka: Tensor, kd: Tensor,
                  ks: Tensor, ke: Tensor | None, ia: Tensor | None, mask: Tensor | None, bg: Tensor | None,
                  batch: int, split_terms: bool) -> tuple[Tensor, ...]:
    """The compiled form of the light sums and :func:`_finish`: all lights at once, one channel at a time.

    Each output channel is one sum over lights of ``kd_c i_d f_d + ks_c i_s f_s (+ ka_c i_a f)``, with the
    material constants folded in: the compiler then emits one loop over pixels that computes each per-light
    factor once, keeps it in registers for the three channel sums and writes the output, where a
    ``(B, 3, Mc) @ (B, Mc, P)`` mix would make it store the factors or compute them once per channel.
    """
    l_pos, l_dif, l_spec, l_amb, *spot_and_att = lights
    f, dif_f, spec_f = _light_factors(n, v, p, ndv, vsq, p, alpha, l_pos, *spot_and_att, *options)

    def channel(t: Tensor | None, c: int) -> Tensor | None:
        return t if t is None or t.shape[1] == 1 else t[:, c:c + 1]  # grey constants are (b, 1, 1)

    def light_sum(intensity: Tensor, c: int, factor: Tensor | None) -> Tensor:
        i = intensity[:, :, c, None]  # (B, M, 1)
        return (i if factor is None else i * factor).sum(1, keepdim=True)

    shape = (batch, 1, n.shape[2])
    parts = []
    for c in range(3):
        ka_c, kd_c, ks_c = channel(ka, c), channel(kd, c), channel(ks, c)
        if split_terms:
            amb = None if l_amb is None else light_sum(l_amb, c, f)
            parts.append(_finish(ka_c, kd_c, ks_c, channel(ke, c), channel(ia, c), amb, light_sum(l_dif, c, dif_f),
                                 light_sum(l_spec, c, spec_f), mask, None, shape, True))
            continue
        per_light = kd_c * (l_dif[:, :, c, None] * dif_f) + ks_c * (l_spec[:, :, c, None] * spec_f)
        if l_amb is not None and f is not None:
            per_light = per_light + ka_c * (l_amb[:, :, c, None] * f)
        total = per_light.sum(1, keepdim=True)
        amb = channel(ia, c)
        if l_amb is not None and f is None:
            amb = l_amb[:, :, c, None].sum(1, keepdim=True) + (0 if amb is None else amb)
        if amb is not None:
            total = total + ka_c * amb
        parts.append(_output(total, channel(ke, c), mask, channel(bg, c), shape))
    return tuple(torch.cat([part[i] for part in parts], dim=1) for i in range(len(parts[0])))


def _finish(ka: Tensor, kd: Tensor, ks: Tensor, ke: Tensor | None, ia: Tensor | None, amb: Tensor | None,
            dif: Tensor, spec: Tensor, mask: Tensor | None, bg: Tensor | None, shape: tuple[int, int, int],
            split_terms: bool) -> tuple[Tensor, ...]:
    """Apply the material constants and the mask to the light sums (all channels, or one)."""
    if ia is not None and amb is not None:
        amb = ia + amb
    elif ia is not None:
        amb = ia
    if split_terms:
        terms = (kd.new_zeros(shape) if amb is None else (ka * amb).expand(shape), (kd * dif).expand(shape),
                 (ks * spec).expand(shape), kd.new_zeros(shape) if ke is None else ke.expand(shape))
        return tuple(t if mask is None else torch.where(mask, t, 0.0) for t in terms)
    total = kd * dif + ks * spec
    if amb is not None:
        total = total + ka * amb
    return _output(total, ke, mask, bg, shape)


def _output(total: Tensor, ke: Tensor | None, mask: Tensor | None, bg: Tensor | None,
            shape: tuple[int, int, int]) -> tuple[Tensor]:
    """Add emission to the lit sum, broadcast it to ``shape`` and apply the mask and background."""
    if ke is not None:
        total = total + ke
    total = total.expand(shape)
    if mask is not None:
        total = torch.where(mask, total, bg) if bg is not None else torch.where(mask, total, 0.0)
    elif bg is not None:
        total = total + 0 * bg  # background only shows through the mask; keep its gradient defined (zero)
    return (total,)


def _tiling(batch: int, pixels: int, num_lights: int, on_gpu: bool = False,
            compiled: bool = False) -> tuple[int | None, int | None]:
    """``(pixels per tile, lights per chunk)``; ``None`` for all of them in one go.

    ``compiled``: tiles for the compiled path, which takes all lights of a larger tile at once.
    """
    if torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export() or torch.jit.is_tracing():
        # One tile and one chunk: a compiled or exported graph then keeps B, H, W and M dynamic, with no
        # loop unrolled into it (and the compiler fuses the ops itself).
        return None, None
    if compiled:
        tile = _TILE_ELEMENTS_COMPILED // max(batch * num_lights, 1)
        return (None if tile >= pixels else tile), None
    chunk = max(1, min(num_lights, _LIGHT_CHUNK))
    tile = max(_MIN_TILE_PIXELS, (_TILE_ELEMENTS_GPU if on_gpu else _TILE_ELEMENTS) // (batch * chunk))
    return (None if tile >= pixels else tile), (None if chunk >= num_lights else chunk)


def _shade_flat(x: _Flat, model: str, squarings: int, lambda_form: str, two_sided: bool,
                split_terms: bool, tile_fn=None) -> tuple[Tensor, ...]:
    """Shade the flat inputs tile by tile; returns flat ``(B, 3, P)`` outputs (one, or four terms).

    ``tile_fn`` replaces :func:`_shade_tile` (the compiled path passes its compiled version, which takes all
    lights of a larger tile at once).
    """
    pixels = x.height * x.width
    per_pixel = (x.n, x.p, x.view, x.ka, x.kd, x.ks, x.ke, x.alpha, x.ambient_light, x.mask, x.background)
    tile, chunk = _tiling(x.batch, pixels, x.lights[0].shape[1], x.n.device.type != "cpu",
                          compiled=tile_fn is not None)
    options = dict(view_is_direction=x.view_is_direction, model=model, squarings=squarings,
                   lambda_form=lambda_form, two_sided=two_sided, light_chunk=chunk, split_terms=split_terms,
                   batch=x.batch)
    inputs = (*per_pixel, *x.lights)
    tensors = tuple(t for t in inputs if t is not None)
    grads = torch.is_grad_enabled() and any(t.requires_grad for t in tensors)
    # The compiled path's graph is differentiated by AOTAutograd, whose partitioner already recomputes the
    # cheap per-light values instead of saving them; compiled and exported graphs see plain autograd.
    if grads and tile_fn is None and not torch.compiler.is_compiling() and not torch.jit.is_tracing():
        layout = (tuple(t is not None for t in inputs), tile, pixels, options)
        return _TiledShading.apply(layout, *tensors)
    return _shade_tiles(inputs, tile, pixels, tile_fn or _shade_tile, options)


_PER_PIXEL_INPUTS = 11  # the leading entries of a tile's inputs, sliced along pixels (unless of size 1)


def _sliced(position: int, t: Tensor | None) -> bool:
    """Whether the tile input at ``position`` is cut into tiles (per-pixel), rather than passed whole."""
    return t is not None and position < _PER_PIXEL_INPUTS and t.shape[-1] != 1


def _tile_inputs(inputs: tuple[Tensor | None, ...], start: int, stop: int) -> tuple[Tensor | None, ...]:
    return tuple(t[..., start:stop] if _sliced(i, t) else t for i, t in enumerate(inputs))


def _spans(pixels: int, tile: int | None) -> list[tuple[int, int]]:
    return [(s, min(s + tile, pixels)) for s in range(0, pixels, tile)] if tile else [(0, pixels)]


def _shade_tiles(inputs: tuple[Tensor | None, ...], tile: int | None, pixels: int, tile_fn,
                 options: dict) -> tuple[Tensor, ...]:
    """Run ``tile_fn`` over the tiles, writing each into preallocated outputs (a single tile is returned as is)."""
    spans = _spans(pixels, tile)
    if len(spans) == 1:
        return tile_fn(*inputs, **options)
    outs: tuple[Tensor, ...] = ()
    for start, stop in spans:
        part = tile_fn(*_tile_inputs(inputs, start, stop), **options)
        if not outs:
            outs = tuple(t.new_empty(t.shape[0], 3, pixels) for t in part)
        for out, t in zip(outs, part):
            out[..., start:stop].copy_(t)
    return outs


class _TiledShading(torch.autograd.Function):
    """The eager path under autograd: tiles shaded without a graph, then differentiated one by one in backward.

    Forward keeps only its inputs (the user's tensors, or views of them). Backward recomputes each tile with
    autograd on, takes that tile's gradients and writes them into full-size gradients allocated once, so that
    memory holds one tile's graph at a time and does not grow with the number of lights. First-order only.
    """

    @staticmethod
    def forward(ctx, layout, *tensors: Tensor) -> tuple[Tensor, ...]:  # type: ignore[override]
        present, tile, pixels, options = layout
        it = iter(tensors)
        inputs = tuple(next(it) if given else None for given in present)
        ctx.layout = layout
        ctx.save_for_backward(*tensors)
        with torch.no_grad():
            return _shade_tiles(inputs, tile, pixels, _shade_tile, options)

    @staticmethod
    @once_differentiable
    def backward(ctx, *grad_outputs: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        present, tile, pixels, options = ctx.layout
        tensors = ctx.saved_tensors
        needs = ctx.needs_input_grad[1:]
        slot = [i for i, given in enumerate(present) if given]  # input position of each saved tensor
        sliced = [_sliced(slot[k], t) for k, t in enumerate(tensors)]
        # Per-pixel gradients are written tile by tile; the others (lights, constants) summed over tiles.
        grads = [None if not need else (torch.empty_like(t) if cut else torch.zeros_like(t))
                 for t, need, cut in zip(tensors, needs, sliced)]
        for start, stop in _spans(pixels, tile):
            args: list[Tensor | None] = [None] * len(present)
            leaves = []
            for k, t in enumerate(tensors):
                piece = t[..., start:stop] if sliced[k] else t
                if needs[k]:
                    piece = piece.detach().requires_grad_()
                    leaves.append(k)
                args[slot[k]] = piece
            with torch.enable_grad():
                outs = _shade_tile(*args, **options)
            pairs = [(o, g[..., start:stop]) for o, g in zip(outs, grad_outputs) if o.requires_grad]
            tile_grads = [None] * len(leaves)
            if pairs:
                tile_grads = torch.autograd.grad([o for o, _ in pairs], [args[slot[k]] for k in leaves],
                                                 [g for _, g in pairs], allow_unused=True)
            for k, g in zip(leaves, tile_grads):
                if sliced[k] and g is not None:
                    grads[k][..., start:stop].copy_(g)
                elif sliced[k]:
                    grads[k][..., start:stop].zero_()
                elif g is not None:
                    grads[k] += g
        return (None, *grads)


def _to_image(t: Tensor, x: _Flat) -> Tensor:
    return t.reshape(x.batch, 3, x.height, x.width).to(x.out_dtype)


def shade_terms(
    normal: Tensor,
    position: Tensor,
    camera_position: Tensor | None,
    lights: Lights,
    material: Material,
    *,
    view_direction: Tensor | None = None,
    ambient_light: Tensor | None = None,
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    two_sided: bool = False,
    mask: Tensor | None = None,
) -> ShadingTerms:
    """The ambient, diffuse, specular and emission terms separately; see :func:`shade` for the arguments.

    Returns:
        :class:`ShadingTerms`, each field ``(B, 3, H, W)`` in the dtype of ``normal``, 0 on background pixels.
        ``sum(terms)`` equals :func:`shade` on foreground pixels.

    Example:
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        >>> lights = Lights.directional(torch.tensor([[[0.0, 1.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> terms = shade_terms(n, torch.zeros(1, 3, 1, 1), torch.tensor([0.0, 0.0, 5.0]), lights,
        ...                     Material(0.0, 1.0, 0.0, 1.0))
        >>> round(float(terms.diffuse[0, 0, 0, 0]), 4)  # cos(45 deg)
        0.7071
    """
    check_options(model, squarings, lambda_form)
    x = _prepare(normal, position, camera_position, lights, material, view_direction, ambient_light, mask, None)
    terms = _shade_flat(x, model, squarings, lambda_form, two_sided, split_terms=True)
    return ShadingTerms(*(_to_image(t, x) for t in terms))


def shade(
    normal: Tensor,
    position: Tensor,
    camera_position: Tensor | None,
    lights: Lights,
    material: Material,
    *,
    view_direction: Tensor | None = None,
    ambient_light: Tensor | None = None,
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    two_sided: bool = False,
    mask: Tensor | None = None,
    background: Tensor | None = None,
) -> Tensor:
    r"""Shade a batched G-buffer with the Phong reflection model.

    All positions and directions are in one world frame (lights, camera and G-buffer alike). See the README's
    "Layouts and broadcasting" for the rules every argument follows; in short, any batch size may be 1.

    Args:
        normal: ``(B, 3, H, W)`` surface normals, any length (normalised inside; zero-length normals get only
            ambient and emission).
        position: ``(B, 3, H, W)`` surface points.
        camera_position: ``(B, 3)`` or ``(3,)`` the eye; ``None`` when ``view_direction`` is given.
        lights: :class:`~torchphong.Lights` with ``M >= 0`` lights.
        material: :class:`~torchphong.Material`; fields broadcast to ``(B, 3, H, W)`` (shininess ``(B, 1, H, W)``).
        view_direction: ``(B, 3)`` or ``(B, 3, H, W)`` toward the viewer (orthographic / infinite viewer).
        ambient_light: ``(B, 3)`` or ``(3,)`` global ambient intensity :math:`i_a`; default 0.
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        squarings: ``n`` in 0..16 for ``"phong-fast"``: :math:`\gamma = 2^n`.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"`` for ``"phong-fast"``.
        two_sided: flip normals that face away from the viewer.
        mask: ``(B, 1, H, W)`` bool or 0/1; 0 marks background pixels, which get ``background`` and exactly zero
            gradient.
        background: ``(3,)`` or ``(B, 3)`` colour of background pixels; default 0.

    Returns:
        ``(B, 3, H, W)`` linear radiance, not clamped, in the dtype of ``normal`` (float16 and bfloat16 are
        computed in float32). Differentiable once: the backward recomputes tile by tile and is not itself
        differentiable (no double backward).

    Example:
        >>> normal = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1).expand(1, 3, 2, 2)
        >>> position = torch.zeros(1, 3, 2, 2)
        >>> lights = Lights.point(torch.tensor([[[0.0, 0.0, 2.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> image = shade(normal, position, torch.tensor([0.0, 0.0, 2.0]), lights, Material(0.1, 0.5, 0.5, 8.0))
        >>> image.shape, round(float(image[0, 0, 0, 0]), 4)
        (torch.Size([1, 3, 2, 2]), 1.0)
    """
    check_options(model, squarings, lambda_form)
    x = _prepare(normal, position, camera_position, lights, material, view_direction, ambient_light, mask,
                 background)
    (image,) = _shade_flat(x, model, squarings, lambda_form, two_sided, split_terms=False)
    return _to_image(image, x)


class PhongShading(nn.Module):
    r"""``nn.Module`` form of :func:`shade`; it stores the model options only.

    Args:
        model: ``"phong"``, ``"blinn-phong"`` or ``"phong-fast"``.
        squarings: ``n`` for ``"phong-fast"`` (:math:`\gamma = 2^n`), 0..16.
        lambda_form: ``"dot"``, ``"difference"`` or ``"cross"``.
        two_sided: flip normals that face away from the viewer.

    Example:
        >>> layer = PhongShading(model="blinn-phong")
        >>> n = torch.tensor([0.0, 0.0, 1.0]).view(1, 3, 1, 1)
        >>> lights = Lights.directional(torch.tensor([[[0.0, 0.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> layer(n, torch.zeros(1, 3, 1, 1), torch.tensor([0.0, 0.0, 1.0]), lights,
        ...       Material(0.0, 0.5, 0.5, 10.0)).flatten()
        tensor([1., 1., 1.])
    """

    def __init__(self, model: str = "phong", squarings: int = 3, lambda_form: str = "dot",
                 two_sided: bool = False) -> None:
        super().__init__()
        check_options(model, squarings, lambda_form)
        self.model = model
        self.squarings = squarings
        self.lambda_form = lambda_form
        self.two_sided = two_sided

    def forward(
        self,
        normal: Tensor,
        position: Tensor,
        camera_position: Tensor | None,
        lights: Lights,
        material: Material,
        *,
        view_direction: Tensor | None = None,
        ambient_light: Tensor | None = None,
        mask: Tensor | None = None,
        background: Tensor | None = None,
    ) -> Tensor:
        return shade(normal, position, camera_position, lights, material, view_direction=view_direction,
                     ambient_light=ambient_light, model=self.model, squarings=self.squarings,
                     lambda_form=self.lambda_form, two_sided=self.two_sided, mask=mask, background=background)

    def extra_repr(self) -> str:
        extra = f", squarings={self.squarings}, lambda_form={self.lambda_form!r}" if self.model == "phong-fast" else ""
        return f"model={self.model!r}{extra}, two_sided={self.two_sided}"
