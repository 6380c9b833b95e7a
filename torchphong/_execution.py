"""How a shading call runs: the plan, the tiling, the CPU tile workers and the autograd Functions.

:func:`choose_plan` is the one function that decides. It reads the entry point's request (``compiled``),
whether the call is traced (compiled by ``torch.compile``, exported to ONNX, traced by ``torch.jit``) or runs
under a ``torch.func`` transform, which inputs require grad, the device and the sizes, and returns a
:class:`Plan` whose :class:`Mode` says everything that follows; :func:`execute` dispatches once on it:

- ``ONE_PASS``: every pixel and every light at once under plain autograd (:func:`~torchphong.kernel.shade_tile`).
  ONNX export and ``torch.jit`` tracing get it, so that the graph keeps ``B``, ``H``, ``W`` and ``M`` dynamic
  with nothing unrolled, and so do calls under ``torch.func`` transforms (whose state is per thread and which
  need no custom ``autograd.Function``) and empty calls.
- ``TILES``: no input requires grad. Pixel tiles and light chunks small enough that every per-light
  intermediate stays in cache (``Limits.tile_elements``), written into a preallocated output, on the CPU workers.
- ``TILES_RECOMPUTING`` (:class:`_RecomputingShading`): forward as ``TILES``, keeping no graph; backward
  recomputes one tile at a time and writes its gradients into full-size buffers, so memory stays flat in ``M``.
- ``TILES_CARRYING`` (:class:`_CarryingShading`): everything that requires grad is per pixel and reaches the
  light through N only (normals, materials, shininess, ambient light, background), and the carried planes fit
  ``Limits.carry_bytes``. Forward also sums over lights the derivatives of the light with respect to the unit
  normal and alpha (:func:`~torchphong.kernel.shade_tile_carrying`); backward is per-pixel arithmetic.
- ``FUSED``: :func:`~torchphong.kernel.fused_tile` under plain autograd (AOTAutograd differentiates it),
  tiles in series: compiled by inductor here for ``shade_compiled``, or as it is inside the user's own
  ``torch.compile`` around ``tp.shade``.

Both tiled Functions differentiate one pass with a graph when a second derivative is asked for
(``create_graph=True``), so that their gradients are themselves differentiable.

:func:`overridden` and :func:`recorded_plans` are the private hooks through which the tests and benchmarks
change the limits and see the plans taken.
"""

from __future__ import annotations

import contextlib
import enum
import functools
import os
import threading
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, wait
from typing import NamedTuple, TypeVar

import torch
from torch import Tensor
from torch.utils import _pytree as pytree

from .kernel import (
    Carried,
    Carry,
    KernelOptions,
    LightSums,
    PixelInputs,
    SceneInputs,
    TileSpec,
    carried_normal_grad,
    carried_shininess_grad,
    combine,
    fused_tile,
    shade_tile,
    shade_tile_carrying,
)

__all__ = ["Mode", "Plan", "Limits", "choose_plan", "execute", "overridden", "recorded_plans"]


class Limits(NamedTuple):
    """The sizes that the plan cuts a call by.

    ``tile_elements``: the most elements of one per-light intermediate on CPU (1 MiB in float32): small
    intermediates stay in a core's cache and are recycled by the allocator, where image-sized ones cost a fresh
    page-faulting allocation per op (``benchmarks/results/compare_revisions.md`` compares sizes).
    ``tile_elements_gpu``: the same on a GPU, where the cost is kernel launches, not cache misses, so tiles only
    bound memory. ``tile_elements_compiled``: the same for the fused
    kernel, which keeps every per-light value in registers. ``light_chunk``: lights per chunk in the eager
    kernel. ``min_tile_pixels``: the smallest tile. ``carry_bytes``: the most memory the forward pass may fill
    with carried derivatives (above it, backward recomputes the tiles; -1: never carry). ``max_pools``: CPU
    worker pools kept, one per thread count.
    """

    tile_elements: int = 1 << 18
    tile_elements_gpu: int = 1 << 24
    tile_elements_compiled: int = 1 << 24
    light_chunk: int = 8
    min_tile_pixels: int = 512
    carry_bytes: int = 1 << 28
    max_pools: int = 4


_limits = Limits()
_recorders: list[list[Plan]] = []


@contextlib.contextmanager
def overridden(**changes: int) -> Iterator[Limits]:
    """Run the enclosed calls with some :class:`Limits` changed (a private hook for tests and benchmarks)."""
    global _limits
    saved = _limits
    _limits = saved._replace(**changes)
    try:
        yield _limits
    finally:
        _limits = saved


@contextlib.contextmanager
def recorded_plans() -> Iterator[list[Plan]]:
    """A list that every :class:`Plan` chosen while the block runs is appended to (a private hook for tests)."""
    plans: list[Plan] = []
    _recorders.append(plans)
    try:
        yield plans
    finally:
        _recorders.remove(plans)


class Mode(enum.Enum):
    """How a call runs (see the module docstring)."""

    ONE_PASS = "one pass"
    TILES = "tiles"
    TILES_RECOMPUTING = "tiles, recomputing backward"
    TILES_CARRYING = "tiles carrying derivatives"
    FUSED = "fused"


Kernel = Callable[[PixelInputs, SceneInputs, KernelOptions, TileSpec], tuple[Tensor, ...]]


class Plan(NamedTuple):
    """One call's plan: its :class:`Mode`, pixels per tile (``None``: one tile), how the kernel forms a tile,
    the CPU workers the tiles are shared among (1: the calling thread), what ``TILES_CARRYING`` carries, and the
    kernel that ``ONE_PASS`` and ``FUSED`` run."""

    mode: Mode
    tile: int | None
    spec: TileSpec
    threads: int = 1
    carry: Carry | None = None
    kernel: Kernel = shade_tile


# ---------------------------------------------------------------------------------------------- tile workers
# On CPU, tiles run on a pool of worker threads, each with one intra-op thread, rather than one after another
# with every op parallelised over torch's threads. A parallel op waits at its end for all of torch's threads;
# when another process holds a core, each such wait can cost a scheduler time slice (milliseconds), and a
# shading call runs thousands of ops: shared with a neighbour, the call became 75x to 146x slower. Workers
# that each take whole tiles only wait once, at the end of the call, and tiles are as large as before (each op
# covers ~1e5 elements, so the GIL is rarely contended).
_T = TypeVar("_T")
# One pool per thread count, so that threads at different counts share none and alternating counts rebuild
# nothing; the least recently used is shut down beyond ``Limits.max_pools``. Work is submitted under the lock: a
# pool is shut down only under it too, and a shut-down pool still runs what was queued before.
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
        while len(_pools) >= _limits.max_pools:
            _pools.pop(next(iter(_pools))).shutdown(wait=False)
    _pools[threads] = pool  # re-inserted last: the dict's order is the order of last use
    return pool


def _forget_pool() -> None:
    # A forked child has the pool objects but none of their threads: work submitted there would never run.
    global _pools, _pool_lock
    _pools, _pool_lock = {}, threading.Lock()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _map_tiles(fn: Callable[[int, int], _T], spans: Sequence[tuple[int, int]], threads: int) -> list[_T]:
    """``[fn(start, stop) for each span]``, in order; on the pool of ``threads`` workers when that is over 1 and
    there are several spans (the pool is started at its first use, never while planning)."""
    if threads <= 1 or len(spans) <= 1:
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


# ---------------------------------------------------------------------------------------------- the plan
def _traced() -> bool:
    from ._checks import tracing  # the package's one answer to "is a trace running?", shared with the value checks

    return tracing()


def _transformed(leaves: list[Tensor | None]) -> bool:
    """Whether the call runs under a ``torch.func`` transform (``grad``, ``vmap``, ``jvp``, ``jacrev``...): its
    tensors are then functorch wrappers. ``leaves``: ``pytree.tree_leaves((pixels, scene))``."""
    wrapped = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", None)
    return wrapped is not None and any(t is not None and wrapped(t) for t in leaves)


def _requires_grad(t: Tensor | None) -> bool:
    return t is not None and t.requires_grad


def choose_plan(pixels: PixelInputs, scene: SceneInputs, batch: int, split_terms: bool, compiled: bool) -> Plan:
    """The one place that decides how a call runs (see the module docstring); starts no threads."""
    plan = _choose(pixels, scene, TileSpec(None, split_terms, batch), compiled)
    for plans in _recorders:
        plans.append(plan)
    return plan


def _choose(pixels: PixelInputs, scene: SceneInputs, spec: TileSpec, compiled: bool) -> Plan:
    if _traced():
        # One tile and one chunk: the traced graph keeps B, H, W and M dynamic, with no loop unrolled into it.
        # Under torch.compile (the user's own, around tp.shade) the fused form lets inductor fuse the lights.
        if torch.compiler.is_compiling():
            return Plan(Mode.FUSED, None, spec, kernel=fused_tile)
        return Plan(Mode.ONE_PASS, None, spec)
    leaves = pytree.tree_leaves((pixels, scene))
    if _transformed(leaves):
        return Plan(Mode.ONE_PASS, None, spec)
    batch, num_pixels, num_lights = spec.batch, pixels.normal.shape[2], scene.lights.position.shape[1]
    if compiled:
        tile = _limits.tile_elements_compiled // max(batch * num_lights, 1)
        return Plan(Mode.FUSED, None if tile >= num_pixels else tile, spec, kernel=_compiled_fused_tile)
    if batch * num_pixels == 0:
        # An empty batch or image: one empty tile (the tile arithmetic below would divide by zero counts).
        return Plan(Mode.ONE_PASS, None, spec)
    on_cpu = pixels.normal.device.type == "cpu"
    tile, chunk = _tiling(batch, num_pixels, num_lights, on_gpu=not on_cpu)
    threads = _pool_threads() if on_cpu and tile is not None else 1
    tiled = Plan(Mode.TILES, _balanced(tile, num_pixels, threads), spec._replace(light_chunk=chunk), threads)
    if not torch.is_grad_enabled() or not any(_requires_grad(t) for t in leaves):
        return tiled
    carry = _carry(pixels, scene, batch)
    if carry is None:
        return tiled._replace(mode=Mode.TILES_RECOMPUTING)
    return tiled._replace(mode=Mode.TILES_CARRYING, carry=carry)


def _tiling(batch: int, pixels: int, num_lights: int, on_gpu: bool = False) -> tuple[int | None, int | None]:
    """``(pixels per tile, lights per chunk)`` of the eager kernel; ``None`` for all of them in one go."""
    chunk = max(1, min(num_lights, _limits.light_chunk))
    elements = _limits.tile_elements_gpu if on_gpu else _limits.tile_elements
    tile = max(_limits.min_tile_pixels, elements // max(batch * chunk, 1))
    return (None if tile >= pixels else tile), (None if chunk >= num_lights else chunk)


def _balanced(tile: int | None, pixels: int, threads: int) -> int | None:
    """The tile size cut so that the tiles split evenly over ``threads`` workers (at most ``tile`` pixels each)."""
    if tile is None or threads <= 1:
        return tile
    count = -(-pixels // tile)
    count = -(-count // threads) * threads
    return -(-pixels // count)


def _carry(pixels: PixelInputs, scene: SceneInputs, batch: int) -> Carry | None:
    """What the forward carries under autograd, or ``None`` for the recomputing backward.

    Carrying is possible when everything that requires grad is per pixel and enters the light sums only
    through N, or not at all: the normals, the material maps and shininess, the ambient light and the background.
    Points, the camera, the lights and visibility enter each light's geometry: their gradients recompute the
    tiles. So do calls whose carried planes would exceed ``Limits.carry_bytes``.
    """
    per_light = (pixels.position, pixels.view, pixels.visibility, scene.scale, *scene.lights)
    if any(_requires_grad(t) for t in per_light):
        return None
    carry = Carry(normal=_requires_grad(pixels.normal), shininess=_requires_grad(pixels.shininess),
                  sums=(_requires_grad(pixels.ambient), _requires_grad(pixels.diffuse),
                        _requires_grad(pixels.specular)))
    if carry.planes * batch * pixels.normal.shape[2] * pixels.normal.element_size() > _limits.carry_bytes:
        return None
    return carry


# ---------------------------------------------------------------------------------------------- the compiled kernel
# Inductor copies a pointwise value into its own buffer when several consumers read it and it costs more than
# about 30 ops: the per-light factors would then make a round trip through memory for each channel's sum.
# Raised, every per-light value stays in registers within the one loop over pixels that writes the output
# (the kernel writes squares as square(): with everything inlined, x * x would evaluate x twice, 2^n times
# after n squarings, and compilation would take minutes).
_INDUCTOR_OPTIONS = {"realize_opcount_threshold": 10_000, "realize_reads_threshold": 100,
                     "realize_acc_reads_threshold": 100}
# Each combination of model options, of optional inputs given or not, of grad mode and of sizes 1 (which
# torch specialises) is a graph of its own: far more than dynamo's default limit of 8 per function.
_RECOMPILE_LIMIT = 256
_compiled = None


def _compile_config():
    return torch._dynamo.config.patch(recompile_limit=_RECOMPILE_LIMIT,
                                      accumulated_recompile_limit=4 * _RECOMPILE_LIMIT)


def _compiled_fused_tile(*args) -> tuple[Tensor, ...]:
    """:func:`~torchphong.kernel.fused_tile` compiled by inductor (once per process, with dynamic shapes)."""
    global _compiled
    # Patched at creation and around each call (the limits are read when a call compiles).
    with _compile_config():
        if _compiled is None:
            _compiled = torch.compile(fused_tile, dynamic=True, fullgraph=True, options=_INDUCTOR_OPTIONS)
        return _compiled(*args)


# ---------------------------------------------------------------------------------------------- running a plan
def execute(pixels: PixelInputs, scene: SceneInputs, opts: KernelOptions, plan: Plan) -> tuple[Tensor, ...]:
    """Run ``plan``; returns flat ``(B, 3, P)`` outputs (one image, or four terms)."""
    if plan.mode is Mode.TILES_CARRYING:
        return _CarryingShading.apply((pixels, scene), opts, plan, *pytree.tree_leaves((pixels, scene)))
    if plan.mode is Mode.TILES_RECOMPUTING:
        return _RecomputingShading.apply((pixels, scene), opts, plan, *pytree.tree_leaves((pixels, scene)))
    if plan.mode is Mode.TILES:
        return _run_tiles(pixels, scene, opts, plan, shade_tile, graph=False)[0]
    # ONE_PASS and FUSED: the kernel under the caller's autograd, tiles (if any) in series.
    return _run_tiles(pixels, scene, opts, plan, plan.kernel, graph=True)[0]


def _pixel_slice(pixels: PixelInputs, start: int, stop: int) -> PixelInputs:
    return PixelInputs(*(t if t is None or t.shape[-1] == 1 else t[..., start:stop] for t in pixels))


def _spans(pixels: int, tile: int | None) -> list[tuple[int, int]]:
    return [(s, min(s + tile, pixels)) for s in range(0, pixels, tile)] if tile else [(0, pixels)]


def _run_tiles(pixels: PixelInputs, scene: SceneInputs, opts: KernelOptions, plan: Plan, kernel: Callable,
               graph: bool, carrying: bool = False) -> tuple[tuple[Tensor, ...], dict[int, Carried]]:
    """Run ``kernel`` over the plan's tiles, writing each tile's outputs into preallocated full-size outputs (a
    single tile is returned as it is); with ``graph`` under the caller's grad mode on the calling thread, else
    without autograd on ``plan.threads`` workers.

    ``kernel`` returns a tile's outputs, or with ``carrying`` (:func:`~torchphong.kernel.shade_tile_carrying`) its
    outputs and its :class:`~torchphong.kernel.Carried`, which are returned as they are, by tile start (copying
    them into full-size buffers would cost a pass over memory that the backward reads once).
    """
    num_pixels = pixels.normal.shape[2]
    spans = _spans(num_pixels, plan.tile)
    carried: dict[int, Carried] = {}

    def tile(start: int, stop: int) -> list[Tensor]:
        # Grad mode is per thread: workers need no_grad set; the calling thread keeps the caller's mode.
        piece = pixels if len(spans) == 1 else _pixel_slice(pixels, start, stop)
        with contextlib.nullcontext() if graph else torch.no_grad():
            part = kernel(piece, scene, opts, plan.spec)
        if carrying:
            part, carried[start] = part
        return list(part)

    if len(spans) == 1:  # (no lock: a traced call builds its graph here)
        return tuple(tile(*spans[0])), carried
    outs: list[Tensor] = []
    lock = threading.Lock()

    def run(start: int, stop: int) -> None:
        part = tile(start, stop)
        with lock:
            if not outs:
                outs.extend(t.new_empty(t.shape[0], 3, num_pixels) for t in part)
        for out, t in zip(outs, part):
            out[..., start:stop].copy_(t)

    _map_tiles(run, spans, 1 if graph else plan.threads)
    return tuple(outs), carried


class _TiledShading(torch.autograd.Function):
    """The eager kernel under autograd: tiles shaded without a graph, differentiated tile by tile in backward.

    Forward keeps only its inputs (the user's tensors, or views of them). Under ``create_graph=True`` backward
    differentiates one pass with a graph instead, so that the gradients it returns are themselves
    differentiable (gradient penalties, Hessian-vector products). The subclasses differ in the first-order
    backward of one tile (:meth:`tile_grads`).
    """

    @staticmethod
    def forward(ctx, tree, opts: KernelOptions, plan: Plan, *leaves: Tensor) -> tuple[Tensor, ...]:  # type: ignore[override]
        ctx.spec = pytree.tree_structure(tree)
        ctx.num_pixel_leaves = len(pytree.tree_leaves(tree[0]))
        ctx.opts, ctx.plan = opts, plan
        ctx.save_for_backward(*leaves)
        carrying = plan.carry is not None
        kernel = functools.partial(shade_tile_carrying, carry=plan.carry) if carrying else shade_tile
        outs, ctx.carried = _run_tiles(*tree, opts, plan, kernel, graph=False, carrying=carrying)
        return outs

    @staticmethod
    def tile_grads(ctx, start: int, pieces: list[Tensor], wanted: list[int],
                   grad_outputs: tuple[Tensor, ...]) -> list[Tensor | None]:
        raise NotImplementedError

    @classmethod
    def backward(cls, ctx, *grad_outputs: Tensor) -> tuple[Tensor | None, ...]:  # type: ignore[override]
        leaves = ctx.saved_tensors
        needs = ctx.needs_input_grad[3:]
        if torch.is_grad_enabled():
            grads = _one_pass_grads(ctx, leaves, needs, grad_outputs)
        else:
            grads = _tiled_grads(ctx, leaves, needs, grad_outputs, cls.tile_grads)
        return (None, None, None, *grads)


class _RecomputingShading(_TiledShading):
    """``TILES_RECOMPUTING``: backward recomputes each tile with autograd on and takes that tile's gradients,
    so that memory holds one tile's graph at a time and does not grow with the number of lights."""

    @staticmethod
    def tile_grads(ctx, start: int, pieces: list[Tensor], wanted: list[int],
                   grad_outputs: tuple[Tensor, ...]) -> list[Tensor | None]:
        with torch.enable_grad():
            pixels, scene = pytree.tree_unflatten(pieces, ctx.spec)
            outs = shade_tile(pixels, scene, ctx.opts, ctx.plan.spec)
        return _outputs_and_grads(outs, grad_outputs, [pieces[k] for k in wanted], create_graph=False)


_NORMAL = PixelInputs._fields.index("normal")
_SHININESS = PixelInputs._fields.index("shininess")


class _CarryingShading(_TiledShading):
    """``TILES_CARRYING``: one tile's first-order gradients from the light sums and derivatives its forward
    carried, with per-pixel arithmetic only.

    The material step (:func:`~torchphong.kernel.combine`) is differentiated by autograd, with the light sums
    as its leaves; the light sums' gradients then go to the normal and alpha through the carried derivatives
    (:func:`~torchphong.kernel.carried_normal_grad`, :func:`~torchphong.kernel.carried_shininess_grad`).
    """

    @staticmethod
    def tile_grads(ctx, start: int, pieces: list[Tensor], wanted: list[int],
                   grad_outputs: tuple[Tensor, ...]) -> list[Tensor | None]:
        carried: Carried = ctx.carried[start]
        through_light = carried.by_diffuse is not None or carried.by_shininess is not None
        batch, width = grad_outputs[0].shape[0], grad_outputs[0].shape[2]
        placeholder = grad_outputs[0].new_zeros(1, 1, 1).expand(batch, 3, width)
        with torch.enable_grad():
            pixels, scene = pytree.tree_unflatten(pieces, ctx.spec)
            # A sum that no material gradient needs is not carried: its value multiplies nothing that needs grad.
            sums = LightSums(*(placeholder if s is None else s for s in carried.sums))
            if through_light:
                sums = sums._replace(diffuse=sums.diffuse.detach().requires_grad_(),
                                     specular=sums.specular.detach().requires_grad_())
            outs = combine(pixels, scene, ctx.plan.spec, sums)
        inputs = [pieces[k] for k in wanted] + ([sums.diffuse, sums.specular] if through_light else [])
        grads = _outputs_and_grads(outs, grad_outputs, inputs, create_graph=False)
        if not through_light:
            return grads
        # The sums require grad and every output uses them: their gradients are never None.
        grads, g_diffuse, g_specular = grads[:len(wanted)], grads[-2], grads[-1]
        if carried.by_diffuse is not None:
            _add_grad(grads, wanted, _NORMAL, carried_normal_grad(carried, g_diffuse, g_specular, pieces[_NORMAL]))
        if carried.by_shininess is not None:
            _add_grad(grads, wanted, _SHININESS, carried_shininess_grad(carried, g_specular, pieces[_SHININESS]))
        return grads


def _add_grad(grads: list[Tensor | None], wanted: list[int], key: int, g: Tensor) -> None:
    i = wanted.index(key)
    grads[i] = g if grads[i] is None else grads[i] + g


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
    outs = shade_tile(pixels, scene, ctx.opts, ctx.plan.spec)
    wanted = [t for t, need in zip(leaves, needs) if need]
    it = iter(_outputs_and_grads(outs, grad_outputs, wanted, create_graph=True))
    return [next(it) if need else None for need in needs]


def _tiled_grads(ctx, leaves: tuple[Tensor, ...], needs: tuple[bool, ...], grad_outputs: tuple[Tensor, ...],
                 tile_grads: Callable) -> list[Tensor | None]:
    """First-order gradients tile by tile: per-pixel ones written slice by slice, the others summed.

    Tiles run on the plan's CPU workers; the gradients of inputs shared by all tiles are summed afterwards in
    tile order, so that the result does not depend on which worker finished first.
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
            pieces = [t[..., start:stop] if cut else t for t, cut in zip(leaves, sliced)]
            pieces = [p.detach().requires_grad_() if need else p for p, need in zip(pieces, needs)]
            tile_grad_outputs = tuple(g[..., start:stop] for g in grad_outputs)
            shared = []
            for k, g in zip(wanted, tile_grads(ctx, start, pieces, wanted, tile_grad_outputs)):
                if sliced[k] and g is not None:
                    grads[k][..., start:stop].copy_(g)
                elif sliced[k]:
                    grads[k][..., start:stop].zero_()
                else:
                    shared.append(g)
            return shared

    per_tile = _map_tiles(run, _spans(num_pixels, ctx.plan.tile), ctx.plan.threads)
    shared_keys = [k for k in wanted if not sliced[k]]
    for i, k in enumerate(shared_keys):
        parts = [tile[i] for tile in per_tile if tile[i] is not None]
        grads[k] = torch.stack(parts).sum(0) if len(parts) > 1 else (parts[0] if parts else torch.zeros_like(
            leaves[k]))
    return grads
