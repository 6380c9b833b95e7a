"""The one decision (``torchphong._execution.choose_plan``): which mode each kind of call gets, and that
planning starts no thread. That each mode computes the same numbers is tested beside the modes' own tests
(test_shading_gradients, test_carried_jacobians, test_func_transforms, test_compiled)."""

from __future__ import annotations

import threading

import pytest
import torch
from conftest import random_gbuffer, random_lights, random_material

import torchphong as tp
import torchphong._execution as execution
from torchphong._execution import Mode


def _scene(b=2, h=24, w=32, m=3):
    normal, position = random_gbuffer(b, h, w, seed=3)
    return normal, position, torch.tensor([0.0, 0.0, 4.0], dtype=torch.float64), random_lights(b, m, seed=4), \
        random_material(b, h, w, seed=5)


def _modes(plans):
    return [p.mode for p in plans]


class TestModes:
    def test_no_grad_is_tiles(self, plans, small_tiles):
        small_tiles(tile=64, chunk=2)
        n, p, cam, lights, mat = _scene()
        with torch.no_grad():
            tp.shade(n.requires_grad_(), p, cam, lights, mat)
        tp.shade(n.detach(), p, cam, lights, mat)  # grad mode on, nothing requires grad
        assert _modes(plans) == [Mode.TILES, Mode.TILES]
        assert plans[0].tile is not None and plans[0].spec.light_chunk == 2

    def test_per_pixel_grads_carry(self, plans):
        n, p, cam, lights, mat = _scene()
        tp.shade(n.requires_grad_(), p, cam, lights, mat).sum().backward()
        assert _modes(plans) == [Mode.TILES_CARRYING]
        assert plans[0].carry == execution.Carry(normal=True, shininess=False, sums=(False, False, False))

    @pytest.mark.parametrize("what", ["position", "camera", "lights"])
    def test_per_light_grads_recompute(self, plans, what):
        n, p, cam, lights, mat = _scene()
        if what == "position":
            p.requires_grad_()
        elif what == "camera":
            cam.requires_grad_()
        else:
            lights = tp.Lights(lights.position.clone().requires_grad_(), lights.diffuse, lights.specular)
        tp.shade(n, p, cam, lights, mat).sum().backward()
        assert _modes(plans) == [Mode.TILES_RECOMPUTING] and plans[0].carry is None

    def test_transforms_are_one_pass(self, plans):
        n, p, cam, lights, mat = _scene(b=1, h=3, w=4)
        torch.func.grad(lambda x: tp.shade(x, p, cam, lights, mat).sum())(n)
        assert _modes(plans) == [Mode.ONE_PASS] and plans[0].tile is None

    def test_jit_trace_is_one_pass(self, plans):
        n, p, cam, lights, mat = _scene(b=1, h=3, w=4)
        torch.jit.trace(lambda x: tp.shade(x, p, cam, lights, mat), (n,), check_trace=False)
        assert _modes(plans) == [Mode.ONE_PASS]

    def test_empty_is_one_pass(self, plans):
        _, _, cam, lights, _ = _scene()
        empty = torch.zeros(2, 3, 0, 5, dtype=torch.float64)
        assert tp.shade(empty, empty, cam, lights, tp.Material(0.1, 0.5, 0.2, 8.0)).shape == (2, 3, 0, 5)
        assert _modes(plans) == [Mode.ONE_PASS]

    def test_compiled_is_fused(self, plans, monkeypatch):
        # The planner's answer for shade_compiled, without paying a compilation here (test_compiled runs it).
        n, p, cam, lights, mat = _scene()
        from torchphong.shading import CallArguments, ShadingOptions, prepare_call

        call = prepare_call(CallArguments(n, p, cam, lights, mat, None, None, None, None, ShadingOptions(), None))
        plan = execution.choose_plan(call.pixels, call.scene, call.batch, False, compiled=True)
        assert plan.mode is Mode.FUSED and plan.kernel is execution._compiled_fused_tile

    def test_planning_starts_no_thread(self, monkeypatch):
        n, p, cam, lights, mat = _scene(b=4, h=192, w=256)  # several tiles
        from torchphong.shading import CallArguments, ShadingOptions, prepare_call

        call = prepare_call(CallArguments(n, p, cam, lights, mat, None, None, None, None, ShadingOptions(), None))
        started = []
        monkeypatch.setattr(threading.Thread, "start", lambda self: started.append(self))
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(3)  # a count that has no pool yet
            pools = dict(execution._pools)
            plan = execution.choose_plan(call.pixels, call.scene, call.batch, False, compiled=False)
        finally:
            torch.set_num_threads(threads)
        assert plan.mode is Mode.TILES and plan.threads == 3
        assert started == [] and execution._pools == pools

    def test_tiles_balanced_over_workers(self, strategy):
        strategy(tile_elements=1 << 10, min_tile_pixels=8)
        n, p, cam, lights, mat = _scene(b=1, h=40, w=40)  # 3 lights: tiles of at most 1024 // 3 = 341 pixels
        from torchphong.shading import CallArguments, ShadingOptions, prepare_call

        call = prepare_call(CallArguments(n, p, cam, lights, mat, None, None, None, None, ShadingOptions(), None))
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(3)
            plan = execution.choose_plan(call.pixels, call.scene, call.batch, False, compiled=False)
        finally:
            torch.set_num_threads(threads)
        spans = execution._spans(1600, plan.tile)
        assert len(spans) == 6 and max(b - a for a, b in spans) <= 341  # 5 tiles would leave a worker idle


class TestHooks:
    def test_overridden_restores(self):
        before = execution._limits
        with execution.overridden(light_chunk=1) as limits:
            assert limits.light_chunk == 1 and execution._limits is limits
        assert execution._limits is before

    def test_unknown_limit_refused(self):
        with pytest.raises(ValueError):
            with execution.overridden(no_such_limit=1):
                pass
