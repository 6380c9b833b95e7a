"""The model at the edges of the float range (docs/tensors.md, "Numerics"): normals between zero and unit
length, distances past the float range, and one NaN or Inf coordinate among finite ones, in eager, compiled
and onnxruntime, values against the float64 reference or a closed form, with finite gradients.

The rule for short vectors: a normal, view vector or spot axis whose length is at most machine epsilon of the
compute dtype counts as zero (no direct light, no specular), and every longer one is normalised to unit length.

Degenerate geometry on finite inputs (zero normals, grazing and back-facing lights, a light or the camera on the
surface, masked zeros) gives no NaN or Inf in the image or any gradient, and float32 coordinates up to the float
range give the image of the unscaled scene.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch._functorch.config as functorch_config
from compiled_gradients import gradients_by_path, phong_of
from conftest import grad_tol, tol
from reference import reference_shade

import torchphong as tp
from torchphong._execution import Mode
from torchphong._safe_math import safe_normalize, safe_normalize_vjp
from torchphong.reflection import coordinate_scale
from torchphong.testing import random_gbuffer, random_lights, random_material

EPS = {torch.float32: float(torch.finfo(torch.float32).eps), torch.float64: float(torch.finfo(torch.float64).eps)}
# Lengths that must shade as the unit normal does: down to 1e-6 in float32 and 1e-10 in float64, and a few
# times eps.
SHORT = {torch.float32: [1e-3, 1e-4, 1e-5, 1e-6, 4e-7], torch.float64: [1e-3, 1e-5, 1e-7, 1e-8, 1e-10, 1e-15]}
# Lengths that count as zero: eps itself and below.
BELOW = {torch.float32: [1.0, 0.5, 1e-3, 1e-13, 1e-30], torch.float64: [1.0, 0.1, 1e-4, 1e-100, 1e-290]}  # x eps


def _unit(t: torch.Tensor, dim: int = 1) -> torch.Tensor:
    return t / t.norm(dim=dim, keepdim=True)


def _directional(dtype, b=1):
    direction = torch.tensor([[[0.3, -0.4, 1.0, 0.0], [-0.6, 0.2, 0.7, 0.0]]], dtype=dtype).expand(b, 2, 4)
    return tp.Lights(direction, torch.ones(b, 2, 3, dtype=dtype), torch.ones(b, 2, 3, dtype=dtype))


class TestShortNormals:
    @pytest.mark.parametrize("model", tp.MODELS)
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
    def test_unit(self, model, dtype):
        # Each pixel's normal a unit normal times one of the lengths: shaded as the unit normal is, by the
        # reference (which normalises exactly) and by torchphong itself.
        lengths = torch.tensor(SHORT[dtype], dtype=torch.float64)
        w = len(lengths)
        normal, position = random_gbuffer(2, 1, w, seed=30)
        unit = _unit(normal)
        short = (unit * lengths.view(1, 1, 1, w)).to(dtype)
        position = position.to(dtype)
        lights = random_lights(2, 3, seed=31, dtype=dtype)
        material = random_material(2, 1, w, seed=32, dtype=dtype, max_shininess=16.0)
        camera = torch.tensor([0.3, -0.2, 4.0], dtype=dtype)
        out = tp.shade(short, position, camera, lights, material, model=model)
        ref = reference_shade(unit, position, camera, lights, material, model=model)
        assert ref[:, :, 0].max() > 0.5  # lit: a wrong length shows
        np.testing.assert_allclose(out.double().numpy(), ref, **tol(dtype))
        torch.testing.assert_close(out, tp.shade(unit.to(dtype), position, camera, lights, material, model=model),
                                   **tol(dtype))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
    def test_at_and_below_eps_is_zero(self, dtype):
        # At and below eps a normal is a zero normal, bit for bit: no direct light at all (dividing by max(l, eps)
        # would instead give a normal of length l < eps the length l / eps and that fraction of the light).
        eps = EPS[dtype]
        factors = torch.tensor(BELOW[dtype], dtype=torch.float64)
        w = len(factors) + 2
        normal = _unit(random_gbuffer(1, 1, w, seed=33)[0])
        normal[..., :len(factors)] *= factors * eps
        normal[0, :, 0, 0] = torch.tensor([0.0, 0.0, eps], dtype=torch.float64)  # exactly eps (squared exactly)
        normal[0, :, 0, -2] = torch.tensor([0.0, 0.0, eps * (1 + 2 ** -8)], dtype=torch.float64)  # just above eps
        normal = normal.to(dtype)
        position = torch.zeros(1, 3, 1, w, dtype=dtype)
        material = tp.Material(0.1, 0.7, 0.3, 4.0)
        camera = torch.tensor([0.0, 0.0, 3.0], dtype=dtype)
        lights = _directional(dtype)
        out = tp.shade(normal, position, camera, lights, material)
        zero = normal.clone()
        zero[..., :len(factors)] = 0.0
        expected = tp.shade(zero, position, camera, lights, material)
        assert torch.equal(out, expected)
        assert torch.equal(out[..., :len(factors)], torch.full_like(out[..., :len(factors)], 0.0))  # no ambient
        # Just above eps, and the unit normal: fully lit.
        np.testing.assert_allclose(out.double().numpy(), reference_shade(zero, position, camera, lights, material),
                                   **tol(dtype))
        assert out[0, 0, 0, -2] > 0.5

    def test_gradcheck_both_backwards(self, plans):
        # float64 gradcheck at normals of length 1e-8 and 1e-12 (and one below eps, whose gradient is 0): the
        # normal is a unit map times the length, so that gradcheck's perturbation is relative to it.
        dtype = torch.float64
        lengths = torch.tensor([1e-8, 1e-12, 1e-17, 1.0], dtype=dtype).view(1, 1, 1, 4)
        unit, position = random_gbuffer(1, 1, 4, seed=34)
        unit = _unit(unit)
        lights = random_lights(1, 2, kinds=("point", "spot"), seed=35)
        camera = torch.tensor([0.2, 0.1, 3.0], dtype=dtype)

        def fn(n, p, shininess):
            material = tp.Material(0.1, 0.6, 0.4, shininess)
            return tp.shade(n * lengths, p, camera, lights, material, two_sided=True)

        shininess = torch.tensor(5.0, dtype=dtype)
        # Normals and shininess only: the carried backward.
        carried = [unit.clone().requires_grad_(), position, shininess.clone().requires_grad_()]
        assert torch.autograd.gradcheck(fn, carried, eps=1e-6, atol=1e-6, rtol=1e-5)
        assert Mode.TILES_CARRYING in {p.mode for p in plans}
        # With the points too: the recomputing backward.
        plans.clear()
        recomputed = [unit.clone().requires_grad_(), position.clone().requires_grad_(), shininess]
        assert torch.autograd.gradcheck(fn, recomputed, eps=1e-6, atol=1e-6, rtol=1e-5)
        assert Mode.TILES_RECOMPUTING in {p.mode for p in plans}
        assert Mode.TILES_CARRYING not in {p.mode for p in plans}
        n = unit.clone().requires_grad_()
        (g,) = torch.autograd.grad(fn(n, position, shininess).sum(), n)
        assert torch.equal(g[..., 2], torch.zeros_like(g[..., 2])) and (g[..., [0, 1, 3]].abs().sum(1) > 0).all()


class TestShortViewVectors:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
    def test_camera_close_to_the_point(self, dtype):
        # One 1x1 image per camera distance; the point's coordinates are in [0.5, 1), so that camera - point is
        # exact in the dtype and the reference sees the same vector.
        distances = torch.tensor(SHORT[dtype], dtype=torch.float64)
        b = len(distances)
        g = torch.Generator().manual_seed(36)
        position = 0.5 + 0.5 * torch.rand(b, 3, 1, 1, generator=g, dtype=torch.float64)
        direction = _unit(torch.tensor([0.2, -0.3, 1.0], dtype=torch.float64), 0)
        camera = (position[..., 0, 0] + distances[:, None] * direction).to(dtype)
        position = position.to(dtype)
        normal = torch.tensor([0.1, 0.1, 1.0], dtype=dtype).view(1, 3, 1, 1)
        lights = tp.Lights(torch.tensor([[[0.2, 0.1, 1.0, 0.0]]], dtype=dtype), torch.ones(1, 1, 3, dtype=dtype),
                           torch.ones(1, 1, 3, dtype=dtype))
        material = tp.Material(0.0, 0.0, 1.0, 2.0)  # specular only: it depends on V
        for model in tp.MODELS:
            out = tp.shade(normal, position, camera, lights, material, model=model)
            ref = reference_shade(normal, position, camera, lights, material, model=model)
            assert ref.min() > 0.3
            np.testing.assert_allclose(out.double().numpy(), ref, **tol(dtype))

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
    def test_at_and_below_eps_is_zero(self, dtype):
        # The view vector follows the normals' rule: a camera within eps of its point is on the point, and a
        # view direction of length at most eps is a zero one (no highlight, no two-sided flip). Pixel 0 faces the
        # light from above, pixel 1 the light from below; a short V toward +z would light pixel 0's highlight
        # and, two-sided, flip pixel 1 to face the light above.
        eps = EPS[dtype]
        factors = BELOW[dtype]
        b = len(factors)
        normal = torch.tensor([[0.0, 0.3, 1.0], [0.0, 0.3, -1.0]], dtype=dtype).T.reshape(1, 3, 1, 2)
        position = torch.full((b, 3, 1, 2), 0.5, dtype=dtype)
        offset = (torch.tensor(factors, dtype=torch.float64)[:, None] * eps
                  * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)).to(dtype)
        lights = tp.Lights(torch.tensor([[[0.2, 0.1, 1.0, 0.0], [0.1, 0.2, -1.0, 0.0]]], dtype=dtype),
                           torch.ones(1, 2, 3, dtype=dtype), torch.ones(1, 2, 3, dtype=dtype))
        material = tp.Material(0.1, 0.5, 1.0, 2.0)
        for two_sided in (False, True):
            on_point = tp.shade(normal, position, position[..., 0, 0], lights, material, two_sided=two_sided)
            near = tp.shade(normal, position, position[..., 0, 0] + offset, lights, material, two_sided=two_sided)
            assert torch.equal(near, on_point)
            zero = tp.shade(normal, position, None, lights, material, view_direction=torch.zeros(b, 3, dtype=dtype),
                            two_sided=two_sided)
            short = tp.shade(normal, position, None, lights, material, view_direction=offset, two_sided=two_sided)
            assert torch.equal(short, zero)
            assert torch.equal(zero, on_point)
            assert (on_point > 0.1).all()  # both pixels lit (diffuse): the zero V leaves them as they are
        # The spot axis too: one of length at most eps is a zero axis.
        spot = dict(spot_cos_cutoff=torch.full((1, 1), 0.5, dtype=dtype),
                    spot_exponent=torch.full((1, 1), 2.0, dtype=dtype))
        point = torch.tensor([[[0.2, 0.1, 2.0, 1.0]]], dtype=dtype)

        def with_axis(axis):
            lt = tp.Lights(point.expand(b, 1, 4), torch.ones(1, 1, 3, dtype=dtype), torch.ones(1, 1, 3, dtype=dtype),
                           spot_direction=axis[:, None], **spot)
            return tp.shade(normal, position, position[..., 0, 0] + 1.0, lt, material)

        assert torch.equal(with_axis(-offset), with_axis(torch.zeros(b, 3, dtype=dtype)))


class TestSafeNormalizeVjp:
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=["float32", "float64"])
    def test_equals_autograd(self, dtype):
        # The carried backward's hand-written gradient of the normalisation, against autograd's of the same
        # function (which the recomputing backward uses), from zero through eps to the overflow scale.
        eps = EPS[dtype]
        lengths = [0.0, 1e-30, 0.5 * eps, eps, 1e-5, 1e-3, 1.0, 1e10, 3e9 * 2.0 ** 32, 1e30, 3e38]
        if dtype == torch.float64:
            lengths += [1e-300, 1e-17, 4 * eps, 1e-15, 1e-10, 1e300]
        lengths = torch.tensor(lengths, dtype=torch.float64)
        g = torch.Generator().manual_seed(37)
        v = (_unit(torch.randn(len(lengths), 3, generator=g, dtype=torch.float64)) * lengths[:, None]).to(dtype)
        v[3] = torch.tensor([0.0, eps, 0.0], dtype=dtype)  # exactly eps: counts as zero
        grad = torch.randn(len(lengths), 3, generator=g, dtype=torch.float64).to(dtype)
        leaf = v.clone().requires_grad_()
        (auto,) = torch.autograd.grad(safe_normalize(leaf, dim=1), leaf, grad)
        by_hand = safe_normalize_vjp(v, grad, dim=1)
        zero = lengths <= eps
        assert torch.equal(auto[zero], torch.zeros_like(auto[zero]))
        assert torch.equal(by_hand[zero], torch.zeros_like(by_hand[zero]))
        # Row by row, relative to the row's size (1 / length): a few ulps of the dtype.
        scale = auto.abs().amax(1, keepdim=True)[~zero]
        rel = ((by_hand[~zero] - auto[~zero]).abs() / scale).max()
        assert rel <= 8 * eps, rel
        assert torch.isfinite(auto).all() and (scale > 0).all()

    def test_gradcheck_short_vectors(self):
        for length in (1e-12, 1e-6, 1.0, 1e20):
            v = _unit(torch.randn(4, 3, generator=torch.Generator().manual_seed(38), dtype=torch.float64)) * length
            assert torch.autograd.gradcheck(lambda x: safe_normalize(x, dim=1), v.requires_grad_(), eps=1e-6 * length,
                                            atol=1e-6 / length, rtol=1e-5)


def _overflow_scene(dtype, k, coefficients):
    """A point light at ``k`` in each coordinate, seen from the point ``(-k, -k, 0)``: ``L = (2, 2, 1) k``,
    ``|L| = 3k``, N = z, so ``L . N = 1/3`` and a diffuse constant of 0.5 gives 1/6 without attenuation."""
    normal = torch.tensor([0.0, 0.0, 1.0], dtype=dtype).view(1, 3, 1, 1)
    position = torch.tensor([-k, -k, 0.0], dtype=dtype).view(1, 3, 1, 1)
    camera = torch.tensor([0.0, 0.0, k], dtype=dtype)  # R . V < 0: no highlight
    light = torch.tensor([[[k, k, k, 1.0]]], dtype=dtype)
    att = torch.tensor(coefficients, dtype=dtype).view(1, 1, 3)
    return normal, position, camera, light, att


# (dtype, k): float32 past its range at 3e38 (|L| = 9e38), float64 past its at 1e308 and within it at 3e38.
OVERFLOWS = [(torch.float32, 3e38), (torch.float64, 3e38), (torch.float64, 1e308), (torch.float32, 1e37)]


class TestAttenuationOverflow:
    @pytest.mark.parametrize("dtype,k", OVERFLOWS, ids=["float32-3e38", "float64-3e38", "float64-1e308",
                                                        "float32-1e37"])
    def test_unit(self, dtype, k):
        material = tp.Material(0.0, 0.5, 0.5, 4.0)
        ones = torch.ones(1, 1, 3, dtype=dtype)
        for coefficients, expected in (((1.0, 0.0, 0.0), 1 / 6), ((4.0, 0.0, 0.0), 1 / 24), ((1.0, 1.0, 0.0), 0.0),
                                       ((1.0, 0.0, 1.0), 0.0), ((0.0, 2.0, 100.0), 0.0), ((1.0, 0.0, 1e-38), None)):
            normal, position, camera, light, att = _overflow_scene(dtype, k, coefficients)
            out = tp.shade(normal, position, camera, tp.Lights(light, ones, ones, attenuation=att), material)
            if expected is None:  # q = 1e-38: q d^2 = 9e38 k^2 / 9e38^2
                d = 3 * k
                expected = 1 / 6 / (1 + 1e-38 * d * d) if d < 1e300 else 0.0
            torch.testing.assert_close(out, torch.full_like(out, expected), **tol(dtype), msg=str(coefficients))

    @pytest.mark.parametrize("dtype,k", OVERFLOWS, ids=["float32-3e38", "float64-3e38", "float64-1e308",
                                                        "float32-1e37"])
    def test_gradients_finite(self, dtype, k, monkeypatch):
        material = tp.Material(0.0, 0.5, 0.5, 4.0)
        ones = torch.ones(1, 1, 3, dtype=dtype)
        for coefficients in ((1.0, 0.0, 0.0), (1.0, 1.0, 0.0), (0.0, 2.0, 100.0)):
            normal, position, camera, light, att = _overflow_scene(dtype, k, coefficients)
            leaves = [t.clone().requires_grad_() for t in (normal, position, light, att)]

            def image(n, p, lp, a, camera=camera):
                return tp.shade(n, p, camera, tp.Lights(lp, ones, ones, attenuation=a), material)

            grads = torch.autograd.grad(image(*leaves).sum(), leaves)  # the recomputing backward
            assert all(torch.isfinite(g).all() for g in grads[:3]), coefficients
            if coefficients == (1.0, 0.0, 0.0):
                # The image sums to att / 2: d/dc = -att^2 / 2, d/dl = -d att^2 / 2, d/dq = -d^2 att^2 / 2, which
                # is beyond the float range here (as d/dl is for d = 9e38 in float32): Inf, never NaN.
                expected = torch.tensor([-0.5, -1.5 * k, -4.5 * k * k], dtype=torch.float64).to(dtype)
                torch.testing.assert_close(grads[3].flatten(), expected, **tol(dtype))
            assert not torch.isnan(grads[3]).any(), coefficients
            n = normal.clone().requires_grad_()
            (g_n,) = torch.autograd.grad(image(n, position, light, att).sum(), n)  # the carried backward
            # d (0.5 * 3 channels * L . N / |N|) / dN at N = z, L = (2, 2, 1) / 3: 1.5 (L - (L . N) N) = (1, 1, 0).
            unattenuated = torch.tensor([1.0, 1.0, 0.0], dtype=dtype).view(1, 3, 1, 1)
            expected = unattenuated if coefficients == (1.0, 0.0, 0.0) else torch.zeros_like(unattenuated)
            torch.testing.assert_close(g_n, expected, **tol(dtype))
            torch.testing.assert_close(grads[0], expected, **tol(dtype))


def _non_finite_scene(dtype, k):
    """Three pixels, camera and light at about ``k``: ``k`` times a scene of small dyadic numbers (exact in any
    float), so that the reference can shade the unit scene. Returns the scaled and the unit scene."""
    # One row per pixel.
    normal = torch.tensor([[0.0, 0.5, 1.0], [0.25, 0.0, 1.0], [-0.25, 0.25, 1.0]], dtype=torch.float64).T
    position = torch.tensor([[1.0, 1.0, 0.0], [0.0, 1.0, -1.0], [0.0, 0.0, 0.0]], dtype=torch.float64).T
    camera = torch.tensor([1.0, 0.0, 1.5], dtype=torch.float64)
    light = torch.tensor([[[0.5, 0.25, 1.25, 1.0], [0.0, 0.5, 1.0, 0.0]]], dtype=torch.float64)
    unit = (normal.reshape(1, 3, 1, 3), position.reshape(1, 3, 1, 3), camera, light)
    scaled = (unit[0].to(dtype), (unit[1] * k).to(dtype), (camera * k).to(dtype),
              (light * torch.tensor([k, k, k, 1.0], dtype=torch.float64)).to(dtype))
    return scaled, unit


# k near 1e25 in float32 and 1e160 in float64: squared lengths overflow unless divided by the coordinate scale.
NON_FINITE = [(torch.float32, 2.0 ** 83), (torch.float64, 2.0 ** 530)]


class TestNonFiniteCoordinate:
    @pytest.mark.parametrize("dtype,k", NON_FINITE, ids=["float32", "float64"])
    def test_unit(self, dtype, k):
        # One NaN or Inf position: NaN in exactly its pixel, the reference's values in the others.
        (normal, position, camera, light), unit = _non_finite_scene(dtype, k)
        lights = tp.Lights(light, torch.full((1, 2, 3), 0.8, dtype=dtype), torch.full((1, 2, 3), 0.6, dtype=dtype))
        material = tp.Material(0.1, 0.7, 0.4, 8.0)
        ref = reference_shade(unit[0], unit[1], unit[2], tp.Lights(unit[3], lights.diffuse.double(),
                                                                   lights.specular.double()), material)
        assert ref.min() > 0.15
        for value in (float("nan"), float("inf"), -float("inf")):
            bad = position.clone()
            bad[0, 1, 0, 1] = value
            out = tp.shade(normal, bad, camera, lights, material)
            finite = torch.isfinite(out)
            assert torch.equal(finite, torch.tensor([True, False, True]).view(1, 1, 1, 3).expand_as(out)), value
            np.testing.assert_allclose(out.double().numpy()[finite.numpy()], ref[finite.numpy()], **tol(dtype))

    def test_coordinate_scale_from_the_finite_coordinates(self):
        k = 2.0 ** 83
        inf, nan = float("inf"), float("nan")
        position = torch.tensor([[k, 1.0, nan, -4 * k], [inf, 1.0, 2.0, -inf]])[:, None].expand(2, 3, 4)
        light = torch.tensor([[[2 * k, 0.0, 0.0, 1.0]], [[nan, 8 * k, 0.0, 1.0]]])
        camera = torch.tensor([[[1.0], [0.0], [0.0]]]).expand(2, 3, 1)
        scale = coordinate_scale(position, camera, light)
        assert scale.shape == (2, 1, 1)
        assert scale.flatten().tolist() == [4 * k / 2.0 ** 60, 8 * k / 2.0 ** 60]
        # Nothing finite beyond 2^60 (a NaN camera, Inf points): 1.
        origin = torch.tensor([[[0.0, 0.0, 0.0, 1.0]]]).expand(2, 1, 4)
        small = torch.tensor([[1.0, nan], [inf, -inf]])[:, None].expand(2, 3, 2)
        assert coordinate_scale(small, torch.full((2, 3, 1), nan), origin).flatten().tolist() == [1.0, 1.0]


# The scenes of the three defects as one batch of three graph inputs (float32, 2 x 3 pixels, 2 lights):
# element 0 a point light past the float range, element 1 a NaN position among coordinates of 1e25, element 2
# normals from 1e-3 long down to below eps (pixel 3 of element 2, which counts as zero).
def _all_edges():
    k = 2.0 ** 83
    f = torch.float32
    normal = torch.zeros(3, 3, 6, dtype=torch.float64)  # pixels flat, reshaped to 2 x 3 at the end
    position = torch.zeros(3, 3, 6, dtype=torch.float64)
    camera = torch.zeros(3, 3, dtype=torch.float64)
    light = torch.zeros(3, 2, 4, dtype=torch.float64)
    att = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64).repeat(3, 2, 1)
    # 0: a light past the float range, unattenuated (1, 0, 0) and (1, 1, 1) (the latter 1e-39 at most).
    normal[0] = torch.tensor([[0.0, 0.0, 1.0], [0.3, 0.1, 1.0], [0.0, -0.2, 1.0], [0.1, 0.0, 1.0], [0.0, 0.2, 1.0],
                              [0.2, 0.2, 1.0]]).T
    position[0] = torch.tensor([[-3e38, -3e38, 0.0], [-1e38, 2e38, 0.0], [0.0, 0.0, 0.0], [1e38, -1e38, 1e37],
                                [2e38, 1e38, -1e37], [0.0, 3e38, 1e37]]).T
    camera[0] = torch.tensor([0.0, 0.0, 1e38])
    light[0] = torch.tensor([[3e38, 3e38, 3e38, 1.0], [3e38, 3e38, 3e38, 1.0]])
    att[0, 1] = torch.tensor([1.0, 1.0, 1.0])
    # 1: coordinates of about 1e25, one NaN position (pixel 1).
    (n1, p1, c1, l1), _ = _non_finite_scene(torch.float64, k)
    normal[1, :, :3], position[1, :, :3], camera[1], light[1] = n1[0, :, 0], p1[0, :, 0], c1, l1[0]
    normal[1, :, 3:] = torch.tensor([[0.0, 0.0, 1.0], [0.1, 0.1, 1.0], [0.0, 0.0, 1.0]]).T
    position[1, :, 3:] = torch.tensor([[1.0, 0.0, 0.0], [0.5, 0.5, -0.5], [0.25, 0.75, 0.0]]).T * k
    # 2: short normals, an ordinary scene.
    lengths = torch.tensor([1e-3, 1e-5, 1e-6, 5e-8, 1.0, 1e-4], dtype=torch.float64)
    directions = torch.tensor([[0.1, 0.2, 1.0], [-0.3, 0.1, 1.0], [0.2, -0.2, 1.0], [0.0, 0.1, 1.0], [0.1, 0.0, 1.0],
                               [0.2, 0.1, 1.0]])
    normal[2] = _unit(directions.T, 0) * lengths
    position[2] = torch.tensor([[0.5, 0.25, 0.0], [-0.5, 0.0, 0.0], [0.0, -0.5, 0.0], [0.25, 0.5, 0.0],
                                [0.0, 0.0, 0.0], [-0.25, -0.25, 0.0]]).T
    camera[2] = torch.tensor([0.25, 0.0, 3.0])
    light[2] = torch.tensor([[1.0, 0.5, 3.0, 1.0], [0.0, 0.2, 1.0, 0.0]])
    position[1, 1, 1] = float("nan")
    g = torch.Generator().manual_seed(39)

    def image(t):
        return t.reshape(3, -1, 2, 3).to(f)

    x = {
        "normal": image(normal), "position": image(position), "camera_position": camera.to(f),
        "light_position": light.to(f), "light_diffuse": torch.full((3, 2, 3), 0.8), "light_specular":
        torch.full((3, 2, 3), 0.6), "light_ambient": torch.full((3, 2, 3), 0.05), "light_attenuation": att.to(f),
        "light_spot_direction": torch.zeros(3, 2, 3), "light_spot_cos_cutoff": torch.full((3, 2), -1.0),
        "light_spot_exponent": torch.zeros(3, 2),
        "material_ambient": 0.3 * torch.rand(3, 3, 2, 3, generator=g),
        "material_diffuse": 0.2 + 0.8 * torch.rand(3, 3, 2, 3, generator=g),
        "material_specular": torch.rand(3, 3, 2, 3, generator=g),
        "material_shininess": 1 + 16 * torch.rand(3, 1, 2, 3, generator=g),
        "material_emission": 0.05 * torch.rand(3, 3, 2, 3, generator=g),
        "ambient_light": torch.full((3, 3), 0.1), "mask": torch.ones(3, 1, 2, 3),
    }
    lights = tp.Lights(*(x[name] for name in tp.onnx.INPUT_NAMES[3:11]))
    material = tp.Material(x["material_ambient"], x["material_diffuse"], x["material_specular"],
                           x["material_shininess"], x["material_emission"])
    bad = torch.zeros(3, 3, 6, dtype=torch.bool)
    bad[1, :, 1] = True
    return x, lights, material, bad.reshape(3, 3, 2, 3)


def _edges_reference(x, lights, material, **options) -> np.ndarray:
    # The reference normalises every non-zero normal: give it the sub-eps one as the zero normal it counts as.
    zeroed = x["normal"].clone()
    zeroed[2, :, 1, 0] = 0.0
    return reference_shade(zeroed, x["position"], x["camera_position"], lights, material,
                           ambient_light=x["ambient_light"], **options)


def _check_edges(out: torch.Tensor, ref: np.ndarray, bad: torch.Tensor, what: str) -> None:
    assert torch.equal(~torch.isfinite(out), bad), what
    good = (~bad).numpy()
    np.testing.assert_allclose(out.double().numpy()[good], ref[good], **tol(torch.float32), err_msg=what)


class TestEveryPath:
    """The three defects' scenes in one batch: eager, compiled and onnxruntime give the reference's values, with
    NaN in exactly the pixel the NaN position reaches."""

    def test_reference_sees_the_cases(self):
        x, lights, material, bad = _all_edges()
        ref = _edges_reference(x, lights, material)
        assert np.isnan(ref[bad.numpy()]).all() and np.isfinite(ref[(~bad).numpy()]).all()
        # The overflowing light and the short normals lit.
        assert ref[0, 0, 0, 0] > 0.1 and ref[2, 0, 0].min() > 0.2 and ref[2, 0, 1, 1:].min() > 0.2
        assert (x["position"][0].abs().amax() > 1e38) and x["normal"][2, :, 1, 0].norm() < EPS[torch.float32]

    def test_eager(self):
        x, lights, material, bad = _all_edges()
        ref = _edges_reference(x, lights, material)
        mask = x["mask"].bool()
        _check_edges(tp.shade(x["normal"], x["position"], x["camera_position"], lights, material, mask=mask,
                              ambient_light=torch.full((3,), 0.1)), ref, bad, "eager")
        _check_edges(tp.onnx.ShadingGraph()(**x), ref, bad, "ShadingGraph")

    @pytest.mark.xdist_group("compiled")
    def test_compiled(self):
        from torchphong.compiled import shade_compiled

        # The layout of test_compiled's phong image (all light fields, per-pixel maps, a mask, a (3,) ambient
        # light), with sizes that its no-recompile test also runs (B = 3, M = 2, H >= 2): its graph is reused.
        x, lights, material, bad = _all_edges()
        ref = _edges_reference(x, lights, material)
        out = shade_compiled(x["normal"], x["position"], x["camera_position"], lights, material,
                             mask=x["mask"].bool(), ambient_light=torch.full((3,), 0.1))
        _check_edges(out, ref, bad, "compiled")

    @pytest.mark.xdist_group("compiled")
    @functorch_config.patch(donated_buffer=False)
    def test_compiled_gradients(self):
        # float64, the layout of test_compiled's gradient test: short and sub-eps normals, and a light past the
        # float range; gradients finite and those of the eager path (the scaffold is tests/compiled_gradients.py).
        # Exactly test_compiled's sizes (2 x 4 x 6 pixels, 3 lights), so that its compiled graph is reused.
        lengths = torch.tensor([1e-3, 1e-8, 1e-12, 1e-17, 1e-20, 1.0] * 4, dtype=torch.float64).view(1, 1, 4, 6)
        n, p = random_gbuffer(2, 4, 6, seed=40)
        n = _unit(n) * lengths
        p[1] = p[1] * 1e307
        lights = random_lights(2, 3, seed=41)
        lights.position[1, 0] = torch.tensor([1.5e308, 1.5e308, 1.5e308, 1.0], dtype=torch.float64)
        mat = random_material(2, 4, 6, seed=42, max_shininess=16.0)
        cam = torch.tensor([[0.3, -0.2, 4.0], [0.0, 0.0, 1e307]], dtype=torch.float64)

        fn = phong_of(cam, lights, mat)
        values = (n, p, lights.diffuse, mat.diffuse, mat.shininess)
        grads = gradients_by_path(fn, values)
        for a, b in zip(*grads):
            assert torch.isfinite(a).all()
            torch.testing.assert_close(a, b, **grad_tol(torch.float64))
        g_n = grads[0][0]
        assert torch.equal(g_n[..., 3:5], torch.zeros_like(g_n[..., 3:5])) and (g_n[0, :, :, :3].abs().sum(0) > 0).all()


@pytest.fixture(scope="module")
def edge_graphs(tmp_path_factory):
    pytest.importorskip("onnxruntime")
    root = tmp_path_factory.mktemp("edges")
    return {model: tp.onnx.export(root / f"{model}.onnx", model, 3, "cross") for model in ("phong", "phong-fast")}


class TestOnnxruntime:
    @pytest.mark.parametrize("model", ["phong", "phong-fast"])
    def test_every_edge(self, edge_graphs, model):
        x, lights, material, bad = _all_edges()
        ref = _edges_reference(x, lights, material, model=model, lambda_form="cross")
        for level in (False, True):
            out = tp.onnx.run(tp.onnx.session(edge_graphs[model], optimize=level, threads=1), x)["image"]
            _check_edges(out, ref, bad, f"onnxruntime {model} optimize={level}")

    def test_nan_light_and_camera(self, edge_graphs):
        # A NaN light or camera reaches every pixel of its batch element, and no other element.
        sess = tp.onnx.session(edge_graphs["phong"], threads=1)
        for key in ("light_position", "camera_position"):
            x, lights, material, _ = _all_edges()
            ref = _edges_reference(x, lights, material)
            x["position"][1, 1, 0, 1] = 0.0
            x[key] = x[key].clone()
            x[key][1].view(-1)[0] = float("nan")
            out = tp.onnx.run(sess, x)["image"]
            with torch.no_grad():
                eager = tp.onnx.ShadingGraph()(**x)
            for o in (out, eager):
                assert torch.isnan(o[1]).all() and torch.isfinite(o[[0, 2]]).all(), key
                np.testing.assert_allclose(o[[0, 2]].double().numpy(), ref[[0, 2]], **tol(torch.float32))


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
