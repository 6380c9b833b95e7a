"""The shading kernel (``torchphong.kernel``) and the specular-model table of ``torchphong.reflection``.

The fused form that inductor compiles is held equal, eagerly, to the form with the one formula of the final sum
(``combine``), in every model and lambda form, with and without each optional input; and a model name the table
does not hold is refused by every dispatcher rather than taken for another model.
"""

from __future__ import annotations

import pytest
import torch
from conftest import model_cases, random_gbuffer, random_lights, random_material

import torchphong as tp
from torchphong import kernel, reflection
from torchphong.shading import CallArguments, ShadingOptions, prepare_call

CASES = model_cases()


def _call(model, form, squarings, *, seed, mask, visibility, light_fields, view_direction=False):
    normal, position = random_gbuffer(2, 4, 6, seed=seed)
    lights = random_lights(2, 5, seed=seed + 1, attenuation=light_fields, ambient=light_fields,
                           kinds=("point", "directional", "spot") if light_fields else ("point", "directional"))
    material = random_material(2, 4, 6, seed=seed + 2, max_shininess=32.0)
    g = torch.Generator().manual_seed(seed + 3)
    m = (torch.rand(2, 1, 4, 6, generator=g) > 0.3) if mask else None
    v = torch.rand(2, 5, 4, 6, generator=g, dtype=torch.float64) if visibility else None
    camera, direction = (None, torch.tensor([[0.2, -0.1, 1.0]], dtype=torch.float64)) if view_direction else (
        torch.tensor([0.3, -0.2, 4.0], dtype=torch.float64), None)
    return prepare_call(CallArguments(normal, position, camera, lights, material, direction,
                                      torch.full((3,), 0.05, dtype=torch.float64), m,
                                      torch.tensor([0.2, 0.3, 0.4], dtype=torch.float64),
                                      ShadingOptions(model, squarings, form, two_sided=True), v))


class TestFusedForm:
    @pytest.mark.parametrize("model,form,squarings", CASES, ids=[f"{m}-{f}-{n}" for m, f, n in CASES])
    @pytest.mark.parametrize("split", [False, True], ids=["image", "terms"])
    @pytest.mark.parametrize("optional", ["none", "all", "view-direction"])
    def test_equals_combine(self, model, form, squarings, split, optional):
        full = optional == "all"
        call = _call(model, form, squarings, seed=len(model) + squarings, mask=full, visibility=full,
                     light_fields=full, view_direction=optional == "view-direction")
        spec = kernel.TileSpec(None, split, call.batch)
        fused = kernel.fused_tile(call.pixels, call.scene, call.options, spec)
        plain = kernel.shade_tile(call.pixels, call.scene, call.options, spec)
        assert len(fused) == len(plain) == (4 if split else 1)
        for a, b in zip(fused, plain):
            assert a.shape == b.shape
            torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-14)
        assert plain[0].abs().sum() > 0

    def test_light_chunks_equal_all_lights(self):
        call = _call("phong", "dot", 3, seed=5, mask=True, visibility=True, light_fields=True)
        whole = kernel.shade_tile(call.pixels, call.scene, call.options, kernel.TileSpec(None, False, call.batch))
        for chunk in (1, 2, 4):
            part = kernel.shade_tile(call.pixels, call.scene, call.options, kernel.TileSpec(chunk, False, call.batch))
            torch.testing.assert_close(part[0], whole[0], rtol=1e-13, atol=1e-14)


class TestSpecularModels:
    @pytest.mark.parametrize("model,form,squarings", CASES, ids=[f"{m}-{f}-{n}" for m, f, n in CASES])
    def test_partials_value_is_the_factor(self, model, form, squarings):
        call = _call(model, form, squarings, seed=11, mask=False, visibility=False, light_fields=True)
        surf = kernel._surface(call.pixels, call.scene, call.options)
        geometry = reflection.light_geometry(call.scene.lights.position, surf)
        value = reflection.specular_factor(model, squarings, form, geometry, surf, call.pixels.shininess)
        parts = reflection.specular_partials(model, squarings, form, geometry, surf, call.pixels.shininess,
                                             normal=True, alpha=True)
        assert torch.equal(parts.value, value) and value.abs().sum() > 0
        assert all(t is not None and torch.isfinite(t).all() for t in parts)
        none = reflection.specular_partials(model, squarings, form, geometry, surf, call.pixels.shininess,
                                            normal=False, alpha=False)
        assert none.d_n_dot_l is None and none.d_n_dot_v is None and none.d_shininess is None

    def test_unknown_model_is_refused(self):
        call = _call("phong", "dot", 3, seed=12, mask=False, visibility=False, light_fields=False)
        surf = kernel._surface(call.pixels, call.scene, call.options)
        geometry = reflection.light_geometry(call.scene.lights.position, surf)
        for dispatch in (lambda: reflection.specular_factor("toy", 3, "dot", geometry, surf, call.pixels.shininess),
                         lambda: reflection.specular_partials("toy", 3, "dot", geometry, surf, call.pixels.shininess,
                                                              normal=True, alpha=False)):
            with pytest.raises(ValueError, match="model: expected one of 'phong', 'blinn-phong', .*got 'toy'"):
                dispatch()
        # Past the entry points' checks too (a model list and the table that disagreed): refused, not shaded.
        options = call.options._replace(model="toy")
        for carry in (None, kernel.Carry(normal=True, shininess=True, sums=(False, True, False))):
            with pytest.raises(ValueError, match="got 'toy'"):
                kernel.light_sums(call.scene.lights, surf, call.pixels.shininess, options, None, carry=carry)

    def test_model_cases_cover_every_model_and_form(self):
        cases = model_cases()
        assert {m for m, _, _ in cases} == set(tp.MODELS)
        assert {f for m, f, _ in cases if m == "phong-fast"} == set(tp.LAMBDA_FORMS)


def jvp_partials(model, form, squarings, geometry, surf, shininess):
    """The three partials of the specular factor by forward-mode autodiff (``torch.func.jvp``) over
    :math:`\\hat L\\cdot\\hat N`, :math:`\\hat N\\cdot\\hat V` and :math:`\\alpha`, one tangent each."""

    def factor(n_dot_l, n_dot_v, alpha):
        return reflection.specular_factor(model, squarings, form, geometry._replace(n_dot_l=n_dot_l),
                                          surf._replace(n_dot_v=n_dot_v), alpha)

    primals = (geometry.n_dot_l, surf.n_dot_v, shininess)
    out = []
    for k in range(3):
        tangents = tuple(torch.ones_like(p) if i == k else torch.zeros_like(p) for i, p in enumerate(primals))
        out.append(torch.func.jvp(factor, primals, tangents)[1])
    return out


@pytest.mark.parametrize("model,form,squarings", CASES, ids=[f"{m}-{f}-{n}" for m, f, n in CASES])
def test_partials_equal_forward_mode(model, form, squarings):
    # The hand-written partials against forward-mode autodiff of the value function: an independent check of
    # every model's derivatives, and the alternative that benchmarks/bench_partials.py times.
    call = _call(model, form, squarings, seed=13, mask=False, visibility=False, light_fields=True)
    surf = kernel._surface(call.pixels, call.scene, call.options)
    geometry = reflection.light_geometry(call.scene.lights.position, surf)
    shininess = call.pixels.shininess
    parts = reflection.specular_partials(model, squarings, form, geometry, surf, shininess, normal=True, alpha=True)
    for name, hand, auto in zip(("d_n_dot_l", "d_n_dot_v", "d_shininess"), parts[1:],
                                jvp_partials(model, form, squarings, geometry, surf, shininess)):
        auto = auto.expand_as(hand)
        torch.testing.assert_close(hand, auto, rtol=1e-10, atol=1e-12, msg=name)
        assert auto.abs().sum() > 0, name
