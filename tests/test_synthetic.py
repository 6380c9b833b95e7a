"""Analytic sphere G-buffers against closed forms."""

from __future__ import annotations

import math

import pytest
import torch

import torchphong as tp
from torchphong.synthetic import sphere_gbuffer


class TestSphereGBuffer:
    def test_cardinality(self):
        g = sphere_gbuffer(9, 13, batch=2, dtype=torch.float64)
        assert g.position.shape == g.normal.shape == (2, 3, 9, 13)
        assert g.mask.shape == g.depth.shape == g.material_id.shape == (2, 1, 9, 13)
        assert g.mask.dtype == torch.bool and g.material_id.dtype == torch.long

    def test_unit_on_sphere(self):
        g = sphere_gbuffer(40, 40, centers=((0.2, -0.1, -3.0),), radii=(0.8,), dtype=torch.float64)
        m = g.mask[0, 0]
        c = torch.tensor([0.2, -0.1, -3.0], dtype=torch.float64).view(3, 1, 1)
        radius = (g.position[0] - c).norm(dim=0)[m]
        torch.testing.assert_close(radius, torch.full_like(radius, 0.8))
        torch.testing.assert_close(g.normal[0].norm(dim=0)[m], torch.ones_like(radius))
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
        torch.testing.assert_close(image, g.shade(cam, lights))
        assert set(g.keys()) == {"normal", "position", "mask", "material"}

    def test_exception(self):
        with pytest.raises(ValueError, match="height, width"):
            sphere_gbuffer(0, 4)
        with pytest.raises(ValueError, match="radii"):
            sphere_gbuffer(4, 4, radii=(-1.0,))
