"""tp.shade and tp.PhongShading captured whole: torch.compile with fullgraph=True (the eager backend, forward and
backward, and inductor) and torch.export with dynamic batch, image and light sizes."""

from __future__ import annotations

import pytest
import torch
from conftest import random_gbuffer, random_lights, random_material

import torchphong as tp


class TestCompile:
    def _inputs(self):
        n, p = random_gbuffer(2, 4, 5, dtype=torch.float32)
        lights = random_lights(2, 3, dtype=torch.float32)
        mat = random_material(2, 4, 5, dtype=torch.float32)
        return n, p, torch.tensor([0.0, 0.0, 3.0]), lights, mat

    @pytest.mark.parametrize("model", tp.MODELS)
    def test_dynamo_fullgraph(self, model):
        n, p, cam, lights, mat = self._inputs()
        mask = torch.rand(2, 1, 4, 5, generator=torch.Generator().manual_seed(81)) > 0.2
        eager = tp.shade(n, p, cam, lights, mat, model=model, mask=mask)
        compiled = torch.compile(tp.shade, fullgraph=True, backend="eager")
        torch.testing.assert_close(compiled(n, p, cam, lights, mat, model=model, mask=mask), eager)

    def test_dynamo_fullgraph_backward(self):
        n, p, cam, lights, mat = self._inputs()
        n.requires_grad_()
        compiled = torch.compile(tp.shade, fullgraph=True, backend="eager")
        compiled(n, p, cam, lights, mat).sum().backward()
        g = n.grad.clone()
        n.grad = None
        tp.shade(n, p, cam, lights, mat).sum().backward()
        torch.testing.assert_close(g, n.grad)

    def test_inductor(self):
        n, p, cam, lights, mat = self._inputs()
        layer = tp.PhongShading(model="phong-fast", lambda_form="cross")
        compiled = torch.compile(layer, fullgraph=True)
        torch.testing.assert_close(compiled(n, p, cam, lights, mat), layer(n, p, cam, lights, mat),
                                   rtol=1e-5, atol=1e-5)

    def test_torch_export_dynamic_shapes(self):
        class Scene(torch.nn.Module):
            def __init__(self):
                super().__init__()
                self.layer = tp.PhongShading(model="blinn-phong")

            def forward(self, n, p, cam, light_position, light_diffuse, light_specular, kd):
                lights = tp.Lights(light_position, light_diffuse, light_specular)
                return self.layer(n, p, cam, lights, tp.Material(0.1, kd, 0.5, 20.0))

        def inputs(b, h, w, m, seed):
            n, p = random_gbuffer(b, h, w, dtype=torch.float32, seed=seed)
            lights = random_lights(b, m, kinds=("point", "directional"), dtype=torch.float32, seed=seed)
            g = torch.Generator().manual_seed(seed)
            return (n, p, torch.rand(b, 3, generator=g) + 2, lights.position, lights.diffuse, lights.specular,
                    torch.rand(b, 3, h, w, generator=g))

        B, H, W, M = (torch.export.Dim(k, min=2, max=64) for k in "BHWM")
        pixel = {0: B, 2: H, 3: W}
        light = {0: B, 1: M}
        exported = torch.export.export(Scene(), inputs(2, 4, 5, 3, 0),
                                       dynamic_shapes=(pixel, pixel, {0: B}, light, light, light, pixel))
        for shape in ((2, 4, 5, 3), (3, 6, 2, 7)):  # one exported program, other B, H, W and M
            args = inputs(*shape, seed=1)
            torch.testing.assert_close(exported.module()(*args), Scene()(*args))

