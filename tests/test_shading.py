"""Tests of tp.shade / tp.shade_terms / tp.PhongShading against closed forms and the float64 reference."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import grad_tol, random_gbuffer, random_lights, random_material, tol
from reference import reference_shade

import torchphong as tp

FAST_FORMS = [("phong-fast", f, n) for f in tp.LAMBDA_FORMS for n in (0, 3, 5)]
# Every model of tp.MODELS, with every lambda form and several squarings for the fast approximation.
MODEL_CASES = [case for m in tp.MODELS for case in (FAST_FORMS if m == "phong-fast" else [(m, "dot", 3)])]
MODEL_IDS = [f"{m}-{f}-{n}" for m, f, n in MODEL_CASES]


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


# Names of the differentiable inputs of tp.shade; the light's w (its kind) and spot cutoff are discrete.
LIGHT_LEAVES = ("xyz", "diffuse", "specular", "ambient", "attenuation", "spot_direction", "spot_exponent")
MATERIAL_LEAVES = ("ka", "kd", "ks", "shininess", "emission")


def _leaf_values(normal, position, camera, lights, material, *, ks=None, ka=None, **kwargs):
    """Every differentiable input of one shading call by name (light fields ``light_*``, material fields, kwargs)."""
    fields = dict(vars(lights), xyz=lights.position[..., :3])
    values = {"normal": normal, "position": position, "camera": camera}
    values.update({f"light_{k}": fields[k] for k in LIGHT_LEAVES})
    # Away from the kink of max(0, e) at e = 0 (lights that are not spots have e = 0), where finite
    # differences see half the one-sided slope.
    values["light_spot_exponent"] = values["light_spot_exponent"] + 0.5
    values.update(ka=material.ambient if ka is None else ka, kd=material.diffuse,
                  ks=material.specular if ks is None else ks, shininess=material.shininess,
                  emission=material.emission)
    return values | kwargs


def _shade_args(v, lights):
    """The positional arguments of tp.shade from named values; ``lights`` gives the discrete fields."""
    lt = tp.Lights(torch.cat([v["light_xyz"], lights.position[..., 3:]], -1), v["light_diffuse"],
                   v["light_specular"], v["light_ambient"], v["light_attenuation"], v["light_spot_direction"],
                   lights.spot_cos_cutoff, v["light_spot_exponent"])
    material = tp.Material(v["ka"], v["kd"], v["ks"], v["shininess"], v["emission"])
    return v["normal"], v["position"], v["camera"], lt, material


def _shade_kwargs(v):
    return {k: v[k] for k in ("ambient_light", "background") if k in v}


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

    @pytest.mark.parametrize("split", [False, True], ids=["image", "terms"])
    def test_tiles_and_light_chunks_equal_one_pass(self, device, small_tiles, split):
        # Every differentiable input is a leaf: per-pixel ones (whose gradients tiles write slice by slice), a
        # batch-1 position, pixel-constant materials, the camera and every light field (summed over tiles).
        n, p = random_gbuffer(2, 8, 9, device=device)
        lights = random_lights(2, 7, device=device)
        mat = random_material(2, 8, 9, device=device)
        cam = torch.tensor([0.0, 0.0, 4.0], device=device, dtype=torch.float64)
        mask = (torch.rand(2, 1, 8, 9, generator=torch.Generator().manual_seed(74)) > 0.3).to(device)
        f64 = dict(device=device, dtype=torch.float64)
        fn = tp.shade_terms if split else tp.shade
        extra = {} if split else {"background": torch.tensor([0.1, 0.2, 0.3], **f64)}
        values = _leaf_values(n, p[:1], cam, lights, mat, ks=torch.tensor([0.3, 0.5, 0.7], **f64),
                              ka=torch.tensor([[[[0.2]], [[0.1]], [[0.3]]]], **f64),
                              ambient_light=torch.tensor([0.05, 0.1, 0.02], **f64), **extra)

        def run():
            leaves = {k: v.clone().requires_grad_() for k, v in values.items()}
            out = fn(*_shade_args(leaves, lights), mask=mask, **_shade_kwargs(leaves))
            out = torch.stack(list(out)) if split else out
            # A weight per output element, so that no gradient is a plain sum that hides a misplaced slice.
            weight = torch.rand(out.shape, generator=torch.Generator().manual_seed(0), dtype=out.dtype).to(device)
            (out * weight).sum().backward()
            with torch.no_grad():
                plain = fn(*_shade_args(values, lights), mask=mask, **_shade_kwargs(values))
            return out.detach(), torch.stack(list(plain)) if split else plain, {k: t.grad for k, t in leaves.items()}

        whole = run()
        # 7 lights in chunks of 2 over tiles of 5 pixels: every boundary is crossed.
        small_tiles(tile=5, chunk=2)
        import torchphong._execution as execution

        assert execution._tiling(2, 72, 7) == (5, 2)
        assert execution._tiling(2, 4, 7) == (None, 2)
        tiled = run()
        torch.testing.assert_close(tiled[0], whole[0], **tol(torch.float64))
        torch.testing.assert_close(tiled[1], whole[1], **tol(torch.float64))
        torch.testing.assert_close(tiled[0], tiled[1], **tol(torch.float64))
        assert set(tiled[2]) == set(values)
        for name, g in tiled[2].items():
            assert g is not None and g.abs().sum() > 0, name
            torch.testing.assert_close(g, whole[2][name], **grad_tol(torch.float64), msg=name)

    @pytest.mark.parametrize("model,form", [("phong", "dot"), ("blinn-phong", "dot"), ("phong-fast", "cross"),
                                            ("phong-fast", "difference")])
    @pytest.mark.parametrize("split", [False, True], ids=["image", "terms"])
    def test_gradcheck_every_input_through_tiles(self, model, form, split, small_tiles):
        # The eager backward recomputes tile by tile and light chunk by chunk: gradcheck it with every
        # differentiable input as a leaf, over 4 pixel tiles and 3 light chunks (fast mode keeps it cheap).
        small_tiles(tile=4, chunk=2)
        n, p = random_gbuffer(2, 3, 5, seed=40)
        lights = random_lights(2, 5, seed=41)
        mat = random_material(2, 3, 5, seed=42, max_shininess=8.0)
        f64 = dict(dtype=torch.float64)
        extra = {} if split else {"background": torch.tensor([[0.1, 0.2, 0.3]], **f64)}
        values = _leaf_values(n, p[:1], torch.tensor([[0.2, 0.1, 4.0], [-0.3, 0.2, 3.5]], **f64), lights, mat,
                              ks=torch.tensor([0.3, 0.5, 0.7], **f64),
                              ambient_light=torch.tensor([0.05, 0.1, 0.02], **f64), **extra)
        names = list(values)
        mask = torch.ones(1, 1, 3, 5, dtype=torch.bool)
        mask[0, 0, 1, 2] = mask[0, 0, 2, 4] = False
        fn = tp.shade_terms if split else tp.shade

        def run(*tensors):
            leaves = dict(zip(names, tensors))
            out = fn(*_shade_args(leaves, lights), mask=mask, model=model, lambda_form=form, **_shade_kwargs(leaves))
            return tuple(out) if split else out

        inputs = [values[k].clone().requires_grad_() for k in names]
        assert torch.autograd.gradcheck(run, inputs, eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)

    def test_gradient_penalty_with_one_input_requiring_grad(self, small_tiles):
        # create_graph=True with only the normals requiring grad: the gradient must itself carry a graph, and its
        # own derivative must match finite differences of the first derivative.
        small_tiles(tile=3, chunk=1)
        n, p = random_gbuffer(1, 2, 3, seed=60)
        lights, mat = random_lights(1, 2, seed=61), random_material(1, 2, 3, seed=62, max_shininess=8.0)
        cam = torch.tensor([0.1, 0.0, 4.0], dtype=torch.float64)

        def penalty(normal):
            (g,) = torch.autograd.grad(tp.shade(normal, p, cam, lights, mat).square().sum(), normal,
                                       create_graph=True)
            return g.square().sum()

        n.requires_grad_()
        value = penalty(n)
        assert value.requires_grad
        (second,) = torch.autograd.grad(value, n)
        assert second.abs().sum() > 0
        direction = torch.randn(n.shape, generator=torch.Generator().manual_seed(63), dtype=torch.float64)
        h = 1e-6
        with torch.enable_grad():
            numeric = (penalty((n + h * direction).detach().requires_grad_())
                       - penalty((n - h * direction).detach().requires_grad_())) / (2 * h)
        torch.testing.assert_close((second * direction).sum(), numeric.detach(), rtol=1e-6, atol=1e-9)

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


class TestGradients:
    @pytest.mark.parametrize("model,form,sq", MODEL_CASES[:2] + [c for c in FAST_FORMS if c[2] == 3],
                             ids=MODEL_IDS[:2] + [f"phong-fast-{f}-3" for f in tp.LAMBDA_FORMS])
    @pytest.mark.parametrize("kinds", [("point",), ("directional",), ("spot",)])
    def test_gradcheck(self, model, form, sq, kinds, device):
        f64 = dict(device=device, dtype=torch.float64)
        n, p = random_gbuffer(1, 2, 2, seed=11, **f64)
        lights = random_lights(1, 2, kinds=kinds, seed=12, **f64)
        mat = random_material(1, 2, 2, seed=13, max_shininess=8.0, **f64)
        cam = torch.tensor([[0.2, 0.1, 3.0]], **f64)
        ia = torch.tensor([[0.1, 0.2, 0.3]], **f64)
        spot = "spot" in kinds
        # w selects the light kind (a discrete choice), so only xyz of the position is perturbed.
        w = lights.position[..., 3:]
        names = ["xyz", "diffuse", "specular", "ambient", "attenuation"] + (
            ["spot_direction", "spot_exponent"] if spot else [])
        fields = dict(vars(lights), xyz=lights.position[..., :3])
        light_tensors = [fields[k].clone().requires_grad_() for k in names]
        mat_tensors = [t.clone().requires_grad_() for t in (mat.ambient, mat.diffuse, mat.specular,
                                                             mat.shininess, mat.emission)]
        inputs = [n.requires_grad_(), p.requires_grad_(), cam.requires_grad_(), ia.requires_grad_(),
                  *light_tensors, *mat_tensors]

        def fn(n, p, cam, ia, *rest):
            lt = dict(zip(names, rest[: len(names)]))
            lt["position"] = torch.cat([lt.pop("xyz"), w], -1)
            if spot:
                lt["spot_cos_cutoff"] = lights.spot_cos_cutoff
            ka, kd, ks, sh, ke = rest[len(names):]
            return tp.shade(n, p, cam, tp.Lights(**lt), tp.Material(ka, kd, ks, sh, ke), ambient_light=ia,
                            model=model, lambda_form=form, squarings=sq)

        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)

    @pytest.mark.parametrize("model,form", [("phong", "dot"), ("blinn-phong", "dot"), ("phong-fast", "dot"),
                                            ("phong-fast", "difference"), ("phong-fast", "cross")])
    @pytest.mark.parametrize("kinds", [("point",), ("directional",), ("spot",)])
    def test_gradgradcheck(self, model, form, kinds, small_tiles):
        # Second derivatives w.r.t. normals, materials, shininess, light intensities and the camera, through the
        # eager path with tiles and light chunks (its recomputing backward must be differentiable itself).
        small_tiles(tile=2, chunk=1)
        n, p = random_gbuffer(1, 2, 2, seed=64)
        lights = random_lights(1, 2, kinds=kinds, seed=65)
        mat = random_material(1, 2, 2, seed=66, max_shininess=8.0)
        cam = torch.tensor([[0.2, 0.1, 3.0]], dtype=torch.float64)

        def fn(n, kd, ks, shininess, light_diffuse, light_specular, cam):
            lt = tp.Lights(lights.position, light_diffuse, light_specular, lights.ambient, lights.attenuation,
                           lights.spot_direction, lights.spot_cos_cutoff, lights.spot_exponent)
            return tp.shade(n, p, cam, lt, tp.Material(mat.ambient, kd, ks, shininess, mat.emission), model=model,
                            lambda_form=form, squarings=2)

        inputs = [t.clone().requires_grad_() for t in (n, mat.diffuse, mat.specular, mat.shininess, lights.diffuse,
                                                       lights.specular, cam)]
        assert torch.autograd.gradgradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)

    def test_gradgradcheck_terms_and_module(self):
        n, p = random_gbuffer(1, 2, 2, seed=67)
        lights, mat = random_lights(1, 2, seed=68), random_material(1, 2, 2, seed=69, max_shininess=8.0)
        cam = torch.tensor([0.2, 0.1, 3.0], dtype=torch.float64)
        layer = tp.PhongShading(model="blinn-phong", two_sided=True)

        def terms(n, kd, shininess):
            return tuple(tp.shade_terms(n, p, cam, lights, tp.Material(mat.ambient, kd, mat.specular, shininess)))

        def module(n, kd, shininess):
            return layer(n, p, cam, lights, tp.Material(mat.ambient, kd, mat.specular, shininess))

        for fn in (terms, module):
            inputs = [t.clone().requires_grad_() for t in (n, mat.diffuse, mat.shininess)]
            assert torch.autograd.gradgradcheck(fn, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)

    def test_zero_spot_axis_gradients(self):
        # Lights with a zero spot axis (no spot) beside real spots: gradcheck through every continuous input at
        # such a light, and finite gradients (zero: the factor is 1 there) for the axis and exponent themselves.
        f64 = dict(dtype=torch.float64)
        n, p = random_gbuffer(1, 2, 3, seed=17)
        lights = random_lights(1, 4, kinds=("spot",), seed=18)
        zero = torch.tensor([True, False, True, False])
        direction = torch.where(zero[None, :, None], 0.0, lights.spot_direction)
        exponent = lights.spot_exponent + 1.0  # e > 0 and cutoffs above 0: a zero axis taken as a spot is dark
        cutoff = lights.spot_cos_cutoff
        assert (cutoff > 0).all()
        mat = random_material(1, 2, 3, seed=19, max_shininess=8.0)
        cam = torch.tensor([[0.2, 0.1, 3.0]], **f64)

        def fn(n, xyz, diffuse, direction, exponent):
            lt = tp.Lights(torch.cat([xyz, lights.position[..., 3:]], -1), diffuse, lights.specular,
                           spot_direction=direction, spot_cos_cutoff=cutoff, spot_exponent=exponent)
            return tp.shade(n, p, cam, lt, mat)

        inputs = [t.clone().requires_grad_() for t in (n, lights.position[..., :3], lights.diffuse, direction,
                                                       exponent)]
        out = fn(*inputs)
        ref = reference_shade(n, p, cam, tp.Lights(lights.position, lights.diffuse, lights.specular,
                                                   spot_direction=direction, spot_cos_cutoff=cutoff,
                                                   spot_exponent=exponent), mat)
        torch.testing.assert_close(out.detach(), torch.from_numpy(ref), **tol(torch.float64))
        grads = torch.autograd.grad(out.sum(), inputs)
        assert all(torch.isfinite(g).all() for g in grads)
        assert (grads[3][0, zero] == 0).all() and (grads[4][0, zero] == 0).all()
        assert (grads[2][0, zero] != 0).all()  # the zero-axis lights do light the pixels

        def continuous(n, xyz, diffuse):
            return fn(n, xyz, diffuse, direction, exponent)

        assert torch.autograd.gradcheck(continuous, inputs[:3], eps=1e-6, atol=1e-5, rtol=1e-4)

    def test_gradcheck_view_direction_and_mask(self, device):
        f64 = dict(device=device, dtype=torch.float64)
        n, p = random_gbuffer(1, 2, 3, seed=14, **f64)
        lights = random_lights(1, 2, seed=15, **f64)
        mat = random_material(1, 2, 3, seed=16, **f64)
        vd = torch.tensor([[0.1, -0.2, 1.0]], **f64, requires_grad=True)
        mask = torch.tensor([[[[1, 0, 1], [1, 1, 0]]]], device=device)
        bg = torch.tensor([0.1, 0.2, 0.3], **f64, requires_grad=True)

        def fn(n, vd, bg):
            return tp.shade(n, p, None, lights, mat, view_direction=vd, mask=mask, background=bg, two_sided=True)

        assert torch.autograd.gradcheck(fn, (n.requires_grad_(), vd, bg), eps=1e-6, atol=1e-5)

    def test_gradients_reach_user_tensors(self, device):
        n, p = random_gbuffer(1, 3, 3, device=device)
        lights = random_lights(1, 2, device=device)
        diffuse = lights.diffuse.clone().requires_grad_()
        kd = torch.rand(3, generator=torch.Generator().manual_seed(77), dtype=torch.float64).to(device).requires_grad_()
        shin = torch.full((1, 1, 1, 1), 10.0, device=device, dtype=torch.float64, requires_grad=True)
        lights = tp.Lights(lights.position, diffuse, lights.specular)
        mat = tp.Material(0.1, kd, 0.5, shin)
        assert mat.diffuse is kd and lights.diffuse is diffuse  # kept as given
        tp.shade(n, p, torch.tensor([0.0, 0.0, 3.0], device=device, dtype=torch.float64), lights, mat).sum().backward()
        for t in (diffuse, kd, shin):
            assert t.grad is not None and t.grad.abs().sum() > 0

    def test_masked_pixels_get_exactly_zero_gradient(self, device):
        n, p = random_gbuffer(2, 4, 4, device=device)
        n.requires_grad_()
        p.requires_grad_()
        lights = random_lights(2, 3, device=device)
        mat = random_material(2, 4, 4, device=device)
        mask = (torch.rand(2, 1, 4, 4, generator=torch.Generator().manual_seed(78)) > 0.5).to(device)
        out = tp.shade(n, p, torch.tensor([0.0, 0.0, 3.0], device=device, dtype=torch.float64), lights, mat,
                       mask=mask)
        out.sum().backward()
        bgm = (~mask).expand(2, 3, 4, 4)
        assert (n.grad[bgm] == 0).all() and (p.grad[bgm] == 0).all()
        assert (n.grad[~bgm] != 0).any()


class TestDegenerate:
    """No NaN or Inf in the output or any gradient on finite inputs."""

    @staticmethod
    def _check_finite(model, form, normal, position, cam, lights, mat, **kw):
        leaves = [normal, position, cam, lights.position, lights.diffuse, lights.specular]
        mat_leaves = [t for t in (mat.ambient, mat.diffuse, mat.specular, mat.shininess) if torch.is_tensor(t)]
        for t in leaves + mat_leaves:
            t.requires_grad_()
        out = tp.shade(normal, position, cam, lights, mat, model=model, lambda_form=form, **kw)
        assert torch.isfinite(out).all()
        out.sum().backward()
        for t in leaves + mat_leaves:
            assert t.grad is not None and torch.isfinite(t.grad).all()
        return out

    CASES = [("phong", "dot"), ("blinn-phong", "dot")] + [("phong-fast", f) for f in tp.LAMBDA_FORMS]

    @pytest.mark.parametrize("model,form", CASES)
    @pytest.mark.parametrize("alpha", [0.0, 0.3, 1.0, 1e4])
    def test_zero_normals_grazing_and_backfacing(self, model, form, alpha, device, dtype):
        kw = dict(device=device, dtype=dtype)
        # Columns: zero normal; grazing light (L.N = 0); light below the surface; R.V < 0; lit.
        normal = torch.tensor([[0, 0, 0], [0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1]], **kw).T.reshape(1, 3, 1, 5)
        position = torch.zeros(1, 3, 1, 5, **kw)
        directions = torch.tensor([[[0, 1, 1], [1, 0, 0], [0, 1, -1], [0, 1, 0.1], [0, 1, 1]]], **kw)
        ones = torch.ones(1, 5, 3, **kw)
        lights = tp.Lights.directional(directions, ones, ones)
        shininess = torch.full((1, 1, 1, 1), alpha, **kw)
        # The camera is far along +y+z: columns 3 see R.V < 0.
        self._check_finite(model, form, normal.clone(), position, torch.tensor([0.0, 5.0, 5.0], **kw), lights,
                           tp.Material(0.1, 0.5, 0.5, shininess))

    @pytest.mark.parametrize("model,form", CASES)
    def test_light_and_camera_on_the_surface(self, model, form, device, dtype):
        kw = dict(device=device, dtype=dtype)
        normal = torch.tensor([0.0, 0.0, 1.0], **kw).view(1, 3, 1, 1).expand(1, 3, 1, 2).clone()
        position = torch.tensor([[0.0, 1.0], [0.0, 0.0], [0.0, 0.0]], **kw).view(1, 3, 1, 2)
        ones = torch.ones(1, 1, 3, **kw)
        # The light sits exactly on pixel 0, the camera exactly on pixel 1.
        lights = tp.Lights.spot(torch.zeros(1, 1, 3, **kw), torch.tensor([[[0.0, 0.0, -1.0]]], **kw), 80.0, 0.0,
                                ones, ones, attenuation=torch.tensor([[[1.0, 1.0, 1.0]]], **kw))
        # A second light straight above lights pixel 1 (where the camera is) with its diffuse term.
        lights = tp.Lights.cat([lights, tp.Lights.directional(torch.tensor([[[0.0, 0.0, 1.0]]], **kw), ones, ones)])
        mat = tp.Material(0.1, 0.5, 0.5, torch.full((1, 1, 1, 1), 0.5, **kw))
        cam = torch.tensor([1.0, 0.0, 0.0], **kw)
        ia = torch.tensor([0.2, 0.3, 0.4], **kw)
        out = self._check_finite(model, form, normal, position, cam, lights, mat, ambient_light=ia)
        # Pixel 0 has the spot light on it (no direction to it: only the overhead light, ambient and diffuse
        # hit it); pixel 1 has the camera on it (no view direction, so no Phong highlight), and both keep the
        # ambient term. The reference says exactly what each model gives there.
        ref = reference_shade(normal, position, cam, lights, mat, ambient_light=ia, model=model, lambda_form=form)
        torch.testing.assert_close(out.detach().double().cpu(), torch.from_numpy(ref), **tol(dtype))
        if model == "phong":
            torch.testing.assert_close(out[0, :, 0, 1].detach(), 0.1 * ia + 0.5, **tol(dtype))

    def test_masked_background_with_garbage_free_zeros(self, device, dtype):
        # G-buffers usually hold zeros on the background; masking them must not produce NaN gradients.
        kw = dict(device=device, dtype=dtype)
        normal = torch.zeros(1, 3, 2, 2, **kw)
        normal[0, 2, 0, 0] = 1
        position = torch.zeros(1, 3, 2, 2, **kw)
        mask = torch.zeros(1, 1, 2, 2, dtype=torch.bool, device=device)
        mask[0, 0, 0, 0] = True
        lights = tp.Lights.point(torch.tensor([[[0.0, 0.0, 0.0]]], **kw), torch.ones(1, 1, 3, **kw),
                                 torch.ones(1, 1, 3, **kw))
        for model, form in self.CASES:
            self._check_finite(model, form, normal.clone(), position.clone(), torch.tensor([0.0, 0.0, 0.0], **kw),
                               lights, tp.Material(0.1, 0.5, 0.5, torch.full((1, 1, 1, 1), 0.2, **kw)), mask=mask)


class TestRange:
    """Finite float32 inputs up to the float range give finite, correct values and gradients (no overflow of
    squared lengths); below eps, lengths count as zero, as documented."""

    CASES = [("phong", "dot"), ("blinn-phong", "dot")] + [("phong-fast", f) for f in tp.LAMBDA_FORMS]

    @staticmethod
    def _scene(scale):
        n, p = random_gbuffer(2, 3, 4, dtype=torch.float32, seed=5)
        lights = random_lights(2, 3, dtype=torch.float32, seed=6)  # point, directional and spot lights
        cam = torch.tensor([[0.3, -0.2, 4.0], [0.1, 0.4, 3.0]])
        xyz = lights.position[..., :3] * scale
        lights = tp.Lights(torch.cat([xyz, lights.position[..., 3:]], -1), lights.diffuse, lights.specular,
                           spot_direction=lights.spot_direction, spot_cos_cutoff=lights.spot_cos_cutoff,
                           spot_exponent=lights.spot_exponent)
        return n, (p * scale).requires_grad_(), (cam * scale).requires_grad_(), lights

    @pytest.mark.parametrize("model,form", CASES)
    @pytest.mark.parametrize("scale", [1e18, 1e19, 2e19, 1e30, 1e36])
    def test_large_coordinates_are_scale_invariant(self, model, form, scale):
        # Without attenuation, scaling every point, the camera and the lights leaves every unit vector, hence the
        # image, unchanged; the gradients with respect to positions scale as 1 / scale.
        mat = random_material(2, 3, 4, dtype=torch.float32)
        outs, grads = [], []
        for s in (1.0, scale):
            n, p, cam, lights = self._scene(s)
            out = tp.shade(n, p, cam, lights, mat, model=model, lambda_form=form)
            assert torch.isfinite(out).all()
            gp, gc = torch.autograd.grad(out.sum(), [p, cam])
            assert torch.isfinite(gp).all() and torch.isfinite(gc).all()
            outs.append(out)
            grads.append((gp.double() * s, gc.double() * s))
        torch.testing.assert_close(outs[1], outs[0], rtol=1e-4, atol=1e-5)
        for g, ref in zip(grads[1], grads[0]):
            torch.testing.assert_close(g, ref, rtol=1e-3, atol=1e-3)

    @pytest.mark.parametrize("model,form", CASES)
    @pytest.mark.parametrize("scale", [1e9, 2e19])
    def test_large_distances_match_the_reference(self, model, form, scale):
        # With attenuation (c, l, q) the far lights' falloff is compared with the float64 reference itself.
        n, p, cam, lights = self._scene(1.0)
        p = (p.detach() + torch.tensor([scale, 0.0, 0.0]).view(1, 3, 1, 1)).requires_grad_()
        cam = (cam.detach() + torch.tensor([scale, 0.0, 0.0])).requires_grad_()
        att = torch.tensor([1.0, 1.0 / scale, 1.0 / scale ** 2]).expand(2, 3, 3)
        lights = tp.Lights(lights.position, lights.diffuse, lights.specular, attenuation=att)
        mat = random_material(2, 3, 4, dtype=torch.float32)
        out = tp.shade(n, p, cam, lights, mat, model=model, lambda_form=form)
        ref = reference_shade(n.double(), p.detach().double(), cam.detach().double(), lights.to(torch.float64),
                              mat.to(torch.float64), model=model, lambda_form=form)
        torch.testing.assert_close(out.detach().double(), torch.from_numpy(ref), rtol=1e-4, atol=1e-4)
        out.sum().backward()
        assert torch.isfinite(p.grad).all() and torch.isfinite(cam.grad).all()

    @pytest.mark.parametrize("model,form", CASES)
    @pytest.mark.parametrize("length", [1e18, 1e19, 2e19, 1e30, 3e38])
    def test_long_normals_and_view_directions_are_unit(self, model, form, length):
        n, p, cam, lights = self._scene(1.0)
        mat = random_material(2, 3, 4, dtype=torch.float32)
        unit = n / n.norm(dim=1, keepdim=True)
        long = (unit * length).requires_grad_()
        short = unit.clone().requires_grad_()
        view = torch.tensor([[0.2, 0.1, 1.0]]) * length / 2
        for vd in (None, view):
            kw = dict(model=model, lambda_form=form, view_direction=vd)
            out = tp.shade(long, p.detach(), None if vd is not None else cam.detach(), lights, mat, **kw)
            ref = tp.shade(short, p.detach(), None if vd is not None else cam.detach(), lights, mat,
                           **{**kw, "view_direction": None if vd is None else view / length})
            torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
            (g_long,) = torch.autograd.grad(out.sum(), long)
            (g_unit,) = torch.autograd.grad(ref.sum(), short)
            assert torch.isfinite(g_long).all()
            torch.testing.assert_close(g_long.double() * length, g_unit.double(), rtol=1e-3, atol=1e-4)

    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
    @pytest.mark.parametrize("key", ["position", "normal"])
    def test_a_non_finite_pixel_stays_local(self, key, value):
        # The coordinate scale is shared by a batch element: a NaN or Inf pixel must not set it for the others,
        # beside a huge coordinate too.
        n, p, cam, lights = self._scene(1.0)
        mat = random_material(2, 3, 4, dtype=torch.float32)
        p = p.detach().clone()
        ref = tp.shade(n, p, cam.detach(), lights, mat)
        x = {"position": p, "normal": n.clone()}
        x[key][0, :, 1, 2] = value
        out = tp.shade(x["normal"], x["position"], cam.detach(), lights, mat)
        bad = ~torch.isfinite(out)
        assert not bad[1].any() and not bad[0, :, [0, 2], :].any()
        keep = torch.ones_like(out, dtype=torch.bool)
        keep[0, :, 1, 2] = False
        torch.testing.assert_close(out[keep], ref[keep])

    def test_normals_below_eps_count_as_zero_length(self):
        # The documented floor: lengths below machine epsilon are zero-length (ambient and emission only).
        n, p, cam, lights = self._scene(1.0)
        mat = random_material(2, 3, 4, dtype=torch.float32)
        tiny = (n / n.norm(dim=1, keepdim=True) * 1e-20).requires_grad_()
        out = tp.shade(tiny, p.detach(), cam.detach(), lights, mat)
        torch.testing.assert_close(out, tp.shade(torch.zeros_like(n), p.detach(), cam.detach(), lights, mat),
                                   rtol=1e-5, atol=1e-6)
        out.sum().backward()
        assert torch.isfinite(tiny.grad).all()


class TestException:
    def _args(self):
        n, p = random_gbuffer(2, 3, 4)
        return n, p, torch.zeros(3, dtype=torch.float64), random_lights(2, 2), random_material(2, 3, 4)

    @pytest.mark.parametrize(
        "mutate,exc,match",
        [
            (lambda a: a.update(normal=a["normal"][0]), ValueError,
             r"normal: expected shape \(B, 3, H, W\), got \(3, 3, 4\)"),
            (lambda a: a.update(normal=a["normal"][:, :2]), ValueError, r"normal: .*got \(2, 2, 3, 4\)"),
            (lambda a: a.update(position=a["position"][..., :3]), ValueError,
             r"position: expected shape \(B, 3, 3, 4\)"),
            (lambda a: a.update(camera_position=torch.zeros(2, 4, dtype=torch.float64)), ValueError, "camera_position"),
            (lambda a: a.update(camera_position=torch.zeros(5, 3, dtype=torch.float64)), ValueError, "batch size 5"),
            (lambda a: a.update(position=a["position"].float()), TypeError, r"position: expected dtype torch.float64"),
            (lambda a: a.update(normal=a["normal"].long()), TypeError, "normal: expected a floating point"),
            (lambda a: a.update(normal=a["normal"].tolist()), TypeError, "normal: expected a torch.Tensor"),
            (lambda a: a.update(lights="sun"), TypeError, "lights: expected torchphong.Lights"),
            (lambda a: a.update(material=0.5), TypeError, "material: expected torchphong.Material"),
            (lambda a: a.update(model="gouraud"), ValueError, "model: expected one of"),
            (lambda a: a.update(lambda_form="taylor"), ValueError, "lambda_form"),
            (lambda a: a.update(squarings=17), ValueError, r"squarings: expected an int in 0..16, got 17"),
            (lambda a: a.update(squarings=-1), ValueError, "squarings"),
            (lambda a: a.update(camera_position=None), ValueError, "exactly one of them, got neither"),
            (lambda a: a.update(view_direction=torch.zeros(2, 3, dtype=torch.float64)), ValueError, "got both"),
            (lambda a: a.update(mask=torch.ones(2, 1, 4, 3)), ValueError, "mask: expected shape"),
            (lambda a: a.update(ambient_light=torch.zeros(2, 4, dtype=torch.float64)), ValueError, "ambient_light"),
            (lambda a: a.update(background=torch.zeros(4, dtype=torch.float64)), ValueError, "background"),
            (lambda a: a.update(material=tp.Material(0.1, torch.zeros(2, 3, 5, 4, dtype=torch.float64), 0.1, 1.0)),
             ValueError, r"material.diffuse: expected a 4-D tensor broadcastable to \(B, 3, H, W\) = \(2, 3, 3, 4\)"),
            (lambda a: a.update(material=tp.Material(0.1, 0.1, 0.1, torch.ones(1, 1, 3, 4))), TypeError,
             "material.shininess: expected dtype torch.float64"),
        ],
    )
    def test_exception(self, mutate, exc, match):
        n, p, cam, lights, mat = self._args()
        args = dict(normal=n, position=p, camera_position=cam, lights=lights, material=mat)
        mutate(args)
        with pytest.raises(exc, match=match):
            tp.shade(args.pop("normal"), args.pop("position"), args.pop("camera_position"), args.pop("lights"),
                     args.pop("material"), **args)

    def test_lights_exceptions(self):
        one = torch.ones(1, 2, 3)
        with pytest.raises(ValueError, match=r"lights.position: expected shape \(B, M, 4\), got \(1, 2, 3\)"):
            tp.Lights(one, one, one)
        with pytest.raises(ValueError, match=r"lights.diffuse: expected shape \(B, M, 3\) with M=2"):
            tp.Lights(torch.ones(1, 2, 4), torch.ones(1, 3, 3), one)
        with pytest.raises(ValueError, match=r"lights.specular: .*B=2 \(or 1\)"):
            tp.Lights(torch.ones(2, 2, 4), one, torch.ones(3, 2, 3))
        with pytest.raises(TypeError,
                           match=r"lights.ambient: expected dtype torch.float32 \(the dtype of lights.position\)"):
            tp.Lights(torch.ones(1, 2, 4), one, one, ambient=one.double())
        with pytest.raises(ValueError, match=r"lights.spot_cos_cutoff: expected shape \(B, M\)"):
            tp.Lights(torch.ones(1, 2, 4), one, one, spot_cos_cutoff=torch.ones(1, 3))
        with pytest.raises(ValueError, match="exponent: expected >= 0"):
            tp.Lights.spot(one, one, 30.0, -1.0, one, one)
        with pytest.raises(ValueError, match="at least one"):
            tp.Lights.cat([])

    def test_material_exceptions(self):
        with pytest.raises(ValueError, match="material.shininess: expected >= 0, got -1.0"):
            tp.Material(0.1, 0.5, 0.5, -1.0)
        with pytest.raises(ValueError, match=r"material.diffuse: .*got shape \(2, 3\)"):
            tp.Material(0.1, torch.ones(2, 3), 0.5, 1.0)
        with pytest.raises(ValueError, match=r"material.shininess: .*\(B, 1, H, W\)"):
            tp.Material(0.1, 0.5, 0.5, torch.ones(1, 3, 1, 1))
        with pytest.raises(TypeError, match="material.ambient: expected a float or a tensor, got str"):
            tp.Material("red", 0.5, 0.5, 1.0)

    NAN, INF = float("nan"), float("inf")

    @pytest.mark.parametrize("w", [0.5, 2.0, -1.0, NAN, INF])
    def test_light_w_other_than_0_and_1_is_rejected(self, w):
        position = torch.tensor([[[0.0, 0.0, 3.0, 1.0], [1.0, 1.0, 1.0, w]]])
        with pytest.raises(ValueError, match=rf"lights.position: expected w = position\[..., 3\] to be 0 .*or 1 "
                                             rf".*got {w} at index \(0, 1\)"):
            tp.Lights(position, torch.ones(1, 2, 3), torch.ones(1, 2, 3))

    @pytest.mark.parametrize("att", [(0.0, 0.0, 0.0), (-1.0, 0.0, 0.0), (1.0, -0.1, 0.0), (1.0, 0.0, -1e-9),
                                     (NAN, 0.0, 0.0), (1.0, 0.0, NAN)])
    def test_attenuation_negative_all_zero_or_nan_is_rejected(self, att):
        one = torch.ones(1, 2, 3)
        position = torch.tensor([[[0.0, 0.0, 3.0, 1.0], [0.0, 0.0, 2.0, 1.0]]])
        with pytest.raises(ValueError, match=r"lights.attenuation: expected coefficients \(c, l, q\) >= 0, not all "
                                             r"zero .*at index \(0, 1\)"):
            tp.Lights(position, one, one, attenuation=torch.tensor([[[1.0, 0.0, 0.0], att]]))
        with pytest.raises(ValueError, match="lights.attenuation"):
            tp.Lights.point(position[..., :3], one, one, attenuation=torch.tensor([[[1.0, 0.0, 0.0], att]]))

    def test_attenuation_accepted_neighbours(self):
        one = torch.ones(1, 3, 3)
        position = torch.tensor([[[0.0, 0.0, 3.0, 1.0], [0.0, 0.0, 2.0, 1.0], [0.0, 0.0, 1.0, 0.0]]])
        # Any one positive coefficient keeps the denominator positive (q alone: the inverse square law); a
        # directional light is never attenuated, so zero padding (w = 0, all fields zero) stays valid.
        att = torch.tensor([[[0.0, 0.0, 1.0], [0.0, 1e-30, 0.0], [0.0, 0.0, 0.0]]])
        tp.Lights(position, one, one, attenuation=att)
        tp.Lights(torch.zeros(1, 3, 4), torch.zeros(1, 3, 3), torch.zeros(1, 3, 3), torch.zeros(1, 3, 3),
                  torch.zeros(1, 3, 3), torch.zeros(1, 3, 3), torch.zeros(1, 3), torch.zeros(1, 3))

    @pytest.mark.parametrize("cutoff", [1.0 + 1e-6, -1.5, 2.0, NAN, INF, -INF])
    def test_spot_cos_cutoff_outside_minus_one_one_is_rejected(self, cutoff):
        one = torch.ones(1, 2, 3)
        with pytest.raises(ValueError, match=r"lights.spot_cos_cutoff: expected a cosine in \[-1, 1\], got .* at "
                                             r"index \(0, 1\)"):
            tp.Lights(torch.tensor([[[0.0, 0.0, 3.0, 1.0]] * 2]), one, one, spot_direction=-one,
                      spot_cos_cutoff=torch.tensor([[0.5, cutoff]]))
        # The boundaries are valid cones: a full sphere and a single ray.
        tp.Lights(torch.tensor([[[0.0, 0.0, 3.0, 1.0]] * 2]), one, one, spot_direction=-one,
                  spot_cos_cutoff=torch.tensor([[-1.0, 1.0]]))

    @pytest.mark.parametrize("value", [NAN, INF])
    def test_spot_degrees_and_exponent_must_be_finite(self, value):
        one = torch.ones(1, 1, 3)
        with pytest.raises(ValueError, match=f"cutoff_degrees: expected a finite number, got {value}"):
            tp.Lights.spot(one, -one, value, 1.0, one, one)
        with pytest.raises(ValueError, match=f"exponent: expected a finite number, got {value}"):
            tp.Lights.spot(one, -one, 30.0, value, one, one)
        with pytest.raises(ValueError, match="lights.spot_cos_cutoff: .*got nan"):
            tp.Lights.spot(one, -one, torch.full((1, 1), math.nan), 1.0, one, one)

    def test_light_values_are_not_read_where_that_is_not_free(self, monkeypatch):
        # Under tracing (and on accelerators) the values are symbolic or far away: nothing is checked there.
        import torchphong._checks as checks

        monkeypatch.setattr(checks, "_tracing", lambda: True)
        one = torch.ones(1, 1, 3)
        tp.Lights(torch.tensor([[[0.0, 0.0, 1.0, 0.5]]]), one, one, attenuation=torch.zeros(1, 1, 3),
                  spot_cos_cutoff=torch.full((1, 1), 3.0))
        assert not checks.values_readable(torch.zeros(1, device="meta"))

    @pytest.mark.parametrize("sizes", [(1, 4, 2), (4, 1, 2), (1, 2, 4), (1, 1, 1, 3, 2)])
    def test_lights_batch_sizes_must_broadcast(self, sizes):
        names = ["position", "diffuse", "specular", "ambient", "attenuation"]
        fields = {name: torch.ones(b, 2, 4 if name == "position" else 3) for name, b in zip(names, sizes)}
        first = next(n for n, b in zip(names, sizes) if b != 1)
        culprit = [(n, b) for n, b in zip(names, sizes) if b not in (1, fields[first].shape[0])][0]
        size = fields[first].shape[0]
        with pytest.raises(ValueError, match=rf"lights.{culprit[0]}: (batch size {culprit[1]} does not broadcast "
                                             rf"with lights.{first} \(batch size {size}\)|expected shape)"):
            tp.Lights(**fields)

    @pytest.mark.parametrize("bad", ["no", 1, 0, None, torch.tensor(True)])
    def test_two_sided_must_be_a_bool(self, bad):
        n, p, cam, lights, mat = self._args()
        with pytest.raises(TypeError, match=f"two_sided: expected a bool, got {type(bad).__name__}"):
            tp.shade(n, p, cam, lights, mat, two_sided=bad)
        with pytest.raises(TypeError, match="two_sided: expected a bool"):
            tp.shade_terms(n, p, cam, lights, mat, two_sided=bad)
        with pytest.raises(TypeError, match="two_sided: expected a bool"):
            tp.PhongShading(two_sided=bad)
        with pytest.raises(TypeError, match="two_sided: expected a bool"):
            tp.shade_compiled(n, p, cam, lights, mat, two_sided=bad)  # rejected before anything compiles

    @pytest.mark.parametrize("value", [NAN, INF, -INF])
    def test_material_numbers_must_be_finite(self, value):
        with pytest.raises(ValueError, match=f"material.shininess: expected a finite float, got {value}"):
            tp.Material(0.1, 0.5, 0.5, value)
        for field in ("ambient", "diffuse", "specular", "emission"):
            kw = {"ambient": 0.1, "diffuse": 0.5, "specular": 0.5, "shininess": 8.0, field: value}
            with pytest.raises(ValueError, match=f"material.{field}: expected a finite float, got {value}"):
                tp.Material(**kw)
        tp.Material(0.1, 0.5, 0.5, 0.0)  # the neighbours that are valid: shininess 0 and large
        tp.Material(0.1, 0.5, 0.5, 1e30)

    @pytest.mark.parametrize("value", [0.5, 2.0, -1.0, NAN, INF])
    def test_mask_values_other_than_0_and_1_are_rejected(self, value):
        n, p, cam, lights, mat = self._args()
        for dtype in (torch.float32, torch.float64):
            mask = torch.ones(2, 1, 3, 4, dtype=dtype)
            mask[1, 0, 2, 1] = value
            with pytest.raises(ValueError, match=rf"mask: expected a bool mask or the values 0 and 1, got {value} at "
                                                 rf"index \(1, 0, 2, 1\)"):
                tp.shade(n, p, cam, lights, mat, mask=mask)
            with pytest.raises(ValueError, match="mask: expected a bool mask"):
                tp.shade_terms(n, p, cam, lights, mat, mask=mask)

    def test_mask_0_1_of_any_dtype_equals_bool(self):
        n, p, cam, lights, mat = self._args()
        mask = torch.rand(2, 1, 3, 4, generator=torch.Generator().manual_seed(0)) > 0.4
        ref = tp.shade(n, p, cam, lights, mat, mask=mask)
        for dtype in (torch.float32, torch.float64, torch.uint8, torch.int64):
            torch.testing.assert_close(tp.shade(n, p, cam, lights, mat, mask=mask.to(dtype)), ref, rtol=0, atol=0)

    def test_nothing_computed_before_errors(self, monkeypatch):
        import torchphong.shading as shading

        called = []
        monkeypatch.setattr(shading, "render_call", lambda *a, **k: called.append(1))
        n, p, cam, lights, mat = self._args()
        with pytest.raises(ValueError):
            tp.shade(n, p, cam, lights, mat, mask=torch.ones(1, 1, 9, 9))
        assert not called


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


class TestMemory:
    def test_backward_memory_does_not_grow_with_lights(self):
        # Count the bytes autograd keeps for backward: with per-chunk recomputation they must not scale with M.
        def saved_bytes(m):
            n, p = random_gbuffer(1, 64, 64, dtype=torch.float32)
            n.requires_grad_()
            lights = random_lights(1, m, dtype=torch.float32)
            mat = random_material(1, 64, 64, dtype=torch.float32)
            total = 0
            seen = set()

            def pack(t):
                nonlocal total
                key = (t.untyped_storage().data_ptr(), t.dtype)
                if key not in seen:
                    seen.add(key)
                    total += t.untyped_storage().nbytes()
                return t

            with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
                tp.shade(n, p, torch.tensor([0.0, 0.0, 3.0]), lights, mat)
            return total

        one, sixteen = saved_bytes(1), saved_bytes(16)
        assert sixteen <= 1.5 * one, (one, sixteen)


def _visibility(b, m, h, w, seed, zeros=0.3):
    """Soft visibility in [0, 1] with about ``zeros`` of the pixel-lights fully shadowed (exact zeros)."""
    g = torch.Generator().manual_seed(seed)
    vis = torch.rand(b, m, h, w, generator=g, dtype=torch.float64)
    return torch.where(torch.rand(b, m, h, w, generator=g, dtype=torch.float64) < zeros, 0.0, vis)


class TestVisibility:
    @pytest.mark.parametrize("model", tp.MODELS)
    @pytest.mark.parametrize("tiled", [False, True], ids=["one-pass", "tiles"])
    def test_reference(self, model, tiled, small_tiles):
        if tiled:
            small_tiles(tile=5, chunk=2)  # 12 pixels in 3 tiles, 5 lights in 3 chunks
        n, p = random_gbuffer(2, 3, 4, seed=70)
        lights = random_lights(2, 5, seed=71)
        mat = random_material(2, 3, 4, seed=72)
        cam = torch.tensor([0.3, -0.2, 3.0], dtype=torch.float64)
        ia = torch.tensor([0.05, 0.1, 0.02], dtype=torch.float64)
        for vis in (_visibility(2, 5, 3, 4, seed=73), _visibility(1, 5, 3, 4, seed=74)):
            out = tp.shade(n, p, cam, lights, mat, ambient_light=ia, model=model, visibility=vis)
            ref = reference_shade(n, p, cam, lights, mat, ambient_light=ia, model=model, visibility=vis)
            torch.testing.assert_close(out, torch.from_numpy(ref), **tol(torch.float64))
            terms = tp.shade_terms(n, p, cam, lights, mat, ambient_light=ia, model=model, visibility=vis)
            torch.testing.assert_close(sum(terms), out, **tol(torch.float64))

    def test_ones_change_nothing(self):
        n, p = random_gbuffer(2, 3, 4, seed=75)
        lights, mat = random_lights(2, 3, seed=76), random_material(2, 3, 4, seed=77)
        cam = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
        plain = tp.shade(n, p, cam, lights, mat)
        assert torch.equal(tp.shade(n, p, cam, lights, mat, visibility=torch.ones(1, 3, 3, 4, dtype=torch.float64)),
                           plain)

    @pytest.mark.parametrize("tiled", [False, True], ids=["one-pass", "tiles"])
    def test_shadowed_from_every_light_is_ambient_plus_emission(self, tiled, small_tiles):
        if tiled:
            small_tiles(tile=3, chunk=2)
        n, p = random_gbuffer(2, 3, 4, seed=78)
        lights = random_lights(2, 5, seed=79)  # with ambient intensities and attenuation: those stay unshadowed
        mat = random_material(2, 3, 4, seed=80)
        cam = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
        ia = torch.tensor([0.05, 0.1, 0.02], dtype=torch.float64)
        vis = _visibility(2, 5, 3, 4, seed=81)
        vis[:, :, 1] = 0.0  # row 1 hidden from every light
        out = tp.shade(n, p, cam, lights, mat, ambient_light=ia, visibility=vis)
        terms = tp.shade_terms(n, p, cam, lights, mat, ambient_light=ia)
        expected = terms.emission + terms.ambient
        assert torch.equal(out[:, :, 1], expected[:, :, 1])
        assert not torch.equal(out[:, :, 0], expected[:, :, 0])
        shadowed = tp.shade_terms(n, p, cam, lights, mat, ambient_light=ia, visibility=vis)
        assert torch.equal(shadowed.ambient, terms.ambient)
        assert torch.equal(shadowed.diffuse[:, :, 1], torch.zeros_like(shadowed.diffuse[:, :, 1]))
        assert torch.equal(shadowed.specular[:, :, 1], torch.zeros_like(shadowed.specular[:, :, 1]))

    @pytest.mark.parametrize("model", tp.MODELS)
    def test_gradcheck_through_tiles_and_chunks(self, model, small_tiles):
        # Visibility is cut by pixel tiles on its last axis and by light chunks on axis 1: 4 tiles, 3 chunks.
        small_tiles(tile=4, chunk=2)
        n, p = random_gbuffer(2, 3, 5, seed=82)
        lights = random_lights(2, 5, seed=83)
        mat = random_material(2, 3, 5, seed=84, max_shininess=8.0)
        cam = torch.tensor([0.2, 0.1, 4.0], dtype=torch.float64)
        vis = (0.1 + 0.8 * _visibility(2, 5, 3, 5, seed=85, zeros=0.0)).requires_grad_()
        kd = mat.diffuse.clone().requires_grad_()
        normal = n.clone().requires_grad_()
        mask = torch.ones(1, 1, 3, 5, dtype=torch.bool)
        mask[0, 0, 1, 2] = False

        def run(v, k, nn):
            return tp.shade(nn, p, cam, lights, tp.Material(mat.ambient, k, mat.specular, mat.shininess),
                            model=model, mask=mask, visibility=v)

        assert torch.autograd.gradcheck(run, (vis, kd, normal), eps=1e-6, atol=1e-6, rtol=1e-5)

        def terms(v):
            return tuple(tp.shade_terms(n, p, cam, lights, mat, model=model, visibility=v))

        assert torch.autograd.gradcheck(terms, (vis,), eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)

    def test_batch_of_one_gradient_sums_over_batch(self):
        import torchphong._execution as execution

        n, p = random_gbuffer(3, 3, 5, seed=86)
        lights, mat = random_lights(1, 3, seed=87), random_material(1, 3, 5, seed=88)
        cam = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
        vis = _visibility(1, 3, 3, 5, seed=89).requires_grad_()
        with execution.overridden(light_chunk=2, min_tile_pixels=4, tile_elements=1):
            out = tp.shade(n, p, cam, lights, mat, visibility=vis)
            assert out.shape == (3, 3, 3, 5)
            weight = torch.rand(out.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
            (g,) = torch.autograd.grad((out * weight).sum(), vis)
        vis2 = vis.detach().clone().requires_grad_()
        (g2,) = torch.autograd.grad((tp.shade(n, p, cam, lights, mat, visibility=vis2) * weight).sum(), vis2)
        torch.testing.assert_close(g, g2, **grad_tol(torch.float64))
        assert g.abs().sum() > 0

    def test_module(self):
        n, p = random_gbuffer(1, 2, 3, seed=90)
        lights, mat = random_lights(1, 2, seed=91), random_material(1, 2, 3, seed=92)
        cam = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
        vis = _visibility(1, 2, 2, 3, seed=93)
        torch.testing.assert_close(tp.PhongShading("blinn-phong")(n, p, cam, lights, mat, visibility=vis),
                                   tp.shade(n, p, cam, lights, mat, model="blinn-phong", visibility=vis))

    def test_errors(self):
        n, p = random_gbuffer(2, 2, 3, seed=94)
        lights, mat = random_lights(2, 2, seed=95), random_material(2, 2, 3, seed=96)
        cam = torch.tensor([0.0, 0.0, 3.0], dtype=torch.float64)
        with pytest.raises(ValueError, match="visibility"):
            tp.shade(n, p, cam, lights, mat, visibility=torch.ones(2, 3, 2, 3, dtype=torch.float64))
        with pytest.raises(ValueError, match="visibility"):
            tp.shade(n, p, cam, lights, mat, visibility=torch.ones(2, 2, 3, 2, dtype=torch.float64))
        with pytest.raises(ValueError, match="visibility"):
            tp.shade(n, p, cam, lights, mat, visibility=torch.ones(3, 2, 2, 3, dtype=torch.float64))
        with pytest.raises(ValueError, match=r"visibility: expected values in \[0, 1\]"):
            tp.shade(n, p, cam, lights, mat, visibility=torch.full((2, 2, 2, 3), 1.5, dtype=torch.float64))
        with pytest.raises(ValueError, match=r"visibility: expected values in \[0, 1\]"):
            tp.shade(n, p, cam, lights, mat, visibility=torch.full((1, 2, 2, 3), float("nan"), dtype=torch.float64))
        with pytest.raises(TypeError, match="visibility"):
            tp.shade(n, p, cam, lights, mat, visibility=torch.ones(2, 2, 2, 3))

    def test_backward_memory_does_not_grow_with_lights(self):
        # Apart from the visibility input itself, what autograd keeps must not scale with M: it is read per chunk.
        def saved_bytes(m):
            n, p = random_gbuffer(1, 64, 64, dtype=torch.float32)
            vis = torch.rand(1, m, 64, 64, generator=torch.Generator().manual_seed(m)).requires_grad_()
            lights = random_lights(1, m, dtype=torch.float32)
            mat = random_material(1, 64, 64, dtype=torch.float32)
            total = 0
            seen = {(vis.untyped_storage().data_ptr(), vis.dtype)}

            def pack(t):
                nonlocal total
                key = (t.untyped_storage().data_ptr(), t.dtype)
                if key not in seen:
                    seen.add(key)
                    total += t.untyped_storage().nbytes()
                return t

            with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
                tp.shade(n, p, torch.tensor([0.0, 0.0, 3.0]), lights, mat, visibility=vis)
            return total

        one, sixteen = saved_bytes(1), saved_bytes(16)
        assert sixteen <= 1.5 * one, (one, sixteen)
