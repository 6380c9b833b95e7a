"""tp.gbuffer.visibility: shadow rays against an independent closed-form shadow test, and its use in shading: the
``visibility`` input of tp.shade against the float64 reference, through tiles and light chunks, its gradients, its
checks and the memory backward keeps for it."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh
from autograd_memory import saved_bytes
from conftest import grad_tol, tol
from reference import reference_shade

import torchphong as tp
from torchphong.camera import look_at
from torchphong.gbuffer import available_backends, from_mesh, visibility
from torchphong.testing import random_gbuffer, random_lights, random_material

CENTRE, RADIUS = np.array([0.2, -0.1, 1.0]), 0.6


def _scene():
    """A ball (finely tessellated) hovering over a floor whose top face is the plane z = 0."""
    floor = trimesh.creation.box((8.0, 8.0, 0.2))
    floor.apply_translation((0.0, 0.0, -0.1))
    ball = trimesh.creation.icosphere(subdivisions=5, radius=RADIUS)
    ball.apply_translation(CENTRE)
    return [floor, ball]


def _lights():
    # A point light, a directional light and a spot light (which casts from its position).
    return tp.Lights(
        position=torch.tensor([[[1.5, 0.5, 3.0, 1.0], [-0.4, 0.3, 1.0, 0.0], [-1.0, -1.2, 2.5, 1.0]]],
                              dtype=torch.float64),
        diffuse=torch.ones(1, 3, 3, dtype=torch.float64), specular=torch.ones(1, 3, 3, dtype=torch.float64),
        spot_direction=torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.4, 0.5, -1.0]]], dtype=torch.float64),
        spot_cos_cutoff=torch.tensor([[-1.0, -1.0, 0.5]], dtype=torch.float64))


def _closed_form(p, n, lights):
    """1 unless the segment (or half-line) from each point toward each light passes through the exact sphere;
    and ``(M, N)`` bool, True where the ray enters the sphere only beyond a point light.

    Every front-facing point of this scene is above z = 0 and every light is above the floor, so only the ball
    can block; a point of the convex ball never blocks its own front-facing light.
    """
    pos = lights.position[0].numpy()
    out = np.ones((len(pos), len(p)))
    beyond = np.zeros((len(pos), len(p)), dtype=bool)
    for m, (x, y, z, w) in enumerate(pos):
        to = np.array([x, y, z])[None] - p if w else np.broadcast_to([x, y, z], p.shape)
        reach = np.linalg.norm(to, axis=1) if w else np.full(len(p), np.inf)
        d = to / np.linalg.norm(to, axis=1, keepdims=True)
        oc = p - CENTRE
        b = np.einsum("nc,nc->n", oc, d)
        disc = b * b - (np.einsum("nc,nc->n", oc, oc) - RADIUS ** 2)
        near = -b - np.sqrt(np.maximum(disc, 0.0))
        # Blocked where the ray enters the ball ahead of the point and before the light.
        blocked = (disc > 0) & (near > 1e-9) & (near < reach)
        out[m, blocked] = 0.0
        beyond[m] = (disc > 0) & (near >= reach)
    return out, beyond


@pytest.mark.parametrize("backend", available_backends())
def test_matches_closed_form_shadow(backend):
    cam = look_at((0.5, -4.0, 3.5), (0.0, 0.0, 0.4), (0.0, 0.0, 1.0), height=96, width=128, fov_degrees=50.0,
                  dtype=torch.float64)
    scene, lights = _scene(), _lights()
    g = from_mesh(scene, cam, normals="smooth", backend=backend, dtype=torch.float64)
    vis = visibility(g, lights, scene, backend=backend)
    assert vis.shape == (1, 3, 96, 128) and vis.dtype == torch.float64
    assert set(vis.unique().tolist()) <= {0.0, 1.0}
    p = g.position[0].reshape(3, -1).T.numpy()
    n = g.normal[0].reshape(3, -1).T.numpy()
    fg = g.mask[0, 0].reshape(-1).numpy()
    expected, _ = _closed_form(p, n, lights)
    got = vis[0].reshape(3, -1).numpy()
    for m in range(3):
        xyz, w = lights.position[0, m, :3].numpy(), lights.position[0, m, 3].item()
        to = xyz[None] - p if w else np.broadcast_to(xyz, p.shape)
        front = fg & (np.einsum("nc,nc->n", n, to) > 0)
        assert front.sum() > 1000
        agree = (got[m, front] == expected[m, front]).mean()
        assert agree >= 0.99, (m, agree)
        shadowed = (expected[m, front] == 0).sum()
        assert shadowed > 100, (m, shadowed)  # the test has shadows to find, on the floor
        assert (got[m, ~front] == 1).all()  # no ray for background and back-facing pixel-lights


def _front(p, n, lights):
    """``(M, N)`` bool: the pixel-lights with N.L > 0, the ones a shadow ray is cast for."""
    out = []
    for x, y, z, w in lights.position[0].numpy():
        to = np.array([x, y, z])[None] - p if w else np.broadcast_to([x, y, z], p.shape)
        out.append(np.einsum("nc,nc->n", n, to) > 0)
    return np.stack(out)


def test_shadow_rays_end_at_the_light():
    """A point light between the floor and the ball: it shadows nothing, yet many of the rays toward it, from
    the floor around and under it, would enter the ball if they went on past the light."""
    cam = look_at((0.5, -4.0, 3.5), (0.0, 0.0, 0.4), (0.0, 0.0, 1.0), height=48, width=64, fov_degrees=50.0,
                  dtype=torch.float64)
    scene = _scene()
    lights = tp.Lights.point(torch.tensor([[[0.2, -0.1, 0.3]]], dtype=torch.float64),
                             torch.ones(1, 1, 3, dtype=torch.float64), torch.ones(1, 1, 3, dtype=torch.float64))
    g = from_mesh(scene, cam, normals="flat", dtype=torch.float64)
    vis = visibility(g, lights, scene)
    p = g.position[0].reshape(3, -1).T.numpy()
    n = g.normal[0].reshape(3, -1).T.numpy()
    front = _front(p, n, lights)[0] & g.mask[0, 0].reshape(-1).numpy()
    expected, beyond = _closed_form(p, n, lights)
    assert (expected[0] == 1).all() and beyond[0, front].sum() > 30
    shadowed = int((vis == 0).sum())
    assert shadowed == 0, f"{shadowed} of {int(front.sum())} lit pixels shadowed from beyond the light"


def test_shadowed_pixels_shade_to_ambient_plus_emission():
    cam = look_at((0.5, -4.0, 3.5), (0.0, 0.0, 0.4), (0.0, 0.0, 1.0), height=40, width=48, dtype=torch.float64)
    scene = _scene()
    lights = tp.Lights.directional(torch.tensor([[[-0.4, 0.3, 1.0]]], dtype=torch.float64),
                                   torch.ones(1, 1, 3, dtype=torch.float64), torch.ones(1, 1, 3, dtype=torch.float64))
    g = from_mesh(scene, cam, dtype=torch.float64)
    vis = visibility(g, lights, scene)
    eye = tp.camera.camera_position(cam)
    ia = torch.tensor([0.1, 0.1, 0.1], dtype=torch.float64)
    image = g.shade(eye, lights, ambient_light=ia, visibility=vis)
    terms = tp.shade_terms(g.normal, g.position, eye, lights, g.material, mask=g.mask, ambient_light=ia)
    dark = (vis[:, 0:1] == 0).expand(-1, 3, -1, -1)
    assert dark.any()
    assert torch.equal(image[dark], (terms.ambient + terms.emission)[dark])


def test_bias_batch_and_errors():
    # The bias against a closed form. Sink every hit point a depth d into its mesh along its normal, as a
    # rounded hit point may lie: a shadow ray then starts inside the closed floor or ball, and every ray cast is
    # blocked (acne) unless the bias lifts its start out again, by bias - d. Above d the rays see what the exact
    # scene casts from those starts.
    cam = look_at((0.5, -4.0, 3.5), (0.0, 0.0, 0.4), (0.0, 0.0, 1.0), height=24, width=32, dtype=torch.float64)
    scene, lights = _scene(), _lights()
    g = from_mesh(scene, cam, normals="flat", dtype=torch.float64)
    p = g.position[0].reshape(3, -1).T.numpy()
    n = g.normal[0].reshape(3, -1).T.numpy()
    front = _front(p, n, lights) & g.mask[0, 0].reshape(-1).numpy()
    vertices = np.concatenate([m.vertices for m in scene])
    # visibility's documented default: 1e-4 times the larger of the bounding-box diagonal and largest coordinate
    size = max(np.linalg.norm(vertices.max(0) - vertices.min(0)), np.abs(vertices).max())
    default = tp.gbuffer.SHADOW_BIAS * size
    for depth, bias in [(1e-2, 0.0), (1e-2, 0.9e-2), (1e-2, 1.1e-2), (1e-2, 2e-2), (2 * default, None),
                        (0.5 * default, None)]:
        sunk = dataclasses.replace(g, position=g.position - depth * g.normal)
        got = visibility(sunk, lights, scene, bias=bias)[0].reshape(3, -1).numpy()
        lifted = (bias if bias is not None else default) - depth
        if lifted < 0:
            assert (got[front] == 0).all(), (depth, bias)  # acne: every lit pixel shadows itself
        else:
            expected, _ = _closed_form(p + lifted * n, n, lights)
            assert (expected[front] == 1).mean() > 0.5  # so that acne would show
            agree = (got[front] == expected[front]).mean()
            assert agree >= 0.99, (depth, bias, agree)
        assert (got[~front] == 1).all()

    cam = look_at([(0.5, -4.0, 3.5), (3.0, 2.0, 3.0)], (0.0, 0.0, 0.4), (0.0, 0.0, 1.0), height=24, width=32,
                  dtype=torch.float64)
    g = from_mesh(scene, cam, dtype=torch.float64)
    vis = visibility(g, lights, scene, bias=1e-3)
    assert vis.shape == (2, 3, 24, 32)
    second = from_mesh(scene, look_at((3.0, 2.0, 3.0), (0.0, 0.0, 0.4), (0.0, 0.0, 1.0), height=24, width=32,
                                      dtype=torch.float64), dtype=torch.float64)
    torch.testing.assert_close(vis[1:], visibility(second, lights, scene, bias=1e-3))
    assert (vis == 0).any()
    empty = visibility(g, tp.Lights.directional(torch.zeros(1, 0, 3), torch.zeros(1, 0, 3), torch.zeros(1, 0, 3)),
                       scene)
    assert empty.shape == (2, 0, 24, 32)
    with pytest.raises(ValueError, match="bias"):
        visibility(g, lights, scene, bias=-1.0)
    with pytest.raises(TypeError, match="gbuffer"):
        visibility(g.normal, lights, scene)
    with pytest.raises(ValueError, match="backend"):
        visibility(g, lights, scene, backend="optix")


def test_scene_render_with_shadows():
    from torchphong.scene import default_scene

    scene = default_scene(32, 48)
    lit, shadowed = scene.render(), scene.render(shadows=True)
    vis = visibility(scene.gbuffer, scene.lights, scene.meshes)
    torch.testing.assert_close(shadowed, scene.render(visibility=vis))
    assert (vis == 0).any()
    assert (shadowed <= lit + 1e-6).all() and (shadowed < lit - 1e-3).any()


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
        def saved(m):
            n, p = random_gbuffer(1, 64, 64, dtype=torch.float32)
            vis = torch.rand(1, m, 64, 64, generator=torch.Generator().manual_seed(m)).requires_grad_()
            lights = random_lights(1, m, dtype=torch.float32)
            mat = random_material(1, 64, 64, dtype=torch.float32)
            return saved_bytes(lambda: tp.shade(n, p, torch.tensor([0.0, 0.0, 3.0]), lights, mat, visibility=vis),
                               not_counted=[vis])

        one, sixteen = saved(1), saved(16)
        assert sixteen <= 1.5 * one, (one, sixteen)
