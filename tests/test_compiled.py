"""The compiled path (torch.compile / inductor) gives the default path's numbers and gradients."""

from __future__ import annotations

import pytest
import torch
from conftest import random_gbuffer, random_lights, random_material

import torchphong as tp
from torchphong.compiled import shade_compiled, shade_terms_compiled

# Powers amplify float32 rounding differences between inductor's and ATen's exp/log by up to alpha,
# so shininess stays moderate here; both paths are compared with the float64 reference elsewhere.
FWD = {"rtol": 1e-5, "atol": 1e-5}


def scene(b, h, w, m, seed=0, dtype=torch.float32):
    n, p = random_gbuffer(b, h, w, dtype=dtype, seed=seed)
    lights = random_lights(b, m, dtype=dtype, seed=seed + 1)
    mat = random_material(b, h, w, dtype=dtype, seed=seed + 2, max_shininess=16.0)
    return n, p, torch.rand(b, 3, dtype=dtype) + torch.tensor([0.0, 0.0, 2.0], dtype=dtype), lights, mat


class TestCompiled:
    @pytest.mark.parametrize("model,form", [("phong", "dot"), ("blinn-phong", "dot"), ("phong-fast", "cross")])
    def test_forward_equals_default(self, model, form):
        n, p, cam, lights, mat = scene(2, 5, 7, 3)
        mask = torch.rand(2, 1, 5, 7) > 0.2
        kw = dict(model=model, lambda_form=form, mask=mask, ambient_light=torch.tensor([0.1, 0.1, 0.1]))
        torch.testing.assert_close(shade_compiled(n, p, cam, lights, mat, **kw),
                                   tp.shade(n, p, cam, lights, mat, **kw), **FWD)

    def test_terms_equal_default(self):
        n, p, cam, lights, mat = scene(1, 4, 4, 2)
        for a, b in zip(shade_terms_compiled(n, p, cam, lights, mat), tp.shade_terms(n, p, cam, lights, mat)):
            torch.testing.assert_close(a, b, **FWD)

    def test_gradients_equal_default(self):
        n, p, cam, lights, mat = scene(2, 4, 6, 3, dtype=torch.float64)
        grads = []
        for fn in (shade_compiled, tp.shade):
            leaves = [t.clone().requires_grad_() for t in (n, p, lights.diffuse, mat.diffuse, mat.shininess)]
            lt = tp.Lights(lights.position, leaves[2], lights.specular, lights.ambient, lights.attenuation,
                           lights.spot_direction, lights.spot_cos_cutoff, lights.spot_exponent)
            m = tp.Material(mat.ambient, leaves[3], mat.specular, leaves[4], mat.emission)
            fn(leaves[0], leaves[1], cam, lt, m, model="phong").square().sum().backward()
            grads.append([t.grad for t in leaves])
        for a, b in zip(*grads):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-8)

    def test_no_recompile_for_new_sizes_and_shininess(self):
        from torch._dynamo.utils import counters

        def call(b, h, w, m, shininess):
            n, p, cam, lights, mat = scene(b, h, w, m, seed=b)
            shin = mat.shininess * shininess if shininess > 0 else -shininess  # a per-pixel map or a float
            out = shade_compiled(n, p, cam, lights, tp.Material(mat.ambient, mat.diffuse, mat.specular, shin,
                                                                mat.emission))
            assert out.shape == (b, 3, h, w)

        # Compiled once per layout. The first sizes all differ (and differ from 3 and 4, the channel and light
        # component sizes): torch's duck sizing would otherwise tie equal sizes together and recompile later.
        call(2, 5, 7, 6, 1.0)
        call(2, 5, 7, 6, -8.0)
        before = counters["stats"]["unique_graphs"]
        for b, h, w, m in ((2, 5, 3, 4), (3, 8, 9, 2), (4, 6, 6, 5), (2, 12, 10, 2)):
            call(b, h, w, m, float(b))
            call(b, h, w, m, -float(b))
        assert counters["stats"]["unique_graphs"] == before

    def test_gradcheck(self, monkeypatch):
        # gradcheck differentiates with retain_graph=True, which compiled graphs allow without donated buffers.
        import torch._functorch.config as functorch_config

        monkeypatch.setattr(functorch_config, "donated_buffer", False)
        f64 = torch.float64
        n, p, cam, lights, mat = scene(1, 2, 3, 2, dtype=f64)

        def fn(n, kd, shininess, light_diffuse):
            # gradcheck perturbs its inputs in place between calls; fresh tensors keep the compiled graph's
            # view of them current.
            n, kd, shininess, light_diffuse = (t + 0 for t in (n, kd, shininess, light_diffuse))
            lt = tp.Lights(lights.position, light_diffuse, lights.specular, lights.ambient, lights.attenuation,
                           lights.spot_direction, lights.spot_cos_cutoff, lights.spot_exponent)
            return shade_compiled(n, p, cam, lt, tp.Material(mat.ambient, kd, mat.specular, shininess), model="phong")

        inputs = [t.clone().requires_grad_() for t in (n, mat.diffuse, mat.shininess, lights.diffuse)]
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)
