"""Surfaces for photometric stereo that the older tests do not use, and the scenes made of them: a tilted torus
(sphere-traced from its signed distance), a bumpy height field ``z = 0.1 sin(5x) cos(4y)`` and a sphere with a
``k_d`` texture, seen by an orthographic camera down -z, under K random directional lights. The images are
rendered by tp.shade, the truth is the G-buffer's normals. benchmarks/bench_fit.py measures the same scenes."""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

import torchphong as tp
from torchphong.synthetic import sphere_gbuffer

__all__ = ["SURFACES", "StereoCase", "lambertian_baseline", "lit_count", "shadowed_case", "stereo_case", "surface"]

SURFACES = ("torus", "bumpy", "textured-sphere")


def _torus(size: int, tilt_degrees: float = 35.0) -> tuple[torch.Tensor, torch.Tensor]:
    """A torus (radii 0.62 and 0.28) tilted about x, orthographic rays down -z over [-1, 1]^2: ``(normal
    (1, 3, H, W), mask (1, 1, H, W))``."""
    big, small = 0.62, 0.28
    c, s = math.cos(math.radians(tilt_degrees)), math.sin(math.radians(tilt_degrees))
    rot = torch.tensor([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]], dtype=torch.float64)  # torus frame -> world
    t = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(-t, t, indexing="ij")
    origin = torch.stack([x, y, torch.full_like(x, 2.0)], -1)  # (H, W, 3)
    direction = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)

    def sdf(p):  # p in the world frame; the torus' axis is its local z
        q = p @ rot
        ring = torch.sqrt(q[..., 0] ** 2 + q[..., 1] ** 2) - big
        return torch.sqrt(ring ** 2 + q[..., 2] ** 2) - small

    depth = torch.zeros_like(x)
    for _ in range(300):
        depth = depth + sdf(origin + depth[..., None] * direction)
    point = origin + depth[..., None] * direction
    hit = sdf(point).abs() < 1e-9
    q = point @ rot
    radial = torch.sqrt(q[..., 0] ** 2 + q[..., 1] ** 2).clamp_min(1e-12)
    centre = torch.stack([q[..., 0] / radial * big, q[..., 1] / radial * big, torch.zeros_like(radial)], -1)
    local = q - centre
    normal = (local / local.norm(dim=-1, keepdim=True)) @ rot.T
    normal = torch.where(hit[..., None], normal, 0.0)
    return normal.permute(2, 0, 1)[None].float(), hit[None, None]


def _height_field(size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``z = 0.1 sin(5x) cos(4y)`` over [-1, 1]^2, every pixel: ``(normal, mask)``."""
    t = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(-t, t, indexing="ij")
    zx = 0.5 * torch.cos(5 * x) * torch.cos(4 * y)
    zy = -0.4 * torch.sin(5 * x) * torch.sin(4 * y)
    n = torch.stack([-zx, -zy, torch.ones_like(x)])
    return (n / n.norm(dim=0))[None].float(), torch.ones(1, 1, size, size, dtype=torch.bool)


def surface(name: str, size: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(normal (1, 3, H, W), mask (1, 1, H, W), k_d (1, 3, H, W))`` of one of :data:`SURFACES`."""
    if name == "torus":
        normal, mask = _torus(size)
    elif name == "bumpy":
        normal, mask = _height_field(size)
    elif name == "textured-sphere":
        g = sphere_gbuffer(size, size)
        normal, mask = g.normal, g.mask
    else:
        raise ValueError(f"surface: expected one of {SURFACES}, got {name!r}")
    kd = torch.tensor([0.6, 0.5, 0.4]).view(1, 3, 1, 1).expand(1, 3, size, size).clone()
    if name == "textured-sphere":
        t = torch.arange(size, dtype=torch.float32) / size
        yy, xx = torch.meshgrid(t, t, indexing="ij")
        stripes = 0.5 + 0.4 * torch.sin(2 * math.pi * 3 * xx) * torch.cos(2 * math.pi * 2 * yy)
        kd = torch.stack([stripes, 0.9 - 0.6 * xx, 0.2 + 0.6 * yy])[None]
    return normal, mask, torch.where(mask, kd, 0.0)


class StereoCase(NamedTuple):
    normal: torch.Tensor  # (1, 3, H, W) the truth
    mask: torch.Tensor  # (1, 1, H, W)
    lights: tp.Lights  # K directional lights, white, diffuse and specular 1
    view: torch.Tensor  # (1, 3)
    images: torch.Tensor  # (1, K, 3, H, W)
    material: tp.Material  # the truth: k_d (1, 3, H, W), k_s and alpha scalars
    directions: torch.Tensor  # (K, 3) unit, toward the lights


def stereo_case(name: str, size: int, k: int, seed: int, noise: float = 0.0, alpha: float = 50.0,
                specular: float = 0.5, elevation: tuple[float, float] = (15.0, 75.0),
                visibility: torch.Tensor | None = None) -> StereoCase:
    """One photometric-stereo case: ``k`` lights at random azimuths and elevations in ``elevation`` degrees
    (seeded), the surface's ``k_d``, ``k_s`` and ``alpha`` given, Gaussian noise ``noise`` (seeded too);
    ``visibility`` ``(1, K, H, W)`` shadows the renders."""
    normal, mask, kd = surface(name, size)
    gen = torch.Generator().manual_seed(1000 + seed)
    az = torch.rand(k, generator=gen, dtype=torch.float64) * 2 * math.pi
    lo, hi = elevation
    el = torch.deg2rad(lo + (hi - lo) * torch.rand(k, generator=gen, dtype=torch.float64))
    dirs = torch.stack([torch.cos(az) * torch.cos(el), torch.sin(az) * torch.cos(el), torch.sin(el)], -1).float()
    material = tp.Material(0.0, kd, specular, alpha)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    position = torch.zeros(1, 3, size, size)
    images = torch.stack([tp.shade(normal, position, None, tp.Lights.directional(
        dirs[None, i:i + 1], torch.ones(1, 1, 3), torch.ones(1, 1, 3)), material, view_direction=view, mask=mask,
        visibility=None if visibility is None else visibility[:, i:i + 1]) for i in range(k)], 1)
    if noise:
        images = images + noise * torch.randn(images.shape, generator=torch.Generator().manual_seed(2000 + seed))
    lights = tp.Lights.directional(dirs[None], torch.ones(1, k, 3), torch.ones(1, k, 3))
    return StereoCase(normal, mask, lights, view, images, material, dirs)


def lit_count(case: StereoCase, visibility: torch.Tensor | None = None) -> torch.Tensor:
    """``(1, 1, H, W)`` how many of the lights reach each pixel (``N . L > 0``, and not hidden)."""
    lit = torch.einsum("bchw,kc->bkhw", case.normal, case.directions) > 0
    if visibility is not None:
        lit = lit & (visibility > 0)
    return (lit & case.mask).sum(1, keepdim=True)


def lambertian_baseline(case: StereoCase, visibility: torch.Tensor | None = None) -> torch.Tensor:
    """The Lambertian least-squares normals given the true shadows: per pixel, ``I_k = rho L_k . N`` over the
    lights that reach it (``N . L > 0`` at the true normal, and not hidden): ``(1, 3, H, W)`` unit."""
    lit = (torch.einsum("bchw,kc->bkhw", case.normal, case.directions) > 0) & case.mask
    if visibility is not None:
        lit = lit & (visibility > 0)
    grey = case.images.double().mean(2)  # (1, K, H, W)
    w = lit.double()
    d = case.directions.double()
    a = torch.einsum("bkhw,ki,kj->bhwij", w, d, d) + 1e-9 * torch.eye(3, dtype=torch.float64)
    rhs = torch.einsum("bkhw,ki->bhwi", w * grey, d)
    g = torch.linalg.solve(a, rhs[..., None])[..., 0].permute(0, 3, 1, 2)
    return (g / g.norm(dim=1, keepdim=True).clamp_min(1e-300)).float()


def shadowed_case(size: int, k: int, seed: int, noise: float = 0.0, alpha: float = 50.0) -> tuple[StereoCase,
                                                                                                   torch.Tensor]:
    """A ball over a floor seen from high above (a long lens: nearly orthographic), under ``k`` suns at 30-70
    degrees elevation (seeded): the ball casts shadows on the floor, found by :func:`tp.gbuffer.visibility`,
    and the images are rendered with them. Returns the case (rendered with the shadows) and the visibility
    ``(1, K, H, W)``."""
    import trimesh

    from torchphong.camera import look_at
    from torchphong.gbuffer import from_mesh, visibility

    floor = trimesh.creation.box((6.0, 6.0, 0.2))
    floor.apply_translation((0.0, 0.0, -0.1))
    ball = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
    ball.apply_translation((0.0, 0.0, 0.75))
    scene = [floor, ball]
    cam = look_at((0.0, 0.0, 40.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), height=size, width=size, fov_degrees=4.0)
    g = from_mesh(scene, cam, normals="smooth")
    gen = torch.Generator().manual_seed(3000 + seed)
    az = torch.rand(k, generator=gen, dtype=torch.float64) * 2 * math.pi
    el = torch.deg2rad(30 + 40 * torch.rand(k, generator=gen, dtype=torch.float64))
    dirs = torch.stack([torch.cos(az) * torch.cos(el), torch.sin(az) * torch.cos(el), torch.sin(el)], -1).float()
    lights = tp.Lights.directional(dirs[None], torch.ones(1, k, 3), torch.ones(1, k, 3))
    vis = visibility(g, lights, scene)
    kd = torch.tensor([0.6, 0.5, 0.4]).view(1, 3, 1, 1).expand(1, 3, size, size)
    material = tp.Material(0.0, torch.where(g.mask, kd, 0.0), 0.5, alpha)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    images = torch.stack([tp.shade(g.normal, g.position, None, tp.Lights.directional(
        dirs[None, i:i + 1], torch.ones(1, 1, 3), torch.ones(1, 1, 3)), material, view_direction=view, mask=g.mask,
        visibility=vis[:, i:i + 1]) for i in range(k)], 1)
    if noise:
        images = images + noise * torch.randn(images.shape, generator=torch.Generator().manual_seed(4000 + seed))
    return StereoCase(g.normal, g.mask, lights, view, images, material, dirs), vis
