"""The compiled path (torch.compile / inductor) gives the default path's numbers and gradients.

Each combination of model options and of optional inputs given is one inductor compilation (10 to 40 s on
2 cores), so the tests share a few of them: every test here uses one of the layouts below, and all of them run
in one xdist worker (``xdist_group``), whose process keeps the compiled graphs.
"""

from __future__ import annotations

import types

import pytest
import torch
import torch._functorch.config as functorch_config
from compiled_gradients import gradients_by_path, phong_of
from conftest import grad_tol, random_gbuffer, random_lights, random_material

import torchphong as tp
from torchphong.compiled import shade_compiled, shade_terms_compiled

pytestmark = pytest.mark.xdist_group("compiled")

# float32 against float32: inductor's and ATen's exp/log round differently, and a power amplifies that by up
# to alpha (16 here): 8.5e-7 measured over 3 seeds. Both paths are compared with the float64 reference elsewhere.
FWD = {"rtol": 5e-6, "atol": 5e-6}
AMBIENT = torch.tensor([0.1, 0.1, 0.1])


def scene(b, h, w, m, seed=0, dtype=torch.float32):
    n, p = random_gbuffer(b, h, w, dtype=dtype, seed=seed)
    lights = random_lights(b, m, dtype=dtype, seed=seed + 1)
    mat = random_material(b, h, w, dtype=dtype, seed=seed + 2, max_shininess=16.0)
    return n, p, torch.rand(b, 3, dtype=dtype) + torch.tensor([0.0, 0.0, 2.0], dtype=dtype), lights, mat


def masked(b, h, w, seed=0):
    return torch.rand(b, 1, h, w, generator=torch.Generator().manual_seed(seed)) > 0.2


class TestCompiled:
    # Layouts compiled: float32 image with a mask and ambient light (phong, phong-fast/cross), float32 terms
    # with a mask (blinn-phong), float32 image with a float shininess, float64 image under autograd.
    @pytest.mark.parametrize("model,form", [("phong", "dot"), ("phong-fast", "cross")])
    def test_forward_equals_default(self, model, form):
        n, p, cam, lights, mat = scene(2, 5, 7, 3)
        kw = dict(model=model, lambda_form=form, mask=masked(2, 5, 7), ambient_light=AMBIENT)
        out = shade_compiled(n, p, cam, lights, mat, **kw)
        torch.testing.assert_close(out, tp.shade(n, p, cam, lights, mat, **kw), **FWD)
        assert out.abs().sum() > 0

    def test_terms_equal_default(self):
        n, p, cam, lights, mat = scene(2, 4, 5, 2)
        kw = dict(model="blinn-phong", mask=masked(2, 4, 5), ambient_light=AMBIENT)
        compiled, eager = shade_terms_compiled(n, p, cam, lights, mat, **kw), tp.shade_terms(n, p, cam, lights, mat,
                                                                                            **kw)
        for name, a, b in zip(tp.ShadingTerms._fields, compiled, eager):
            torch.testing.assert_close(a, b, **FWD, msg=name)
            assert b.abs().sum() > 0, name

    def test_no_recompile_for_new_sizes_and_shininess(self):
        from torch._dynamo.utils import counters

        def call(b, h, w, m, shininess):
            n, p, cam, lights, mat = scene(b, h, w, m, seed=b)
            shin = mat.shininess * shininess if shininess > 0 else -shininess  # a per-pixel map or a float
            material = tp.Material(mat.ambient, mat.diffuse, mat.specular, shin, mat.emission)
            kw = dict(mask=masked(b, h, w, seed=b), ambient_light=AMBIENT)
            out = shade_compiled(n, p, cam, lights, material, **kw)
            torch.testing.assert_close(out, tp.shade(n, p, cam, lights, material, **kw), **FWD)

        # Compiled once per layout (the map shares test_forward_equals_default's). The first sizes all differ
        # (and differ from 3 and 4, the channel and light component sizes): torch's duck sizing would otherwise
        # tie equal sizes together and recompile later.
        call(2, 5, 7, 6, 1.0)
        call(2, 5, 7, 6, -8.0)
        before = counters["stats"]["unique_graphs"]
        for b, h, w, m in ((2, 5, 3, 4), (3, 8, 9, 2), (4, 6, 6, 5), (2, 12, 10, 2)):
            call(b, h, w, m, float(b))
            call(b, h, w, m, -float(b))
        assert counters["stats"]["unique_graphs"] == before

    def test_visibility_forward_and_gradients_equal_default(self):
        # One more compilation (visibility given): the fused kernel multiplies each light's direct factors.
        n, p, cam, lights, mat = scene(2, 5, 7, 3, seed=20)
        vis = torch.rand(1, 3, 5, 7, generator=torch.Generator().manual_seed(21))
        vis[:, :, 2] = 0.0
        kw = dict(ambient_light=AMBIENT, mask=masked(2, 5, 7))
        leaf = vis.clone().requires_grad_()
        out = shade_compiled(n, p, cam, lights, mat, visibility=leaf, **kw)
        eager_leaf = vis.clone().requires_grad_()
        eager = tp.shade(n, p, cam, lights, mat, visibility=eager_leaf, **kw)
        torch.testing.assert_close(out, eager, **FWD)
        out.square().sum().backward()
        eager.square().sum().backward()
        torch.testing.assert_close(leaf.grad, eager_leaf.grad, rtol=1e-4, atol=1e-5)
        assert leaf.grad.abs().sum() > 0

    # gradcheck differentiates with retain_graph=True, which compiled graphs allow without donated buffers. The
    # config's own patch() restores the option; monkeypatch's undo deleted it, breaking later compilations.
    @functorch_config.patch(donated_buffer=False)
    def test_gradients_equal_default_and_gradcheck(self):
        n, p, cam, lights, mat = scene(2, 4, 6, 3, dtype=torch.float64)

        fn = phong_of(cam, lights, mat)
        values = (n, p, lights.diffuse, mat.diffuse, mat.shininess)
        grads = gradients_by_path(fn, values)
        for a, b in zip(*grads):
            assert b.abs().sum() > 0
            torch.testing.assert_close(a, b, **grad_tol(torch.float64))

        def compiled(*tensors):
            # gradcheck perturbs its inputs in place between calls; fresh tensors keep the compiled graph's
            # view of them current.
            return fn(shade_compiled, *(t + 0 for t in tensors))

        inputs = [t.clone().requires_grad_() for t in values]
        assert torch.autograd.gradcheck(compiled, inputs, eps=1e-6, atol=1e-6, rtol=1e-5, fast_mode=True)



class TestLearnableTexture:
    # tp.shade itself under torch.compile, with an nn.Parameter texture as k_d: Dynamo keeps a parameter's sizes
    # static while the G-buffer's are symbolic, and the size checks must treat them alike. backend="eager" traces
    # with Dynamo exactly as the default backend does (the checks run there) without an inductor compilation.
    @pytest.mark.parametrize("dynamic", [True, False, None], ids=["dynamic", "static", "default"])
    def test_texture_parameter_under_compile(self, dynamic):
        def render(n, p, cam, lights, texture):
            return tp.shade(n, p, cam, lights, tp.Material(0.1, texture, 0.4, 8.0), model="blinn-phong")

        # Dynamo keeps its graphs, and the sizes it has seen, per code object: a code object of its own per mode
        # starts each from a cold cache (the default turns sizes dynamic only on a recompile), and unlike
        # torch._dynamo.reset() it keeps the other tests' compiled graphs.
        fresh = types.FunctionType(render.__code__.replace(co_name=f"render_{dynamic}"), globals())
        compiled = torch.compile(fresh, fullgraph=True, dynamic=dynamic, backend="eager")
        # Two sizes, each with its own texture: the second call recompiles, with dynamic sizes by default.
        for seed, (h, w) in enumerate(((3, 4), (5, 6))):
            n, p, cam, lights, _ = scene(2, h, w, 2, seed=30 + seed)
            texture = torch.nn.Parameter(torch.rand(1, 3, h, w, generator=torch.Generator().manual_seed(seed)))
            out = compiled(n, p, cam, lights, texture)
            (grad,) = torch.autograd.grad(out.square().sum(), texture)
            expected = render(n, p, cam, lights, texture)
            (expected_grad,) = torch.autograd.grad(expected.square().sum(), texture)
            torch.testing.assert_close(out, expected, **FWD)
            torch.testing.assert_close(grad, expected_grad, **grad_tol(torch.float32))
            assert expected_grad.abs().sum() > 0
