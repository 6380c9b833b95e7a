"""The global screen of recover_normals (torchphong/fit/normal_screen.py) against a plain float64 reference: the
directions, the per-candidate least squares of k_d (and k_s), and the strip that packs pixels."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch
from reference import reference_shade

import torchphong as tp
from torchphong.fit.normal_screen import PixelData, candidate_terms, hemisphere, screen
from torchphong.fit.pixel_strip import Strip


def identity(t):
    return t


@pytest.mark.parametrize("spacing", [2.0, 5.0])
@pytest.mark.parametrize("view", [(0.0, 0.0, 1.0), (0.3, -0.5, 0.8), (-1.0, 0.0, 0.0)])
def test_hemisphere_covers_the_visible_directions_evenly(spacing, view):
    v = torch.tensor([view], dtype=torch.float64)
    d = hemisphere(spacing, v)[0]
    torch.testing.assert_close(d.norm(dim=-1), torch.ones(d.shape[0], dtype=torch.float64))
    v = v[0] / v[0].norm()
    assert bool(((d @ v) > 0).all())
    # Every visible direction (random, seeded) has a screened one within about the spacing.
    probe = torch.randn(4000, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    probe = probe / probe.norm(dim=-1, keepdim=True)
    probe = torch.where((probe @ v)[:, None] < 0, -probe, probe)
    probe = probe[(probe @ v) > 0.05]  # away from the horizon, which the spiral leaves out
    nearest = torch.rad2deg(torch.acos((probe @ d.T).amax(1).clamp(-1, 1)))
    assert float(nearest.max()) < 1.0 * spacing, float(nearest.max())
    # ... and none is much closer to its neighbour than the spacing: even in area.
    gaps = torch.rad2deg(torch.acos((d @ d.T - 2 * torch.eye(d.shape[0], dtype=torch.float64)).amax(1).clamp(-1, 1)))
    assert float(gaps.median()) > 0.6 * spacing


def _problem(seed, k=5, p=7, d=40):
    """A random screen problem: K directional lights, P pixels with weights (some 0) and visibility, D
    directions, in float64."""
    gen = torch.Generator().manual_seed(seed)
    kw = {"generator": gen, "dtype": torch.float64}
    dirs = torch.randn(k, 3, **kw)
    dirs[:, 2] = dirs[:, 2].abs() + 0.3
    lights = tp.Lights.directional(dirs[None], torch.rand(1, k, 3, **kw) + 0.2, torch.rand(1, k, 3, **kw) + 0.2)
    w = (torch.rand(1, k, p, **kw) > 0.2).double()
    v = torch.rand(1, k, p, **kw)
    y = torch.rand(1, k, 3, p, **kw)
    directions = torch.randn(1, d, 3, **kw)
    directions[..., 2] = directions[..., 2].abs()
    directions = directions / directions.norm(dim=-1, keepdim=True)
    return lights, w, v, y, directions


def _views(lights, alpha, view):
    """The per-image lights and keywords candidate_terms reads (as recover_normals builds them)."""
    k = lights.num_lights
    per_image = tp.Lights.directional(lights.position[0, :, None, :3], lights.diffuse[0, :, None],
                                      lights.specular[0, :, None])
    kw = {"view_direction": view.expand(k, 3), "model": "phong", "squarings": 3, "lambda_form": "dot",
          "mask": None, "visibility": None}

    class Views:  # the two fields candidate_terms uses
        pass

    views = Views()
    views.per_image, views.shade_kw = per_image, kw
    return views


def _reference_terms(lights, directions, alpha, view):
    """Diffuse and specular terms of unit k_d and k_s by the independent reference, (K, 3, D) each."""
    k = lights.num_lights
    n = directions[0].T[None, :, None, :]  # (1, 3, 1, D)
    pos = torch.zeros_like(n)
    out = []
    for material in (tp.Material(0.0, 1.0, 0.0, alpha), tp.Material(0.0, 0.0, 1.0, alpha)):
        per = [reference_shade(n, pos, None, tp.Lights.directional(lights.position[:, j:j + 1, :3],
                                                                    lights.diffuse[:, j:j + 1],
                                                                    lights.specular[:, j:j + 1]),
                               material, view_direction=view[None])[0, :, 0] for j in range(k)]
        out.append(np.stack(per))
    return out


def _brute_costs(y, w, v, dt, st, ks, top=4.0):
    """(P, D) the exact least-squares cost per pixel and direction, k_d >= 0 (and 0 <= k_s <= ``top`` when ``ks``
    is None), by trying every set of active bounds (each solved with the bounds active held, lstsq for the rest)
    and keeping the best feasible one."""
    _, k, _, p = y.shape
    d = dt.shape[-1]
    out = np.zeros((p, d))
    for i, j in itertools.product(range(p), range(d)):
        total = 0.0
        for c in range(3):
            wk, vk, yk = w[0, :, i].numpy(), v[0, :, i].numpy(), y[0, :, c, i].numpy()
            a_d, a_s = vk * dt[:, c, j], vk * st[:, c, j]
            if ks is not None:
                rest = yk - float(ks[0, c]) * a_s
                best = np.sum(wk * rest ** 2)
                den = np.sum(wk * a_d ** 2)
                if den > 0:
                    x = max(0.0, np.sum(wk * rest * a_d) / den)
                    best = np.sum(wk * (rest - x * a_d) ** 2)
            else:
                sw = np.sqrt(wk)
                cols = np.stack([a_d, a_s], 1) * sw[:, None]
                best = np.inf
                # k_d: free or 0; k_s: free, 0 or top.
                for kd_fixed, ks_fixed in itertools.product([None, 0.0], [None, 0.0, top]):
                    fixed = np.array([0.0 if kd_fixed is None else kd_fixed, 0.0 if ks_fixed is None else ks_fixed])
                    free = [i for i, f in enumerate((kd_fixed, ks_fixed)) if f is None]
                    target = yk * sw - cols @ fixed
                    x = fixed.copy()
                    if free:
                        sol, *_ = np.linalg.lstsq(cols[:, free], target, rcond=None)
                        x[free] = sol
                    if x[0] >= -1e-12 and -1e-12 <= x[1] <= top + 1e-12:
                        best = min(best, float(np.sum((yk * sw - cols @ x) ** 2)))
            total += best
        out[i, j] = total
    return out


@pytest.mark.parametrize("held", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_screen_is_the_exact_least_squares_of_every_candidate(seed, held):
    lights, w, v, y, directions = _problem(seed)
    view = torch.tensor([0.1, -0.2, 1.0], dtype=torch.float64)
    view = view / view.norm()
    alpha = torch.tensor([20.0], dtype=torch.float64)
    dt, st = candidate_terms(_views(lights, alpha, view[None]), directions, alpha)
    rd, rs = _reference_terms(lights, directions, 20.0, view)
    np.testing.assert_allclose(dt[0].numpy(), rd, atol=1e-12)
    np.testing.assert_allclose(st[0].numpy(), rs, atol=1e-12)
    ks = torch.tensor([[0.3, 0.5, 0.7]], dtype=torch.float64) if held else None
    raw2 = (w[:, :, None] * y * y).sum(2)
    data = PixelData(y * (w * v)[:, :, None], w * v, w * v * v, raw2.sum(1), raw2)
    truth = _brute_costs(y, w, v, rd, rs, ks)
    for chunk in (1 << 22, 40, 1):  # one chunk, several, one pixel each: the same answers
        found = screen(data, (dt, st), ks, directions, identity, 30.0, far_count=2, chunk_values=chunk)
        np.testing.assert_array_equal(found.best[0].numpy(), truth.argmin(1))
        np.testing.assert_allclose(found.best_cost[0].numpy(), truth.min(1), rtol=1e-9, atol=1e-12)
        best_dir = directions[0, found.best[0]]
        cos = (best_dir @ directions[0].T).numpy()
        near = cos > math.cos(math.radians(30.0))
        np.testing.assert_allclose(found.near_cost[0].numpy(), np.where(near, truth, np.inf).min(1), rtol=1e-9,
                                   atol=1e-12)
        first = np.where(near, np.inf, truth)
        np.testing.assert_allclose(found.far_cost[0, :, 0].numpy(), first.min(1), rtol=1e-9, atol=1e-12)
        # The second far direction is beyond the separation from the first one too.
        f0, f1 = directions[0, found.far[0, :, 0]], directions[0, found.far[0, :, 1]]
        assert bool(((f0 * f1).sum(-1) <= math.cos(math.radians(30.0)) + 1e-12).all())
        assert bool((found.far_cost[0, :, 1] >= found.far_cost[0, :, 0]).all())


def test_strip_round_trip():
    chosen = torch.zeros(2, 5, 6, dtype=torch.bool)
    chosen[0, 1, 2] = chosen[0, 4, 5] = chosen[0, 0, 0] = True
    chosen[1, 3, 3] = True
    strip = Strip.of(chosen)
    assert strip.size == 3 and strip.real.tolist() == [[True, True, True], [True, False, False]]
    image = torch.arange(2 * 2 * 30, dtype=torch.float64).reshape(2, 2, 5, 6)
    packed = strip.pack(image)
    assert packed.shape == (2, 2, 1, 3)
    assert packed[0, 0, 0].tolist() == [0.0, 8.0, 29.0]
    back = strip.unpack(packed * 0 - 1, image)
    assert bool((back[chosen[:, None].expand_as(back)] == -1).all())
    assert bool((back[~chosen[:, None].expand_as(back)] == image[~chosen[:, None].expand_as(image)]).all())
    empty = Strip.of(torch.zeros(1, 2, 2, dtype=torch.bool))
    assert empty.size == 1 and not bool(empty.real.any())
    torch.testing.assert_close(empty.unpack(torch.ones(1, 1, 1), torch.zeros(1, 1, 2, 2)), torch.zeros(1, 1, 2, 2))


@pytest.mark.parametrize("spacing", [0.5, 3.0])
def test_neighbours_are_the_nearest_directions(spacing):
    # The Fibonacci shortcut against brute force: every listed neighbour is among the closest (ties aside:
    # within 5 % of the brute force's k-th nearest distance), none is the point itself.
    from torchphong.fit.normal_screen import NEIGHBOURS, neighbours

    v = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    d = hemisphere(spacing, v)[0]
    nb = neighbours(spacing, d.device)
    assert nb.shape == (d.shape[0], NEIGHBOURS)
    assert not bool((nb == torch.arange(d.shape[0])[:, None]).any())
    rows = torch.randperm(d.shape[0], generator=torch.Generator().manual_seed(0))[:500]
    cos = d[rows] @ d.T
    kth = cos.topk(NEIGHBOURS + 1, dim=1).values[:, -1]  # the k-th nearest other direction
    listed = (d[rows][:, None] * d[nb[rows]]).sum(-1)  # (500, NEIGHBOURS)
    far_ok = torch.acos(listed.clamp(-1, 1)) <= 1.05 * torch.acos(kth.clamp(-1, 1))[:, None] + 1e-12
    assert float(far_ok.double().mean()) > 0.98
    # Away from the horizon (where the last ring has neighbours on one side only), all are close.
    inner = d[rows][:, 2] > 0.1
    assert float(torch.rad2deg(torch.acos(listed[inner].clamp(-1, 1))).max()) < 2.0 * spacing
