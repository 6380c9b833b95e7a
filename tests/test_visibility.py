"""tp.gbuffer.visibility: shadow rays against an independent closed-form shadow test, and its use in shading."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

import torchphong as tp
from torchphong.camera import look_at
from torchphong.gbuffer import available_backends, from_mesh, visibility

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
