"""tp.shade, tp.shade_terms, tp.PhongShading and tp.Lights against the float64 reference and each other: every
model and lambda form, light kind and broadcast layout; the terms sum to the image; the module is the function;
concatenated lights shade as the sum of their parts."""

from __future__ import annotations

import pytest
import torch
from conftest import random_gbuffer, random_lights, random_material, tol
from reference import reference_shade
from shading_cases import MODEL_CASES, MODEL_IDS

import torchphong as tp


class TestShade:
    # --------------------------------------------------------------------------------- the reference
    @pytest.mark.parametrize("model,form,sq", MODEL_CASES, ids=MODEL_IDS)
    @pytest.mark.parametrize("per_pixel", [True, False], ids=["per-pixel", "per-batch"])
    def test_reference(self, model, form, sq, per_pixel, device, dtype):
        n, p = random_gbuffer(2, 3, 4, device=device, dtype=dtype, seed=3)
        lights = random_lights(2, 4, device=device, dtype=dtype, seed=4)
        mat = random_material(2, 3, 4, per_pixel=per_pixel, device=device, dtype=dtype, seed=5)
        cam = torch.tensor([[0.3, -0.2, 3.0], [-1.0, 0.5, 2.5]], device=device, dtype=dtype)
        ia = torch.tensor([0.05, 0.1, 0.02], device=device, dtype=dtype)
        kw = dict(ambient_light=ia, model=model, lambda_form=form, squarings=sq)
        out = tp.shade(n, p, cam, lights, mat, **kw)
        ref = reference_shade(n, p, cam, lights, mat, **kw)
        torch.testing.assert_close(out.double().cpu(), torch.from_numpy(ref), **tol(dtype))

    @pytest.mark.parametrize("kinds", [("point",), ("directional",), ("spot",)])
    @pytest.mark.parametrize("model", tp.MODELS)
    def test_reference_light_kinds(self, kinds, model, device):
        n, p = random_gbuffer(1, 4, 4, device=device, seed=6)
        lights = random_lights(1, 3, kinds=kinds, device=device, seed=7)
        mat = random_material(1, 4, 4, device=device, seed=8)
        cam = torch.tensor([0.0, 0.0, 3.0], device=device, dtype=torch.float64)
        out = tp.shade(n, p, cam, lights, mat, model=model)
        torch.testing.assert_close(out.cpu(), torch.from_numpy(reference_shade(n, p, cam, lights, mat, model=model)),
                                   **tol(torch.float64))

    def test_reference_broadcast_forms(self, device):
        # Material as float / (3,) tensor / (1,3,1,1) / (B,3,H,W); view_direction per pixel; mask and background.
        n, p = random_gbuffer(3, 3, 5, device=device, seed=9)
        lights = random_lights(1, 2, device=device, seed=10)
        f64 = dict(device=device, dtype=torch.float64)
        g = torch.Generator().manual_seed(71)

        def draw(fn, *shape):
            return fn(*shape, generator=g, dtype=torch.float64).to(device)

        mat = tp.Material(0.2, torch.tensor([0.9, 0.5, 0.1], **f64), draw(torch.rand, 1, 3, 1, 1),
                          draw(torch.rand, 3, 1, 3, 5) * 30, emission=draw(torch.rand, 3, 3, 3, 5) * 0.1)
        vd = draw(torch.randn, 3, 3, 3, 5)
        vd[:, 2] = vd[:, 2].abs() + 0.5
        mask = draw(torch.rand, 3, 1, 3, 5) > 0.3
        bg = torch.tensor([[0.1, 0.2, 0.3]], **f64).expand(3, 3)
        for model in tp.MODELS:
            kw = dict(view_direction=vd, model=model, mask=mask, background=bg, two_sided=True)
            out = tp.shade(n, p, None, lights, mat, **kw)
            ref = reference_shade(n, p, None, lights, mat, batch=3, **kw)
            torch.testing.assert_close(out.cpu(), torch.from_numpy(ref), **tol(torch.float64))

    @pytest.mark.parametrize("b_n,b_p,b_v", [(1, 1, 3), (3, 1, 1), (1, 3, 1)])
    def test_reference_batch_broadcast(self, b_n, b_p, b_v, device):
        # Normal, position and view each with their own batch size of 1 or B (photometric-stereo layouts).
        n, _ = random_gbuffer(b_n, 3, 4, device=device, seed=30)
        _, p = random_gbuffer(b_p, 3, 4, device=device, seed=31)
        vd = torch.randn(b_v, 3, generator=torch.Generator().manual_seed(72), dtype=torch.float64).to(device) + \
            torch.tensor([0.0, 0.0, 3.0], device=device, dtype=torch.float64)
        lights = random_lights(1, 3, device=device, seed=32)
        mat = random_material(1, 3, 4, device=device, seed=33)
        for model in tp.MODELS:
            out = tp.shade(n, p, None, lights, mat, view_direction=vd, model=model)
            ref = reference_shade(n, p, None, lights, mat, view_direction=vd, model=model, batch=3)
            torch.testing.assert_close(out.cpu(), torch.from_numpy(ref), **tol(torch.float64))

    def test_terms_sum_to_image(self, device, dtype):
        n, p = random_gbuffer(2, 3, 4, device=device, dtype=dtype)
        lights = random_lights(2, 3, device=device, dtype=dtype)
        mat = random_material(2, 3, 4, device=device, dtype=dtype)
        cam = torch.tensor([0.0, 0.0, 4.0], device=device, dtype=dtype)
        mask = (torch.rand(2, 1, 3, 4, generator=torch.Generator().manual_seed(73)) > 0.5).to(device)
        terms = tp.shade_terms(n, p, cam, lights, mat, mask=mask)
        image = tp.shade(n, p, cam, lights, mat, mask=mask)
        torch.testing.assert_close(sum(terms), image, **tol(dtype))
        diffuse_only = tp.shade(n, p, cam, lights, tp.Material(0.0, mat.diffuse, 0.0, mat.shininess), mask=mask)
        torch.testing.assert_close(terms.diffuse, diffuse_only, **tol(dtype))

    @pytest.mark.parametrize("model", tp.MODELS)
    def test_reference_terms_with_mask(self, model, device, dtype):
        # Each term against the reference shading that material alone; background pixels are 0 in every term,
        # and shade() gives them the background colour while the foreground equals the sum of the terms.
        n, p = random_gbuffer(2, 3, 4, device=device, dtype=dtype, seed=50)
        lights = random_lights(2, 3, device=device, dtype=dtype, seed=51)
        mat = random_material(2, 3, 4, device=device, dtype=dtype, seed=52)
        cam = torch.tensor([0.2, -0.1, 3.5], device=device, dtype=dtype)
        ia = torch.tensor([0.05, 0.1, 0.02], device=device, dtype=dtype)
        bg = torch.tensor([[0.7, 0.2, 0.9], [0.3, 0.8, 0.1]], device=device, dtype=dtype)
        mask = torch.zeros(2, 1, 3, 4, dtype=torch.bool, device=device)
        mask.view(-1)[torch.randperm(24, generator=torch.Generator().manual_seed(53))[:14]] = True
        kw = dict(ambient_light=ia, model=model, mask=mask)
        terms = tp.shade_terms(n, p, cam, lights, mat, **kw)
        alone = {"ambient": tp.Material(mat.ambient, 0.0, 0.0, mat.shininess),
                 "diffuse": tp.Material(0.0, mat.diffuse, 0.0, mat.shininess),
                 "specular": tp.Material(0.0, 0.0, mat.specular, mat.shininess),
                 "emission": tp.Material(0.0, 0.0, 0.0, mat.shininess, emission=mat.emission)}
        for name, m in alone.items():
            ref = torch.from_numpy(reference_shade(n, p, cam, lights, m, **kw))
            term = getattr(terms, name)
            torch.testing.assert_close(term.double().cpu(), ref, **tol(dtype), msg=name)
            assert (term.expand(2, 3, 3, 4)[~mask.expand(2, 3, 3, 4)] == 0).all(), name
            assert term[mask.expand(2, 3, 3, 4)].abs().sum() > 0, name
        image = tp.shade(n, p, cam, lights, mat, background=bg, **kw)
        ref = torch.from_numpy(reference_shade(n, p, cam, lights, mat, background=bg, **kw))
        torch.testing.assert_close(image.double().cpu(), ref, **tol(dtype))
        fg = mask.expand(2, 3, 3, 4)
        torch.testing.assert_close(image[fg], sum(terms)[fg], **tol(dtype))
        torch.testing.assert_close(image.permute(0, 2, 3, 1)[~mask[:, 0]],
                                   bg[:, None, None].expand(2, 3, 4, 3)[~mask[:, 0].cpu()].to(device), rtol=0, atol=0)


class TestModule:
    @pytest.mark.parametrize("model,form,sq", MODEL_CASES[:4], ids=MODEL_IDS[:4])
    def test_module_equals_function(self, model, form, sq, device):
        n, p = random_gbuffer(2, 3, 4, device=device)
        lights = random_lights(2, 3, device=device)
        mat = random_material(2, 3, 4, device=device)
        cam = torch.tensor([0.0, 0.0, 4.0], device=device, dtype=torch.float64)
        mask = (torch.rand(2, 1, 3, 4, generator=torch.Generator().manual_seed(76)) > 0.5).to(device)
        bg = torch.tensor([0.2, 0.3, 0.4], device=device, dtype=torch.float64)
        layer = tp.PhongShading(model=model, squarings=sq, lambda_form=form, two_sided=True)
        out = layer(n, p, cam, lights, mat, mask=mask, background=bg)
        ref = tp.shade(n, p, cam, lights, mat, model=model, squarings=sq, lambda_form=form, two_sided=True,
                       mask=mask, background=bg)
        assert torch.equal(out, ref)
        assert "model=" in repr(layer)

    def test_module_rejects_bad_options(self):
        with pytest.raises(ValueError, match="model"):
            tp.PhongShading(model="gouraud")
        with pytest.raises(ValueError, match="squarings"):
            tp.PhongShading(model="phong-fast", squarings=17)


class TestLights:
    def test_constructors_agree(self):
        pos = torch.randn(2, 3, 3, generator=torch.Generator().manual_seed(79))
        one = torch.ones(2, 3, 3)
        point = tp.Lights.point(pos, one, one)
        assert torch.equal(point.position[..., 3], torch.ones(2, 3))
        directional = tp.Lights.directional(pos, one, one)
        assert torch.equal(directional.position[..., 3], torch.zeros(2, 3))
        spot = tp.Lights.spot(pos, -pos, torch.full((2, 3), 60.0), torch.full((2, 3), 2.0), one, one)
        torch.testing.assert_close(spot.spot_cos_cutoff, torch.full((2, 3), 0.5))
        mixed = tp.Lights.cat([point, directional, spot])
        assert mixed.num_lights == 9 and mixed.batch_size == 2
        assert torch.equal(mixed.spot_cos_cutoff[:, :3], torch.full((2, 3), -1.0))
        assert torch.equal(mixed.attenuation[:, 4], torch.tensor([1.0, 0.0, 0.0]).expand(2, 3))

    def test_cat_shades_as_sum(self):
        n, p = random_gbuffer(2, 3, 4)
        a = random_lights(2, 2, seed=20)
        b = random_lights(1, 3, seed=21)
        mat = random_material(2, 3, 4)
        cam = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
        emissionless = tp.Material(mat.ambient, mat.diffuse, mat.specular, mat.shininess)
        torch.testing.assert_close(
            tp.shade(n, p, cam, tp.Lights.cat([a, b]), emissionless),
            tp.shade(n, p, cam, a, emissionless) + tp.shade(n, p, cam, b, emissionless), **tol(torch.float64))

    def test_to_and_gradients(self):
        pos = torch.randn(1, 2, 3, generator=torch.Generator().manual_seed(80)).requires_grad_()
        lights = tp.Lights.point(pos, torch.ones(1, 2, 3), torch.ones(1, 2, 3)).to(torch.float64)
        assert lights.dtype == torch.float64
        (lights.position * torch.arange(8.0, dtype=torch.float64).view(1, 2, 4)).sum().backward()
        # d/d xyz of sum(weight * [xyz, 1]) is the weight of xyz: the gradient reaches pos through .to().
        assert torch.equal(pos.grad, torch.tensor([[[0.0, 1.0, 2.0], [4.0, 5.0, 6.0]]]))

