"""``torch.func`` transforms through tp.shade: grad, vmap, jvp, jacrev and hessian.

Under a transform the call runs as one pass of plain torch ops on the calling thread (``_execution``); each
result is checked against plain autograd (or finite differences for forward mode) on the same inputs.
"""

from __future__ import annotations

import pytest
import torch
import torch.func as func

import torchphong as tp
from torchphong.testing import random_gbuffer, random_lights, random_material

CAMERA = torch.tensor([0.2, 0.0, 4.0], dtype=torch.float64)


def _scene(seed=0, b=2, h=6, w=5, m=3):
    normal, position = random_gbuffer(b, h, w, seed=seed)
    return normal, position, random_lights(b, m, seed=seed + 1), random_material(b, h, w, seed=seed + 2)


@pytest.mark.parametrize("model,form", [("phong", "dot"), ("blinn-phong", "dot"), ("phong-fast", "cross")])
def test_grad_equals_autograd(model, form):
    normal, position, lights, material = _scene()
    mask = torch.ones(2, 1, 6, 5, dtype=torch.bool)
    mask[0, 0, 1, 2] = False

    def loss(n, kd):
        mat = tp.Material(material.ambient, kd, material.specular, material.shininess, material.emission)
        return tp.shade(n, position, CAMERA, lights, mat, model=model, lambda_form=form, mask=mask).square().sum()

    g_func = func.grad(loss, argnums=(0, 1))(normal, material.diffuse)
    n, kd = normal.clone().requires_grad_(), material.diffuse.clone().requires_grad_()
    g_autograd = torch.autograd.grad(loss(n, kd), (n, kd))
    for a, b in zip(g_func, g_autograd):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-14)


def test_vmap_equals_a_loop():
    normal, position, lights, material = _scene(3)
    normals = torch.stack([normal, 1.5 * normal, -normal])
    batched = func.vmap(lambda n: tp.shade(n, position, CAMERA, lights, material, two_sided=True))(normals)
    looped = torch.stack([tp.shade(n, position, CAMERA, lights, material, two_sided=True) for n in normals])
    torch.testing.assert_close(batched, looped, rtol=1e-12, atol=1e-14)


def test_jvp_equals_finite_differences():
    normal, position, lights, material = _scene(5)
    tangent = torch.randn(normal.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)

    def image(n):
        return tp.shade(n, position, CAMERA, lights, material, model="blinn-phong")

    _, forward = func.jvp(image, (normal,), (tangent,))
    eps = 1e-6
    central = (image(normal + eps * tangent) - image(normal - eps * tangent)) / (2 * eps)
    torch.testing.assert_close(forward, central, rtol=1e-5, atol=1e-7)


def test_jacrev_and_hessian_equal_autograd():
    normal, position, lights, material = _scene(7)

    def image(alpha):
        mat = tp.Material(material.ambient, material.diffuse, material.specular, alpha)
        return tp.shade(normal, position, CAMERA, lights, mat)

    alpha = torch.tensor(8.0, dtype=torch.float64)
    jacobian = func.jacrev(image)(alpha)
    hessian = func.hessian(lambda a: image(a).sum())(alpha)
    a = alpha.clone().requires_grad_()
    out = image(a)
    (first,) = torch.autograd.grad(out.sum(), a, create_graph=True)
    (second,) = torch.autograd.grad(first, a)
    assert jacobian.shape == out.shape
    torch.testing.assert_close(jacobian.sum(), first.detach(), rtol=1e-12, atol=0.0)
    torch.testing.assert_close(hessian, second, rtol=1e-10, atol=0.0)


def test_module_and_terms_under_grad():
    normal, position, lights, material = _scene(9)
    layer = tp.PhongShading(model="phong-fast")

    def loss(n):
        terms = tp.shade_terms(n, position, CAMERA, lights, material)
        return layer(n, position, CAMERA, lights, material).sum() + terms[2].square().sum()

    n = normal.clone().requires_grad_()
    (expected,) = torch.autograd.grad(loss(n), n)
    torch.testing.assert_close(func.grad(loss)(normal), expected, rtol=1e-12, atol=1e-14)
