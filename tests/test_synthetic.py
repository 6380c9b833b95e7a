"""Analytic sphere G-buffers against closed forms."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from reference import reference_shade

import torchphong as tp
from torchphong.synthetic import sphere_gbuffer


def sphere_hits(h, w, fov_degrees, center, radius):
    """Closed form, float64 numpy: unit rays through pixel centres (camera at 0 looking down -z, +y up) and
    the first hit on one sphere: (mask, (H, W, 3) position)."""
    f = 0.5 * h / math.tan(math.radians(fov_degrees) / 2)
    v, u = np.mgrid[0:h, 0:w].astype(np.float64) + 0.5
    rays = np.stack([(u - w / 2) / f, -(v - h / 2) / f, -np.ones_like(u)], -1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    c = np.asarray(center, dtype=np.float64)
    b = rays @ c
    disc = b * b - c @ c + radius**2
    t = b - np.sqrt(np.maximum(disc, 0))
    mask = (disc > 0) & (t > 0)
    return mask, np.where(mask[..., None], rays * t[..., None], 0.0)


class TestSphereGBuffer:
    def test_cardinality(self):
        g = sphere_gbuffer(9, 13, batch=2, dtype=torch.float64)
        assert g.position.shape == g.normal.shape == (2, 3, 9, 13)
        assert g.mask.shape == g.depth.shape == g.material_id.shape == (2, 1, 9, 13)
        assert g.mask.dtype == torch.bool and g.material_id.dtype == torch.long
        # every batch element is the same view: the closed-form hits of the default sphere
        mask, position = sphere_hits(9, 13, 45.0, (0.0, 0.0, -3.0), 1.0)
        assert mask.any() and not mask.all()
        for k in range(2):
            assert (g.mask[k, 0].numpy() == mask).all()
            np.testing.assert_allclose(g.position[k].permute(1, 2, 0).numpy(), position, rtol=0, atol=1e-14)
            np.testing.assert_allclose(g.depth[k, 0].numpy(), -position[..., 2], rtol=0, atol=1e-14)
            assert (g.material_id[k, 0].numpy() == np.where(mask, 0, -1)).all()

    def test_unit_on_sphere(self):
        g = sphere_gbuffer(40, 40, centers=((0.2, -0.1, -3.0),), radii=(0.8,), dtype=torch.float64)
        m = g.mask[0, 0]
        c = torch.tensor([0.2, -0.1, -3.0], dtype=torch.float64).view(3, 1, 1)
        radius = (g.position[0] - c).norm(dim=0)[m]
        # measured: 2.7e-15 (radius), 3.3e-15 (normal length)
        torch.testing.assert_close(radius, torch.full_like(radius, 0.8), rtol=0, atol=2e-14)
        torch.testing.assert_close(g.normal[0].norm(dim=0)[m], torch.ones_like(radius), rtol=0, atol=2e-14)
        # the normal is the outward radial direction
        torch.testing.assert_close(g.normal[0][:, m], (g.position[0] - c)[:, m] / 0.8, rtol=0, atol=2e-14)
        assert (g.normal[0][:, ~m] == 0).all() and (g.material_id[0, 0][~m] == -1).all()

    def test_unit_silhouette_area(self):
        # A unit sphere at distance d subtends a disc of angular radius asin(1/d); its image area in
        # pixels is pi * (f * tan(asin(1/d)))^2 for a pinhole with focal f.
        h = w = 200
        d = 4.0
        g = sphere_gbuffer(h, w, centers=((0.0, 0.0, -d),), radii=(1.0,), fov_degrees=40.0)
        f = 0.5 * h / math.tan(math.radians(20.0))
        expected = math.pi * (f * math.tan(math.asin(1 / d))) ** 2
        assert abs(g.mask.sum().item() - expected) / expected < 0.01

    def test_shade_with_gbuffer_mapping(self):
        g = sphere_gbuffer(8, 8)
        g.material = tp.Material(0.1, 0.5, 0.5, 10.0)
        lights = tp.Lights.directional(torch.tensor([[[0.0, 0.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        cam = torch.zeros(3)
        image = tp.shade(**g, camera_position=cam, lights=lights)
        torch.testing.assert_close(image, g.shade(cam, lights), rtol=0, atol=0)
        assert set(g.keys()) == {"normal", "position", "mask", "material"}
        # and the values: the float64 reference on the same (float32) G-buffer; measured 3.3e-7
        ref = reference_shade(g.normal, g.position, cam, lights, g.material, mask=g.mask)
        assert ref.max() > 0.5  # the highlight faces the camera
        np.testing.assert_allclose(image.numpy(), ref, rtol=0, atol=1e-6)

    def test_exception(self):
        with pytest.raises(ValueError, match="height, width"):
            sphere_gbuffer(0, 4)
        with pytest.raises(ValueError, match="radii"):
            sphere_gbuffer(4, 4, radii=(-1.0,))
