"""The standard errors of tp.fit (``fit.uncertainty``, ``fit.residual_variance``, ``fit.determined``):

- the residual variance ``s^2 = RSS / (n - p)`` against the known noise variance of a per-pixel fit (where p is a
  quarter of n, so ``RSS / n`` would be 25 % low), and the whole covariance against ``scipy.optimize.curve_fit``
  on a linear case;
- calibration: over 100 noise draws, the fitted values lie within 2 sigma of the truth about 95 % of the time;
- near-singular designs: directions whose eigenvalue is tiny next to the largest are undetermined;
- the tables' layout, the per-pixel maps, and the errors against the truth on the default scene.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from fitting_cases import AMBIENT, CAMERA, fit, fit_scene, four_lights, scene_truth, sphere_scene
from scipy.optimize import curve_fit
from scipy.stats import binom, chi2

import torchphong as tp
from torchphong.fit.uncertainty import _invert

NOISE = 0.02
COVERAGE_2SIGMA = math.erf(2 / math.sqrt(2))  # 0.9545 for a normal error


def _band(p: float, n: int, tail: float = 5e-4) -> tuple[float, float]:
    """The fraction of ``n`` independent trials of probability ``p`` that holds with probability 1 - 2 tail."""
    return float(binom.ppf(tail, n, p)) / n, float(binom.ppf(1 - tail, n, p)) / n


class TestResidualVariance:
    def test_per_pixel_noise(self):
        # 4 single-light images, k_d fitted per pixel: 3 parameters for each pixel's 12 values (fewer where a
        # light does not reach), so RSS / (n - p) is the noise variance and RSS / n is about 25 % low.
        g, lights, true, clean = sphere_scene(16, lights=four_lights(per_image=True))
        noisy = clean + NOISE * torch.randn(clean.shape, generator=torch.Generator().manual_seed(7))
        r = fit(noisy, g, lights, groups="pixel", fixed={"ambient": true.ambient, "specular": true.specular,
                                                         "shininess": 35.0}, steps=10)
        values = int(g.mask.sum()) * 4 * 3
        dof = values - int(g.mask.sum()) * 3
        # s^2 (n - p) / sigma^2 is chi-square with n - p degrees of freedom: its 99.9 % interval.
        low, high = (chi2.ppf(q, dof) / dof for q in (5e-4, 1 - 5e-4))
        assert low * NOISE ** 2 <= r.residual_variance <= high * NOISE ** 2, (r.residual_variance, low, high)
        # The errors of the lit pixels' k_d, each pixel its own fit, are covered at 2 sigma as a normal's.
        lit = r.lit.any(0).reshape(-1, 1).expand(-1, 3)
        assert torch.isfinite(r.uncertainty["diffuse"][lit]).all()
        z = (r.tables["diffuse"].double() - torch.as_tensor(true.diffuse).double()) / r.uncertainty["diffuse"]
        coverage, trials = float((z[lit].abs() <= 2).double().mean()), int(lit.sum())
        low, high = _band(COVERAGE_2SIGMA, trials)
        assert trials > 300 and low <= coverage <= high, (coverage, trials, low, high)

    def test_linear_case_equals_curve_fit(self):
        # k_a and k_d with k_s = 0: the image is linear in the 6 constants, and curve_fit's covariance (scaled
        # by RSS / (n - 6), absolute_sigma=False) is the reference. A 6x6 sphere keeps n small (n - p is 7 %
        # below n), so that s^2 with n alone would differ by far more than the tolerance.
        f64 = torch.float64
        true = tp.Material(torch.tensor([0.3, 0.25, 0.2], dtype=f64), torch.tensor([0.7, 0.4, 0.2], dtype=f64),
                           0.0, 10.0)
        g, lights, _, clean = sphere_scene(6, dtype=f64, material=true)
        noisy = clean + NOISE * torch.randn(clean.shape, generator=torch.Generator().manual_seed(3), dtype=f64)
        r = fit(noisy, g, lights, fixed={"specular": 0.0, "shininess": 10.0}, steps=20)
        # The design written from the model: ambient I_a, and sum over the directional lights of I_d max(N.L, 0).
        mask = g.mask[0, 0].numpy()
        normal = g.normal[0].numpy()[:, mask]  # (3, n)
        dirs = lights.position[0, :, :3].numpy()
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        shade = np.einsum("lc,ln->cn", lights.diffuse[0].numpy(), np.maximum(dirs @ normal, 0.0))
        ambient = AMBIENT.double().numpy()[:, None].repeat(shade.shape[1], 1)
        observed = noisy[0].numpy()[:, mask]  # (3, n)

        def model(_, ka_r, ka_g, ka_b, kd_r, kd_g, kd_b):
            return (np.array([ka_r, ka_g, ka_b])[:, None] * ambient
                    + np.array([kd_r, kd_g, kd_b])[:, None] * shade).ravel()

        popt, pcov = curve_fit(model, None, observed.ravel(), p0=np.full(6, 0.3))
        fitted = np.concatenate([r.tables["ambient"][0].numpy(), r.tables["diffuse"][0].numpy()])
        sigma = np.concatenate([r.uncertainty["ambient"][0].numpy(), r.uncertainty["diffuse"][0].numpy()])
        np.testing.assert_allclose(fitted, popt, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(sigma, np.sqrt(np.diag(pcov)), rtol=1e-4)
        rss = float(((model(None, *popt) - observed.ravel()) ** 2).sum())
        assert r.residual_variance == pytest.approx(rss / (observed.size - 6), rel=1e-4)



class TestCalibration:
    SEEDS = 100

    def test_coverage_over_noise_draws(self):
        # The global sphere fit under 100 noise draws: 100 copies of the sphere's G-buffer side by side in one
        # image, each its own material id, are 100 independent fits in one call (blocks of their own; s^2
        # pooled over them), and one image keeps the tiles large. A normal error lies within 2 sigma with
        # probability 0.9545; the band below holds for 0.9545 with probability 0.999 (binomial): [0.91, 0.99]
        # for the 300 k_a and k_d values, [0.87, 1] for the 100 alphas. A sigma 20 % low (coverage 0.89) or
        # 35 % high (0.9955) leaves it. k_s is left out: its three channels share alpha's error, so they are
        # not independent trials.
        g, lights, true, _ = sphere_scene(12)
        side, n, size = 10, self.SEEDS, g.normal.shape[-1]
        normal, position, mask = (t.repeat(1, 1, side, side) for t in (g.normal, g.position, g.mask))
        clean = tp.shade(normal, position, CAMERA, lights, true, ambient_light=AMBIENT, mask=mask)
        observed = clean + NOISE * torch.randn(clean.shape, generator=torch.Generator().manual_seed(0))
        copy = torch.arange(side).repeat_interleave(size)
        ids = (copy[:, None] * side + copy[None, :])[None, None]
        r = tp.fit.fit_material(observed, normal, position, CAMERA, lights, ambient_light=AMBIENT, mask=mask,
                                groups=ids, progress=False, steps=20)
        assert r.status == "converged" and r.tables["diffuse"].shape == (n, 3)
        for q in ("ambient", "diffuse", "shininess"):
            truth = torch.as_tensor(getattr(true, q)).double().flatten()
            z = (r.tables[q].double() - truth) / r.uncertainty[q].double()
            coverage = float((z.abs() <= 2).double().mean())
            low, high = _band(COVERAGE_2SIGMA, z.numel())
            assert low <= coverage <= high, (q, coverage, low, high)


    def test_coverage_without_a_mask(self):
        # The same 100 fits without a mask, the background exactly 0 and no ambient light: the background
        # pixels' predictions depend on no parameter, so they must add no degree of freedom (counted, they
        # made s^2, and sigma, too small: 2-sigma coverage fell to 0.80). k_a is unseen without ambient light.
        g, lights, true, _ = sphere_scene(12)
        side, n, size = 10, self.SEEDS, g.normal.shape[-1]
        normal, position, mask = (t.repeat(1, 1, side, side) for t in (g.normal, g.position, g.mask))
        clean = tp.shade(normal, position, CAMERA, lights, true, mask=mask)
        noise = NOISE * torch.randn(clean.shape, generator=torch.Generator().manual_seed(1))
        observed = clean + noise * mask  # the background exactly 0
        copy = torch.arange(side).repeat_interleave(size)
        ids = (copy[:, None] * side + copy[None, :])[None, None]
        r = tp.fit.fit_material(observed, normal, position, CAMERA, lights, groups=ids, progress=False, steps=20)
        assert r.status == "converged" and not bool(r.determined["ambient"].any())
        foreground = float(mask.sum()) * 3
        # s^2 estimates the noise variance over the foreground: within the chi-square band of its n - p values.
        dof = foreground - 3 * n * 3 - n  # k_d and k_s per channel, alpha per copy (k_a unseen: no column)
        low, high = chi2.ppf([5e-4, 1 - 5e-4], dof) / dof
        assert low <= r.residual_variance / NOISE ** 2 <= high, (r.residual_variance / NOISE ** 2, low, high)
        for q in ("diffuse", "shininess"):
            truth = torch.as_tensor(getattr(true, q)).double().flatten()
            z = (r.tables[q].double() - truth) / r.uncertainty[q].double()
            coverage = float((z.abs() <= 2).double().mean())
            low, high = _band(COVERAGE_2SIGMA, z.numel())
            assert low <= coverage <= high, (q, coverage, low, high)


class TestNotConverged:
    def test_nothing_determined_after_a_fit_that_stopped_short(self):
        # Adam from a constant start, stopped after 100 steps: the values are where it stopped, not an optimum
        # (k_d's blue 0.22 for 0.2), so none is determined however small its sigma (counted by sigma alone, k_d's
        # red and green, k_s and alpha were); the same problem fitted to convergence is.
        g, lights, true, image = sphere_scene(24, noise=0.005, seed=3)
        kw = dict(ambient_light=AMBIENT, mask=g.mask, progress=False)
        short = tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, init="constant", optimizer="adam",
                                    steps=100, **kw)
        assert short.status == "max_steps"
        assert not any(bool(d.any()) for d in short.determined.values())
        assert all(torch.isfinite(s).all() for q, s in short.uncertainty.items() if q != "emission")
        assert "the fit did not converge (status 'max_steps')" in str(short)
        done = tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, **kw)
        assert done.status == "converged" and bool(done.determined["diffuse"].all())


class TestNearSingular:
    def test_invert_nearly_collinear_pair(self):
        # Eigenvalues 2 and 5e-13: the weak one is 2.5e-13 of the largest, below CONDITION_LIMIT, so both
        # parameters (each half of that direction) are not determined; their variance would be 1e12.
        h = torch.tensor([[[1.0, 1.0], [1.0, 1.0 + 1e-12]]], dtype=torch.float64)
        var, flat = _invert(h)
        assert flat.tolist() == [[True, True]]
        assert torch.isfinite(var).all()
        # A well-conditioned pair stays determined, with the inverse's diagonal as its variance.
        var, flat = _invert(torch.tensor([[[2.0, 1.0], [1.0, 2.0]]], dtype=torch.float64))
        assert flat.tolist() == [[False, False]]
        torch.testing.assert_close(var, torch.tensor([[2 / 3, 2 / 3]], dtype=torch.float64))

    def test_plane_under_a_distant_point_light(self):
        # A plane lit at 45 degrees by a point light 3e4 away: N.L varies by 1e-4 over it, so k_d's column of J
        # is nearly k_a's and the images cannot tell them apart: the scaled J^T J's weakest eigenvalue is 6e-11
        # of its largest, positive (not rounded to 0 or below, as it is with the light straight above). Both
        # must be reported undetermined (sigma inf), not with sigma from the inverse of that eigenvalue.
        f64 = torch.float64
        h = w = 8
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h, dtype=f64), torch.linspace(-1, 1, w, dtype=f64),
                                indexing="ij")
        position = torch.stack([xs, ys, torch.full_like(xs, -3.0)])[None]
        normal = torch.zeros_like(position)
        normal[:, 2] = 1.0
        mask = torch.ones(1, 1, h, w, dtype=torch.bool)
        far = 3e4 / 2 ** 0.5
        lights = tp.Lights.point(torch.tensor([[[far, 0.0, far]]], dtype=f64), torch.ones(1, 1, 3, dtype=f64),
                                 torch.ones(1, 1, 3, dtype=f64))
        true = tp.Material(torch.tensor([0.3, 0.25, 0.2], dtype=f64), torch.tensor([0.6, 0.5, 0.4], dtype=f64),
                           0.0, 10.0)
        camera, ambient = CAMERA.double(), AMBIENT.double()
        clean = tp.shade(normal, position, camera, lights, true, ambient_light=ambient, mask=mask)
        noisy = clean + 0.01 * torch.randn(clean.shape, generator=torch.Generator().manual_seed(5), dtype=f64)
        r = tp.fit.fit_material(noisy, normal, position, camera, lights, ambient_light=ambient, mask=mask,
                                fixed={"specular": 0.0, "shininess": 10.0}, progress=False, steps=10)
        for q in ("ambient", "diffuse"):
            assert not r.determined[q].any(), (q, r.uncertainty[q])
            assert torch.isinf(r.uncertainty[q]).all(), (q, r.uncertainty[q])


def default_scene_fit(size, noise, seed):
    sc = tp.scene.default_scene(*size)
    g = sc.gbuffer
    clean = sc.render()
    gen = torch.Generator().manual_seed(seed)
    observed = torch.where(g.mask, clean + noise * torch.randn(clean.shape, generator=gen), clean)
    r = fit_scene(sc, observed)
    return r, scene_truth(sc, r)


class TestUncertainty:
    def test_layout_and_held_quantities(self):
        g, lights, true, image = sphere_scene(24, noise=0.01)
        r = fit(image, g, lights, fixed={"ambient": 0.15}, steps=5)
        for q in tp.fit.material_fit.QUANTITIES:
            assert r.uncertainty[q].shape == r.tables[q].shape and r.determined[q].shape == r.tables[q].shape
        assert (r.uncertainty["ambient"] == 0).all() and r.determined["ambient"].all()  # given: known
        assert r.determined["diffuse"].all() and (r.uncertainty["diffuse"] > 0).all()
        r = tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, mask=g.mask, progress=False, steps=5)
        assert torch.isinf(r.uncertainty["ambient"]).all() and not r.determined["ambient"].any()  # no ambient
        assert "+-" in str(r) and " ?" in str(r) and str(r).startswith(repr(r))

    def test_per_pixel_maps(self):
        g, lights, true, image = sphere_scene(16, lights=four_lights(per_image=True))
        r = fit(image, g, lights, groups="pixel", fixed={"ambient": true.ambient, "specular": true.specular,
                                                         "shininess": 35.0}, steps=5)
        pixels = 16 * 16
        assert r.uncertainty["diffuse"].shape == (pixels, 3) and r.determined["diffuse"].shape == (pixels, 3)
        lit = r.lit.any(0).flatten()
        # Lit pixels seen in 4 images pin k_d down; background pixels (no data) never count as determined.
        assert r.determined["diffuse"][lit].float().mean() > 0.9 and not r.determined["diffuse"][~lit].any()

    def test_calibration_noisy_default_scene(self):
        pytest.importorskip("trimesh")
        count = 0
        for seed in range(3):
            r, truth = default_scene_fit((48, 64), 0.01, seed)
            for q in truth:
                ok, error = r.determined[q], (r.tables[q].double() - truth[q]).abs()
                z = error / r.uncertainty[q].double()
                assert (z[ok] < 4).all(), (seed, q, z)  # measured max 3.2 sigma over 3 seeds at 128 x 128
                assert (error[ok] <= 0.1 * truth[q][ok]).all(), (seed, q)
                count += int(ok.sum())
        assert count >= 30  # most k_d, k_a and the red sphere's highlight are determined

    def test_noise_free_default_scene(self):
        pytest.importorskip("trimesh")
        r, truth = default_scene_fit((64, 64), 0.0, 0)
        for q in truth:
            ok, error = r.determined[q], (r.tables[q].double() - truth[q]).abs()
            bound = 0.01 * truth[q] if q == "shininess" else torch.full_like(error, 1e-3)
            assert (error[ok] <= bound[ok]).all(), q
        # The blue box's k_s stops near 0.375 for 0.4 at a loss of 1e-15: reported, but not as determined.
        assert not r.determined["specular"][2].any() and (r.tables["specular"][2] - 0.4).abs().max() > 5e-3
        assert r.status == "converged"  # about the optimisation only
