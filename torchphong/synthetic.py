"""Analytic G-buffers that need no mesh: spheres seen by a pinhole camera looking down -z.

Exact (ray-sphere intersection in closed form), fast and dependency-free: they serve the demo, the tests and
synthetic data for fitting. The camera sits at the origin of the world frame looking along -z, +y up.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor

from .gbuffer import GBuffer

__all__ = ["sphere_gbuffer"]


def sphere_gbuffer(
    height: int = 128,
    width: int = 128,
    *,
    centers: Sequence[Sequence[float]] = ((0.0, 0.0, -3.0),),
    radii: Sequence[float] = (1.0,),
    fov_degrees: float = 45.0,
    batch: int = 1,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> GBuffer:
    """Ray-cast spheres analytically into a :class:`~torchphong.GBuffer`.

    Args:
        height, width: image size in pixels, > 0.
        centers: sphere centres, world frame (the camera is at the origin looking down -z).
        radii: one radius per centre, > 0.
        fov_degrees: vertical field of view.
        batch: ``B``; every batch element is the same view.

    Returns:
        A GBuffer with ``(B, 3, H, W)`` position and unit normal, ``(B, 1, H, W)`` mask, depth (distance along
        -z) and ``material_id`` (index of the sphere hit, -1 on background).

    Example:
        >>> g = sphere_gbuffer(32, 48)
        >>> g.normal.shape, bool(g.mask[0, 0, 16, 24]), bool(g.mask[0, 0, 0, 0])
        (torch.Size([1, 3, 32, 48]), True, False)
    """
    if height <= 0 or width <= 0:
        raise ValueError(f"height, width: expected positive sizes, got {height}x{width}")
    if len(centers) != len(radii) or any(r <= 0 for r in radii):
        raise ValueError(f"radii: expected one positive radius per centre, got {list(radii)} for {len(centers)}")
    kw = {"device": device, "dtype": torch.float64}
    focal = 0.5 * height / math.tan(math.radians(fov_degrees) / 2)
    ys, xs = torch.meshgrid(torch.arange(height, **kw) + 0.5, torch.arange(width, **kw) + 0.5, indexing="ij")
    rays = torch.stack([(xs - width / 2) / focal, -(ys - height / 2) / focal, -torch.ones_like(xs)])
    rays = rays / rays.norm(dim=0, keepdim=True)  # (3, H, W) unit rays from the origin
    best = torch.full((height, width), math.inf, **kw)
    ident = torch.full((height, width), -1, dtype=torch.long, device=device)
    normal = torch.zeros(3, height, width, **kw)
    for i, (c, r) in enumerate(zip(centers, radii)):
        c = torch.tensor(c, **kw).view(3, 1, 1)
        b = (rays * c).sum(0)
        disc = b * b - (c * c).sum() + r * r
        t = b - torch.sqrt(disc.clamp_min(0))
        hit = (disc > 0) & (t > 0) & (t < best)
        best = torch.where(hit, t, best)
        ident = torch.where(hit, torch.full_like(ident, i), ident)
        normal = torch.where(hit, (rays * t - c) / r, normal)
    mask = ident >= 0
    t = torch.where(mask, best, torch.zeros_like(best))
    position = rays * t
    depth = -position[2:3]

    def batched(x: Tensor) -> Tensor:
        x = x.unsqueeze(0).expand(batch, *x.shape).clone()
        return x.to(dtype) if x.is_floating_point() else x

    return GBuffer(position=batched(position), normal=batched(normal), mask=batched(mask[None]),
                   depth=batched(depth), material_id=batched(ident[None]))
