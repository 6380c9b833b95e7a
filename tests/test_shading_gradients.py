"""Gradients of tp.shade, tp.shade_terms and tp.PhongShading: gradcheck and gradgradcheck of every differentiable
input in every model and light kind, the tiles and light chunks of the eager path against one pass, gradients
that reach the user's tensors and stop at masked pixels, and the memory backward keeps as lights are added."""

from __future__ import annotations

import pytest
import torch
from autograd_memory import saved_bytes
from conftest import grad_tol, random_gbuffer, random_lights, random_material, tol
from reference import reference_shade
from shading_cases import FAST_FORMS, MODEL_CASES, MODEL_IDS

import torchphong as tp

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


class TestMemory:
    def test_backward_memory_does_not_grow_with_lights(self):
        # Count the bytes autograd keeps for backward: with per-chunk recomputation they must not scale with M.
        def saved(m):
            n, p = random_gbuffer(1, 64, 64, dtype=torch.float32)
            n.requires_grad_()
            lights = random_lights(1, m, dtype=torch.float32)
            mat = random_material(1, 64, 64, dtype=torch.float32)
            return saved_bytes(lambda: tp.shade(n, p, torch.tensor([0.0, 0.0, 3.0]), lights, mat))

        one, sixteen = saved(1), saved(16)
        assert sixteen <= 1.5 * one, (one, sixteen)

