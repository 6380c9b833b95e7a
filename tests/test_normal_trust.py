"""recover_normals on surfaces and light sets the older tests do not use (tests/stereo_surfaces.py): the global
screen finds every pixel's best basin, and the per-pixel report (trusted, ambiguous, misfit, angle_sigma) tells
the pixels to rely on from the others. Truth from the G-buffers; baselines computed here, plainly."""

from __future__ import annotations

import pytest
import torch
from stereo_surfaces import SURFACES, lambertian_baseline, lit_count, shadowed_case, stereo_case

import torchphong as tp
from torchphong.synthetic import sphere_gbuffer

ALPHAS = (10.0, 50.0, 200.0)


def _errors(normal, truth):
    return torch.rad2deg(torch.acos((normal * truth).sum(1).clamp(-1, 1)))  # (B, H, W)


def _fit(case, **kw):
    return tp.fit.recover_normals(case.images, case.lights, case.view, mask=case.mask, progress=False, **kw)


@pytest.mark.parametrize("k", [4, 6])
@pytest.mark.parametrize("surface", SURFACES)
def test_noise_free_every_pixel_reaches_its_global_optimum(surface, k):
    # Random lights (15-75 degrees elevation) and alpha, seeds the benchmark does not use. Targets of the
    # global screen: over the pixels lit by 3 lights or more, none more than 1 degree off unless marked
    # ambiguous, and those under 0.5 % of the pixels lit by 4 or more; converged means that.
    seed = 10 + 3 * SURFACES.index(surface) + k
    case = stereo_case(surface, 40, k, seed, alpha=ALPHAS[seed % 3])
    r = _fit(case)
    err = _errors(r.normal, case.normal)
    lit3 = (lit_count(case) >= 3)[:, 0] & r.solved[:, 0]
    lit4 = (lit_count(case) >= 4)[:, 0] & r.solved[:, 0]
    ambiguous = r.ambiguous[:, 0]
    assert r.status == "converged", r.message
    assert float(err[lit3 & ~ambiguous].max()) < 1.0, float(err[lit3 & ~ambiguous].max())
    assert int((ambiguous & lit4).sum()) <= 0.005 * int(lit4.sum())
    trusted = r.trusted[:, 0]
    assert float(err[trusted].max()) < 0.1
    assert float(err[lit3].mean()) < 0.05
    # Better than the Lambertian least squares given the true lit set, which the highlights pull off.
    assert float(err[lit3].mean()) < 0.2 * float(_errors(lambertian_baseline(case), case.normal)[lit3].mean())


@pytest.mark.parametrize("seed", [60, 52, 59])
def test_noise_free_narrow_basin_beside_the_polish(seed):
    # Textured sphere, K = 4, alpha (10, 50, 200)[seed % 3]. Seed 60: one pixel (lit by 3) stopped 2 degrees off
    # with a residual of 5e-7 of its signal, under the floor of the fine and leave-one-out screens but far above
    # the view's typical share (about 1e-15): the ring restarts bring it back. Seeds 52 and 59: pixels lit by 3
    # stopped 2-18 degrees off, singly among correct neighbours, some with a cost under the rounding floor of
    # the noise estimate or a share of 1e-9 of their signal; the fit said converged. Their neighbours' normals,
    # as starts, bring them back.
    case = stereo_case("textured-sphere", 64, 4, seed, alpha=ALPHAS[seed % 3])
    r = _fit(case)
    err = _errors(r.normal, case.normal)
    lit3 = (lit_count(case) >= 3)[:, 0] & r.solved[:, 0]
    assert r.status == "converged", r.message
    assert float(err[lit3 & ~r.ambiguous[:, 0]].max()) < 1.0, float(err[lit3 & ~r.ambiguous[:, 0]].max())


def test_neighbour_normals():
    # Each offset's normal where that neighbour is a solved pixel, the pixel's own elsewhere (off the image too).
    from torchphong.fit.normal_recovery import _neighbour_normals

    normal = torch.randn(2, 3, 4, 5, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    pixels = torch.rand(2, 4, 5, generator=torch.Generator().manual_seed(1)) > 0.3
    shifted = _neighbour_normals(normal, pixels)
    offsets = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]
    assert len(shifted) == len(offsets)
    for (dy, dx), got in zip(offsets, shifted):
        for b in range(2):
            for i in range(4):
                for j in range(5):
                    y, x = i + dy, j + dx
                    inside = 0 <= y < 4 and 0 <= x < 5 and bool(pixels[b, y, x])
                    expected = normal[b, :, y, x] if inside else normal[b, :, i, j]
                    assert torch.equal(got[b, :, i, j], expected), ((dy, dx), b, i, j)


@pytest.mark.parametrize("surface", SURFACES)
def test_noise_trusted_pixels(surface):
    # sigma 0.01, K = 8: over the pixels marked trusted, p99 under 5 degrees and none over 10; they are at
    # least 95 % of the pixels lit by 4 lights or more.
    seed = 20 + SURFACES.index(surface)
    case = stereo_case(surface, 48, 8, seed, noise=0.01, alpha=ALPHAS[seed % 3])
    r = _fit(case)
    err = _errors(r.normal, case.normal)
    lit4 = (lit_count(case) >= 4)[:, 0] & r.solved[:, 0]
    trusted = r.trusted[:, 0] & r.solved[:, 0]
    e = err[trusted].double()
    assert float(torch.quantile(e, 0.99)) < 5.0 and float(e.max()) < 10.0, (float(torch.quantile(e, 0.99)),
                                                                            float(e.max()))
    assert int((trusted & lit4).sum()) >= 0.95 * int(lit4.sum()), (int((trusted & lit4).sum()), int(lit4.sum()))
    assert abs(r.noise - 0.01) < 0.002, r.noise  # estimated from the fit


def test_three_coplanar_lights_are_ambiguous():
    # Three lights in the x-z plane, the view in it too: a normal and its mirror image across that plane light
    # every observation alike, so no fit can tell them apart (noise 0.002). The report says so and trusts
    # none of them.
    g = sphere_gbuffer(32, 32)
    angles = torch.deg2rad(torch.tensor([-40.0, 0.0, 40.0]))
    dirs = torch.stack([torch.sin(angles), torch.zeros(3), torch.cos(angles)], -1)[None]
    view = torch.tensor([[0.0, 0.0, 1.0]])
    material = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.3, 20.0)
    images = torch.stack([tp.shade(g.normal, g.position, None, tp.Lights.directional(
        dirs[:, i:i + 1], torch.ones(1, 1, 3), torch.ones(1, 1, 3)), material, view_direction=view, mask=g.mask)
        for i in range(3)], 1)
    images = images + 0.002 * torch.randn(images.shape, generator=torch.Generator().manual_seed(5))
    lights = tp.Lights.directional(dirs, torch.ones(1, 3, 3), torch.ones(1, 3, 3))
    r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False)
    lit3 = (torch.einsum("bchw,bkc->bkhw", g.normal, dirs) > 0).all(1) & r.solved[:, 0]
    off_plane = lit3 & (g.normal[:, 1].abs() > 0.2)
    assert float(r.ambiguous[:, 0][off_plane].double().mean()) > 0.95
    assert not bool((r.trusted[:, 0] & off_plane).any())


def test_misfit_marks_light_the_model_cannot_send():
    # Extra red light on a patch of one image (as light bounced from a red wall would add), 15 times the noise:
    # no normal and k_d explain it (a turn of the normal would brighten every channel in proportion to k_d), so
    # those pixels are marked misfit and not trusted; the rest stay trusted.
    case = stereo_case("textured-sphere", 40, 8, 31, noise=0.01, alpha=50.0)
    patch = torch.zeros(1, 1, 40, 40, dtype=torch.bool)
    patch[..., 12:22, 14:26] = True
    lit = torch.einsum("bchw,kc->bkhw", case.normal, case.directions) > 0.2
    bump = (patch & lit[:, 2:3]).float()
    images = case.images.clone()
    images[:, 2, 0] = images[:, 2, 0] + 0.15 * bump[:, 0]
    r = tp.fit.recover_normals(images, case.lights, case.view, mask=case.mask, progress=False)
    hit = bump[:, 0].bool() & r.solved[:, 0]
    assert float(r.misfit[:, 0][hit].double().mean()) > 0.9
    assert not bool((r.trusted[:, 0] & hit).any())
    lit4 = (lit_count(case) >= 4)[:, 0] & r.solved[:, 0] & ~patch[:, 0]
    assert int((r.trusted[:, 0] & lit4).sum()) >= 0.9 * int(lit4.sum())
    err = _errors(r.normal, case.normal)
    assert float(err[r.trusted[:, 0]].max()) < 10.0


@pytest.mark.parametrize("noise", [0.0, 0.01])
def test_cast_shadows_without_visibility(noise):
    # A ball over a floor under 8 suns, rendered with the shadows tp.gbuffer.visibility casts, fitted without
    # them: no worse than the Lambertian least squares given the true shadows, on mean and p99.
    case, vis = shadowed_case(48, 8, 0, noise=noise)
    r = _fit(case)
    lit3 = (lit_count(case, vis) >= 3)[:, 0] & r.solved[:, 0]
    err = _errors(r.normal, case.normal)[lit3].double()
    base = _errors(lambertian_baseline(case, vis), case.normal)[lit3].double()
    assert float(err.mean()) <= float(base.mean()), (float(err.mean()), float(base.mean()))
    assert float(torch.quantile(err, 0.99)) <= float(torch.quantile(base, 0.99))


def test_report_fields_and_a_given_noise():
    case = stereo_case("bumpy", 24, 6, 40, noise=0.01)
    r = _fit(case)
    b, h, w = 1, 24, 24
    for name in ("trusted", "ambiguous", "misfit", "screen_best"):
        value = getattr(r, name)
        assert value.shape == (b, 1, h, w) and value.dtype == torch.bool, name
        assert not bool((value & ~r.solved).any()), name
    assert r.residual.shape == (b, 1, h, w) and r.residual.dtype == torch.float32
    assert r.angle_sigma.shape == (b, 1, h, w) and bool(torch.isinf(r.angle_sigma[~r.solved]).all())
    assert r.observations.dtype == torch.int64 and int(r.observations.max()) <= 6
    # The residual is the root mean square per value: near the noise on the pixels the model explains.
    assert 0.5 * 0.01 < float(r.residual[r.trusted].median()) < 1.5 * 0.01
    given = tp.fit.recover_normals(case.images, case.lights, case.view, mask=case.mask, progress=False, noise=0.02)
    assert given.noise == pytest.approx(0.02)
    # angle_sigma is linear in the noise level (same normals: same Jacobian).
    ratio = given.angle_sigma[given.solved] / r.angle_sigma[given.solved]
    torch.testing.assert_close(ratio, torch.full_like(ratio, 0.02 / r.noise), rtol=1e-3, atol=0)
    # Over many pixels, the reported sigma covers the error as a 2-D Gaussian would: about 86 % within 2 sigma
    # (here with the error's largest axis, an upper bound).
    err = _errors(r.normal, case.normal)[r.trusted[:, 0]]
    inside = float((err <= 2 * r.angle_sigma[:, 0][r.trusted[:, 0]]).double().mean())
    assert inside > 0.75, inside


def test_steps_zero_reports_without_restarting():
    # With steps=0 the start comes back as it is; the report still screens it, and a pixel left far from its
    # truth is not trusted.
    case = stereo_case("torus", 32, 4, 41, alpha=50.0)
    r = _fit(case, steps=0, polish=0)
    torch.testing.assert_close(r.normal, r.start_normal)
    err = _errors(r.normal, case.normal)
    far = (err > 5) & r.solved[:, 0]
    assert bool(far.any())  # the trimmed Lambertian start is off somewhere: the case tests something
    assert not bool((r.trusted[:, 0] & far).any())
    assert r.status == "max_steps"
