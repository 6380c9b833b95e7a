"""The eager backward that carries per-pixel derivatives from the forward pass (``Mode.TILES_CARRYING``).

Where only per-pixel inputs that enter the light through N (normals, material maps, shininess, ambient light,
background) require grad, forward carries the derivatives of the light sums and backward does no per-light
work. These tests check that plan is taken exactly then, and that its gradients are those of the recomputing
backward (itself checked by gradcheck elsewhere) and of finite differences, on random scenes, in every model and
lambda form, through tiles and light chunks, and at the degenerate inputs.
"""

from __future__ import annotations

import contextlib
import itertools

import pytest
import torch
from conftest import model_cases

import torchphong as tp
import torchphong._execution as execution
from torchphong._execution import Mode
from torchphong.testing import random_gbuffer, random_lights, random_material

MODELS = model_cases()


def _scene(seed, dtype=torch.float64, b=2, h=5, w=7, m=5, kinds=("point", "directional", "spot"), per_pixel=True):
    normal, position = random_gbuffer(b, h, w, seed=seed, dtype=dtype)
    lights = random_lights(b, m, kinds=kinds, seed=seed + 1, dtype=dtype)
    material = random_material(b, h, w, seed=seed + 2, dtype=dtype, per_pixel=per_pixel, max_shininess=16.0)
    camera = torch.tensor([0.3, -0.2, 4.0], dtype=dtype)
    return normal, position, camera, lights, material


def _gradients(scene, grad_names, *, recompute, terms=False, **options):
    """Gradients of a random weighting of the output w.r.t. ``grad_names``, by either backward."""
    normal, position, camera, lights, material = scene
    leaves = {"normal": normal.clone(), "ambient": material.ambient.clone(), "diffuse": material.diffuse.clone(),
              "specular": material.specular.clone(), "shininess": material.shininess.clone(),
              "emission": material.emission.clone(), "ambient_light": torch.full((3,), 0.1, dtype=normal.dtype),
              "background": torch.full((3,), 0.3, dtype=normal.dtype)}
    for name in grad_names:
        leaves[name].requires_grad_()
    mat = tp.Material(leaves["ambient"], leaves["diffuse"], leaves["specular"], leaves["shininess"],
                      leaves["emission"])
    # carry_bytes=-1: no carried plane fits, so every call with grads takes the recomputing backward.
    with execution.overridden(carry_bytes=-1) if recompute else contextlib.nullcontext():
        if terms:
            options.pop("background", None)
            outs = tp.shade_terms(leaves["normal"], position, camera, lights, mat,
                                  ambient_light=leaves["ambient_light"], **options)
        else:
            outs = (tp.shade(leaves["normal"], position, camera, lights, mat, ambient_light=leaves["ambient_light"],
                             background=leaves["background"], **options),)
        g = torch.Generator().manual_seed(7)
        loss = sum((o * torch.randn(o.shape, generator=g, dtype=o.dtype)).sum() for o in outs)
        grads = torch.autograd.grad(loss, [leaves[n] for n in grad_names])
    return [o.detach() for o in outs], grads


def _both_backwards(scene, grad_names, **options):
    """``(outputs, gradients)`` of :func:`_gradients` by the recomputing backward, then by the carrying one."""
    return (_gradients(scene, grad_names, recompute=True, **options),
            _gradients(scene, grad_names, recompute=False, **options))


GRAD_SETS = [("normal",), ("shininess",), ("diffuse", "specular"), ("normal", "diffuse", "shininess"),
             ("normal", "ambient", "emission", "ambient_light", "background")]


class TestPlan:
    @pytest.mark.parametrize("names", GRAD_SETS)
    def test_carried_for_per_pixel_inputs(self, names, plans):
        _gradients(_scene(0), names, recompute=False)
        assert [p.mode for p in plans] == [Mode.TILES_CARRYING]

    @pytest.mark.parametrize("what", ["position", "camera", "light", "visibility"])
    def test_recomputed_for_per_light_inputs(self, what, plans):
        normal, position, camera, lights, material = _scene(1)
        normal = normal.clone().requires_grad_()
        vis = torch.rand(2, lights.num_lights, 5, 7, dtype=torch.float64)
        if what == "position":
            position = position.clone().requires_grad_()
        elif what == "camera":
            camera = camera.clone().requires_grad_()
        elif what == "light":
            lights = tp.Lights(lights.position, lights.diffuse.clone().requires_grad_(), lights.specular)
        else:
            vis.requires_grad_()
        out = tp.shade(normal, position, camera, lights, material, visibility=vis)
        leaves = [t for t in (normal, position, camera, lights.diffuse, vis) if t.requires_grad]
        grads = torch.autograd.grad(out.sum(), leaves)
        assert [p.mode for p in plans] == [Mode.TILES_RECOMPUTING]
        assert all(torch.isfinite(g).all() for g in grads)

    def test_recomputed_above_the_memory_budget(self, strategy, plans):
        scene = _scene(3)
        # 2 x 35 pixels x (18 + 3) float64 planes = 11760 bytes carried.
        strategy(carry_bytes=11760)
        carried = _gradients(scene, ("normal", "diffuse"), recompute=False)[1]
        assert plans[-1].mode is Mode.TILES_CARRYING and plans[-1].carry.planes == 21
        strategy(carry_bytes=11759)
        recomputed = _gradients(scene, ("normal", "diffuse"), recompute=False)[1]
        assert plans[-1].mode is Mode.TILES_RECOMPUTING
        for a, c in zip(recomputed, carried):
            torch.testing.assert_close(c, a, rtol=1e-11, atol=1e-13)

    def test_no_grad_and_nothing_requiring_grad(self):
        normal, position, camera, lights, material = _scene(2)
        # Under autograd with nothing requiring grad, and under no_grad: the plain forward, same bits.
        with torch.no_grad():
            a = tp.shade(normal, position, camera, lights, material)
        b = tp.shade(normal, position, camera, lights, material)
        assert not b.requires_grad
        assert torch.equal(a, b)


class TestEqualToRecomputed:
    @pytest.mark.parametrize("model,form,squarings", MODELS)
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
    def test_random_scenes(self, model, form, squarings, dtype, small_tiles):
        small_tiles()  # 35 pixels in tiles of 8, 5 lights in chunks of 2
        rtol = 1e-11 if dtype == torch.float64 else 2e-4
        for seed, (names, two_sided, masked, visible) in enumerate(
                itertools.product(GRAD_SETS, [False, True], [False, True], [False, True])):
            scene = _scene(10 * seed, dtype)
            b, m = scene[0].shape[0], scene[3].num_lights
            g = torch.Generator().manual_seed(seed)
            options = dict(model=model, lambda_form=form, squarings=squarings, two_sided=two_sided)
            if masked:
                options["mask"] = torch.rand(b, 1, 5, 7, generator=g) > 0.3
            if visible:
                options["visibility"] = torch.rand(b, m, 5, 7, generator=g, dtype=torch.float64).to(dtype)
            (outs_r, grads_r), (outs_c, grads_c) = _both_backwards(scene, names, **options)
            for o_r, o_c in zip(outs_r, outs_c):
                assert torch.equal(o_r, o_c)
            for name, a, c in zip(names, grads_r, grads_c):
                scale = a.abs().max().clamp_min(1e-30)
                assert ((a - c).abs().max() / scale).item() <= rtol, (name, seed)

    @pytest.mark.parametrize("model,form,squarings", MODELS[:3])
    def test_terms_batch_broadcast_and_constant_material(self, model, form, squarings, small_tiles):
        small_tiles(tile=4, chunk=3)
        # Normals of batch 1 under lights of batch 2, per-batch (not per-pixel) material constants.
        normal, position, camera, lights, material = _scene(3, b=2, per_pixel=False)
        scene = (normal[:1], position[:1], camera, lights, material)
        options = dict(model=model, lambda_form=form, squarings=squarings)
        for terms in (False, True):
            names = ("normal", "diffuse", "specular", "shininess", "ambient")
            (outs_r, grads_r), (outs_c, grads_c) = _both_backwards(scene, names, terms=terms, **options)
            assert all(torch.equal(a, c) for a, c in zip(outs_r, outs_c))
            for a, c in zip(grads_r, grads_c):
                assert a.shape == c.shape
                torch.testing.assert_close(c, a, rtol=1e-11, atol=1e-13)

    def test_module_equals_function(self, small_tiles):
        small_tiles()
        normal, position, camera, lights, material = _scene(4)
        layer = tp.PhongShading(model="blinn-phong")
        grads = []
        for fn in (layer, lambda *a: tp.shade(*a, model="blinn-phong")):
            n = normal.clone().requires_grad_()
            grads.append(torch.autograd.grad(fn(n, position, camera, lights, material).square().sum(), n)[0])
        assert torch.equal(grads[0], grads[1])


class TestGradcheck:
    @pytest.mark.parametrize("model,form,squarings", MODELS)
    def test_normals_materials_shininess(self, model, form, squarings, small_tiles):
        small_tiles(tile=3, chunk=2)
        normal, position, camera, lights, material = _scene(5, b=1, h=2, w=3, m=3)
        mask = torch.tensor([[[[True, False, True], [True, True, True]]]])
        vis = torch.rand(1, 3, 2, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

        def fn(n, kd, ks, shininess, ambient_light):
            mat = tp.Material(material.ambient, kd, ks, shininess, material.emission)
            return tp.shade(n, position, camera, lights, mat, ambient_light=ambient_light, model=model,
                            lambda_form=form, squarings=squarings, mask=mask, visibility=vis, two_sided=True)

        inputs = [t.clone().requires_grad_() for t in (normal, material.diffuse, material.specular,
                                                       material.shininess, torch.full((3,), 0.1, dtype=torch.float64))]
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)

    def test_scalar_shininess(self, small_tiles):
        small_tiles(tile=2, chunk=1)
        normal, position, camera, lights, material = _scene(6, b=2, h=2, w=2, m=2, kinds=("point",))

        def fn(n, shininess):
            mat = tp.Material(material.ambient, material.diffuse, material.specular, shininess)
            return tp.shade(n, position, camera, lights, mat)

        inputs = [normal.clone().requires_grad_(), torch.tensor(6.0, dtype=torch.float64, requires_grad=True)]
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-5)


class TestDegenerate:
    @pytest.mark.parametrize("model,form,squarings", MODELS)
    def test_finite_and_equal_at_edge_cases(self, model, form, squarings):
        dtype = torch.float64
        normal, position, camera, lights, material = _scene(8, b=1, h=2, w=4, m=3, kinds=("point",))
        normal, position = normal.clone(), position.clone()
        normal[0, :, 0, 0] = 0.0  # zero-length normal
        position[0, :, 0, 1] = lights.position[0, 0, :3]  # light 0 exactly on the point
        normal[0, :, 0, 2] = -normal[0, :, 0, 2]  # facing away from the lights and camera
        # N.L = 0 for light 1 at pixel 3: a normal perpendicular to the direction toward it.
        to_light = lights.position[0, 1, :3] - position[0, :, 0, 3]
        normal[0, :, 0, 3] = torch.linalg.cross(to_light, torch.tensor([0.0, 1.0, 0.0], dtype=dtype))
        scene = (normal, position, camera, lights, material)
        names = ("normal", "diffuse", "specular", "shininess")
        options = dict(model=model, lambda_form=form, squarings=squarings)
        for two_sided in (False, True):
            (outs_r, grads_r), (outs_c, grads_c) = _both_backwards(scene, names, two_sided=two_sided, **options)
            assert all(torch.equal(a, c) for a, c in zip(outs_r, outs_c))
            for a, c in zip(grads_r, grads_c):
                assert torch.isfinite(c).all()
                torch.testing.assert_close(c, a, rtol=1e-11, atol=1e-12)

    def test_huge_normals_and_view_directions(self, small_tiles):
        small_tiles(tile=4, chunk=2)
        normal, position, camera, lights, material = _scene(11, b=2, h=2, w=4, m=3)
        normal = normal.clone()
        normal[0, :, 0, 0] *= 1e30  # divided by the overflow scale before its squared length
        normal[1, :, 1, 1] = torch.tensor([0.0, 0.0, 3e38], dtype=torch.float64)
        g = torch.Generator().manual_seed(1)
        per_pixel = torch.randn(2, 3, 2, 4, generator=g, dtype=torch.float64)
        per_pixel[:, 2] = per_pixel[:, 2].abs() + 0.5
        for view in (None, torch.tensor([[0.2, -0.1, 1.0]], dtype=torch.float64), per_pixel):
            scene = (normal, position, None if view is not None else camera, lights, material)
            for two_sided in (False, True):
                options = dict(view_direction=view, two_sided=two_sided, model="blinn-phong")
                (_, grads_r), (_, grads_c) = _both_backwards(scene, ("normal", "shininess"), **options)
                for a, c in zip(grads_r, grads_c):
                    assert torch.isfinite(c).all()
                    torch.testing.assert_close(c, a, rtol=1e-11, atol=0.0)

    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
    def test_short_and_sub_epsilon_normals(self, dtype, small_tiles):
        # Normals from 1e-3 long down to 1e-10 (float64) or 1e-6 (float32), and at or below eps, where a normal
        # counts as zero: both backwards agree pixel by pixel (their gradients grow as 1 / length), and are exactly
        # 0 below eps. A normal map scaled by 1e-17 in float64 checks the gate in the carried backward's
        # normalisation: without it, that backward would pass g / eps (1.26e15) instead of 0.
        small_tiles(tile=4, chunk=2)
        eps = torch.finfo(dtype).eps
        short = [1e-3, 1e-5, 1e-7, 1e-10] if dtype == torch.float64 else [1e-3, 1e-4, 1e-5, 1e-6]
        lengths = torch.tensor(short + [0.9 * eps, 0.4 * eps, 1e-17 if dtype == torch.float64 else 1e-9, 1.0],
                               dtype=torch.float64).view(1, 1, 1, 8)
        normal, position, camera, lights, material = _scene(13, dtype, b=2, h=2, w=8, m=3)
        unit = normal.double() / normal.double().norm(dim=1, keepdim=True)
        scene = ((unit * lengths).to(dtype), position, camera, lights, material)
        zero = (lengths <= eps).expand(2, 3, 2, 8)
        for two_sided in (False, True):
            options = dict(two_sided=two_sided, model="phong", mask=None)
            (_, grads_r), (_, grads_c) = _both_backwards(scene, ("normal", "shininess"), **options)
            assert all(torch.isfinite(g).all() for g in (*grads_r, *grads_c))
            g_r, g_c = grads_r[0], grads_c[0]
            assert torch.equal(g_r[zero], torch.zeros_like(g_r[zero]))
            assert torch.equal(g_c[zero], torch.zeros_like(g_c[zero]))
            # Pixel by pixel, relative to the pixel's largest component.
            size = g_r.abs().amax(1, keepdim=True)
            lit = size > 0
            assert lit[:, :, :, :4].all()
            rel = ((g_c - g_r).abs() / size.clamp_min(1e-300))[lit.expand_as(g_r)].max()
            assert rel <= (1e-11 if dtype == torch.float64 else 2e-4), rel
            torch.testing.assert_close(grads_c[1], grads_r[1], rtol=1e-11 if dtype == torch.float64 else 2e-4,
                                       atol=0.0)
        # The whole map scaled by 1e-17 (float64) or 5e-8 (float32): no gradient at all, by either backward.
        tiny = ((unit * (1e-17 if dtype == torch.float64 else 5e-8)).to(dtype), position, camera, lights, material)
        for recompute in (True, False):
            g = _gradients(tiny, ("normal",), recompute=recompute)[1][0]
            assert torch.equal(g, torch.zeros_like(g)), recompute

    def test_empty_image_and_no_lights(self):
        normal, position, camera, lights, material = _scene(9, b=1, h=2, w=3, m=1)
        n = normal.clone().requires_grad_()
        none = tp.Lights(lights.position[:, :0], lights.diffuse[:, :0], lights.specular[:, :0])
        out = tp.shade(n, position, camera, none, material)
        (g,) = torch.autograd.grad(out.sum(), n)
        assert torch.equal(g, torch.zeros_like(g))  # no light: the image does not depend on N
        empty = torch.zeros(1, 3, 0, 3, dtype=torch.float64, requires_grad=True)
        out = tp.shade(empty, position[:, :, :0], camera, lights, tp.Material(0.1, 0.5, 0.2, 8.0))
        assert out.shape == (1, 3, 0, 3)
        (g,) = torch.autograd.grad(out.sum(), empty)
        assert g.shape == empty.shape


class TestWorkers:
    @pytest.mark.parametrize("grad_names", [("normal", "diffuse"), ("normal", "shininess", "specular")])
    def test_pool_gradients_plain_and_equal_to_one_thread(self, grad_names, strategy):
        # Tiles run on the worker pool when torch has 2 threads; a worker's grad mode is on by default, so its
        # backward arithmetic must not build graphs: gradients would carry one, and two workers filling the
        # shared gradient buffers would race.
        strategy(tile_elements=1 << 13)  # 12 tiles of 1024 pixels, 2 lights each
        threads = torch.get_num_threads()
        normal, position, camera, lights, material = _scene(12, dtype=torch.float32, b=4, h=96, w=128, m=2)
        results = {}
        try:
            for count in (1, 2):
                torch.set_num_threads(count)
                for _ in range(6):
                    n = normal.clone().requires_grad_("normal" in grad_names)
                    kd, ks, shininess = (getattr(material, k).clone().requires_grad_(k in grad_names)
                                         for k in ("diffuse", "specular", "shininess"))
                    mat = tp.Material(material.ambient, kd, ks, shininess)
                    leaves = [t for t in (n, mat.diffuse, mat.specular, mat.shininess) if t.requires_grad]
                    grads = torch.autograd.grad(tp.shade(n, position, camera, lights, mat).square().sum(), leaves)
                    assert all(not g.requires_grad and g.grad_fn is None for g in grads)
                    results.setdefault(count, grads)
                    for a, b in zip(results[count], grads):
                        assert torch.equal(a, b)  # deterministic: shared gradients are summed in tile order
        finally:
            torch.set_num_threads(threads)
        for a, b in zip(results[1], results[2]):
            assert torch.equal(a, b)
