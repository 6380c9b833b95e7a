r"""The shading kernel: one tile of pixels, every light, summed and combined with the material.

The middle of three layers. :mod:`torchphong.reflection` holds the maths of one light at one pixel;
this module sums it over the lights of a tile and applies the material; ``torchphong/_execution.py`` decides
how a call is cut into tiles, which of these functions run, and how gradients are formed.

- :func:`shade_tile`: the light sums chunk by chunk (``(B, 3, M) @ (B, M, P)`` channel mixing), then
  :func:`combine`, the one formula of the final sum.
- :func:`shade_tile_carrying`: the same, with the derivatives of the light sums with respect to the unit
  normal and to :math:`\alpha` summed over lights as well (:class:`Carried`), from which
  :func:`carried_normal_grad` and :func:`carried_shininess_grad` form the backward with per-pixel work only.
- :func:`fused_tile`: the same image written for inductor, all lights at once, each output channel one sum
  over lights; held equal to :func:`shade_tile` by the tests for every model.

Layout: flat pixels as in :mod:`torchphong.reflection`, ``(b, C, P)`` per pixel, ``(b, C, 1)`` when constant.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from ._safe_math import safe_normalize_vjp
from .reflection import (
    Surface,
    attenuation,
    diffuse_factor,
    diffuse_slope,
    light_geometry,
    specular_factor,
    specular_partials,
    spot_factor,
    surface,
)

__all__ = [
    "KernelOptions",
    "LightSet",
    "PixelInputs",
    "SceneInputs",
    "TileSpec",
    "Carry",
    "LightSums",
    "Carried",
    "light_sums",
    "combine",
    "shade_tile",
    "shade_tile_carrying",
    "fused_tile",
    "carried_normal_grad",
    "carried_shininess_grad",
]


class KernelOptions(NamedTuple):
    """Everything static about a call: the model, and which optional inputs were given.

    ``attenuated``, ``spots`` and ``light_ambient`` say whether the lights have those fields; when they do
    not, the fields hold their neutral defaults and their arithmetic is skipped.
    """

    model: str
    squarings: int
    lambda_form: str
    two_sided: bool
    view_is_direction: bool
    attenuated: bool
    spots: bool
    light_ambient: bool


class LightSet(NamedTuple):
    """The lights with every default resolved: ``(b, M, 4)``, ``(b, M, 3)`` or ``(b, M)`` tensors."""

    position: Tensor
    diffuse: Tensor
    specular: Tensor
    ambient: Tensor
    attenuation: Tensor
    spot_direction: Tensor
    spot_cos_cutoff: Tensor
    spot_exponent: Tensor


class PixelInputs(NamedTuple):
    """Per-pixel inputs in the flat layout ``(b, C, P)``, or ``(b, C, 1)`` when constant over pixels.

    Tiles cut every field along its last axis (unless it is 1). ``view`` is the camera position
    ``(b, 3, 1)`` or the direction toward the viewer; ``mask`` is bool or ``None`` (every pixel shaded).
    ``visibility`` ``(b, M, P)`` or ``None`` (every light visible) is per pixel *and* per light: tiles cut its
    last axis like the other fields, and :func:`light_sums` cuts its axis 1 with the light chunks.
    """

    normal: Tensor
    position: Tensor
    view: Tensor
    ambient: Tensor
    diffuse: Tensor
    specular: Tensor
    emission: Tensor
    shininess: Tensor
    mask: Tensor | None
    visibility: Tensor | None = None


class SceneInputs(NamedTuple):
    """Inputs shared by every pixel: the lights, ``ambient_light`` and ``background`` ``(b, 3, 1)``.

    ``scale`` ``(b, 1, 1)`` (detached) is :func:`~torchphong.reflection.coordinate_scale` of the whole call, so
    that every tile divides its points by the same number.
    """

    lights: LightSet
    ambient_light: Tensor
    background: Tensor
    scale: Tensor


class TileSpec(NamedTuple):
    """How the kernel forms one tile: ``light_chunk`` lights at a time (``None``: all at once), the image or
    the four terms (``split_terms``), and the call's batch size ``batch`` (the outputs' first axis)."""

    light_chunk: int | None
    split_terms: bool
    batch: int


class Carry(NamedTuple):
    r"""Which derivatives :func:`shade_tile_carrying` carries: with respect to the unit normal (``normal``),
    to :math:`\alpha` (``shininess``), and which light sums (ambient, diffuse, specular: ``sums``), those whose
    material requires grad."""

    normal: bool
    shininess: bool
    sums: tuple[bool, bool, bool]

    @property
    def planes(self) -> int:
        """``(P,)`` planes carried per batch element: 9 by component and channel for each of the diffuse and the
        specular light's derivative with respect to the normal, 3 by channel for :math:`\\alpha`, 3 per sum."""
        return 2 * 9 * self.normal + 3 * self.shininess + 3 * sum(self.sums)


class LightSums(NamedTuple):
    """Ambient, diffuse and specular light summed over lights, each ``(B, 3, P)`` (or ``(1, 3, 1)`` zeros)."""

    ambient: Tensor
    diffuse: Tensor
    specular: Tensor


class _Slopes(NamedTuple):
    """One light chunk's scalar slopes ``(B, M, P)`` without the falloff and visibility, and ``to_light``.

    ``diffuse`` and ``specular_n_dot_l`` are the diffuse and specular factors' derivatives with respect to
    :math:`\\hat L\\cdot\\hat N` divided by :math:`|L|` (so that times ``to_light`` they are derivatives with
    respect to N), ``specular_n_dot_v`` with respect to :math:`\\hat N\\cdot\\hat V`, ``shininess`` with respect
    to :math:`\\alpha`; ``None`` where not carried.
    """

    diffuse: Tensor | None
    specular_n_dot_l: Tensor | None
    specular_n_dot_v: Tensor | None
    shininess: Tensor | None
    to_light: Tensor | None  # (B, M, 3, P)


class _Rows(NamedTuple):
    """:class:`_Slopes` mixed with the lights' intensities and summed over lights.

    ``by_diffuse`` and ``by_specular`` ``(B, 9, P)``: the diffuse and specular light's derivatives with respect
    to the (flipped) unit normal, row ``3 j + c`` for component ``j`` and channel ``c``; ``by_n_dot_v`` and
    ``by_shininess`` ``(B, 3, P)`` by channel. ``None`` where not carried.
    """

    by_diffuse: Tensor | None
    by_specular: Tensor | None
    by_n_dot_v: Tensor | None
    by_shininess: Tensor | None


class Carried(NamedTuple):
    """What :func:`shade_tile_carrying` keeps of one tile for the backward, every field ``(B, C, P)``.

    ``sums``: the light sums whose material requires grad (``None`` for the others). ``by_diffuse`` and
    ``by_specular`` ``(B, 9, P)``: the diffuse and specular light's derivatives with respect to the unit normal
    *before* the two-sided flip, through both N.L and N.V, row ``3 j + c`` (component ``j``, channel ``c``);
    ``by_shininess`` ``(B, 3, P)``. ``None`` where not carried.
    """

    sums: LightSums
    by_diffuse: Tensor | None
    by_specular: Tensor | None
    by_shininess: Tensor | None


def _mix(intensity: Tensor, factor: Tensor) -> Tensor:
    """Channel mixing over lights: ``(b, M, 3)`` intensities and ``(B, M, P)`` factors to ``(B, 3, P)``."""
    intensity = intensity.transpose(1, 2)
    if intensity.shape[0] != factor.shape[0]:
        # bmm does not broadcast and matmul's broadcasting is far slower: expand the batch of 1 (a view). The
        # other batch size is the result's, also when it is 0 (an empty batch), which max() would miss.
        batch = factor.shape[0] if intensity.shape[0] == 1 else intensity.shape[0]
        intensity, factor = intensity.expand(batch, -1, -1), factor.expand(batch, -1, -1)
    return torch.bmm(intensity, factor)


def _mix_vectors(intensity: Tensor, factor: Tensor, vector: Tensor) -> Tensor:
    """``sum_m intensity[m, c] factor[m] vector[m, j]``: ``(b, M, 3)``, ``(B, M, P)``, ``(B, M, 3, P)`` to
    ``(B, 9, P)``, row ``3 j + c`` (component-major, so that each component's rows line up with a ``(B, 3, P)``
    colour gradient); one batched product with a block matrix, as :func:`_mix` does for scalars."""
    b, m = intensity.shape[:2]
    eye = torch.eye(3, dtype=intensity.dtype, device=intensity.device)
    blocks = (intensity[:, :, None, None, :] * eye[None, None, :, :, None]).reshape(b, 3 * m, 9)
    planes = factor[:, :, None] * vector
    return _mix(blocks, planes.reshape(planes.shape[0], 3 * m, planes.shape[-1]))


def _falloff(lights: LightSet, geometry, opts: KernelOptions) -> Tensor | None:
    """Attenuation times spot factor ``(B, M, P)``; ``None`` when the lights have neither (it is 1)."""
    is_point = lights.position[..., 3:] != 0
    falloff = None
    if opts.attenuated:
        falloff = attenuation(lights.attenuation, geometry, is_point)
    if opts.spots:
        spot = spot_factor(geometry, lights.spot_direction, lights.spot_cos_cutoff, lights.spot_exponent, is_point)
        falloff = spot if falloff is None else falloff * spot
    return falloff


def _light_factors(lights: LightSet, surf: Surface, shininess: Tensor, opts: KernelOptions,
                   carry: Carry | None) -> tuple[Tensor | None, Tensor, Tensor, _Slopes | None]:
    """``(falloff, diffuse, specular, slopes)`` per light and pixel, ``(B, M, P)``; diffuse and specular include
    the falloff, the slopes (``None`` without ``carry``) do not."""
    geometry = light_geometry(lights.position, surf)
    falloff = _falloff(lights, geometry, opts)
    diffuse = diffuse_factor(geometry.n_dot_l)
    slopes = None
    if carry is None:
        specular = specular_factor(opts.model, opts.squarings, opts.lambda_form, geometry, surf, shininess)
    else:
        parts = specular_partials(opts.model, opts.squarings, opts.lambda_form, geometry, surf, shininess,
                                  normal=carry.normal, alpha=carry.shininess)
        specular = parts.value
        # d(L.N)/dN = L / |L|: the scalar slopes are scaled by 1/|L| here, L itself is mixed in later.
        slopes = _Slopes(
            diffuse=diffuse_slope(geometry.n_dot_l) * geometry.inv_length if carry.normal else None,
            specular_n_dot_l=parts.d_n_dot_l * geometry.inv_length if carry.normal else None,
            specular_n_dot_v=parts.d_n_dot_v,
            shininess=parts.d_shininess,
            to_light=geometry.to_light if carry.normal else None)
    if falloff is not None:
        diffuse, specular = falloff * diffuse, falloff * specular
    return falloff, diffuse, specular, slopes


def _rows(lights: LightSet, slopes: _Slopes, weight: Tensor | None) -> _Rows:
    """One light chunk's :class:`_Rows`; ``weight`` ``(B, M, P)`` is the falloff times the visibility (``None``:
    1), the factor that :class:`_Slopes` leaves out."""

    def weighted(s: Tensor | None) -> Tensor | None:
        return s if s is None or weight is None else s * weight

    def mix(intensity: Tensor, s: Tensor | None) -> Tensor | None:
        return None if s is None else _mix(intensity, weighted(s))

    def mix_vectors(intensity: Tensor, s: Tensor | None) -> Tensor | None:
        return None if s is None else _mix_vectors(intensity, weighted(s), slopes.to_light)

    return _Rows(by_diffuse=mix_vectors(lights.diffuse, slopes.diffuse),
                 by_specular=mix_vectors(lights.specular, slopes.specular_n_dot_l),
                 by_n_dot_v=mix(lights.specular, slopes.specular_n_dot_v),
                 by_shininess=mix(lights.specular, slopes.shininess))


def _add(a: Tensor | None, b: Tensor | None) -> Tensor | None:
    return b if a is None else (a if b is None else a + b)


def light_sums(lights: LightSet, surf: Surface, shininess: Tensor, opts: KernelOptions, light_chunk: int | None,
               visibility: Tensor | None = None, carry: Carry | None = None) -> tuple[LightSums, _Rows | None]:
    """The light summed over lights, chunk by chunk, and (with ``carry``) its derivatives summed the same way.

    ``visibility`` ``(b, M, P)`` scales each light's diffuse and specular factors (not its ambient, which is
    unshadowed as in OpenGL); it is sliced with the chunk, so that only a chunk's planes are ever formed.
    """
    num = lights.position.shape[1]
    size = num if light_chunk is None else light_chunk
    ambient = diffuse = specular = surf.normal.new_zeros(1, 3, 1)
    rows = None if carry is None else _Rows(None, None, None, None)
    for start in [0] if light_chunk is None else range(0, num, light_chunk):
        chunk = lights if light_chunk is None else LightSet(*(t[:, start:start + size] for t in lights))
        falloff, dif, spec, slopes = _light_factors(chunk, surf, shininess, opts, carry)
        vis = None
        if visibility is not None:
            vis = visibility if light_chunk is None else visibility[:, start:start + size]
            dif, spec = dif * vis, spec * vis
        diffuse = diffuse + _mix(chunk.diffuse, dif)
        specular = specular + _mix(chunk.specular, spec)
        if opts.light_ambient:
            # The lights' ambient intensities, attenuated as their direct light is.
            ambient = ambient + (chunk.ambient.sum(1)[..., None] if falloff is None else _mix(chunk.ambient, falloff))
        if slopes is not None:
            weight = falloff if vis is None else (vis if falloff is None else falloff * vis)
            rows = _Rows(*(_add(r, q) for r, q in zip(rows, _rows(chunk, slopes, weight))))
    return LightSums(ambient, diffuse, specular), rows


def _masked(t: Tensor, mask: Tensor | None, fill: Tensor | float) -> Tensor:
    return t if mask is None else torch.where(mask, t, fill)


def _surface(pixels: PixelInputs, scene: SceneInputs, opts: KernelOptions) -> Surface:
    return surface(pixels.normal, pixels.position, pixels.view, view_is_direction=opts.view_is_direction,
                   two_sided=opts.two_sided, scale=scene.scale)


def combine(pixels: PixelInputs, scene: SceneInputs, spec: TileSpec, sums: LightSums) -> tuple[Tensor, ...]:
    """The final sum: the material times the light sums ``(B, 3, P)``, masked; the image ``(B, 3, P)`` (one
    tensor), or with ``spec.split_terms`` the four terms (ambient, diffuse, specular, emission)."""
    shape = (spec.batch, 3, pixels.normal.shape[2])
    terms = (pixels.ambient * (scene.ambient_light + sums.ambient), pixels.diffuse * sums.diffuse,
             pixels.specular * sums.specular, pixels.emission)
    if spec.split_terms:
        return tuple(_masked(t.expand(shape), pixels.mask, 0.0) for t in terms)
    image = (terms[3] + terms[0] + terms[1] + terms[2]).expand(shape)
    return (_masked(image, pixels.mask, scene.background),)


def shade_tile(pixels: PixelInputs, scene: SceneInputs, opts: KernelOptions, spec: TileSpec) -> tuple[Tensor, ...]:
    """Shade one tile, flat ``(b, C, P_tile)`` inputs to :func:`combine`'s ``(B, 3, P_tile)`` outputs."""
    surf = _surface(pixels, scene, opts)
    sums, _ = light_sums(scene.lights, surf, pixels.shininess, opts, spec.light_chunk, pixels.visibility)
    return combine(pixels, scene, spec, sums)


def shade_tile_carrying(pixels: PixelInputs, scene: SceneInputs, opts: KernelOptions, spec: TileSpec,
                        carry: Carry) -> tuple[tuple[Tensor, ...], Carried]:
    """:func:`shade_tile`'s outputs, and what ``carry`` asks to keep for the backward (:class:`Carried`)."""
    surf = _surface(pixels, scene, opts)
    sums, rows = light_sums(scene.lights, surf, pixels.shininess, opts, spec.light_chunk, pixels.visibility,
                            carry)
    outs = combine(pixels, scene, spec, sums)
    shape = (spec.batch, 3, surf.normal.shape[2])
    kept = LightSums(*(t.expand(shape) if keep else None for t, keep in zip(sums, carry.sums)))
    by_diffuse = by_specular = None
    if carry.normal:
        by_diffuse, by_specular = _before_flip(rows, surf)
    return outs, Carried(kept, by_diffuse, by_specular, rows.by_shininess)


def _before_flip(rows: _Rows, surf: Surface) -> tuple[Tensor, Tensor]:
    """The diffuse and specular rows with respect to the unit normal before the flip, from those with respect
    to the flipped unit normal N and to N.V: ``N.V`` is ``N . V``, so its rows join the specular ones along V,
    and the flip (a constant) multiplies both. Backward then needs neither V nor the flip."""
    batch, _, width = rows.by_diffuse.shape
    by_diffuse, by_specular = rows.by_diffuse.view(batch, 3, 3, width), rows.by_specular.view(batch, 3, 3, width)
    by_specular.addcmul_(surf.view[:, :, None], rows.by_n_dot_v[:, None])  # (component, channel)
    if surf.flip is not None:
        flip = surf.flip[:, None]
        by_diffuse.mul_(flip)
        by_specular.mul_(flip)
    return by_diffuse.view(batch, 9, width), by_specular.view(batch, 9, width)


def carried_normal_grad(carried: Carried, g_diffuse: Tensor, g_specular: Tensor, normal: Tensor) -> Tensor:
    """The gradient for the normals as given (any length), from the gradients ``(B, 3, P)`` of the diffuse and
    specular light sums and the rows :func:`shade_tile_carrying` carried; summed to ``normal``'s shape."""
    batch, _, width = g_diffuse.shape
    by_diffuse, by_specular = (r.reshape(batch, 3, 3, width) for r in (carried.by_diffuse, carried.by_specular))
    # Broadcast over the outer axis only: a broadcast inner axis runs a slow loop on CPU.
    g_unit = torch.addcmul(g_diffuse[:, None] * by_diffuse, g_specular[:, None], by_specular).sum(2)
    # Back through the normalisation by hand (per pixel; autograd would rebuild the tile's surface graph).
    return safe_normalize_vjp(normal, g_unit, dim=1).sum_to_size(normal.shape)


def carried_shininess_grad(carried: Carried, g_specular: Tensor, shininess: Tensor) -> Tensor:
    """The gradient for the shininess, from the specular light sum's gradient ``(B, 3, P)``."""
    return (g_specular * carried.by_shininess).sum(1, keepdim=True).sum_to_size(shininess.shape)


def fused_tile(pixels: PixelInputs, scene: SceneInputs, opts: KernelOptions, spec: TileSpec) -> tuple[Tensor, ...]:
    """:func:`shade_tile` in the form inductor fuses best: all lights at once, one channel at a time.

    Each output channel is one sum over lights of ``kd_c i_d f_d + ks_c i_s f_s (+ ka_c i_a f)``: the compiler
    then emits one loop over pixels that computes each per-light factor once, keeps it in registers for the
    three channel sums and writes the output, where a ``(B, 3, M) @ (B, M, P)`` mix would make it store the
    factors or compute them once per channel. The arithmetic is :func:`combine`'s, regrouped.
    """
    surf = _surface(pixels, scene, opts)
    lights = scene.lights
    falloff, dif_f, spec_f, _ = _light_factors(lights, surf, pixels.shininess, opts, None)
    if pixels.visibility is not None:
        # Direct light only: ``falloff`` (the lights' ambient) stays unshadowed.
        dif_f, spec_f = dif_f * pixels.visibility, spec_f * pixels.visibility
    shape = (spec.batch, 1, surf.normal.shape[2])

    def channel(t: Tensor, c: int) -> Tensor:
        return t if t.shape[1] == 1 else t[:, c:c + 1]  # grey constants are (b, 1, 1)

    def light_sum(intensity: Tensor, c: int, factor: Tensor | None) -> Tensor:
        i = intensity[:, :, c, None]  # (b, M, 1)
        return (i if factor is None else i * factor).sum(1, keepdim=True)

    parts = []
    for c in range(3):
        ka, kd, ks, ke = (channel(t, c) for t in (pixels.ambient, pixels.diffuse, pixels.specular, pixels.emission))
        ambient = channel(scene.ambient_light, c)
        if opts.light_ambient:
            ambient = ambient + light_sum(lights.ambient, c, falloff)
        if spec.split_terms:
            terms = (ka * ambient, kd * light_sum(lights.diffuse, c, dif_f), ks * light_sum(lights.specular, c, spec_f),
                     ke)
            parts.append(tuple(_masked(t.expand(shape), pixels.mask, 0.0) for t in terms))
            continue
        total = (kd * (lights.diffuse[:, :, c, None] * dif_f) + ks * (lights.specular[:, :, c, None] * spec_f)).sum(
            1, keepdim=True)
        image = (ke + ka * ambient + total).expand(shape)
        parts.append((_masked(image, pixels.mask, channel(scene.background, c)),))
    return tuple(torch.cat([part[i] for part in parts], dim=1) for i in range(len(parts[0])))
