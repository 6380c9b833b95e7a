"""tp.shade on scenes whose answer is known without the reference: output shapes and batch broadcasting, closed
forms of each term and light kind in every model, half precision computed in float32, and empty inputs."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import random_gbuffer, random_lights, random_material, tol
from shading_cases import MODEL_CASES, MODEL_IDS

import torchphong as tp


def flat_scene(device, dtype, light_dir=(0.0, 1.0, 1.0), view=(0.0, 0.0, 1.0)):
    """One pixel at the origin with normal +z; a directional light and an infinite viewer."""
    n = torch.tensor([0.0, 0.0, 1.0], device=device, dtype=dtype).view(1, 3, 1, 1)
    p = torch.zeros(1, 3, 1, 1, device=device, dtype=dtype)
    lights = tp.Lights.directional(
        torch.tensor([[light_dir]], device=device, dtype=dtype),
        torch.ones(1, 1, 3, device=device, dtype=dtype),
        torch.ones(1, 1, 3, device=device, dtype=dtype),
    )
    vd = torch.tensor([view], device=device, dtype=dtype)
    return n, p, lights, vd


class TestShade:
    def test_smoke(self, device, dtype):
        n, p = random_gbuffer(2, 4, 5, device=device, dtype=dtype)
        lights = random_lights(2, 3, device=device, dtype=dtype)
        mat = random_material(2, 4, 5, device=device, dtype=dtype)
        out = tp.shade(n, p, torch.tensor([0.0, 0.0, 4.0], device=device, dtype=dtype), lights, mat)
        assert out.shape == (2, 3, 4, 5)
        assert out.dtype == dtype and out.device.type == device.type
        assert torch.isfinite(out).all()

    @pytest.mark.parametrize("b_n,b_l,b_m", [(1, 1, 1), (3, 1, 1), (1, 3, 1), (1, 1, 3), (3, 3, 3)])
    @pytest.mark.parametrize("m", [0, 1, 5])
    def test_cardinality(self, b_n, b_l, b_m, m, device):
        n, p = random_gbuffer(b_n, 3, 7, device=device)
        lights = random_lights(b_l, m, device=device) if m else tp.Lights(
            torch.zeros(b_l, 0, 4, device=device, dtype=torch.float64),
            torch.zeros(b_l, 0, 3, device=device, dtype=torch.float64),
            torch.zeros(b_l, 0, 3, device=device, dtype=torch.float64))
        mat = random_material(b_m, 3, 7, device=device)
        out = tp.shade(n, p, torch.tensor([0.0, 0.0, 4.0], device=device, dtype=torch.float64), lights, mat,
                       ambient_light=torch.tensor([0.1, 0.2, 0.3], device=device, dtype=torch.float64))
        assert out.shape == (max(b_n, b_l, b_m), 3, 3, 7)

    # --------------------------------------------------------------------------------- closed forms
    def test_unit_diffuse_45_degrees(self, device, dtype):
        n, p, lights, vd = flat_scene(device, dtype)
        out = tp.shade(n, p, None, lights, tp.Material(0.0, 1.0, 0.0, 1.0), view_direction=vd)
        torch.testing.assert_close(out.flatten(), torch.full((3,), 1 / math.sqrt(2), device=device, dtype=dtype),
                                   **tol(dtype))

    def test_unit_grazing_gives_zero(self, device, dtype):
        n, p, lights, vd = flat_scene(device, dtype, light_dir=(1.0, 0.0, 0.0), view=(-1.0, 0.0, 1e-3))
        for model in tp.MODELS:
            out = tp.shade(n, p, None, lights, tp.Material(0.0, 1.0, 1.0, 0.0), view_direction=vd, model=model)
            assert (out == 0).all(), model  # L.N = 0: neither diffuse nor (even at alpha = 0) specular

    @pytest.mark.parametrize("model,form,sq", MODEL_CASES, ids=MODEL_IDS)
    def test_unit_mirror_direction_full_highlight(self, model, form, sq, device, dtype):
        # V = R = reflection of L about N: R.V = 1, N.H = 1, lambda = 0 in every form.
        n, p, lights, vd = flat_scene(device, dtype, light_dir=(0.0, 1.0, 1.0), view=(0.0, -1.0, 1.0))
        out = tp.shade(n, p, None, lights, tp.Material(0.0, 0.0, 1.0, 50.0), view_direction=vd, model=model,
                       lambda_form=form, squarings=sq)
        torch.testing.assert_close(out.flatten(), torch.ones(3, device=device, dtype=dtype), **tol(dtype))

    def test_unit_phong_closed_form(self, device, dtype):
        # L at 45 degrees, V straight up: R.V = cos(45 deg), S = cos(45)^alpha.
        n, p, lights, vd = flat_scene(device, dtype)
        alpha = 7.0
        out = tp.shade(n, p, None, lights, tp.Material(0.0, 0.0, 1.0, alpha), view_direction=vd)
        expected = (1 / math.sqrt(2)) ** alpha
        torch.testing.assert_close(out.flatten(), torch.full((3,), expected, device=device, dtype=dtype),
                                   **tol(dtype))
        # Blinn: H is at 22.5 degrees from N.
        out = tp.shade(n, p, None, lights, tp.Material(0.0, 0.0, 1.0, alpha), view_direction=vd,
                       model="blinn-phong")
        expected = math.cos(math.radians(22.5)) ** alpha
        torch.testing.assert_close(out.flatten(), torch.full((3,), expected, device=device, dtype=dtype),
                                   **tol(dtype))

    def test_unit_fast_closed_form(self, device, dtype):
        # R.V = cos 45 = c; lambda_dot = 1 - c, lambda_cross = (1 - c^2) / 2; S = (1 - beta lambda)^gamma.
        n, p, lights, vd = flat_scene(device, dtype)
        c = 1 / math.sqrt(2)
        alpha, sq = 10.0, 3
        gamma = 2**sq
        for form, lam in (("dot", 1 - c), ("difference", 1 - c), ("cross", (1 - c * c) / 2)):
            out = tp.shade(n, p, None, lights, tp.Material(0.0, 0.0, 1.0, alpha), view_direction=vd,
                           model="phong-fast", lambda_form=form, squarings=sq)
            expected = max(0.0, 1 - alpha / gamma * lam) ** gamma
            torch.testing.assert_close(out.flatten(), torch.full((3,), expected, device=device, dtype=dtype),
                                       **tol(dtype))

    def test_unit_specular_gate_at_alpha_zero(self, device, dtype):
        # The light is below the surface: 0^0 must not light it, in any model.
        n, p, lights, vd = flat_scene(device, dtype, light_dir=(0.0, 1.0, -1.0), view=(0.0, -1.0, -1.0))
        for model in tp.MODELS:
            out = tp.shade(n, p, None, lights, tp.Material(0.0, 1.0, 1.0, 0.0), view_direction=vd, model=model)
            assert (out == 0).all(), model
        # Light above but viewer below the reflection's hemisphere: R.V < 0 gates the specular term.
        n, p, lights, vd = flat_scene(device, dtype, light_dir=(0.0, 1.0, 1.0), view=(0.0, 1.0, 0.01))
        for model in ("phong", "phong-fast"):
            out = tp.shade(n, p, None, lights, tp.Material(0.0, 0.0, 1.0, 0.0), view_direction=vd, model=model)
            assert (out == 0).all(), model

    def test_unit_attenuation_and_ambient(self, device, dtype):
        # A point light at distance 2 straight above: f = 1 / (1 + 0.5 * 2 + 0.25 * 4) = 1/3.
        n = torch.tensor([0.0, 0.0, 1.0], device=device, dtype=dtype).view(1, 3, 1, 1)
        p = torch.zeros(1, 3, 1, 1, device=device, dtype=dtype)
        one = torch.ones(1, 1, 3, device=device, dtype=dtype)
        att = torch.tensor([[[1.0, 0.5, 0.25]]], device=device, dtype=dtype)
        lights = tp.Lights.point(torch.tensor([[[0.0, 0.0, 2.0]]], device=device, dtype=dtype), one, 0 * one,
                                 ambient=0.3 * one, attenuation=att)
        ia = torch.tensor([0.1, 0.2, 0.3], device=device, dtype=dtype)
        mat = tp.Material(0.5, 0.6, 0.0, 1.0, emission=0.01)
        out = tp.shade(n, p, torch.tensor([3.0, 0.0, 3.0], device=device, dtype=dtype), lights, mat,
                       ambient_light=ia)
        expected = 0.01 + 0.5 * (ia + 0.3 / 3) + 0.6 * 1 / 3
        torch.testing.assert_close(out.flatten(), expected, **tol(dtype))

    def test_unit_spot_cone(self, device, dtype):
        # A spot at z=2 aimed straight down with a 30 degree cone: the pixel below it is inside
        # (cos = 1), a pixel 2 units away is at 45 degrees, outside.
        n = torch.tensor([0.0, 0.0, 1.0], device=device, dtype=dtype).view(1, 3, 1, 1).expand(1, 3, 1, 2)
        p = torch.tensor([[0.0, 2.0], [0.0, 0.0], [0.0, 0.0]], device=device, dtype=dtype).view(1, 3, 1, 2)
        one = torch.ones(1, 1, 3, device=device, dtype=dtype)
        lights = tp.Lights.spot(torch.tensor([[[0.0, 0.0, 2.0]]], device=device, dtype=dtype),
                                torch.tensor([[[0.0, 0.0, -1.0]]], device=device, dtype=dtype), 30.0, 2.0,
                                one, 0 * one)
        out = tp.shade(n, p, torch.tensor([0.0, 0.0, 5.0], device=device, dtype=dtype), lights,
                       tp.Material(0.0, 1.0, 0.0, 1.0))
        torch.testing.assert_close(out[0, :, 0, 0], torch.ones(3, device=device, dtype=dtype), **tol(dtype))
        assert (out[0, :, 0, 1] == 0).all()
        # With a 60 degree cone the far pixel is lit by cos(45)^2 * cos(45) (spot * diffuse).
        lights = tp.Lights.spot(lights.position[..., :3], lights.spot_direction, 60.0, 2.0, one, 0 * one)
        out = tp.shade(n, p, torch.tensor([0.0, 0.0, 5.0], device=device, dtype=dtype), lights,
                       tp.Material(0.0, 1.0, 0.0, 1.0))
        torch.testing.assert_close(out[0, :, 0, 1], torch.full((3,), 0.5 ** 1.5, device=device, dtype=dtype),
                                   **tol(dtype))

    def test_unit_spot_cone_boundaries(self, device, dtype):
        # The cone includes its boundary (cos >= cutoff). A 0-degree cone aimed straight down at the pixel
        # below it: cos = cutoff = 1 exactly, so the pixel is lit. A spot aimed straight up with cutoff -1
        # (no cone): the pixel below it is behind the spot, cos = cutoff = -1, and is lit at exponent 0.
        kw = dict(device=device, dtype=dtype)
        n = torch.tensor([0.0, 0.0, 1.0], **kw).view(1, 3, 1, 1)
        p = torch.zeros(1, 3, 1, 1, **kw)
        one = torch.ones(1, 1, 3, **kw)
        above = torch.tensor([[[0.0, 0.0, 2.0]]], **kw)
        mat = tp.Material(0.0, 1.0, 0.0, 1.0)
        cam = torch.tensor([0.0, 0.0, 5.0], **kw)
        cases = [
            (torch.tensor([[[0.0, 0.0, -1.0]]], **kw), 0.0, 1.0),  # on the axis of a 0-degree cone
            (torch.tensor([[[0.0, 0.0, 1.0]]], **kw), 180.0, 1.0),  # behind the spot, cutoff -1: lit
            (torch.tensor([[[0.0, 0.0, 1.0]]], **kw), 179.0, 0.0),  # behind the spot, a 179-degree cone: dark
        ]
        for direction, angle, expected in cases:
            lights = tp.Lights.spot(above, direction, angle, 0.0, one, 0 * one)
            if angle in (0.0, 180.0):  # the boundary cases need the cutoff exactly at +-1
                assert float(lights.spot_cos_cutoff) == math.cos(math.radians(angle)), angle
            for model in tp.MODELS:
                out = tp.shade(n, p, cam, lights, mat, model=model)
                assert (out == expected).all(), (angle, model, out.flatten().tolist())
        # The same through explicit cutoffs, as an exported graph receives them.
        lights = tp.Lights(torch.tensor([[[0.0, 0.0, 2.0, 1.0]]], **kw), one, 0 * one,
                           spot_direction=torch.tensor([[[0.0, 0.0, 1.0]]], **kw),
                           spot_cos_cutoff=torch.tensor([[-1.0]], **kw))
        assert (tp.shade(n, p, cam, lights, mat) == 1).all()

    def test_unit_zero_spot_axis_is_no_spot(self, device, dtype):
        # A zero spot_direction means no spot (Lights, the ONNX interface): a plain point light whatever the
        # exponent and cutoff, while an axis of any other length is a spot. Diffuse only: k_d N.L, times the
        # spot's cos^e = (-L.S)^e = (2 / sqrt(4.09))^e for the axis straight down.
        kw = dict(device=device, dtype=dtype)
        n = torch.tensor([0.0, 0.0, 1.0], **kw).view(1, 3, 1, 1)
        p = torch.zeros(1, 3, 1, 1, **kw)
        one = torch.ones(1, 1, 3, **kw)
        cam = torch.tensor([0.0, 0.0, 5.0], **kw)
        n_dot_l = 2.0 / math.sqrt(0.3 ** 2 + 2.0 ** 2)
        cases = [  # (axis, cos cutoff, exponent, factor)
            ((0.0, 0.0, 0.0), -1.0, 2.0, 1.0),
            ((0.0, 0.0, 0.0), 0.5, 0.0, 1.0),
            ((0.0, 0.0, 0.0), 0.995, 7.0, 1.0),
            ((0.0, 0.0, -1.0), 0.5, 2.0, n_dot_l ** 2),
            ((0.0, 0.0, -1e-3), 0.5, 2.0, n_dot_l ** 2),
            ((0.0, 0.0, -1.0), 0.995, 2.0, 0.0),  # outside a narrower cone (cos = 0.989)
        ]
        for axis, cutoff, exponent, factor in cases:
            lights = tp.Lights(torch.tensor([[[0.3, 0.0, 2.0, 1.0]]], **kw), one, 0 * one,
                               spot_direction=torch.tensor([[axis]], **kw),
                               spot_cos_cutoff=torch.tensor([[cutoff]], **kw),
                               spot_exponent=torch.tensor([[exponent]], **kw))
            for model in tp.MODELS:
                out = tp.shade(n, p, cam, lights, tp.Material(0.0, 0.8, 0.0, 1.0), model=model)
                torch.testing.assert_close(out.flatten(), torch.full((3,), 0.8 * n_dot_l * factor, **kw),
                                           **tol(dtype), msg=f"{axis} {cutoff} {exponent} {model}")

    def test_unit_two_sided(self, device, dtype):
        # The normal points away from the viewer; two_sided flips it and the light (on the viewer's side) lights it.
        n, p, lights, vd = flat_scene(device, dtype, light_dir=(0.0, 0.0, -1.0), view=(0.0, 0.0, -1.0))
        mat = tp.Material(0.0, 1.0, 0.0, 1.0)
        assert (tp.shade(n, p, None, lights, mat, view_direction=vd) == 0).all()
        out = tp.shade(n, p, None, lights, mat, view_direction=vd, two_sided=True)
        torch.testing.assert_close(out.flatten(), torch.ones(3, device=device, dtype=dtype), **tol(dtype))

    @pytest.mark.parametrize("model", tp.MODELS)
    def test_unit_two_sided_at_grazing_view(self, model, device, dtype):
        # N.V = 0 exactly: the viewer sees the surface edge-on, so there is no back side to flip to and two-sided
        # shading must equal one-sided. Normal +x, viewer along +z (a direction, and a camera on the z axis),
        # a directional light along (1, 0, 1): diffuse k_d N.L = k_d / sqrt(2).
        n, p, lights, vd = flat_scene(device, dtype, light_dir=(1.0, 0.0, 1.0))
        n = torch.tensor([1.0, 0.0, 0.0], device=device, dtype=dtype).view(1, 3, 1, 1)
        mat = tp.Material(0.0, 0.8, 0.5, 4.0)
        cam = torch.tensor([0.0, 0.0, 5.0], device=device, dtype=dtype)
        for form in tp.LAMBDA_FORMS if model == "phong-fast" else ("dot",):
            for view in (dict(camera_position=None, view_direction=vd), dict(camera_position=cam)):
                camera = view.pop("camera_position")
                kw = dict(model=model, lambda_form=form, **view)
                one_sided = tp.shade_terms(n, p, camera, lights, mat, **kw)
                two_sided = tp.shade_terms(n, p, camera, lights, mat, two_sided=True, **kw)
                torch.testing.assert_close(two_sided.diffuse.flatten(),
                                           torch.full((3,), 0.8 / math.sqrt(2.0), device=device, dtype=dtype),
                                           **tol(dtype), msg=f"{model} {form} {sorted(view)}")
                for name, a, b in zip(tp.ShadingTerms._fields, one_sided, two_sided):
                    assert torch.equal(a, b), (model, form, sorted(view), name)

    def test_unit_zero_intensity_light_is_padding(self, device):
        n, p = random_gbuffer(2, 3, 4, device=device)
        lights = random_lights(2, 3, device=device)
        mat = random_material(2, 3, 4, device=device)
        cam = torch.tensor([0.0, 0.0, 4.0], device=device, dtype=torch.float64)
        xyz = torch.randn(2, 2, 3, generator=torch.Generator().manual_seed(70), dtype=torch.float64).to(device)
        pad = tp.Lights.point(xyz,
                              torch.zeros(2, 2, 3, device=device, dtype=torch.float64),
                              torch.zeros(2, 2, 3, device=device, dtype=torch.float64))
        torch.testing.assert_close(tp.shade(n, p, cam, tp.Lights.cat([lights, pad]), mat),
                                   tp.shade(n, p, cam, lights, mat), **tol(torch.float64))

    # --------------------------------------------------------------------------------- dtypes
    @pytest.mark.parametrize("half", [torch.float16, torch.bfloat16])
    def test_half_precision_computed_in_float32(self, half, device):
        n, p = random_gbuffer(1, 4, 4, device=device, dtype=torch.float32)
        lights = random_lights(1, 2, device=device, dtype=torch.float32)
        mat = random_material(1, 4, 4, device=device, dtype=torch.float32)
        cam = torch.tensor([0.0, 0.0, 3.0], device=device)
        out = tp.shade(n.to(half), p.to(half), cam.to(half), lights.to(half), mat.to(half))
        assert out.dtype == half
        f32 = torch.float32
        ref = tp.shade(n.to(half).float(), p.to(half).float(), cam.to(half).float(), lights.to(half).to(f32),
                       mat.to(half).to(f32))
        # Computed in float32 and rounded once at the end: bit-exact to the float32 path.
        assert torch.equal(out, ref.to(half))
        # Not a vacuous equality: computing in half gives other bits.
        assert not torch.equal(ref, ref.to(half).float())


class TestEmpty:
    """Empty batches, images and light sets give empty (or light-free) results, never an error."""

    # A light batch of 0 broadcasts only with B = 0, so it is paired with those cases only.
    @pytest.mark.parametrize("b,h,w,m,light_batch", [
        (b, h, w, m, lb) for b, h, w, m in [(0, 4, 5, 2), (0, 0, 0, 0), (0, 300, 600, 9), (2, 0, 5, 2), (2, 4, 0, 2),
                                            (2, 4, 5, 0), (0, 4, 5, 0)]
        for lb in (0, 1) if lb == 1 or b == 0])
    def test_empty(self, b, h, w, m, light_batch):
        normal = torch.zeros(b, 3, h, w, dtype=torch.float64, requires_grad=True)
        position = torch.zeros(b, 3, h, w, dtype=torch.float64)
        lights = random_lights(light_batch, m)
        # Per-pixel maps of batch 1 (they broadcast against B = 0) and per-batch constants.
        kd = torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(75), dtype=torch.float64).requires_grad_()
        mat = tp.Material(0.1, kd, 0.3, torch.full((1, 1, 1, 1), 8.0, dtype=torch.float64))
        cam = torch.zeros(3, dtype=torch.float64)
        mask = torch.ones(b, 1, h, w, dtype=torch.bool)
        for model in tp.MODELS:
            out = tp.shade(normal, position, cam, lights, mat, model=model, mask=mask)
            assert out.shape == (b, 3, h, w) and out.dtype == torch.float64
            out.sum().backward()
            assert normal.grad.shape == normal.shape and kd.grad.shape == kd.shape
            if b * h * w == 0:
                assert torch.equal(kd.grad, torch.zeros_like(kd))  # a map shared by no pixel gets no gradient
            terms = tp.shade_terms(normal, position, cam, lights, mat, model=model)
            assert all(t.shape == (b, 3, h, w) for t in terms)
            sum(terms).sum().backward()
            with torch.no_grad():
                assert tp.shade(normal, position, cam, lights, mat, model=model).shape == (b, 3, h, w)
            normal.grad = kd.grad = None

    def test_empty_batch_with_tiles(self, strategy):
        # Tiles and light chunks smaller than the call: the plan must not divide by the empty batch.
        strategy(tile_elements=64, min_tile_pixels=4, light_chunk=2)
        for b in (0, 2):
            normal, position = random_gbuffer(b, 8, 9) if b else (torch.zeros(0, 3, 8, 9, dtype=torch.float64),) * 2
            normal = normal.clone().requires_grad_()
            out = tp.shade(normal, position, torch.zeros(3, dtype=torch.float64), random_lights(1, 5),
                           random_material(1, 8, 9))
            out.sum().backward()
            assert out.shape == (b, 3, 8, 9) and normal.grad.shape == normal.shape

