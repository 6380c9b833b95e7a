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


def test_profile_sigma_equals_a_plain_search():
    # angle_sigma and profile_sigma against a plain float64 reference, per pixel: residuals rendered by the
    # independent renderer (tests/reference.py) with k_d solved per channel in closed form, k_s and alpha the
    # fit's; the Gauss-Newton covariance from central differences of those residuals; the ellipses of
    # Mahalanobis radius 3 and 6 it draws about the fitted normal, 720 points each, and the lowest rise over the
    # answer's cost on each, in noise variances; sigma = the largest standard deviation x m* / 3, m* the radius
    # where the rise reaches 9.
    # Pixels with every observation in the loss, so that the reference sees what the fit saw.
    import math

    import numpy as np
    from reference import reference_shade

    case = stereo_case("torus", 20, 8, 42, noise=0.01, alpha=50.0)
    r = _fit(case)
    k = case.images.shape[1]
    keep = r.solved[0, 0] & (r.observations[0, 0] == k) & torch.isfinite(r.profile_sigma[0, 0])
    pixels = keep.nonzero()[:: max(1, int(keep.sum()) // 6)][:6]
    assert len(pixels) >= 4
    ks = r.material.specular.reshape(-1)[:1].item()
    alpha = r.material.shininess.reshape(-1)[0].item()
    variance = r.noise ** 2
    ones = torch.ones(1, 1, 3, dtype=torch.float64)

    def residuals(normals: np.ndarray, y: int, x: int) -> np.ndarray:
        # normals (N, 3) -> (N, 3 K) residuals with k_d solved, over the K observations of pixel (y, x).
        n = torch.from_numpy(normals.T.copy())[None, :, None, :]  # (1, 3, 1, N)
        d, sp = [], []
        for j in range(k):
            light = tp.Lights.directional(case.directions[None, j:j + 1].double(), ones, ones)
            for out, material in ((d, tp.Material(0.0, 1.0, 0.0, alpha)), (sp, tp.Material(0.0, 0.0, 1.0, alpha))):
                out.append(reference_shade(n, torch.zeros_like(n), None, light, material,
                                           view_direction=case.view.double())[0, 0, 0])
        d, sp = np.stack(d), np.stack(sp)  # (K, N)
        rows = []
        for c in range(3):
            rest = case.images[0, :, c, y, x].double().numpy()[:, None] - ks * sp
            kd = np.clip((rest * d).sum(0) / np.maximum((d * d).sum(0), 1e-300), 0, None)
            rows.append(rest - kd * d)
        return np.concatenate(rows, 0).T

    def turned(n0, t1, t2, u, v):
        delta = u * t1 + v * t2
        angle = np.linalg.norm(delta, axis=-1, keepdims=True)
        return np.cos(angle) * n0 + np.sin(angle) * delta / np.maximum(angle, 1e-300)

    for y, x in pixels.tolist():
        n0 = r.normal[0, :, y, x].double().numpy()
        n0 = n0 / np.linalg.norm(n0)
        t1 = np.cross(n0, [1.0, 0.0, 0.0] if abs(n0[0]) < 0.9 else [0.0, 1.0, 0.0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n0, t1)
        h = 1e-6
        steps = np.array([[h, 0], [-h, 0], [0, h], [0, -h]])
        res = residuals(turned(n0, t1, t2, steps[:, :1], steps[:, 1:]), y, x)
        jacobian = np.stack([(res[0] - res[1]) / (2 * h), (res[2] - res[3]) / (2 * h)], 1)  # (3K, 2)
        covariance = variance * np.linalg.inv(jacobian.T @ jacobian)
        values, vectors = np.linalg.eigh(covariance)
        sigma_max = math.sqrt(values[1])
        assert math.degrees(sigma_max) == pytest.approx(float(r.angle_sigma[0, 0, y, x]), rel=0.02)
        own = (residuals(n0[None], y, x) ** 2).sum()
        roots = []
        phi = np.linspace(0, 2 * np.pi, 720, endpoint=False)[:, None]
        for m in (3.0, 6.0):
            uv = m * (np.cos(phi) * math.sqrt(values[1]) * vectors[:, 1] + np.sin(phi) * math.sqrt(values[0])
                      * vectors[:, 0])
            rise = ((residuals(turned(n0, t1, t2, uv[:, :1], uv[:, 1:]), y, x) ** 2).sum(1).min() - own) / variance
            roots.append(math.sqrt(max(rise, 0.0)))
        # The radius where sqrt(rise) reaches 3, the linear model's on the first ellipse.
        if roots[0] >= 3:
            crossing = 3 * 3 / roots[0]
        elif roots[1] >= 3:
            crossing = 3 + 3 * (3 - roots[0]) / (roots[1] - roots[0])
        else:
            crossing = 6.0 if roots[1] > 0 else math.inf
        expected = sigma_max * crossing / 3
        got = math.radians(float(r.profile_sigma[0, 0, y, x]))
        assert got == pytest.approx(expected, rel=0.03), (y, x, got, expected)


def test_profile_sigma_in_chunks(monkeypatch):
    # The profile in chunks of pixels (one pixel, 37, all at once) gives the same sigmas, to rounding.
    import torchphong.fit.normal_trust as trust

    calls = []
    plain = trust.profile_sigma

    def spy(*args, **kwargs):
        calls.append(args)
        return plain(*args, **kwargs)

    monkeypatch.setattr(trust, "profile_sigma", spy)
    case = stereo_case("torus", 16, 6, 43, noise=0.01, alpha=50.0)
    _fit(case)
    args = calls[-1]
    whole = plain(*args)
    assert bool(torch.isfinite(whole).any())
    per_pixel = args[0].k_images * trust._PROFILE_AZIMUTHS
    for values in (per_pixel, 37 * per_pixel):
        torch.testing.assert_close(plain(*args, chunk_values=values), whole, rtol=1e-12, atol=0)


def test_profile_sigma_bounds_a_long_valley():
    # Torus, K = 8, alpha 10, noise 0.01, light seed 3 at 48x48: with lights close together, pixels lie in long,
    # curved valleys of the cost, where the Gauss-Newton angle_sigma (about 1.4 degrees) missed an error of 26
    # degrees (18 of its sigmas), and the pixel was trusted. Now no trusted pixel is off by more than 5 of its
    # larger sigma, and 2 of them cover the trusted pixels as they would a 2-D Gaussian's errors, or better.
    case = stereo_case("torus", 48, 8, 3, noise=0.01, alpha=10.0)
    r = _fit(case)
    err = _errors(r.normal, case.normal)[:, None]
    trusted = r.trusted
    sigma = torch.maximum(r.angle_sigma, r.profile_sigma)[trusted]
    assert float((err[trusted] / sigma).max()) < 5.0
    assert float((err[trusted] <= 2 * sigma).double().mean()) > 0.86
    assert bool((r.profile_sigma[r.solved] >= 0).all())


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
