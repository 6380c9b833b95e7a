"""How a shading call is executed: the per-tile kernel and the strategies that run it.

The maths is in :mod:`torchphong.reflection`; this module only decides how pixels and lights are cut into
pieces and how gradients are formed. :func:`choose_plan` is the one place that decides, from the entry
point's explicit request (``compiled``) and from whether the call is being traced (compiled by
``torch.compile``, exported to ONNX, traced by ``torch.jit``):

- **one pass**: every pixel and every light at once under plain autograd. Traced and exported graphs get it,
  so that they keep ``B``, ``H``, ``W`` and ``M`` dynamic with nothing unrolled, and so do calls under
  ``torch.func`` transforms; it is also what the recomputing backward differentiates when a second derivative
  is asked for.
- **tiles**: pixel tiles and light chunks small enough that every per-light intermediate stays in cache
  (``_TILE_ELEMENTS``), so that memory does not grow with ``B * H * W * M``. Without autograd the tiles are
  written into a preallocated output.
- **tiles with a recomputing backward** (:class:`_TiledShading`): under autograd, forward keeps no graph;
  backward recomputes one tile at a time and writes its gradients into full-size buffers, so memory stays
  flat in ``M``. With ``create_graph=True`` it differentiates one pass instead, so second derivatives are
  exact.
- **tiles carrying Jacobians** (``Plan.jacobians``, the same :class:`_TiledShading`): when everything that
  requires grad is per pixel and reaches the light through N only (normals, materials, shininess), forward
  also sums over lights the derivatives of the light with respect to N, N.V and alpha
  (:mod:`torchphong.reflection_partials`), per pixel, so flat in ``M``; backward is then per-pixel arithmetic.
- **compiled**: the kernel compiled by inductor in its fused form (``Plan.fused``): all lights of a large
  tile at once, each output channel one sum over lights with the material constants folded in.
"""

from __future__ import annotations

import contextlib
import os
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from typing import NamedTuple, TypeVar

import torch
from torch import Tensor
from torch.utils import _pytree as pytree

from ._safe_math import safe_normalize_vjp
from .reflection import Surface, attenuation, diffuse_factor, light_geometry, specular_factor, spot_factor, surface
from .reflection_partials import diffuse_slope, specular_partials

# Work is split into pixel tiles and light chunks so that each per-light intermediate holds at most this many
# elements (512 KiB in float32). Small intermediates stay in cache and are recycled by the allocator, where
# image-sized ones cost a fresh page-faulting allocation per op; memory then no longer grows with B*H*W*M.
_TILE_ELEMENTS = 1 << 17
# On a GPU the cost is kernel launches, not cache misses: tiles there only bound memory (64 MiB per plane).
_TILE_ELEMENTS_GPU = 1 << 24
# The compiled path fuses all per-light work into one loop over pixels: tiles there only bound memory.
_TILE_ELEMENTS_COMPILED = 1 << 24
_LIGHT_CHUNK = 8
# The most memory the forward pass may fill with carried Jacobians and light sums (30 rows per pixel at most;
# normals and one material map at B=4, 512x512, float32: 21 rows, 84 MiB); above it, backward recomputes the
# tiles instead.
_CARRY_BYTES = 1 << 28
_MIN_TILE_PIXELS = 512


class ShadingOptions(NamedTuple):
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
    last axis like the other fields, and :func:`_light_sums` cuts its axis 1 with the light chunks.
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


class Jacobians(NamedTuple):
    r"""Which per-pixel derivatives a forward pass carries for its backward (:func:`choose_plan` decides).

    The carried rows, each ``(B, 3, P)`` over colour channels: with ``normal``, the diffuse and the specular
    light with respect to each component of the unit normal before the two-sided flip, through
    :math:`\hat L\cdot\hat N` and (specular) :math:`\hat N\cdot\hat V` (``3 x 3`` rows each); with
    ``shininess``, the specular light with respect to :math:`\alpha` (3 rows). ``sums`` says which light sums
    (ambient, diffuse, specular) are carried: those whose material requires grad.
    """

    normal: bool
    shininess: bool
    sums: tuple[bool, bool, bool]

    @property
    def rows(self) -> int:
        return 18 * self.normal + 3 * self.shininess


class Plan(NamedTuple):
    """How to cut one call: pixels per tile and lights per chunk (``None``: all at once), the kernel form, and
    the derivatives the forward pass carries (``None``: backward recomputes the tiles)."""

    tile: int | None
    light_chunk: int | None
    fused: bool
    split_terms: bool
    batch: int
    jacobians: Jacobians | None = None


# ---------------------------------------------------------------------------------------------- the kernel
def _mix(intensity: Tensor, factor: Tensor) -> Tensor:
    """Channel mixing over lights: ``(b, M, 3)`` intensities and ``(B, M, P)`` factors to ``(B, 3, P)``."""
    intensity = intensity.transpose(1, 2)
    if intensity.shape[0] != factor.shape[0]:
        # bmm does not broadcast and matmul's broadcasting is far slower: expand the batch of 1 (a view). The
        # other batch size is the result's, also when it is 0 (an empty batch), which max() would miss.
        batch = factor.shape[0] if intensity.shape[0] == 1 else intensity.shape[0]
        intensity, factor = intensity.expand(batch, -1, -1), factor.expand(batch, -1, -1)
    return torch.bmm(intensity, factor)


def _light_factors(lights: LightSet, surf: Surface, shininess: Tensor, opts: ShadingOptions,
                   jacobians: Jacobians | None = None) -> tuple[Tensor | None, Tensor, Tensor, list[Tensor]]:
    """``(falloff, diffuse, specular, slopes)`` per light and pixel, ``(B, M, P)``; diffuse and specular include
    the falloff.

    ``falloff`` (attenuation times spot factor) is ``None`` when the lights have neither, i.e. it is 1.
    ``slopes`` are the derivatives that ``jacobians`` asks for, without the falloff, as
    :func:`_jacobian_rows` takes them (empty without ``jacobians``).
    """
    geometry = light_geometry(lights.position, surf)
    is_point = lights.position[..., 3:] != 0
    falloff = None
    if opts.attenuated:
        falloff = attenuation(lights.attenuation, geometry, is_point)
    if opts.spots:
        spot = spot_factor(geometry, lights.spot_direction, lights.spot_cos_cutoff, lights.spot_exponent,
                           is_point)
        falloff = spot if falloff is None else falloff * spot
    diffuse = diffuse_factor(geometry.n_dot_l)
    slopes: list[Tensor] = []
    if jacobians is None:
        specular = specular_factor(opts.model, opts.squarings, opts.lambda_form, geometry, surf, shininess)
    else:
        parts = specular_partials(opts.model, opts.squarings, opts.lambda_form, geometry, surf, shininess,
                                  normal=jacobians.normal, alpha=jacobians.shininess)
        specular = parts.value
        if jacobians.normal:
            # d(L.N)/dN = L / |L|: the scalar slopes are scaled by 1/|L| here, L itself is mixed in later.
            slopes += [diffuse_slope(geometry.n_dot_l) * geometry.inv_length, parts.d_n_dot_l * geometry.inv_length,
                       parts.d_n_dot_v, geometry.to_light]
        if jacobians.shininess:
            slopes.append(parts.d_shininess)
    if falloff is not None:
        diffuse, specular = falloff * diffuse, falloff * specular
    return falloff, diffuse, specular, slopes


def _mix_vectors(intensity: Tensor, factor: Tensor, vector: Tensor) -> Tensor:
    """``sum_m intensity[m, c] factor[m] vector[m, j]``: ``(b, M, 3)``, ``(B, M, P)``, ``(B, M, 3, P)`` to
    ``(B, 9, P)``, row ``3 j + c`` (component-major, so that each component's rows line up with a ``(B, 3, P)``
    colour gradient); one batched product with a block matrix, as :func:`_mix` does for scalars."""
    b, m = intensity.shape[:2]
    eye = torch.eye(3, dtype=intensity.dtype, device=intensity.device)
    blocks = (intensity[:, :, None, None, :] * eye[None, None, :, :, None]).reshape(b, 3 * m, 9)
    planes = factor[:, :, None] * vector
    return _mix(blocks, planes.reshape(planes.shape[0], 3 * m, planes.shape[-1]))


def _jacobian_rows(lights: LightSet, slopes: list[Tensor], weight: Tensor | None,
                   jacobians: Jacobians) -> list[Tensor]:
    """One light chunk's rows of :class:`Jacobians`, ``(B, 9 or 3, P)`` each; ``weight`` ``(B, M, P)`` is the
    falloff times the visibility (``None``: 1), the factor that the slopes of :func:`_light_factors` leave out."""
    if weight is not None:
        slopes = [s if s.dim() == 4 else s * weight for s in slopes]
    rows = []
    if jacobians.normal:
        diffuse, specular, n_dot_v, to_light = slopes[:4]
        rows += [_mix_vectors(lights.diffuse, diffuse, to_light), _mix_vectors(lights.specular, specular, to_light),
                 _mix(lights.specular, n_dot_v)]
    if jacobians.shininess:
        rows.append(_mix(lights.specular, slopes[-1]))
    return rows


def _light_sums(lights: LightSet, surf: Surface, shininess: Tensor, opts: ShadingOptions,
                light_chunk: int | None, visibility: Tensor | None = None,
                jacobians: Jacobians | None = None) -> tuple[Tensor, Tensor, Tensor, list[Tensor]]:
    """Ambient, diffuse and specular light summed over lights, each ``(B, 3, P)``, chunk by chunk, and the
    rows of ``jacobians`` summed the same way (a list of ``(B, 9 or 3, P)``; empty when there are none).

    ``visibility`` ``(b, M, P)`` scales each light's diffuse and specular factors (not its ambient, which is
    unshadowed as in OpenGL); it is sliced with the chunk, so that only a chunk's planes are ever formed.
    """
    num = lights.position.shape[1]
    starts = [0] if light_chunk is None else list(range(0, num, light_chunk))
    size = num if light_chunk is None else light_chunk
    ambient = diffuse = specular = surf.normal.new_zeros(1, 3, 1)
    rows: list[Tensor] = []
    for start in starts:
        chunk = lights if light_chunk is None else LightSet(*(t[:, start:start + size] for t in lights))
        falloff, dif, spec, slopes = _light_factors(chunk, surf, shininess, opts, jacobians)
        vis = None
        if visibility is not None:
            vis = visibility if light_chunk is None else visibility[:, start:start + size]
            dif, spec = dif * vis, spec * vis
        diffuse = diffuse + _mix(chunk.diffuse, dif)
        specular = specular + _mix(chunk.specular, spec)
        if opts.light_ambient:
            # The lights' ambient intensities, attenuated as their direct light is.
            ambient = ambient + (chunk.ambient.sum(1)[..., None] if falloff is None else _mix(chunk.ambient, falloff))
        if slopes:
            weight = falloff if vis is None else (vis if falloff is None else falloff * vis)
            part = _jacobian_rows(chunk, slopes, weight, jacobians)
            rows = part if not rows else [r + q for r, q in zip(rows, part)]
    return ambient, diffuse, specular, rows


def _masked(t: Tensor, mask: Tensor | None, fill: Tensor | float) -> Tensor:
    return t if mask is None else torch.where(mask, t, fill)


def shade_tile(pixels: PixelInputs, scene: SceneInputs, opts: ShadingOptions, plan: Plan) -> tuple[Tensor, ...]:
    """Shade one tile, flat ``(b, C, P_tile)`` inputs to ``(B, 3, P_tile)`` outputs.

    Returns the image with the mask applied (one tensor), or with ``plan.split_terms`` the four masked terms.
    """
    surf = _surface(pixels, scene, opts)
    if plan.fused:
        return _fused_output(pixels, scene, surf, opts, plan)
    ambient, diffuse, specular, rows = _light_sums(scene.lights, surf, pixels.shininess, opts, plan.light_chunk,
                                                   pixels.visibility, plan.jacobians)
    outs = _combine(pixels, scene, plan, ambient, diffuse, specular)
    if plan.jacobians is None:
        return outs
    # Carried for the backward (see _TiledShading): the light sums the material gradients need, then the
    # Jacobian rows.
    shape = (plan.batch, 3, surf.normal.shape[2])
    sums = [t.expand(shape) for t, kept in zip((ambient, diffuse, specular), plan.jacobians.sums) if kept]
    if plan.jacobians.normal:
        rows = [*_unit_normal_rows(rows[:3], surf), *rows[3:]]
    return (*outs, *sums, *rows)


def _unit_normal_rows(rows: list[Tensor], surf: Surface) -> list[Tensor]:
    """The diffuse and specular rows with respect to the unit normal before the flip, from those with respect
    to the flipped unit normal N and to N.V: ``N.V`` is ``N . V``, so its rows join the specular ones along V,
    and the flip (a constant) multiplies both. Backward then needs neither V nor the flip."""
    by_diffuse, by_specular, by_n_dot_v = rows
    batch, _, width = by_diffuse.shape
    by_diffuse, by_specular = by_diffuse.view(batch, 3, 3, width), by_specular.view(batch, 3, 3, width)
    by_specular.addcmul_(surf.view[:, :, None], by_n_dot_v[:, None])  # (component, channel)
    if surf.flip is not None:
        flip = surf.flip[:, None]
        by_diffuse.mul_(flip)
        by_specular.mul_(flip)
    return [by_diffuse.view(batch, 9, width), by_specular.view(batch, 9, width)]


def _surface(pixels: PixelInputs, scene: SceneInputs, opts: ShadingOptions) -> Surface:
    return surface(pixels.normal, pixels.position, pixels.view, view_is_direction=opts.view_is_direction,
                   two_sided=opts.two_sided, scale=scene.scale)


def _combine(pixels: PixelInputs, scene: SceneInputs, plan: Plan, ambient: Tensor, diffuse: Tensor,
             specular: Tensor) -> tuple[Tensor, ...]:
    """The material times the light sums ``(B, 3, P)``, masked: the image, or with ``plan.split_terms`` the
    four terms."""
    shape = (plan.batch, 3, pixels.normal.shape[2])
    terms = (pixels.ambient * (scene.ambient_light + ambient), pixels.diffuse * diffuse,
             pixels.specular * specular, pixels.emission)
    if plan.split_terms:
        return tuple(_masked(t.expand(shape), pixels.mask, 0.0) for t in terms)
    image = (terms[3] + terms[0] + terms[1] + terms[2]).expand(shape)
    return (_masked(image, pixels.mask, scene.background),)


def _fused_output(pixels: PixelInputs, scene: SceneInputs, surf: Surface, opts: ShadingOptions,
                  plan: Plan) -> tuple[Tensor, ...]:
    """The compiled form of the light sums and the material: all lights at once, one channel at a time.

    Each output channel is one sum over lights of ``kd_c i_d f_d + ks_c i_s f_s (+ ka_c i_a f)``: the compiler
    then emits one loop over pixels that computes each per-light factor once, keeps it in registers for the
    three channel sums and writes the output, where a ``(B, 3, M) @ (B, M, P)`` mix would make it store the
    factors or compute them once per channel.
    """
    lights = scene.lights
    falloff, dif_f, spec_f, _ = _light_factors(lights, surf, pixels.shininess, opts)
    if pixels.visibility is not None:
        # Direct light only: ``falloff`` (the lights' ambient) stays unshadowed.
        dif_f, spec_f = dif_f * pixels.visibility, spec_f * pixels.visibility
    shape = (plan.batch, 1, surf.normal.shape[2])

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
        if plan.split_terms:
            terms = (ka * ambient, kd * light_sum(lights.diffuse, c, dif_f), ks * light_sum(lights.specular, c, spec_f),
                     ke)
            parts.append(tuple(_masked(t.expand(shape), pixels.mask, 0.0) for t in terms))
            continue
        total = (kd * (lights.diffuse[:, :, c, None] * dif_f) + ks * (lights.specular[:, :, c, None] * spec_f)).sum(
            1, keepdim=True)
        image = (ke + ka * ambient + total).expand(shape)
        parts.append((_masked(image, pixels.mask, channel(scene.background, c)),))
    return tuple(torch.cat([part[i] for part in parts], dim=1) for i in range(len(parts[0])))


# ---------------------------------------------------------------------------------------------- tile workers
# On CPU, tiles run on a pool of worker threads, each with one intra-op thread, rather than one after another
# with every op parallelised over torch's threads. A parallel op waits at its end for all of torch's threads;
# when another process holds a core, each such wait can cost a scheduler time slice (milliseconds), and a
# shading call runs thousands of ops: shared with a neighbour, the call became 75x to 146x slower. Workers
# that each take whole tiles only wait once, at the end of the call, and tiles are as large as before (each op
# covers ~1e5 elements, so the GIL is rarely contended).
_T = TypeVar("_T")
# One pool per thread count, so that threads at different counts share none and alternating counts rebuild
# nothing; the least recently used is shut down beyond _MAX_POOLS. Work is submitted under the lock: a pool
# is shut down only under it too, and a shut-down pool still runs what was queued before.
_MAX_POOLS = 4
_pools: dict[int, ThreadPoolExecutor] = {}
_pool_lock = threading.Lock()
_worker = threading.local()


def _init_worker(ready: threading.Barrier) -> None:
    # A thread takes its count from torch's process-wide default at its first parallel op, over a count set
    # before it: read the count first, so that the 1 set next holds once the caller restores the default.
    torch.get_num_threads()
    torch.set_num_threads(1)  # this thread's own count: the caller's thread keeps its own
    _worker.active = True
    ready.wait()


def _pool_threads() -> int:
    """The workers a call on this thread shares its tiles among (1: no pool, the tiles run in the caller)."""
    return 1 if getattr(_worker, "active", False) else max(torch.get_num_threads(), 1)


def _pool_for(threads: int) -> ThreadPoolExecutor:
    """The pool of ``threads`` workers, started now if there is none; call with ``_pool_lock`` held."""
    pool = _pools.pop(threads, None)
    if pool is None:
        ready = threading.Barrier(threads + 1)
        pool = ThreadPoolExecutor(threads, "torchphong-tile", _init_worker, (ready,))
        for _ in range(threads):  # start every worker now: each runs its initializer and waits
            pool.submit(lambda: None)
        ready.wait()
        # torch.set_num_threads also records the count that threads started later inherit; the workers
        # set it to 1, so set it back to the caller's count (the caller's own count is unchanged).
        torch.set_num_threads(threads)
        while len(_pools) >= _MAX_POOLS:
            _pools.pop(next(iter(_pools))).shutdown(wait=False)
    _pools[threads] = pool  # re-inserted last: the dict's order is the order of last use
    return pool


def _forget_pool() -> None:
    # A forked child has the pool objects but none of their threads: work submitted there would never run.
    global _pools, _pool_lock
    _pools, _pool_lock = {}, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _map_tiles(fn: Callable[[int, int], _T], spans: Sequence[tuple[int, int]], on_cpu: bool) -> list[_T]:
    """``[fn(start, stop) for each span]``, in order; on CPU on the worker pool when there are several tiles."""
    threads = _pool_threads() if on_cpu and len(spans) > 1 else 1
    if threads == 1:
        return [fn(start, stop) for start, stop in spans]
    with _pool_lock:
        pool = _pool_for(threads)
        futures = [pool.submit(fn, start, stop) for start, stop in spans]
    try:
        return [future.result() for future in futures]
    finally:  # on an error, no tile is left running once the caller has it
        for future in futures:
            future.cancel()
        wait(futures)


def _balanced(tile: int | None, pixels: int, on_cpu: bool) -> int | None:
    """The tile size cut so that the tiles split evenly over the CPU workers (at most ``tile`` pixels each)."""
    if tile is None or not on_cpu:
        return tile
    workers = _pool_threads()
    count = -(-pixels // tile)
    count = -(-count // workers) * workers
    return -(-pixels // count)


# ---------------------------------------------------------------------------------------------- strategies
def _tiling(batch: int, pixels: int, num_lights: int, on_gpu: bool = False,
            compiled: bool = False) -> tuple[int | None, int | None]:
    """``(pixels per tile, lights per chunk)``; ``None`` for all of them in one go.

    ``compiled``: tiles for the compiled kernel, which takes all lights of a larger tile at once.
    """
    if compiled:
        tile = _TILE_ELEMENTS_COMPILED // max(batch * num_lights, 1)
        return (None if tile >= pixels else tile), None
    chunk = max(1, min(num_lights, _LIGHT_CHUNK))
    tile = max(_MIN_TILE_PIXELS, (_TILE_ELEMENTS_GPU if on_gpu else _TILE_ELEMENTS) // max(batch * chunk, 1))
    return (None if tile >= pixels else tile), (None if chunk >= num_lights else chunk)


def _traced() -> bool:
    return torch.compiler.is_compiling() or torch.onnx.is_in_onnx_export() or torch.jit.is_tracing()


def _transformed(leaves: list[Tensor | None]) -> bool:
    """Whether the call runs under a ``torch.func`` transform (``grad``, ``vmap``, ``jvp``, ``jacrev``...).

    Its tensors are then functorch wrappers: the transform's state is per thread (the tile workers would not
    see it), and a ``torch.autograd.Function`` needs rules that transforms can use. Such calls run as one pass of
    plain torch ops on the calling thread, which every transform differentiates and batches as it is.
    ``leaves``: ``pytree.tree_leaves((pixels, scene))``.
    """
    wrapped = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", None)
    return wrapped is not None and any(t is not None and wrapped(t) for t in leaves)


def choose_plan(pixels: PixelInputs, scene: SceneInputs, batch: int, split_terms: bool, compiled: bool) -> Plan:
    """The one place that decides how a call runs (see the module docstring)."""
    if _traced():
        # One tile and one chunk: the traced graph keeps B, H, W and M dynamic, with no loop unrolled into it.
        # Under torch.compile (the user's own, around tp.shade) the fused form lets inductor fuse the lights.
        return Plan(None, None, torch.compiler.is_compiling(), split_terms, batch)
    leaves = pytree.tree_leaves((pixels, scene))
    if _transformed(leaves):
        return Plan(None, None, False, split_terms, batch)
    num_pixels, num_lights = pixels.normal.shape[2], scene.lights.position.shape[1]
    if batch * num_pixels == 0:
        # An empty batch or image: one empty tile (the tile arithmetic below would divide by zero counts).
        return Plan(None, None, compiled, split_terms, batch)
    on_cpu = pixels.normal.device.type == "cpu"
    tile, chunk = _tiling(batch, num_pixels, num_lights, not on_cpu, compiled=compiled)
    if compiled:
        return Plan(tile, chunk, compiled, split_terms, batch)
    return Plan(_balanced(tile, num_pixels, on_cpu), chunk, compiled, split_terms, batch,
                _carried_jacobians(pixels, scene, batch, leaves))


def _carried_jacobians(pixels: PixelInputs, scene: SceneInputs, batch: int,
                       leaves: list[Tensor | None]) -> Jacobians | None:
    """The derivatives the eager forward carries under autograd, or ``None`` for the recomputing backward.

    Carrying them is possible when everything that requires grad is per pixel and enters the light sums only
    through N, or not at all: the normals, the material maps and shininess, the ambient light and the background.
    Then backward is per-pixel arithmetic only. Points, the camera, the lights and visibility enter each light's
    geometry: their gradients recompute the tiles. So do calls whose carried rows would exceed ``_CARRY_BYTES``.
    """
    def grad(t: Tensor | None) -> bool:
        return t is not None and t.requires_grad

    if not torch.is_grad_enabled() or not any(grad(t) for t in leaves):
        return None
    per_light = (pixels.position, pixels.view, pixels.visibility, scene.scale, *scene.lights)
    if any(grad(t) for t in per_light):
        return None
    jacobians = Jacobians(normal=grad(pixels.normal), shininess=grad(pixels.shininess),
                          sums=(grad(pixels.ambient), grad(pixels.diffuse), grad(pixels.specular)))
    rows = jacobians.rows + 3 * sum(jacobians.sums)
    if rows * batch * pixels.normal.shape[2] * pixels.normal.element_size() > _CARRY_BYTES:
        return None
    return jacobians


Kernel = Callable[[PixelInputs, SceneInputs, ShadingOptions, Plan], tuple[Tensor, ...]]


def execute(pixels: PixelInputs, scene: SceneInputs, opts: ShadingOptions, plan: Plan,
            kernel: Kernel = shade_tile) -> tuple[Tensor, ...]:
    """Run ``kernel`` as ``plan`` says; returns flat ``(B, 3, P)`` outputs (one image, or four terms).

    The eager kernel under autograd goes through :class:`_TiledShading` (carried or recomputing backward, as
    ``plan.jacobians`` says); a compiled kernel's graph is differentiated by AOTAutograd, whose partitioner
    already recomputes the cheap per-light values, and traced or transformed calls by plain autograd.
    """
    leaves = pytree.tree_leaves((pixels, scene))  # tensors, and None for an absent mask
    grads = torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in leaves)
    if grads and kernel is shade_tile and not _traced() and not _transformed(leaves):
        return _TiledShading.apply((pixels, scene), opts, plan, *leaves)
    return _run_tiles(pixels, scene, opts, plan, kernel)


def _pixel_slice(pixels: PixelInputs, start: int, stop: int) -> PixelInputs:
    return PixelInputs(*(t if t is None or t.shape[-1] == 1 else t[..., start:stop] for t in pixels))


def _spans(pixels: int, tile: int | None) -> list[tuple[int, int]]:
    return [(s, min(s + tile, pixels)) for s in range(0, pixels, tile)] if tile else [(0, pixels)]


def _run_tiles(pixels: PixelInputs, scene: SceneInputs, opts: ShadingOptions, plan: Plan,
               kernel: Kernel) -> tuple[Tensor, ...]:
    """Run ``kernel`` over the tiles, writing each into preallocated outputs (a single tile is returned as is).

    Without autograd (the caller is under ``no_grad``) the eager kernel's tiles run on the CPU workers; a
    compiled kernel or a graph being built stays on the calling thread.
    """
    return _run_tiles_carrying(pixels, scene, opts, plan, kernel, 0)[0]


def _run_tiles_carrying(pixels: PixelInputs, scene: SceneInputs, opts: ShadingOptions, plan: Plan, kernel: Kernel,
                        outputs: int) -> tuple[tuple[Tensor, ...], dict[int, tuple[Tensor, ...]]]:
    """:func:`_run_tiles`, where only the first ``outputs`` of each tile's results (0: all) are written into the
    full-size outputs; the others are returned as they are, by tile start (the carried Jacobians: copying them
    into full-size buffers would cost a pass over memory that the backward reads once)."""
    num_pixels = pixels.normal.shape[2]
    spans = _spans(num_pixels, plan.tile)
    if len(spans) == 1:
        part = kernel(pixels, scene, opts, plan)
        return (part, {}) if not outputs else (part[:outputs], {0: part[outputs:]})
    parallel = kernel is shade_tile and not torch.is_grad_enabled()
    outs: list[Tensor] = []
    carried: dict[int, tuple[Tensor, ...]] = {}
    lock = threading.Lock()

    def run(start: int, stop: int) -> None:
        # Grad mode is per thread: workers need no_grad set; the calling thread keeps the caller's mode.
        with torch.no_grad() if parallel else contextlib.nullcontext():
            part = kernel(_pixel_slice(pixels, start, stop), scene, opts, plan)
        if outputs:
            part, carried[start] = part[:outputs], part[outputs:]
        with lock:
            if not outs:
                outs.extend(t.new_empty(t.shape[0], 3, num_pixels) for t in part)
        for out, t in zip(outs, part):
            out[..., start:stop].copy_(t)

    if parallel:
        _map_tiles(run, spans, pixels.normal.device.type == "cpu")
    else:
        for start, stop in spans:
            run(start, stop)
    return tuple(outs), carried


class _TiledShading(torch.autograd.Function):
    """The eager kernel under autograd: tiles shaded without a graph, then differentiated one by one in backward.

    Forward keeps only its inputs (the user's tensors, or views of them). Backward recomputes each tile with
    autograd on, takes that tile's gradients and writes them into full-size gradients allocated once, so that
    memory holds one tile's graph at a time and does not grow with the number of lights. Under
    ``create_graph=True`` it differentiates one pass with a graph instead, so that the gradients it returns are
    themselves differentiable (gradient penalties, Hessian-vector products).
    """

    @staticmethod
    def forward(ctx, tree, opts: ShadingOptions, plan: Plan, *leaves: Tensor) -> tuple[Tensor, ...]:  # type: ignore[override]
        ctx.spec = pytree.tree_structure(tree)
        ctx.num_pixel_leaves = len(pytree.tree_leaves(tree[0]))
        ctx.opts, ctx.plan = opts, plan
        ctx.save_for_backward(*leaves)
        with torch.no_grad():
            # With carried Jacobians, each tile's light sums and rows are kept for backward (not outputs).
            outs, ctx.carried = _run_tiles_carrying(*tree, opts, plan, shade_tile, 4 if plan.split_terms else 1)
        return outs

    @staticmethod
    def backward(ctx, *grad_outputs: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        leaves = ctx.saved_tensors
        needs = ctx.needs_input_grad[3:]
        if torch.is_grad_enabled():
            grads = _one_pass_grads(ctx, leaves, needs, grad_outputs)
        else:
            grads = _tiled_grads(ctx, leaves, needs, grad_outputs)
        return (None, None, None, *grads)


def _outputs_and_grads(outs: tuple[Tensor, ...], grad_outputs: tuple[Tensor, ...], inputs: list[Tensor],
                       create_graph: bool) -> list[Tensor | None]:
    pairs = [(o, g) for o, g in zip(outs, grad_outputs) if o.requires_grad]
    if not pairs or not inputs:
        return [None] * len(inputs)
    return list(torch.autograd.grad([o for o, _ in pairs], inputs, [g for _, g in pairs], allow_unused=True,
                                    create_graph=create_graph))


def _one_pass_grads(ctx, leaves: tuple[Tensor, ...], needs: tuple[bool, ...],
                    grad_outputs: tuple[Tensor, ...]) -> list[Tensor | None]:
    """Gradients with a graph of their own, for a second derivative: one pass over the saved inputs."""
    pixels, scene = pytree.tree_unflatten(list(leaves), ctx.spec)
    plan = ctx.plan._replace(tile=None, jacobians=None)
    outs = shade_tile(pixels, scene, ctx.opts, plan)
    wanted = [t for t, need in zip(leaves, needs) if need]
    it = iter(_outputs_and_grads(outs, grad_outputs, wanted, create_graph=True))
    return [next(it) if need else None for need in needs]


def _tiled_grads(ctx, leaves: tuple[Tensor, ...], needs: tuple[bool, ...],
                 grad_outputs: tuple[Tensor, ...]) -> list[Tensor | None]:
    """First-order gradients tile by tile: per-pixel ones written slice by slice, the others summed.

    Tiles run on the CPU workers; the gradients of inputs shared by all tiles are summed afterwards in tile
    order, so that the result does not depend on which worker finished first.
    """
    num_pixels = leaves[0].shape[2]
    sliced = [k < ctx.num_pixel_leaves and t is not None and t.shape[-1] != 1 for k, t in enumerate(leaves)]
    grads = [None if not need else (torch.empty_like(t) if cut else None)
             for t, need, cut in zip(leaves, needs, sliced)]
    wanted = [k for k, need in enumerate(needs) if need]

    def run(start: int, stop: int) -> list[Tensor | None]:
        # Grad mode is per thread, and a worker's is on: without no_grad, arithmetic on the pieces (which
        # require grad) would build graphs, and copying its results into the shared gradients would race.
        with torch.no_grad():
            return run_tile(start, stop)

    def run_tile(start: int, stop: int) -> list[Tensor | None]:
        pieces = [t[..., start:stop] if cut else t for t, cut in zip(leaves, sliced)]
        pieces = [p.detach().requires_grad_() if need else p for p, need in zip(pieces, needs)]
        tile_grad_outputs = tuple(g[..., start:stop] for g in grad_outputs)
        if ctx.plan.jacobians is not None:
            tile_grads = _carried_grads(ctx, pieces, wanted, list(ctx.carried[start]), tile_grad_outputs)
        else:
            with torch.enable_grad():
                pixels, scene = pytree.tree_unflatten(pieces, ctx.spec)
                outs = shade_tile(pixels, scene, ctx.opts, ctx.plan)
            tile_grads = _outputs_and_grads(outs, tile_grad_outputs, [pieces[k] for k in wanted],
                                            create_graph=False)
        shared = []
        for k, g in zip(wanted, tile_grads):
            if sliced[k] and g is not None:
                grads[k][..., start:stop].copy_(g)
            elif sliced[k]:
                grads[k][..., start:stop].zero_()
            else:
                shared.append(g)
        return shared

    per_tile = _map_tiles(run, _spans(num_pixels, ctx.plan.tile), leaves[0].device.type == "cpu")
    shared_keys = [k for k in wanted if not sliced[k]]
    for i, k in enumerate(shared_keys):
        parts = [tile[i] for tile in per_tile if tile[i] is not None]
        grads[k] = torch.stack(parts).sum(0) if len(parts) > 1 else (parts[0] if parts else torch.zeros_like(
            leaves[k]))
    return grads


_NORMAL = PixelInputs._fields.index("normal")
_SHININESS = PixelInputs._fields.index("shininess")


def _carried_grads(ctx, pieces: list[Tensor], wanted: list[int], carried: list[Tensor],
                   grad_outputs: tuple[Tensor, ...]) -> list[Tensor | None]:
    """One tile's first-order gradients from the light sums and Jacobian rows its forward carried.

    Only per-pixel arithmetic runs: the material step is differentiated by autograd (the light sums are
    leaves of it), the light sums' gradients are contracted with the rows into gradients for the unit normal
    (before the flip) and alpha, and the former goes back through the normalisation by
    :func:`~torchphong._safe_math.safe_normalize_vjp`.
    """
    jacobians: Jacobians = ctx.plan.jacobians
    carried_sums = iter(carried[:sum(jacobians.sums)])
    rows = carried[sum(jacobians.sums):]
    batch, width = grad_outputs[0].shape[0], grad_outputs[0].shape[2]
    placeholder = grad_outputs[0].new_zeros(1, 1, 1)
    with torch.enable_grad():
        pixels, scene = pytree.tree_unflatten(pieces, ctx.spec)
        # A sum that no material gradient needs is not carried: its value multiplies nothing that needs grad.
        ambient, diffuse, specular = (next(carried_sums) if kept else placeholder.expand(batch, 3, width)
                                      for kept in jacobians.sums)
        if rows:
            diffuse, specular = diffuse.detach().requires_grad_(), specular.detach().requires_grad_()
        outs = _combine(pixels, scene, ctx.plan, ambient, diffuse, specular)
    inputs = [pieces[k] for k in wanted] + ([diffuse, specular] if rows else [])
    grads = _outputs_and_grads(outs, grad_outputs, inputs, create_graph=False)
    if not rows:
        return grads
    # The sums require grad and every output uses them: their gradients are never None.
    grads, g_diffuse, g_specular = grads[:len(wanted)], grads[-2], grads[-1]
    offset = 0
    if jacobians.normal:
        by_diffuse, by_specular = (r.reshape(batch, 3, 3, width) for r in rows[:2])  # (component, channel)
        # Broadcast over the outer axis only: a broadcast inner axis runs a slow loop on CPU.
        g_unit = torch.addcmul(g_diffuse[:, None] * by_diffuse, g_specular[:, None], by_specular).sum(2)
        offset = 2
        # Back through the normalisation by hand (per pixel; autograd would rebuild the tile's surface graph).
        normal = pieces[_NORMAL]
        _add_grad(grads, wanted, _NORMAL, safe_normalize_vjp(normal, g_unit, dim=1).sum_to_size(normal.shape))
    if jacobians.shininess:
        g_alpha = (g_specular * rows[offset]).sum(1, keepdim=True)
        _add_grad(grads, wanted, _SHININESS, g_alpha.sum_to_size(pieces[_SHININESS].shape))
    return grads


def _add_grad(grads: list[Tensor | None], wanted: list[int], key: int, g: Tensor | None) -> None:
    i = wanted.index(key)
    if g is not None:
        grads[i] = g if grads[i] is None else grads[i] + g
