r"""The global screen of :func:`~torchphong.fit.recover_normals`: every pixel's normal chosen from a dense set of
directions over the visible hemisphere, so that the refinement starts in the best basin, not in the nearest.

A unit normal has 2 degrees of freedom; given it, the render is linear in the pixel's ``k_d`` (the views' ``k_s``
and alpha held), so ``k_d`` has a closed form and each candidate direction costs a few multiply-adds per pixel
(variable projection). The lights are directional and the camera orthographic, so a direction's diffuse and
specular terms do not depend on the pixel: they are rendered once per view (:func:`candidate_terms`), and the
screen of ``P`` pixels against ``D`` directions is a handful of ``(P, K) x (K, D)`` products per colour channel,
in chunks of pixels that keep every ``(P, D)`` table under a fixed budget (:func:`screen`). No ``(P, D, K)``
tensor is formed.

Per colour channel ``c`` and pixel ``p``, with ``w`` the observation's weight, ``v`` its visibility, ``D`` and
``S`` the diffuse and specular terms of unit constants:

.. math::

    E_c(\hat N) = \sum_k w (y - v\,k_s S - v\,k_d D)^2, \qquad
    k_d^* = \max\!\Big(0, \frac{\sum_k w v (y - v\,k_s S) D}{\sum_k w v^2 D^2}\Big)

and the pixel's cost is :math:`\sum_c E_c` at :math:`k_d^*`, the same cost as the refinement's.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import torch
from torch import Tensor

from ..material import Material
from ..shading import shade_terms
from .parameterization import to_alpha, to_positive
from .pixel_strip import Strip
from .stereo_problem import Observations, Views

__all__ = ["NEIGHBOURS", "ScreenResult", "candidate_terms", "hemisphere", "neighbours", "pixel_data", "screen"]

# A direction of the screen is a local minimum when no one of its NEIGHBOURS nearest is lower.
NEIGHBOURS = 6

# The bound of a pixel's own k_s in the screen that leaves k_s free (per channel).
FREE_SPECULAR_MAX = 4.0

# The far directions are chosen among this many of the lowest away from the reference.
_FAR_POOL = 64

# Each (P, D) table of a chunk holds at most this many values (float64: 32 MiB); about 8 are alive at once.
_CHUNK_VALUES = 1 << 22


def _spiral(count: int, dtype: torch.dtype = torch.float64, device: torch.device | None = None) -> Tensor:
    """``(count, 3)`` unit directions over the hemisphere about +z, even in area (a Fibonacci spiral)."""
    kw = {"dtype": dtype, "device": device}
    i = torch.arange(count, **kw) + 0.5
    z = 1 - i / count
    phi = i * math.pi * (3 - math.sqrt(5))  # the golden angle
    r = torch.sqrt((1 - z ** 2).clamp_min(0))
    return torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)


def _count(spacing_degrees: float) -> int:
    return max(8, round(2 * math.pi / math.radians(spacing_degrees) ** 2))


def hemisphere(spacing_degrees: float, view: Tensor) -> Tensor:
    """``(B, D, 3)`` float64 unit directions over the hemisphere facing each view ``(B, 3)``, about
    ``spacing_degrees`` apart, even in area (a Fibonacci spiral; the horizon itself left out).

    Example:
        >>> d = hemisphere(3.0, torch.tensor([[0.0, 0.0, 1.0]]))
        >>> d.shape, bool((d[..., 2] > 0).all())
        (torch.Size([1, 2292, 3]), True)
    """
    kw = {"dtype": torch.float64, "device": view.device}
    local = _spiral(_count(spacing_degrees), **kw)  # (D, 3) about +z
    v = view.double() / view.double().norm(dim=-1, keepdim=True).clamp_min(1e-300)
    # A frame whose third axis is the view: the directions turned onto it.
    helper = torch.where(v[:, :1].abs() < 0.9, torch.tensor([1.0, 0.0, 0.0], **kw), torch.tensor([0.0, 1.0, 0.0], **kw))
    t1 = helper - (helper * v).sum(-1, keepdim=True) * v
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = torch.linalg.cross(v, t1, dim=-1)
    frame = torch.stack([t1, t2, v], 1)  # (B, 3, 3), rows the axes
    return local @ frame


@functools.lru_cache(maxsize=8)
def _spiral_neighbours(count: int) -> Tensor:
    """``(count, NEIGHBOURS)`` int64: each direction's nearest others on the spiral of ``count`` (the same after
    turning it onto any view); computed once per count.

    On a Fibonacci spiral the nearest neighbours of point ``i`` lie at ``i +- F`` for Fibonacci numbers ``F``,
    so only those are compared: about 50 candidates a point instead of all ``count``.
    """
    fib = [1, 2]
    while fib[-1] < count:
        fib.append(fib[-1] + fib[-2])
    offsets = torch.tensor([f for f in fib if f < count] + [-f for f in fib if f < count])
    d = _spiral(count)
    index = torch.arange(count)[:, None] + offsets[None]  # (count, C)
    inside = (index >= 0) & (index < count)
    index = index.clamp(0, count - 1)
    cos = torch.where(inside, (d[:, None] * d[index]).sum(-1), -2.0)
    found = index.gather(1, cos.topk(NEIGHBOURS, dim=1).indices)
    # Near the pole, where the spiral starts, the lattice is not yet regular: those rows by brute force.
    head = min(count, 512)
    found[:head] = (d[:head] @ d.T).topk(NEIGHBOURS + 1, dim=1).indices[:, 1:]
    return found


def neighbours(spacing_degrees: float, device: torch.device) -> Tensor:
    """The nearest directions of each of :func:`hemisphere`'s, ``(D, NEIGHBOURS)`` int64."""
    return _spiral_neighbours(_count(spacing_degrees)).to(device)


def candidate_terms(views: Views, directions: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor]:
    """The diffuse and specular terms of unit ``k_d`` and ``k_s`` for every direction ``(B, D, 3)`` as the normal,
    under each view's ``K`` lights and its ``alpha`` ``(B,)``: ``(B, K, 3, D)`` each, float64, no visibility."""
    b, d = directions.shape[:2]
    k = views.per_image.batch_size // b
    normal = directions.permute(0, 2, 1)[:, :, None].repeat_interleave(k, 0)  # (B * K, 3, 1, D)
    position = torch.zeros(1, 3, 1, d, dtype=torch.float64, device=directions.device)
    kw = {**views.shade_kw, "mask": None, "visibility": None,
          "view_direction": views.shade_kw["view_direction"].double()}
    shininess = alpha.double().repeat_interleave(k, 0).view(-1, 1, 1, 1)
    t = shade_terms(normal, position, None, views.per_image.to(torch.float64), Material(0.0, 1.0, 1.0, shininess),
                    **kw)
    return t.diffuse[:, :, 0].unflatten(0, (b, k)), t.specular[:, :, 0].unflatten(0, (b, k))


class PixelData(NamedTuple):
    """The screened pixels' data, float64: ``y`` ``(B, K, 3, P)`` the observations times weight and visibility,
    ``u1`` and ``u2`` ``(B, K, P)`` weight times visibility and times its square, ``y2`` ``(B, P)`` the weighted sum of
    squares of the observations (over processes)."""

    y: Tensor
    u1: Tensor
    u2: Tensor
    y2: Tensor
    raw2: Tensor  # (B, K, P) each observation's share of y2, this process's (not summed over processes)


def pixel_data(views: Views, obs: Observations, strip: Strip) -> PixelData:
    """The observations of ``strip``'s pixels, as :func:`screen` reads them."""
    k = obs.k_images
    b = obs.target.shape[0] // k
    w = strip.pack(obs.weight, k).double()[:, 0, 0].unflatten(0, (b, k))  # (B, K, P)
    w = w * strip.real[:, None]
    y = strip.pack(obs.target, k).double()[:, :, 0].unflatten(0, (b, k))  # (B, K, 3, P)
    vis = views.shade_kw["visibility"]
    v = torch.ones_like(w) if vis is None else strip.pack(vis, k).double()[:, 0, 0].unflatten(0, (b, k))
    raw2 = (w[:, :, None] * y * y).sum(2)
    return PixelData(y * (w * v)[:, :, None], w * v, w * v * v, obs.sync(raw2.sum(1)), raw2)


class ScreenResult(NamedTuple):
    """Per screened pixel ``(B, P)``: the best direction's index and cost; the lowest cost within
    ``separation`` of the reference direction (``near_cost``, its index ``near``); and ``(B, P, M)`` the best
    directions farther than that from it and from each other, their indices and costs (``far``, ``far_cost``;
    ``inf`` where none is left)."""

    best: Tensor
    best_cost: Tensor
    near_cost: Tensor
    far: Tensor
    far_cost: Tensor
    near: Tensor


def screen(data: PixelData, terms: tuple[Tensor, Tensor], specular: Tensor | None, directions: Tensor, sync,
           separation_degrees: float, reference: Tensor | None = None, far_count: int = 1,
           chunk_values: int = _CHUNK_VALUES, around: Tensor | None = None) -> ScreenResult:
    """Every pixel of ``data`` against every direction ``(B, D, 3)``, each at its best ``k_d``
    (``specular`` ``(B, 3)`` the views' ``k_s``, or ``None``: ``k_s`` is a per-pixel unknown too, in
    ``[0, FREE_SPECULAR_MAX]``, solved exactly with ``k_d``; ``terms`` from :func:`candidate_terms`).

    ``reference`` ``(B, P, 3)``: the direction to tell near and far from, per pixel (default: the best one);
    ``far_count``: how many far directions to return, each more than the separation from the others;
    ``chunk_values``: the most values of one ``(P, D)`` table of a chunk of pixels; ``around`` ``(D, m)``
    (:func:`neighbours`): the far directions are the screen's local minima only (the bottoms of other basins,
    not the slopes of the reference's), else any direction.
    """
    diffuse, spec = terms  # (B, K, 3, D)
    d = diffuse.shape[-1]
    p = data.y2.shape[1]
    cos_sep = math.cos(math.radians(separation_degrees))
    chunk = max(1, chunk_values // max(d, 1))
    out = []
    for lo in range(0, p, chunk):
        sl = slice(lo, min(p, lo + chunk))
        if specular is None:
            cost = _cost_free_specular(data, diffuse, spec, sl, sync)
        else:
            cost = _cost_held_specular(data, diffuse, spec, specular, sl, sync)
        cost = cost.clamp_min(0)
        best_cost, best = cost.min(-1)
        ref = directions.gather(1, best[..., None].expand(-1, -1, 3)) if reference is None else reference[:, sl]
        near = torch.einsum("bpi,bdi->bpd", ref.double(), directions) > cos_sep
        near_cost, near_index = torch.where(near, cost, math.inf).min(-1)
        # The best direction away from the reference, then the best away from it and the reference, ...:
        # the bottoms of up to `far_count` other basins, among the _FAR_POOL lowest directions away from it
        # (those that are local minima, with `around`).
        away = torch.where(near, math.inf, cost)
        pool_cost, pool = away.topk(min(_FAR_POOL, d), dim=-1, largest=False)  # (B, Pc, T)
        if around is not None:
            ring = around[pool]  # (B, Pc, T, m)
            lowest_around = cost.gather(-1, ring.flatten(-2)).unflatten(-1, ring.shape[-2:]).amin(-1)
            pool_cost = torch.where(pool_cost <= lowest_around, pool_cost, math.inf)
        pool_dir = directions[:, None].expand(-1, pool.shape[1], -1, -1).gather(
            2, pool[..., None].expand(-1, -1, -1, 3))  # (B, Pc, T, 3)
        fars, far_costs = [], []
        for _ in range(far_count):
            c_m, k_m = pool_cost.min(-1)
            fars.append(pool.gather(-1, k_m[..., None])[..., 0])
            far_costs.append(c_m)
            picked = pool_dir.gather(2, k_m[..., None, None].expand(-1, -1, 1, 3))  # (B, Pc, 1, 3)
            pool_cost = torch.where((pool_dir * picked).sum(-1) > cos_sep, math.inf, pool_cost)
        out.append((best, best_cost, near_cost, torch.stack(fars, -1), torch.stack(far_costs, -1), near_index))
    return ScreenResult(*(torch.cat(parts, 1) for parts in zip(*out)))


def _products(left: Tensor, right: Tensor, sync) -> Tensor:
    """``sum_k left[b, k, p] right[b, k, d]`` over processes: ``(B, P, D)``."""
    return sync(torch.einsum("bkp,bkd->bpd", left, right))


def _cost_held_specular(data: PixelData, diffuse: Tensor, spec: Tensor, specular: Tensor, sl: slice,
                        sync) -> Tensor:
    """``(B, P, D)`` the cost of pixels ``sl`` at their best ``k_d``, ``k_s`` ``(B, 3)`` held."""
    ks = specular.double()[:, None, :, None]  # (B, 1, 3, 1)
    y, u2 = data.y[..., sl], data.u2[..., sl]
    # Per channel q_c = sum_k w v (y - v k_s S) D and b_c = sum_k w v^2 D^2 (k_d's normal equation), and the part
    # of the cost without k_d, sum_c sum_k (-2 w v y k_s S + w v^2 k_s^2 S^2): each one product over 2K or 6K rows.
    u2c = u2[:, :, None].expand(-1, -1, 3, -1)
    cost = _products(torch.cat([y, u2c], 1).flatten(1, 2), torch.cat([-2 * ks * spec, (ks * spec) ** 2], 1)
                     .flatten(1, 2), sync) + data.y2[:, sl, None]
    for c in range(3):
        q = _products(torch.cat([y[:, :, c], u2], 1), torch.cat([diffuse[:, :, c], -ks[:, :, c] * diffuse[:, :, c]
                                                                  * spec[:, :, c]], 1), sync)
        den = _products(u2, diffuse[:, :, c] ** 2, sync)
        # In place, these tables being the screen's cost. Where den = 0 every w v D is 0, so q is 0 too.
        cost.sub_(q.clamp_(min=0).square_().div_(den.clamp_(min=1e-300)))
    return cost


def _cost_free_specular(data: PixelData, diffuse: Tensor, spec: Tensor, sl: slice, sync) -> Tensor:
    """``(B, P, D)`` the cost of pixels ``sl`` at their best ``k_d >= 0`` and ``0 <= k_s <= FREE_SPECULAR_MAX``
    per channel.

    The bound matters: where a direction's highlight barely reaches a pixel (a specular column of 1e-40), an
    unbounded ``k_s`` would scale it up to explain anything, and every such direction would look good.
    """
    y, u2 = data.y[..., sl], data.u2[..., sl]
    top = FREE_SPECULAR_MAX
    cost = data.y2[:, sl, None].expand(-1, -1, diffuse.shape[-1])
    for c in range(3):
        dc, sc = diffuse[:, :, c], spec[:, :, c]
        a, e = _products(y[:, :, c], dc, sync), _products(y[:, :, c], sc, sync)
        bb, ff, gg = _products(u2, dc * dc, sync), _products(u2, dc * sc, sync), _products(u2, sc * sc, sync)
        safe_b, safe_g = bb.clamp_min(1e-300), gg.clamp_min(1e-300)
        # The optimum of a convex quadratic over the box is the constrained optimum of one of its faces: the
        # cost falls by the largest reduction among k_s = 0 (k_d >= 0 free), k_d = 0 (k_s clipped to the box),
        # k_s at its bound (k_d >= 0 free) and the interior, where feasible.
        on_d = torch.where(bb > 0, a.clamp_min(0) ** 2 / safe_b, 0.0)
        s_only = torch.where(gg > 0, (e / safe_g).clamp(0, top), 0.0)
        on_s = 2 * s_only * e - s_only ** 2 * gg
        rest = a - top * ff
        at_top = 2 * top * e - top ** 2 * gg + torch.where(bb > 0, rest.clamp_min(0) ** 2 / safe_b, 0.0)
        det = bb * gg - ff * ff
        ok = det > 1e-12 * (bb * gg).clamp_min(1e-300)
        safe = torch.where(ok, det, 1.0)
        xd, xs = (a * gg - e * ff) / safe, (e * bb - a * ff) / safe
        inside = torch.where(ok & (xd >= 0) & (xs >= 0) & (xs <= top), a * xd + e * xs, 0.0)
        cost = cost - torch.maximum(torch.maximum(on_d, on_s), torch.maximum(at_top, inside))
    return cost


def view_constants(theta: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
    """``(k_s (B, 3), alpha (B,))`` float64 of the parameters, one row per view."""
    return to_positive(theta["specular"]).double(), to_alpha(theta["shininess"]).double()[:, 0]
