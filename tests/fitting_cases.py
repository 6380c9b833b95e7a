"""The scenes the fit tests share: spheres rendered by torchphong from known materials and lights, and the calls
and error measures the tests make of them (benchmarks/bench_fit.py times the same scenes)."""

from __future__ import annotations

import dataclasses
import math

import torch

import torchphong as tp
from torchphong.fit.material_fit import QUANTITIES
from torchphong.synthetic import sphere_gbuffer

__all__ = ["AMBIENT", "CAMERA", "LIGHT_COLOURS", "LIGHT_DIRS", "StandInScene", "angular_error", "as3", "error_stats",
           "fit", "fit_scene", "fit_with", "four_lights", "random_light_scene", "scene_truth", "sphere_scene",
           "stand_in_scene", "stereo_scene", "three_spheres"]

CAMERA = torch.zeros(3)
LIGHT_DIRS = ((1.0, 1.0, 1.0), (-1.0, 0.5, 1.0), (0.3, -1.0, 1.0), (-0.5, -0.6, 1.5))
LIGHT_COLOURS = ((1.0, 0.9, 0.8), (0.5, 0.5, 0.6), (0.4, 0.4, 0.4), (0.3, 0.35, 0.3))
AMBIENT = torch.tensor([0.3, 0.3, 0.3])


def four_lights(dtype=torch.float32, per_image=False) -> tp.Lights:
    """The 4 lights of the material-fit scenes: directional, coloured. ``per_image``: 4 light sets of one light each
    (B = 4)."""
    d = torch.tensor([LIGHT_DIRS], dtype=dtype)
    c = torch.tensor([LIGHT_COLOURS], dtype=dtype)
    if per_image:
        d, c = d.transpose(0, 1), c.transpose(0, 1)
    return tp.Lights.directional(d, c, torch.ones_like(c))


def sphere_scene(size=64, dtype=torch.float32, material=None, lights=None, noise=0.0, seed=0):
    """A sphere under :func:`four_lights` (or ``lights``), shaded with a known global material and, given ``noise``,
    seeded Gaussian noise: ``(gbuffer, lights, material, image)``."""
    g = sphere_gbuffer(size, size, dtype=dtype)
    lights = four_lights(dtype) if lights is None else lights
    material = material or tp.Material(torch.tensor([0.15, 0.1, 0.05], dtype=dtype),
                                       torch.tensor([0.7, 0.4, 0.2], dtype=dtype),
                                       torch.tensor([0.3, 0.35, 0.4], dtype=dtype), 35.0)
    image = tp.shade(g.normal, g.position, CAMERA.to(dtype), lights, material, ambient_light=AMBIENT.to(dtype),
                     mask=g.mask)
    if noise:
        gen = torch.Generator().manual_seed(seed)
        image = image + noise * torch.randn(image.shape, generator=gen, dtype=dtype)
    return g, lights, material, image


def three_spheres(size=64, dtype=torch.float32):
    """Three spheres of material ids 0, 1 and 2, each its own material: ``(gbuffer, lights, (ka, kd, ks, alpha),
    image)`` with one row per id in the tables."""
    g = sphere_gbuffer(size, size, centers=((-1.2, -0.4, -4.5), (1.2, -0.4, -4.5), (0.0, 1.1, -5.0)),
                       radii=(0.9, 0.9, 0.8), dtype=dtype)
    ka = torch.tensor([[0.1, 0.05, 0.05], [0.05, 0.1, 0.2], [0.2, 0.2, 0.2]], dtype=dtype)
    kd = torch.tensor([[0.8, 0.1, 0.1], [0.1, 0.3, 0.8], [0.5, 0.5, 0.5]], dtype=dtype)
    ks = torch.tensor([[0.6, 0.6, 0.6], [0.2, 0.2, 0.3], [0.4, 0.3, 0.3]], dtype=dtype)
    alpha = torch.tensor([60.0, 8.0, 20.0], dtype=dtype)
    ids = g.material_id.clamp_min(0)[:, 0]
    material = tp.Material(ka[ids].permute(0, 3, 1, 2), kd[ids].permute(0, 3, 1, 2), ks[ids].permute(0, 3, 1, 2),
                           alpha[ids][:, None])
    lights = four_lights(dtype)
    image = tp.shade(g.normal, g.position, CAMERA.to(dtype), lights, material, ambient_light=AMBIENT.to(dtype),
                     mask=g.mask)
    return g, lights, (ka, kd, ks, alpha), image


def fit(image, g, lights, **kw):
    """``fit_material`` of ``image`` on the G-buffer ``g`` with the scenes' camera and ambient light, no progress bar
    unless asked."""
    kw.setdefault("progress", False)
    return tp.fit.fit_material(image, g.normal, g.position, CAMERA.to(image.dtype), lights,
                               ambient_light=AMBIENT.to(image.dtype), mask=g.mask, **kw)


def as3(v):
    """A material constant, scalar or RGB, as 3 values."""
    return torch.as_tensor(v).flatten().expand(3) if torch.as_tensor(v).numel() == 1 else torch.as_tensor(v).flatten()


def fit_scene(sc, observed, **kw):
    """``fit_material`` of ``observed`` on the G-buffer, camera and lights of the scene ``sc``
    (a ``tp.scene.Scene``), one group per material id."""
    g = sc.gbuffer
    kw.setdefault("progress", False)
    return tp.fit.fit_material(observed, g.normal, g.position, sc.camera_position, sc.lights,
                               ambient_light=sc.ambient_light, mask=g.mask, groups=g.material_id, **kw)


def scene_truth(sc, r) -> dict[str, torch.Tensor]:
    """The true values of the scene ``sc`` laid out as the tables of its fit ``r``: one row per fitted id."""
    return {q: torch.stack([as3(getattr(sc.materials[i], q)).double()[: r.tables[q].shape[1]]
                            for i in r.ids.tolist()]) for q in QUANTITIES}


def stereo_scene(size, noise=0.0, k=8, seed=0):
    """The normal-recovery case: k directional lights around the view axis, shiny (alpha 50, k_s 0.5)."""
    g = sphere_gbuffer(size, size)
    az = torch.arange(k) * 2 * math.pi / k
    el = math.radians(50)
    dirs = torch.stack([torch.cos(az) * math.cos(el), torch.sin(az) * math.cos(el),
                        torch.full((k,), math.sin(el))], -1)[None]
    material = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.5, 50.0)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    images = torch.stack([
        tp.shade(g.normal, g.position, None, tp.Lights.directional(dirs[:, i:i + 1], torch.ones(1, 1, 3),
                                                                   torch.ones(1, 1, 3)),
                 material, view_direction=view, mask=g.mask) for i in range(k)], 1)
    if noise:
        images = images + noise * torch.randn(images.shape, generator=torch.Generator().manual_seed(seed))
    lights = tp.Lights.directional(dirs, torch.ones(1, k, 3), torch.ones(1, k, 3))
    return g, lights, view, images


def random_light_scene(size, seed, noise=0.0, visibility=None):
    """Normal recovery under lights not chosen to suit it: 8 directional lights at random directions (azimuth
    uniform, elevation 30-75 degrees, seeded), alpha 50, k_s 0.5, k_d (0.6, 0.5, 0.4); ``visibility``
    ``(1, 8, H, W)`` shadows the renders."""
    gen = torch.Generator().manual_seed(seed)
    az = torch.rand(8, generator=gen, dtype=torch.float64) * 2 * math.pi
    el = torch.deg2rad(30 + 45 * torch.rand(8, generator=gen, dtype=torch.float64))
    dirs = torch.stack([torch.cos(az) * torch.cos(el), torch.sin(az) * torch.cos(el), torch.sin(el)], -1)
    dirs = dirs[None].float()
    g = sphere_gbuffer(size, size)
    true = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.5, 50.0)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    images = torch.stack([tp.shade(g.normal, g.position, None, tp.Lights.directional(
        dirs[:, i:i + 1], torch.ones(1, 1, 3), torch.ones(1, 1, 3)), true, view_direction=view, mask=g.mask,
        visibility=None if visibility is None else visibility[:, i:i + 1]) for i in range(8)], 1)
    if noise:
        images = images + noise * torch.randn(images.shape, generator=torch.Generator().manual_seed(100 + seed))
    return g, tp.Lights.directional(dirs, torch.ones(1, 8, 3), torch.ones(1, 8, 3)), view, images


def error_stats(r, g, normal=None):
    """(mean, p99, max) angular error in degrees of ``normal`` (default ``r.normal``) over the solved pixels."""
    normal = r.normal if normal is None else normal
    err = torch.rad2deg(torch.acos((normal * g.normal).sum(1).clamp(-1, 1)))[r.solved[:, 0]].double()
    return float(err.mean()), float(torch.quantile(err, 0.99)), float(err.max())


def angular_error(a, b, mask):
    cos = (a * b).sum(1).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos))[mask[:, 0]].mean())


def fit_with(image, g, lights, options, **kw):
    """``fit`` with ``options=`` instead of ``fit``'s own ``progress=False`` keyword."""
    return tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, ambient_light=AMBIENT, mask=g.mask,
                               options=options, **kw)


@dataclasses.dataclass
class StandInScene:
    """The fields of torchphong.scene.Scene that ``torchphong fit`` uses, built from analytic spheres."""

    gbuffer: object
    lights: tp.Lights
    camera: object
    camera_position: torch.Tensor
    materials: list
    ambient_light: torch.Tensor

    def render(self, model="phong", **kw):
        return self.gbuffer.shade(self.camera_position, self.lights, ambient_light=self.ambient_light, model=model,
                                  **kw)


def stand_in_scene(height, width):
    g, lights, (ka, kd, ks, alpha), _ = three_spheres(height)
    ids = g.material_id.clamp_min(0)[:, 0]
    g.material = tp.Material(ka[ids].permute(0, 3, 1, 2), kd[ids].permute(0, 3, 1, 2), ks[ids].permute(0, 3, 1, 2),
                             alpha[ids][:, None])
    materials = [tp.Material(ka[i], kd[i], ks[i], float(alpha[i])) for i in range(3)]
    return StandInScene(g, lights, None, torch.zeros(1, 3), materials, AMBIENT)
