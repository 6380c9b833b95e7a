"""Tests of tp.fit: the closed-form start, material fitting, normal recovery, results, checkpoints and the CLI.

Most data are rendered by torchphong itself from known materials; the accuracy targets of the issue are checked
on small images (the benchmark reports them at 128x128 with iterations and seconds). The tests named
``*_reference_*`` fit images rendered by the independent float64 reference of tests/reference.py instead, so that
an error in the shading layer, shared by the data and the model fitted to them, cannot cancel out.
"""

from __future__ import annotations

import dataclasses
import math
import os
import types
import warnings

import numpy as np
import pytest
import torch
from PIL import Image
from reference import reference_shade
from scipy.optimize import nnls as scipy_nnls

import torchphong as tp
from torchphong.fit.least_squares import _solve_small, nnls_small
from torchphong.fit.losses import pixel_loss
from torchphong.synthetic import sphere_gbuffer

CAMERA = torch.zeros(3)
LIGHT_DIRS = ((1.0, 1.0, 1.0), (-1.0, 0.5, 1.0), (0.3, -1.0, 1.0), (-0.5, -0.6, 1.5))
LIGHT_COLOURS = ((1.0, 0.9, 0.8), (0.5, 0.5, 0.6), (0.4, 0.4, 0.4), (0.3, 0.35, 0.3))
AMBIENT = torch.tensor([0.3, 0.3, 0.3])


def four_lights(dtype=torch.float32, per_image=False) -> tp.Lights:
    """The issue's 4 lights: directional, coloured. ``per_image``: 4 light sets of one light each (B = 4)."""
    d = torch.tensor([LIGHT_DIRS], dtype=dtype)
    c = torch.tensor([LIGHT_COLOURS], dtype=dtype)
    if per_image:
        d, c = d.transpose(0, 1), c.transpose(0, 1)
    return tp.Lights.directional(d, c, torch.ones_like(c))


def sphere_scene(size=64, dtype=torch.float32, material=None, lights=None, noise=0.0, seed=0):
    g = sphere_gbuffer(size, size, dtype=dtype)
    lights = four_lights(dtype) if lights is None else lights
    material = material or tp.Material(torch.tensor([0.15, 0.1, 0.05], dtype=dtype),
                                       torch.tensor([0.7, 0.4, 0.2], dtype=dtype),
                                       torch.tensor([0.3, 0.35, 0.4], dtype=dtype), 35.0)
    image = tp.shade(g.normal, g.position, CAMERA.to(dtype), lights, material, ambient_light=AMBIENT.to(dtype),
                     mask=g.mask)
    if noise:
        gen = torch.Generator().manual_seed(seed)
        image = image + noise * torch.randn(image.shape, generator=gen, dtype=dtype)
    return g, lights, material, image


def three_spheres(size=64, dtype=torch.float32):
    g = sphere_gbuffer(size, size, centers=((-1.2, -0.4, -4.5), (1.2, -0.4, -4.5), (0.0, 1.1, -5.0)),
                       radii=(0.9, 0.9, 0.8), dtype=dtype)
    ka = torch.tensor([[0.1, 0.05, 0.05], [0.05, 0.1, 0.2], [0.2, 0.2, 0.2]], dtype=dtype)
    kd = torch.tensor([[0.8, 0.1, 0.1], [0.1, 0.3, 0.8], [0.5, 0.5, 0.5]], dtype=dtype)
    ks = torch.tensor([[0.6, 0.6, 0.6], [0.2, 0.2, 0.3], [0.4, 0.3, 0.3]], dtype=dtype)
    alpha = torch.tensor([60.0, 8.0, 20.0], dtype=dtype)
    ids = g.material_id.clamp_min(0)[:, 0]
    material = tp.Material(ka[ids].permute(0, 3, 1, 2), kd[ids].permute(0, 3, 1, 2), ks[ids].permute(0, 3, 1, 2),
                           alpha[ids][:, None])
    lights = four_lights(dtype)
    image = tp.shade(g.normal, g.position, CAMERA.to(dtype), lights, material, ambient_light=AMBIENT.to(dtype),
                     mask=g.mask)
    return g, lights, (ka, kd, ks, alpha), image


def fit(image, g, lights, **kw):
    kw.setdefault("progress", False)
    return tp.fit.fit_material(image, g.normal, g.position, CAMERA.to(image.dtype), lights,
                               ambient_light=AMBIENT.to(image.dtype), mask=g.mask, **kw)


def reference_image(g, lights, material, **kw) -> torch.Tensor:
    """``tests/reference.py``'s float64 render of the sphere scene (camera at the origin, ambient), as float32."""
    return torch.from_numpy(reference_shade(g.normal, g.position, CAMERA.double(), lights, material,
                                            ambient_light=AMBIENT.double(), mask=g.mask, **kw)).float()


def as3(v):
    return torch.as_tensor(v).flatten().expand(3) if torch.as_tensor(v).numel() == 1 else torch.as_tensor(v).flatten()


# ---------------------------------------------------------------------------------------------- closed form
class TestLeastSquares:
    def test_unit_nnls_matches_scipy(self):
        gen = torch.Generator().manual_seed(0)
        for k in (1, 2, 3):
            a = torch.randn(40, 12, k, generator=gen, dtype=torch.float64)
            b = torch.randn(40, 12, generator=gen, dtype=torch.float64)
            x = nnls_small(a.transpose(1, 2) @ a, (a.transpose(1, 2) @ b[..., None])[..., 0])
            ref = torch.stack([torch.from_numpy(scipy_nnls(a[i].numpy(), b[i].numpy())[0]) for i in range(40)])
            torch.testing.assert_close(x, ref, atol=1e-9, rtol=1e-7)

    def test_unit_solve_small(self):
        gen = torch.Generator().manual_seed(1)
        for k in (1, 2, 3):
            m = torch.randn(7, k, k, generator=gen, dtype=torch.float64)
            a = m @ m.transpose(1, 2) + 0.1 * torch.eye(k, dtype=torch.float64)
            b = torch.randn(7, k, generator=gen, dtype=torch.float64)
            torch.testing.assert_close(_solve_small(a, b), torch.linalg.solve(a, b))

    def test_zero_column_gives_zero(self):
        g = torch.tensor([[1.0, 0.0], [0.0, 0.0]], dtype=torch.float64)
        torch.testing.assert_close(nnls_small(g, torch.tensor([0.5, 0.0], dtype=torch.float64)),
                                   torch.tensor([0.5, 0.0], dtype=torch.float64))


# ---------------------------------------------------------------------------------------------- fit_material
class TestFitMaterial:
    def test_smoke(self, monkeypatch):
        # A clock of the fit modules' own that only moves in the callback, 10 s per iteration: the reported
        # seconds must be the differences of its readings over the whole fit, whatever the real clock does.
        clock = {"now": 1000.0}
        fake_time = types.SimpleNamespace(perf_counter=lambda: clock["now"])
        monkeypatch.setattr(tp.fit.material_fit, "time", fake_time)
        monkeypatch.setattr(tp.fit.optimization, "time", fake_time)

        def tick(*_):
            clock["now"] += 10.0

        g, lights, true, image = sphere_scene(24, noise=0.01)
        r = fit(image, g, lights, steps=2, tol=0.0, callback=tick)
        assert isinstance(r, tp.fit.MaterialFit)
        assert r.init == "least-squares" and r.optimizer == "lbfgs" and r.groups == "global"
        assert r.material.diffuse.shape == (1, 3, 1, 1) and r.material.shininess.shape == (1, 1, 1, 1)
        assert len(r.materials) == 1 and r.iterations == 2 and r.status == "max_steps"
        assert r.seconds == 20.0 and r.init_seconds == 0.0
        assert repr(r) == ("MaterialFit(groups='global', init='least-squares', optimizer='lbfgs', iterations=2, "
                           f"final_loss={r.final_loss:.3e}, seconds=20.00, status='max_steps')")
        # The fit explains the noisy image down to the noise (sigma^2 = 1e-4) and the table is the material.
        assert r.final_loss <= r.loss_history[0] and r.final_loss == pytest.approx(1e-4, rel=0.1)
        torch.testing.assert_close(r.material.diffuse.flatten(), r.tables["diffuse"][0])
        assert (as3(r.materials[0].diffuse) - true.diffuse).abs().max() < 0.01

    def test_global_noise_free_target(self):
        # Issue target: every k within 1e-3 absolute, alpha within 1% (128x128, 4 lights). Checked far tighter:
        # measured k within 1.3e-6, alpha within 6.3e-6 (relative), loss 3.9e-14.
        g, lights, true, image = sphere_scene(128)
        r = fit(image, g, lights)
        for q in ("ambient", "diffuse", "specular"):
            assert (as3(getattr(r.materials[0], q)) - as3(getattr(true, q))).abs().max() < 1e-5, q
        assert abs(r.materials[0].shininess - 35.0) / 35.0 < 5e-5
        assert r.final_loss < 1e-12

    def test_global_noise_target(self):
        # sigma = 0.01 on [0, 1] images: the target is k within 2e-2, alpha within 5%; measured (seed 3)
        # k within 1.25e-3, alpha within 0.19%, loss 9.86e-5.
        g, lights, true, image = sphere_scene(128, noise=0.01, seed=3)
        r = fit(image, g, lights)
        for q in ("ambient", "diffuse", "specular"):
            assert (as3(getattr(r.materials[0], q)) - as3(getattr(true, q))).abs().max() < 5e-3, q
        assert abs(r.materials[0].shininess - 35.0) / 35.0 < 0.01
        assert r.final_loss == pytest.approx(1e-4, rel=0.05)  # the noise variance: no over- or under-fitting

    @pytest.mark.parametrize("model", ["phong", "blinn-phong"])
    def test_reference_rendered_target(self, model):
        # The image is the independent reference's (float64 per pixel, R and H formed explicitly), so a wrong
        # reflection or half vector in tp.shade makes the fitted model differ from the data: no exact fit then.
        g = sphere_gbuffer(24, 24)
        lights = four_lights()
        true = tp.Material(torch.tensor([0.15, 0.1, 0.05]), torch.tensor([0.7, 0.4, 0.2]),
                           torch.tensor([0.3, 0.35, 0.4]), 35.0)
        image = reference_image(g, lights, true, model=model)
        r = fit(image, g, lights, model=model)
        for q in ("ambient", "diffuse", "specular"):
            err = (as3(getattr(r.materials[0], q)) - as3(getattr(true, q))).abs().max()
            assert err < 1e-5, (q, float(err))  # measured <= 1.1e-6 (phong), 3.6e-6 (blinn-phong)
        assert abs(r.materials[0].shininess - 35.0) / 35.0 < 5e-5  # measured 6.3e-6
        assert r.final_loss < 1e-11  # measured 1.5e-13

    def test_refinement_returns_from_a_perturbed_start(self):
        # Start the refinement away from the closed-form solution (k_a, k_d x 1.3, k_s x 0.7, alpha x 0.6): L-BFGS
        # must walk back to the truth, not stop where the line search first fails (see _make_optimizer).
        g, lights, true, image = sphere_scene(24)
        closed = fit(image, g, lights, steps=0).material
        start = tp.Material(closed.ambient * 1.3, closed.diffuse * 1.3, closed.specular * 0.7, closed.shininess * 0.6)
        # 300 steps: float32 L-BFGS takes 95 to 105 iterations from here, depending on rounding in the shading.
        r = fit(image, g, lights, init=start, optimizer="lbfgs", steps=300)
        assert r.init == "given" and r.status == "converged"
        torch.testing.assert_close(r.init_material.diffuse, closed.diffuse * 1.3)
        assert r.loss_history[0] > 1e-2
        for q in ("ambient", "diffuse", "specular"):
            err = (as3(getattr(r.materials[0], q)) - as3(getattr(true, q))).abs().max()
            # measured 1.8e-5 and 7.1e-5 (k_a) on two float32 trajectories; 2.9e-2 when the line search stalls
            assert err < 3e-4, (q, float(err))
        assert abs(r.materials[0].shininess - 35.0) / 35.0 < 3e-4  # measured 3.9e-6 and 7.8e-5
        assert r.final_loss < 1e-10  # measured 5e-13 and 2.7e-11; 1.5e-6 when the line search stalls

    def test_per_id_target(self):
        g, lights, (ka, kd, ks, alpha), image = three_spheres(64)
        r = fit(image, g, lights, groups=g.material_id)
        assert r.groups == "ids" and len(r.materials) == 3
        for i, m in enumerate(r.materials):
            for q, t in (("ambient", ka), ("diffuse", kd), ("specular", ks)):
                assert (as3(getattr(m, q)) - t[i]).abs().max() < 2e-5, (i, q)  # measured <= 4.6e-6
            assert abs(m.shininess - float(alpha[i])) / float(alpha[i]) < 1e-4  # measured <= 2.1e-5
        # The maps put each id's values on its pixels and 0 outside every group.
        inside = g.material_id[0, 0] == 1
        torch.testing.assert_close(r.material.diffuse[0, :, inside].mean(1), kd[1], atol=1e-5, rtol=0)
        assert float(r.material.diffuse[0, :, ~g.mask[0, 0]].abs().max()) == 0

    def test_per_pixel_diffuse_target(self):
        # One view under 4 single-light images: per-pixel k_d, the rest shared (measured: k_d within 2.7e-6 on lit
        # pixels, k_s 2.7e-6, alpha 4.3e-4).
        gen = torch.Generator().manual_seed(0)
        texture = 0.2 + 0.6 * torch.rand(1, 3, 48, 48, generator=gen)
        g = sphere_gbuffer(48, 48)
        lights = four_lights(per_image=True)
        true = tp.Material(0.1, texture, 0.4, 30.0)
        images = tp.shade(g.normal, g.position, CAMERA, lights, true, ambient_light=AMBIENT, mask=g.mask)
        r = fit(images, g, lights, groups="pixel", shared=("ambient", "specular", "shininess"))
        lit = r.lit.any(0, keepdim=True).expand(1, 3, 48, 48)
        assert lit.sum() > 0.5 * g.mask.sum() * 3
        assert float((r.material.diffuse - texture).abs()[lit].max()) < 1e-5
        assert float((r.tables["specular"] - 0.4).abs().max()) < 1e-5
        assert abs(float(r.tables["shininess"]) - 30.0) < 2e-3

    def test_per_pixel_single_image_with_fixed(self):
        gen = torch.Generator().manual_seed(1)
        texture = 0.2 + 0.6 * torch.rand(1, 3, 32, 32, generator=gen)
        g, lights, _, image = sphere_scene(32, material=tp.Material(0.1, texture, 0.4, 30.0))
        r = fit(image, g, lights, groups="pixel", fixed={"ambient": 0.1, "specular": 0.4, "shininess": 30.0})
        lit = r.lit.expand(1, 3, 32, 32)
        assert float((r.material.diffuse - texture).abs()[lit].max()) < 1e-6  # measured 1.2e-7
        assert float(r.material.specular.flatten()[0]) == pytest.approx(0.4)

    def test_models(self):
        for model in ("blinn-phong", "phong-fast"):
            g = sphere_gbuffer(32, 32)
            lights = four_lights()
            true = tp.Material(0.1, torch.tensor([0.6, 0.5, 0.3]), 0.5, 40.0)
            image = tp.shade(g.normal, g.position, CAMERA, lights, true, ambient_light=AMBIENT, mask=g.mask,
                             model=model)
            r = fit(image, g, lights, model=model)
            # measured: k_d within 1.8e-6, alpha within 3.5e-4 (both models)
            assert (as3(r.materials[0].diffuse) - true.diffuse).abs().max() < 1e-5, model
            assert abs(r.materials[0].shininess - 40.0) < 2e-3, model

    def test_closed_form_start_beats_a_guess(self):
        g, lights, true, image = sphere_scene(32)
        closed = fit(image, g, lights, steps=0)
        guess = fit(image, g, lights, init="constant", optimizer="adam", steps=30)
        assert closed.init == "least-squares" and guess.init == "constant"
        err = (as3(closed.materials[0].diffuse) - true.diffuse).abs().max()
        err_guess = (as3(guess.materials[0].diffuse) - true.diffuse).abs().max()
        assert err < 1e-5 and err_guess > 1e-2  # measured 4.0e-7 and 0.125

    @pytest.mark.parametrize("loss, srgb", [("l1", False), ("huber", False), ("l2", True), ("huber", True)])
    def test_loss_value(self, loss, srgb):
        # The first loss of a fit from a given material is the mean of the per-pixel loss over fitted values,
        # here written out independently (kornia's sRGB curve).
        g, lights, _, image = sphere_scene(24, noise=0.02)
        start = tp.Material(0.1, 0.5, 0.5, 10.0)
        r = fit(image, g, lights, init=start, loss=loss, srgb=srgb, steps=1, optimizer="adam")
        pred = tp.shade(g.normal, g.position, CAMERA, lights, start, ambient_light=AMBIENT, mask=g.mask)
        p, o = pred.double(), image.double()
        if srgb:
            def enc(x):
                return torch.where(x > 0.0031308, 1.055 * x.clamp_min(0.0031308) ** (1 / 2.4) - 0.055, 12.92 * x)
            p, o = enc(p), enc(o)
        d = (p - o).abs()
        per = {"l1": d, "huber": torch.where(d < 0.01, 0.5 * d * d, 0.01 * (d - 0.005)), "l2": d * d}[loss]
        expected = float(per[g.mask.expand_as(per)].mean())
        assert r.loss_history[0] == pytest.approx(expected, rel=1e-4)
        assert r.optimizer == "adam"

    def test_gradcheck_loss(self):
        p = torch.rand(1, 3, 2, 2, dtype=torch.float64, requires_grad=True)
        o = torch.rand(1, 3, 2, 2, dtype=torch.float64)
        for kind in ("l2", "l1", "huber"):
            assert torch.autograd.gradcheck(lambda x, k=kind: pixel_loss(x + 0.01, o, k, srgb=True, delta=0.1), (p,))

    def test_fit_lights(self):
        # Observations made with lights 30% brighter / 20% dimmer than the nominal ones (gains with geometric
        # mean 1 per channel, the identifiable part). Fitting the light intensities too explains the images far
        # better than the material alone can (measured: loss x 0.005) and recovers the specular gains (within
        # 7.6e-3); the diffuse gains only move toward the truth (error 0.31 -> 0.24): L-BFGS ends in a minimum
        # with loss 1.1e-5, not at the truth (0), with or without more iterations.
        g = sphere_gbuffer(48, 48)
        nominal = four_lights()
        gains = torch.tensor([1.3, 0.8, 1.0, 1.0]).view(1, 4, 1)
        gains = gains / gains.log().mean().exp()
        true_lights = dataclasses.replace(nominal, diffuse=nominal.diffuse * gains, specular=nominal.specular * gains)
        true = tp.Material(0.1, torch.tensor([0.6, 0.5, 0.3]), 0.5, 30.0)
        image = tp.shade(g.normal, g.position, CAMERA, true_lights, true, ambient_light=AMBIENT, mask=g.mask)
        plain = fit(image, g, nominal)
        r = fit(image, g, nominal, fit_lights=True)
        assert plain.lights is None and r.lights is not None
        assert r.final_loss < 0.02 * plain.final_loss
        fitted_gains = (r.lights.diffuse / nominal.diffuse)[0, :, 0]
        start_error = float((1 - gains).abs().max())
        assert float((fitted_gains - gains.flatten()).abs().max()) < 0.85 * start_error
        specular_gains = (r.lights.specular / nominal.specular)[0, :, 0]
        assert (specular_gains - gains.flatten()).abs().max() < 0.03
        assert (fitted_gains.log().mean()).abs() < 1e-5  # geometric mean held at 1

    def test_ambient_not_observable_is_said(self):
        g, lights, _, _ = sphere_scene(24)
        image = tp.shade(g.normal, g.position, CAMERA, lights, tp.Material(0.2, 0.5, 0.3, 20.0), mask=g.mask)
        r = tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, mask=g.mask, progress=False)
        assert any("k_a is not observable" in n for n in r.notes)
        assert float(r.material.ambient.abs().max()) == 0
        assert (as3(r.materials[0].diffuse) - 0.5).abs().max() < 1e-5  # measured 3.6e-7

    def test_nan_loss_stops_and_keeps_last_good(self):
        # The lights are corrupted in place after iteration 2: the next loss is NaN.
        g, lights, _, image = sphere_scene(24)
        lights = dataclasses.replace(lights, diffuse=lights.diffuse.clone())
        seen = []

        def corrupt(iteration, loss, material):
            seen.append(material.diffuse.clone())
            if iteration == 2:
                lights.diffuse.fill_(float("nan"))

        with pytest.warns(RuntimeWarning, match="fit stopped"):
            r = fit(image, g, lights, init="constant", optimizer="adam", steps=20, callback=corrupt)
        assert r.status == "nan" and "kept" in r.message
        assert r.iterations == 2 and len(r.loss_history) == 2
        assert all(math.isfinite(v) for v in r.loss_history)
        assert bool(torch.isfinite(r.material.diffuse).all())
        torch.testing.assert_close(r.material.diffuse, seen[-2])  # after iteration 1: the last finite loss

    def test_checkpoint_resume(self, tmp_path):
        g, lights, _, image = sphere_scene(24, noise=0.01)
        kw = {"init": "constant", "optimizer": "adam"}
        straight = fit(image, g, lights, steps=8, **kw)
        path = tmp_path / "fit.pt"
        first = fit(image, g, lights, steps=4, checkpoint=path, **kw)
        assert first.iterations == 4 and path.is_file()
        state = torch.load(path, weights_only=True)
        assert state["iteration"] == 4 and set(state["theta"]) >= {"diffuse", "shininess"}
        resumed = fit(image, g, lights, steps=8, resume=path, **kw)
        assert resumed.resumed_from == 4 and resumed.iterations == 8 and resumed.init == "constant"
        assert resumed.loss_history[:4] == first.loss_history
        for q in ("ambient", "diffuse", "specular", "shininess"):
            torch.testing.assert_close(resumed.tables[q], straight.tables[q])
        with pytest.raises(ValueError, match="different fit"):
            fit(image, g, lights, steps=8, resume=path, init="constant", optimizer="lbfgs")

    def test_progress_bar(self, monkeypatch, capsys):
        # tqdm redraws at most every 0.1 s (mininterval) and adapts how many updates it skips: a bar that draws
        # on every update makes what is shown independent of the clock.
        import tqdm.auto

        class EveryUpdate(tqdm.auto.tqdm):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **{**kwargs, "mininterval": 0, "miniters": 1})

        monkeypatch.setattr(tqdm.auto, "tqdm", EveryUpdate)
        g, lights, _, image = sphere_scene(16)
        r = fit(image, g, lights, init="constant", optimizer="adam", steps=3, progress=True)
        err = capsys.readouterr().err
        assert "fit_material" in err and "3/3" in err
        # Each iteration's loss is shown (set after that iteration's update, drawn with the next one).
        for loss in r.loss_history[:2]:
            assert f"loss={loss:.3e}" in err

    def test_float64(self):
        g, lights, true, image = sphere_scene(32, dtype=torch.float64)
        r = fit(image, g, lights)
        assert r.material.diffuse.dtype == torch.float64
        assert (as3(r.materials[0].diffuse) - true.diffuse).abs().max() < 1e-6

    def test_exception(self):
        g, lights, _, image = sphere_scene(16)
        with pytest.raises(ValueError, match="same shape"):
            fit(image[:, :, :8], g, lights)
        with pytest.raises(ValueError, match="observed"):
            fit(image[:, :2], g, lights)
        bad = image.clone()
        bad[0, 0, 8, 8] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            fit(bad, g, lights)
        r = fit(bad, g, lights, nan_policy="mask", steps=3)
        assert bool(torch.isfinite(r.material.diffuse).all())
        assert (as3(r.materials[0].diffuse) - torch.tensor([0.7, 0.4, 0.2])).abs().max() < 1e-5  # measured 4.5e-7
        assert not bool(r.lit[0, 0, 8, 8]) and bool(r.lit[0, 0, 8, 7])  # the NaN pixel is left out, not its row
        with pytest.raises(ValueError, match="no lit pixels"):
            dark = tp.Lights.directional(torch.tensor([[[0.0, 0.0, -1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
            fit(image, g, dark)
        with pytest.raises(ValueError, match=r"material id\(s\) \[1\]"):
            ids = g.material_id.clone()
            ids[:, :, :, 8:] = torch.where(g.mask[:, :, :, 8:], 1, -1)  # the right half, normals x > 0
            one_side = tp.Lights.directional(torch.tensor([[[-1.0, 0.0, 0.0]]]), torch.ones(1, 1, 3),
                                             torch.ones(1, 1, 3))
            fit(image, g, one_side, groups=ids)
        with pytest.raises(ValueError, match="unknowns"):
            fit(image, g, lights, groups="pixel")
        with pytest.raises(ValueError, match="loss"):
            fit(image, g, lights, loss="l3")
        with pytest.raises(ValueError, match="groups"):
            fit(image, g, lights, groups="per-face")
        with pytest.raises(TypeError, match="integer"):
            fit(image, g, lights, groups=g.mask.float())
        with pytest.raises(ValueError, match="shared"):
            fit(image, g, lights, shared=("gloss",))
        with pytest.raises(ValueError, match="fixed"):
            fit(image, g, lights, fixed={"ambient": 0.1, "diffuse": 0.1, "specular": 0.1, "shininess": 1.0})
        with pytest.raises(ValueError, match="resume"):
            fit(image, g, lights, resume="/nonexistent/fit.pt")


# ---------------------------------------------------------------------------------------------- normals
def stereo_scene(size, noise=0.0, k=8, seed=0):
    """The issue's normal-recovery case: k directional lights around the view axis, shiny (alpha 50, k_s 0.5)."""
    g = sphere_gbuffer(size, size)
    az = torch.arange(k) * 2 * math.pi / k
    el = math.radians(50)
    dirs = torch.stack([torch.cos(az) * math.cos(el), torch.sin(az) * math.cos(el),
                        torch.full((k,), math.sin(el))], -1)[None]
    material = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.5, 50.0)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    images = torch.stack([
        tp.shade(g.normal, g.position, None, tp.Lights.directional(dirs[:, i:i + 1], torch.ones(1, 1, 3),
                                                                   torch.ones(1, 1, 3)),
                 material, view_direction=view, mask=g.mask) for i in range(k)], 1)
    if noise:
        images = images + noise * torch.randn(images.shape, generator=torch.Generator().manual_seed(seed))
    lights = tp.Lights.directional(dirs, torch.ones(1, k, 3), torch.ones(1, k, 3))
    return g, lights, view, images


def reference_stereo_scene(size):
    """:func:`stereo_scene` with its single-light images rendered by the independent float64 reference
    (tests/reference.py) instead of tp.shade: ``(gbuffer, lights, view, images, true material)``."""
    g, lights, view, _ = stereo_scene(size)
    k = lights.num_lights
    one_each = tp.Lights.directional(lights.position[0, :, None, :3], torch.ones(k, 1, 3), torch.ones(k, 1, 3))
    true = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.5, 50.0)
    images = torch.from_numpy(reference_shade(g.normal, g.position, None, one_each, true, view_direction=view,
                                              mask=g.mask)).float()[None]
    return g, lights, view, images, true


def random_light_scene(size, seed, noise=0.0, visibility=None):
    """Issue 12's case: 8 directional lights at random directions (azimuth uniform, elevation 30-75 degrees,
    seeded), alpha 50, k_s 0.5, k_d (0.6, 0.5, 0.4); ``visibility`` ``(1, 8, H, W)`` shadows the renders."""
    gen = torch.Generator().manual_seed(seed)
    az = torch.rand(8, generator=gen, dtype=torch.float64) * 2 * math.pi
    el = torch.deg2rad(30 + 45 * torch.rand(8, generator=gen, dtype=torch.float64))
    dirs = torch.stack([torch.cos(az) * torch.cos(el), torch.sin(az) * torch.cos(el), torch.sin(el)], -1)
    dirs = dirs[None].float()
    g = sphere_gbuffer(size, size)
    true = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.5, 50.0)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    images = torch.stack([tp.shade(g.normal, g.position, None, tp.Lights.directional(
        dirs[:, i:i + 1], torch.ones(1, 1, 3), torch.ones(1, 1, 3)), true, view_direction=view, mask=g.mask,
        visibility=None if visibility is None else visibility[:, i:i + 1]) for i in range(8)], 1)
    if noise:
        images = images + noise * torch.randn(images.shape, generator=torch.Generator().manual_seed(100 + seed))
    return g, tp.Lights.directional(dirs, torch.ones(1, 8, 3), torch.ones(1, 8, 3)), view, images


def test_four_lights_restart_reaches_a_far_basin():
    """With 4 lights a highlight held one pixel 34 degrees off, at a residual 1e4 times the true normal's: the
    restart's screen must reach that far (seed 11, 32x32; the other seeds' four-light cases are not as clean)."""
    g, lights, view, images = random_light_scene(32, 11)
    four = tp.Lights.directional(lights.position[:, :4, :3], torch.ones(1, 4, 3), torch.ones(1, 4, 3))
    r = tp.fit.recover_normals(images[:, :4], four, view_direction=view, mask=g.mask, progress=False)
    mean, p99, worst = error_stats(r, g)
    assert mean < 0.1 and p99 < 1.0 and worst < 10.0, (mean, p99, worst)


def error_stats(r, g, normal=None):
    """(mean, p99, max) angular error in degrees of ``normal`` (default ``r.normal``) over the solved pixels."""
    normal = r.normal if normal is None else normal
    err = torch.rad2deg(torch.acos((normal * g.normal).sum(1).clamp(-1, 1)))[r.solved[:, 0]].double()
    return float(err.mean()), float(torch.quantile(err, 0.99)), float(err.max())


def angular_error(a, b, mask):
    cos = (a * b).sum(1).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos))[mask[:, 0]].mean())


class TestRecoverNormals:
    def test_noise_free_target(self):
        g, lights, view, images = stereo_scene(48)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, steps=300, lr=0.02)
        assert isinstance(r, tp.fit.NormalFit)
        assert r.normal.shape == (1, 3, 48, 48) and r.lambertian_normal.shape == (1, 3, 48, 48)
        phong = angular_error(r.normal, g.normal, r.solved)
        lambert = angular_error(r.lambertian_normal, g.normal, r.solved)
        assert phong < 0.05 and phong < 0.05 * lambert  # measured 0.011 and 2.08 degrees
        torch.testing.assert_close(r.normal.norm(dim=1)[r.solved[:, 0]], torch.ones(int(r.solved.sum())))
        assert abs(float(r.material.shininess) - 50) < 1 and (r.material.specular - 0.5).abs().max() < 0.01

    def test_noise_target(self):
        g, lights, view, images = stereo_scene(48, noise=0.01, seed=2)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, steps=300, lr=0.02)
        assert angular_error(r.normal, g.normal, r.solved) < 1.5  # measured 0.56 degrees (Lambertian 2.49)

    def test_reference_rendered_target(self):
        # The 8 single-light images come from the independent float64 reference (tests/reference.py), not from
        # tp.shade: a wrong reflection vector in the shading layer would turn the refined normals away.
        g, lights, view, images, true = reference_stereo_scene(16)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, steps=100, lr=0.05)
        assert bool((r.solved == g.mask).all())
        cos = (r.normal * g.normal).sum(1).clamp(-1, 1)
        err = torch.rad2deg(torch.acos(cos))[r.solved[:, 0]]
        lambert = angular_error(r.lambertian_normal, g.normal, r.solved)
        assert float(err.mean()) < 0.05 and float(err.max()) < 0.2  # measured 0.035 and 0.163 (0.017, 0.063 untrimmed)
        assert lambert > 1.5  # the highlights the Lambertian start reads as diffuse light (measured 2.05)
        # measured: alpha 49.51, k_s 0.495, k_d within 7.1e-4, loss 9.0e-8 (1.4e-4 with R.V mis-formed)
        assert abs(float(r.material.shininess) - 50) < 1.5 and (r.material.specular - 0.5).abs().max() < 0.015
        kd_err = (r.material.diffuse - true.diffuse.view(1, 3, 1, 1)).abs()[r.solved.expand(1, 3, 16, 16)]
        assert float(kd_err.max()) < 3e-3
        assert r.final_loss < 5e-7

    @pytest.mark.parametrize("optimizer", ["lm", "adam", "lbfgs"])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_random_lights_no_stuck_pixels(self, seed, optimizer):
        # Issue 12: 8 directional lights at random directions (seeded, not chosen), alpha 50, k_s 0.5, noise-free.
        # Seeds 0 and 1 left single pixels 8-12 degrees off before the restarts from rings of candidates (the
        # issue's 96x96 case: p99 29.8, max 39.9 degrees). Targets: mean < 0.3, p99 < 2, max < 5 degrees.
        g, lights, view, images = random_light_scene(64, seed)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, optimizer=optimizer)
        mean, p99, worst = error_stats(r, g)
        # measured: mean <= 0.005, p99 <= 0.028, max <= 0.12 degrees (adam and lbfgs)
        assert mean < 0.3 and p99 < 2 and worst < 5, (mean, p99, worst)
        assert angular_error(r.lambertian_normal, g.normal, r.solved) > 1.5  # the classic solve: measured 1.93-1.98

    @pytest.mark.parametrize("seed", [0, 1])
    def test_lm_noise_target(self, seed):
        # Issue 12 with sigma 0.01: mean < 1 degree; the solver stops because it converged, not at max steps.
        g, lights, view, images = random_light_scene(40, seed, noise=0.01)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False)
        mean, _, _ = error_stats(r, g)
        assert r.optimizer == "lm" and r.status == "converged" and r.iterations < 100, (r.status, r.message)
        assert mean < 1, mean  # measured 0.51 and 0.55 degrees (Lambertian start 2.4)
        # Converged means at the minimum: the loss is below that of the true normals and material (which the
        # noise moves the minimum away from), computed here from the truth, not by the fit.
        true = tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]).view(1, 3, 1, 1), 0.5, 50.0)
        per = [tp.shade(g.normal, g.position, None, tp.Lights.directional(lights.position[:, i:i + 1, :3],
                                                                          torch.ones(1, 1, 3), torch.ones(1, 1, 3)),
                        true, view_direction=view, mask=g.mask) for i in range(8)]
        inside = r.solved[:, None].expand(1, 8, 3, 40, 40)
        at_truth = float(((torch.stack(per, 1) - images)[inside] ** 2).double().mean())
        assert r.final_loss < at_truth, (r.final_loss, at_truth)

    def test_lm_alpha_joint_on_the_reference_scene(self):
        # The views' k_s and alpha are unknowns of the same Levenberg-Marquardt step as the normals (Schur
        # complement), not alternated with them: noise-free they come back to rounding (alternating left alpha
        # at 51.2 for 50 here). Images by the independent float64 reference.
        g, lights, view, images, true = reference_stereo_scene(16)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, optimizer="lm")
        assert r.status == "converged", r.message
        assert abs(float(r.material.shininess) - 50) < 0.25, float(r.material.shininess)  # 0.5%
        assert float((r.material.specular - 0.5).abs().max()) < 2.5e-3
        assert error_stats(r, g)[2] < 0.05

    def test_status_is_honest(self):
        # Capped runs report max_steps; converged ones stop early with the reason. polish=0 starts every
        # optimiser from the trimmed Lambertian solve, far enough that 2 iterations cannot converge.
        g, lights, view, images = stereo_scene(16, k=4)
        kw = {"mask": g.mask, "progress": False, "polish": 0}
        for optimizer in ("lm", "lbfgs"):
            capped = tp.fit.recover_normals(images, lights, view, optimizer=optimizer, steps=2, **kw)
            assert capped.status == "max_steps" and capped.iterations == 2, (optimizer, capped.message)
        lm = tp.fit.recover_normals(images, lights, view, optimizer="lm", **kw)
        assert lm.status == "converged" and lm.iterations < 100, lm.message
        # L-BFGS on an easy problem (the polished start, k_d and the normals nearly there): converged by its
        # tolerance, well before its 150 steps.
        easy = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, optimizer="lbfgs")
        assert easy.status == "converged" and easy.iterations < 150, (easy.iterations, easy.message)

    def test_visibility(self):
        # Light 0 is hidden from the left half of the sphere (a visibility map, as tp.gbuffer.visibility casts):
        # given the map, the fit renders it and the start leaves those observations out; without it, the dark
        # observations are read as a normal turned away from light 0.
        size = 40
        vis = torch.ones(1, 8, size, size)
        vis[:, 0, :, : size // 2] = 0.0
        g, lights, view, images = random_light_scene(size, 0, visibility=vis)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, visibility=vis)
        mean, p99, worst = error_stats(r, g)
        assert mean < 0.3 and p99 < 2 and worst < 5, (mean, p99, worst)  # measured 0.001 / 0.02 / 0.03
        blind = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False)
        assert error_stats(blind, g)[2] > 5  # measured 40 degrees
        with pytest.raises(ValueError, match=r"visibility: expected shape \(1, 8, 40, 40\)"):
            tp.fit.recover_normals(images, lights, view, visibility=vis[:, :7], progress=False)
        with pytest.raises(ValueError, match=r"visibility: expected values in \[0, 1\]"):
            tp.fit.recover_normals(images, lights, view, visibility=vis * 2, progress=False)
        with pytest.raises(TypeError, match="visibility: expected a torch.Tensor"):
            tp.fit.recover_normals(images, lights, view, visibility=vis.numpy(), progress=False)

    def test_lambertian_exact_without_highlights(self):
        g, lights, view, images = stereo_scene(32)
        matte = dataclasses.replace(lights, specular=torch.zeros_like(lights.specular))
        diffuse_only = torch.stack([
            tp.shade(g.normal, g.position, None, tp.Lights.directional(lights.position[:, i:i + 1, :3],
                                                                       torch.ones(1, 1, 3), torch.zeros(1, 1, 3)),
                     tp.Material(0.0, torch.tensor([0.6, 0.5, 0.4]), 0.0, 1.0), view_direction=view, mask=g.mask)
            for i in range(8)], 1)
        r = tp.fit.recover_normals(diffuse_only, matte, view[0], mask=g.mask, steps=0, progress=False)
        assert angular_error(r.lambertian_normal, g.normal, r.solved) < 1e-2
        inside = r.solved.expand(1, 3, 32, 32)
        assert float((r.lambertian_diffuse - torch.tensor([0.6, 0.5, 0.4]).view(1, 3, 1, 1))
                     .abs()[inside].max()) < 1e-6  # measured 6e-8

    def test_exception(self):
        g, lights, view, images = stereo_scene(16, k=3)
        with pytest.raises(ValueError, match="at least 3"):
            tp.fit.recover_normals(images[:, :2], tp.Lights.directional(
                lights.position[:, :2, :3], torch.ones(1, 2, 3), torch.ones(1, 2, 3)), view, progress=False)
        with pytest.raises(ValueError, match="M = K"):
            tp.fit.recover_normals(torch.cat([images, images[:, :1]], 1), lights, view, progress=False)
        point = tp.Lights.point(lights.position[..., :3], lights.diffuse, lights.specular)
        with pytest.raises(ValueError, match="directional"):
            tp.fit.recover_normals(images, point, view, progress=False)
        bad = images.clone()
        bad[0, 1, 0, 8, 8] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            tp.fit.recover_normals(bad, lights, view, mask=g.mask, progress=False)
        with pytest.raises(ValueError, match="observed"):
            tp.fit.recover_normals(images[0], lights, view, progress=False)


# ---------------------------------------------------------------------------------------------- FitOptions
def fit_with(image, g, lights, options, **kw):
    """``fit`` with ``options=`` instead of ``fit``'s own ``progress=False`` keyword."""
    return tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, ambient_light=AMBIENT, mask=g.mask,
                               options=options, **kw)


class TestFitOptions:
    # The keywords fit_material and recover_normals share, each with a value other than its default.
    TAIL = {"optimizer": "adam", "steps": 6, "lr": 0.03, "tol": 1e-6, "progress": False, "checkpoint_every": 2,
            "nan_policy": "mask"}

    def test_fields_are_the_keywords_of_both_fits(self):
        import inspect

        names = [f.name for f in dataclasses.fields(tp.fit.FitOptions)]
        assert names == ["optimizer", "steps", "lr", "tol", "progress", "callback", "checkpoint",
                         "checkpoint_every", "resume", "process_group", "nan_policy"]
        for fn in (tp.fit.fit_material, tp.fit.recover_normals):
            params = inspect.signature(fn).parameters
            assert set(names) | {"options"} <= set(params), fn.__name__
            assert all(params[n].kind is inspect.Parameter.KEYWORD_ONLY for n in names)

    def test_material_options_equal_keywords(self, tmp_path):
        g, lights, _, image = sphere_scene(16, noise=0.01)
        calls = {"keywords": [], "options": []}
        by_kw = fit(image, g, lights, **self.TAIL, checkpoint=tmp_path / "kw.pt",
                    callback=lambda i, v, m: calls["keywords"].append((i, v, m.diffuse.sum().item())))
        options = tp.fit.FitOptions(**self.TAIL, checkpoint=tmp_path / "opt.pt",
                                    callback=lambda i, v, m: calls["options"].append((i, v, m.diffuse.sum().item())))
        by_opt = fit_with(image, g, lights, options)
        assert by_opt.loss_history == by_kw.loss_history and len(by_kw.loss_history) == 6
        assert by_opt.final_loss == by_kw.final_loss and by_opt.optimizer == "adam"
        assert by_opt.tables.keys() == by_kw.tables.keys()
        assert all(torch.equal(by_opt.tables[q], by_kw.tables[q]) for q in by_kw.tables)
        assert calls["options"] == calls["keywords"] and len(calls["options"]) == 6
        kw_state, opt_state = (torch.load(tmp_path / f, weights_only=True) for f in ("kw.pt", "opt.pt"))
        assert kw_state["iteration"] == opt_state["iteration"] == 6
        # resume= in the options continues the fit as the keyword does
        more = dataclasses.replace(options, steps=9, resume=tmp_path / "opt.pt", checkpoint=None, callback=None)
        resumed = fit_with(image, g, lights, more)
        again = fit(image, g, lights, **(self.TAIL | {"steps": 9}), resume=tmp_path / "kw.pt")
        assert resumed.resumed_from == again.resumed_from == 6 and resumed.loss_history == again.loss_history

    def test_defaults_are_each_fits(self):
        g, lights, _, image = sphere_scene(16)
        none = tp.fit.FitOptions(steps=0, progress=False)
        assert fit_with(image, g, lights, none).optimizer == "lbfgs"
        assert fit_with(image, g, lights, none, loss="l1").optimizer == "adam"  # "auto": Adam for L1
        gs, slights, view, images = stereo_scene(16, k=3)
        assert tp.fit.recover_normals(images, slights, view, mask=gs.mask, options=none).optimizer == "lm"

    def test_normals_options_equal_keywords(self):
        g, lights, view, images = stereo_scene(16, k=4)
        tail = self.TAIL | {"optimizer": "lbfgs", "steps": 4}
        by_kw = tp.fit.recover_normals(images, lights, view, mask=g.mask, **tail)
        by_opt = tp.fit.recover_normals(images, lights, view, mask=g.mask, options=tp.fit.FitOptions(**tail))
        assert by_opt.loss_history == by_kw.loss_history and by_opt.optimizer == "lbfgs"
        assert torch.equal(by_opt.normal, by_kw.normal) and torch.equal(by_opt.material.diffuse,
                                                                         by_kw.material.diffuse)

    def test_options_and_keywords_together(self):
        g, lights, _, image = sphere_scene(16)
        with pytest.raises(TypeError, match=r"fit_material: got options= and the keyword\(s\) steps, lr"):
            fit(image, g, lights, options=tp.fit.FitOptions(), steps=3, lr=0.1)
        # progress=False is given explicitly by fit(); even a keyword equal to the default is refused
        with pytest.raises(TypeError, match="progress"):
            fit(image, g, lights, options=tp.fit.FitOptions(progress=False))
        gs, slights, view, images = stereo_scene(16, k=3)
        with pytest.raises(TypeError, match="recover_normals: .* callback"):
            tp.fit.recover_normals(images, slights, view, options=tp.fit.FitOptions(), callback=None)
        with pytest.raises(TypeError, match="options: expected torchphong.fit.FitOptions, got dict"):
            tp.fit.recover_normals(images, slights, view, options={"steps": 3})

    @pytest.mark.parametrize("field, value, error, message", [
        ("optimizer", "sgd", ValueError, "optimizer: expected one of 'auto', 'lbfgs', 'adam', got 'sgd'"),
        ("steps", -1, ValueError, "steps: expected >= 0, got -1"),
        ("steps", 2.5, TypeError, "steps: expected an int, got float"),
        ("nan_policy", "drop", ValueError, "nan_policy: expected one of 'raise', 'mask', got 'drop'"),
    ])
    def test_validation(self, field, value, error, message):
        g, lights, _, image = sphere_scene(16)
        with pytest.raises(error) as by_kw:
            fit(image, g, lights, **{field: value})
        with pytest.raises(error) as by_opt:
            fit_with(image, g, lights, tp.fit.FitOptions(**{field: value}))
        assert str(by_kw.value) == str(by_opt.value) == message

    def test_validation_normals(self):
        g, lights, view, images = stereo_scene(16, k=3)
        for options in (tp.fit.FitOptions(optimizer="auto"), tp.fit.FitOptions(steps=-2)):
            with pytest.raises(ValueError) as by_opt:
                tp.fit.recover_normals(images, lights, view, options=options)
            with pytest.raises(ValueError) as by_kw:
                tp.fit.recover_normals(images, lights, view, optimizer=options.optimizer or "adam",
                                       steps=options.steps)
            assert str(by_opt.value) == str(by_kw.value)
        assert str(by_opt.value) == "steps: expected >= 0, got -2"
        with pytest.raises(ValueError, match="optimizer: expected one of 'lm', 'lbfgs', 'adam', got 'auto'"):
            tp.fit.recover_normals(images, lights, view, optimizer="auto")

    def test_frozen(self):
        options = tp.fit.FitOptions(steps=3)
        with pytest.raises(dataclasses.FrozenInstanceError):
            options.steps = 4
        assert dataclasses.replace(options, lr=0.1) == tp.fit.FitOptions(steps=3, lr=0.1)


# ---------------------------------------------------------------------------------------------- hardening
class _Payload:
    """A pickled object whose loading would run code: ``weights_only=True`` must refuse it unrun."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _no_work(monkeypatch):
    """Any work of either fit after its options are checked fails the test."""
    monkeypatch.setattr(tp.fit.material_fit, "_fitted_pixels", lambda *a, **k: pytest.fail("work done"))
    monkeypatch.setattr(tp.fit.normal_recovery, "_observations", lambda *a, **k: pytest.fail("work done"))


class TestCheckpointFiles:
    """Item 1 of issue 11: every checkpoint path is checked before any work, in both fits."""

    @pytest.mark.parametrize("where,message", [
        ("missing/ck.pt", "checkpoint: folder .* does not exist"),
        (".", "checkpoint: expected a file to write, got the folder"),
        ("file/ck.pt", "checkpoint: expected .* to be a folder, got a file"),
        ("ck.pt.tmp/", None),  # the temporary file the checkpoint is replaced from is a folder
    ])
    def test_unwritable_path_is_refused_before_work(self, tmp_path, monkeypatch, where, message):
        (tmp_path / "file").write_text("x")
        if message is None:
            (tmp_path / "ck.pt.tmp").mkdir()
            where, message = "ck.pt", r"checkpoint: expected a file to write, got the folder .*ck\.pt\.tmp"
        path = tmp_path / where
        g, lights, _, image = sphere_scene(8)
        _, nlights, view, images = stereo_scene(8, k=3)
        _no_work(monkeypatch)
        with pytest.raises(ValueError, match=message):
            fit(image, g, lights, steps=300, checkpoint=path, checkpoint_every=1000)
        with pytest.raises(ValueError, match=message):
            fit_with(image, g, lights, tp.fit.FitOptions(checkpoint=str(path)))
        with pytest.raises(ValueError, match=message):
            tp.fit.recover_normals(images, nlights, view, checkpoint=path, progress=False)

    def test_read_only_folder_is_refused(self, tmp_path, monkeypatch):
        # Root writes anywhere, so the folder is made read-only for the check itself: os.access is what it asks.
        import torchphong._paths as paths

        folder = tmp_path / "ro"
        folder.mkdir()
        real_access = os.access
        monkeypatch.setattr(paths.os, "access",
                            lambda p, mode: False if str(p) == str(folder) else real_access(p, mode))
        g, lights, _, image = sphere_scene(8)
        _no_work(monkeypatch)
        with pytest.raises(ValueError, match="checkpoint: folder .* is not writable"):
            fit(image, g, lights, checkpoint=folder / "ck.pt")
        # The same path in a writable folder passes the check (and the stub then stops the work).
        with pytest.raises(pytest.fail.Exception, match="work done"):
            fit(image, g, lights, checkpoint=tmp_path / "ck.pt")

    def test_resume_and_type(self, tmp_path, monkeypatch):
        g, lights, _, image = sphere_scene(8)
        _no_work(monkeypatch)
        with pytest.raises(ValueError, match="resume: checkpoint file .* does not exist \\(it is a folder\\)"):
            fit(image, g, lights, resume=tmp_path)
        with pytest.raises(TypeError, match="checkpoint: expected a file path"):
            fit(image, g, lights, checkpoint=3)


class TestResume:
    """Item 2 of issue 11: a bad checkpoint or another problem gives one ValueError naming the file."""

    KW = {"init": "constant", "optimizer": "adam", "steps": 3}

    @pytest.fixture
    def saved(self, tmp_path):
        g, lights, _, image = sphere_scene(12)
        path = tmp_path / "ck.pt"
        fit(image, g, lights, checkpoint=path, **self.KW)
        return g, lights, image, path

    def _refused(self, saved, message, path=None, **kw):
        g, lights, image, good = saved
        path = good if path is None else path
        with pytest.raises(ValueError, match=message) as info:
            fit(image, g, lights, resume=path, **(self.KW | {"steps": 5} | kw))
        assert str(path) in str(info.value) and "\n" not in str(info.value)

    def _edited(self, saved, edit):
        state = torch.load(saved[3], weights_only=True)
        edit(state)
        path = saved[3].with_name("edited.pt")
        torch.save(state, path)
        return path

    def test_good_checkpoint_resumes(self, saved):
        g, lights, image, path = saved
        r = fit(image, g, lights, resume=path, **(self.KW | {"steps": 5}))
        assert r.resumed_from == 3 and r.iterations == 5

    def test_unreadable_files(self, saved, tmp_path):
        data = saved[3].read_bytes()
        cases = {"empty.pt": (b"", "is empty"), "truncated.pt": (data[: len(data) // 2], "corrupt or truncated"),
                 "corrupt.pt": (bytes(range(256)) * 4, "corrupt or truncated"),
                 "text.pt": (b"not a checkpoint\n", "corrupt or truncated")}
        for name, (content, message) in cases.items():
            (tmp_path / name).write_bytes(content)
            self._refused(saved, message, tmp_path / name)

    def test_pickle_payload_never_runs(self, saved, tmp_path):
        marker = tmp_path / "payload-ran"
        path = tmp_path / "payload.pt"
        torch.save({"format": "torchphong.fit/2", "theta": _Payload(marker)}, path)
        self._refused(saved, "other than plain tensors, which are never loaded", path)
        assert not marker.exists()

    def test_not_a_checkpoint(self, saved, tmp_path):
        torch.save([1, 2, 3], tmp_path / "list.pt")
        self._refused(saved, "is not a torchphong fit checkpoint", tmp_path / "list.pt")
        path = self._edited(saved, lambda s: s.update(format="torchphong.fit/1"))
        self._refused(saved, "older torchphong", path)

    @pytest.mark.parametrize("edit,message", [
        (lambda s: s.pop("theta"), "lacks 'theta'"),
        (lambda s: s.pop("optimizer"), "lacks 'optimizer'"),
        (lambda s: s.update(iteration="3"), "'iteration' is a str, expected int"),
        (lambda s: s["theta"].pop("diffuse"), "'theta' holds"),
        (lambda s: s["theta"].update(diffuse=torch.zeros(2, 3)),
         r"theta\['diffuse'\] has shape \(2, 3\), expected \(1, 3\)"),
        (lambda s: s["theta"].update(diffuse=torch.zeros(0, 3)), r"has shape \(0, 3\)"),
        (lambda s: s["theta"]["diffuse"].fill_(float("nan")), r"theta\['diffuse'\] holds NaN"),
        (lambda s: s["best_theta"]["shininess"].fill_(float("inf")), r"best_theta\['shininess'\] holds NaN or Inf"),
        (lambda s: s["theta"].update(diffuse=torch.zeros(1, 3, dtype=torch.int64)), "expected a floating tensor"),
        (lambda s: s["init_tables"].update(diffuse=torch.zeros(1)), r"init_tables\['diffuse'\] has shape"),
        (lambda s: s.update(loss_history=torch.zeros(2)), "as many finite values in 'loss_history'"),
        (lambda s: s.update(best_loss=float("nan")), "finite 'best_loss'"),
        (lambda s: s["optimizer"]["state"][0].update(exp_avg=torch.zeros(5)), "optimizer state 'exp_avg' has 5"),
        (lambda s: s["optimizer"]["state"][0]["exp_avg_sq"].fill_(float("nan")), "'exp_avg_sq' holds NaN"),
        (lambda s: s["optimizer"].update(param_groups=[]), "optimizer state does not fit this fit"),
    ])
    def test_damaged_contents(self, saved, edit, message):
        self._refused(saved, message, self._edited(saved, edit))

    def test_other_problem_is_refused(self, saved):
        g, lights, image, path = saved
        other = {"observed images": (image * 1.01, g, lights),
                 "geometry": (image, types.SimpleNamespace(normal=g.normal, position=g.position + 0.01, mask=g.mask),
                              lights),
                 "lights": (image, g, dataclasses.replace(lights, diffuse=lights.diffuse * 0.9))}
        for what, (im, gb, li) in other.items():
            with pytest.raises(ValueError, match="different problem") as info:
                fit(im, gb, li, resume=path, **(self.KW | {"steps": 5}))
            assert str(path) in str(info.value), what
        with pytest.raises(ValueError, match="different problem"):
            tp.fit.fit_material(image, g.normal, g.position, CAMERA, lights, ambient_light=AMBIENT, progress=False,
                                mask=g.mask & (g.position[:, :1] < 0), resume=path, **(self.KW | {"steps": 5}))

    def test_other_group_layout_is_refused(self, tmp_path):
        g, lights, _, image = sphere_scene(12)
        left = torch.where(g.position[:, :1] < 0, 0, 1)
        path = tmp_path / "ids.pt"
        fit(image, g, lights, groups=left, checkpoint=path, **self.KW)
        fit(image, g, lights, groups=left, resume=path, **(self.KW | {"steps": 4}))  # its own layout resumes
        with pytest.raises(ValueError, match="different problem"):
            fit(image, g, lights, groups=1 - left, resume=path, **(self.KW | {"steps": 4}))

    def test_normals(self, tmp_path):
        g, lights, view, images = stereo_scene(10, k=3)
        path = tmp_path / "normals.pt"
        kw = {"steps": 2, "progress": False, "mask": g.mask}
        tp.fit.recover_normals(images, lights, view, checkpoint=path, **kw)
        r = tp.fit.recover_normals(images, lights, view, resume=path, **(kw | {"steps": 3}))
        assert r.resumed_from == 2
        with pytest.raises(ValueError, match="different problem"):
            tp.fit.recover_normals(images * 1.01, lights, view, resume=path, **(kw | {"steps": 3}))
        state = torch.load(path, weights_only=True)
        state["theta"]["normal"] = state["theta"]["normal"][..., :5]
        torch.save(state, path)
        with pytest.raises(ValueError, match=r"theta\['normal'\] has shape \(1, 3, 10, 5\), expected \(1, 3, 10, 10\)"):
            tp.fit.recover_normals(images, lights, view, resume=path, **(kw | {"steps": 3}))

    def test_never_writes_unevaluated_or_nan_parameters(self, tmp_path):
        # The lights turn NaN after iteration 2; checkpoints are due after every iteration. Each written one must
        # hold parameters whose loss was evaluated finite, and resume on the intact problem.
        g, lights, _, image = sphere_scene(12)
        clean = lights
        lights = dataclasses.replace(lights, diffuse=lights.diffuse.clone())
        path = tmp_path / "ck.pt"

        def corrupt(iteration, loss, material):
            if iteration == 2:
                lights.diffuse.fill_(float("nan"))

        with pytest.warns(RuntimeWarning, match="fit stopped"):
            r = fit(image, g, lights, checkpoint=path, checkpoint_every=1, callback=corrupt, **(self.KW | {"steps": 9}))
        assert r.status == "nan"
        state = torch.load(path, weights_only=True)
        assert all(bool(torch.isfinite(t).all()) for t in state["theta"].values())
        assert state["iteration"] == 2
        resumed = fit(image, g, clean, resume=path, **(self.KW | {"steps": 4}))
        assert resumed.status != "nan" and math.isfinite(resumed.final_loss)


class TestBestParameters:
    """Item 3 of issue 11: the fit returns the parameters with the lowest finite loss, and reports that loss."""

    def _loss(self, r, g, lights, image):
        pred = tp.shade(g.normal, g.position, CAMERA, lights, r.material, ambient_light=AMBIENT, mask=g.mask)
        return float(((pred - image) ** 2 * g.mask).sum() / (3 * g.mask.sum()))

    def test_diverging_adam_keeps_the_best(self):
        g, lights, _, image = sphere_scene(16, noise=0.01)
        with pytest.warns(RuntimeWarning, match="lowest finite loss"):
            r = fit(image, g, lights, optimizer="adam", lr=1e6, steps=40, init="constant")
        assert r.status == "nan" and "became nan" in r.message and "kept the parameters after iteration" in r.message
        assert math.isfinite(r.final_loss) and r.final_loss == min(r.loss_history)
        assert bool(torch.isfinite(r.material.diffuse).all()) and math.isfinite(float(r.material.shininess.max()))
        assert self._loss(r, g, lights, image) == pytest.approx(r.final_loss, rel=1e-5)

    def test_a_step_that_raises_the_loss_is_undone(self):
        # Noise-free, the closed-form start is at the rounding floor; one Adam step at lr=3 overshoots (finite).
        g, lights, _, image = sphere_scene(24)
        r = fit(image, g, lights, optimizer="adam", lr=3.0, steps=6)
        assert r.status == "converged" and "the loss rose to" in r.message and "after iteration 0" in r.message
        assert r.final_loss == r.loss_history[0] and len(r.loss_history) == 1
        assert self._loss(r, g, lights, image) == pytest.approx(r.final_loss, rel=1e-3, abs=1e-12)
        # Adam at lr=3 from a guess oscillates: whatever the last step did, the best parameters come back.
        r = fit(image, g, lights, optimizer="adam", lr=3.0, steps=6, init="constant")
        assert r.final_loss <= min(r.loss_history)
        assert self._loss(r, g, lights, image) == pytest.approx(r.final_loss, rel=1e-5)

    def test_normals_keep_the_best(self):
        g, lights, view, images = stereo_scene(12, k=4)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            r = tp.fit.recover_normals(images, lights, view, mask=g.mask, lr=1e6, steps=10, progress=False)
        assert math.isfinite(r.final_loss) and r.final_loss <= min(r.loss_history)
        assert bool(torch.isfinite(r.normal).all())


class TestSparseIds:
    """Item 11 of issue 11: cost follows the number of distinct material ids, and the result says which."""

    @pytest.mark.parametrize("big", [200_000, 10**9, 2**63 - 1])
    def test_one_pixel_with_a_huge_id(self, big):
        g, lights, _, image = sphere_scene(16)
        ids = torch.where(g.mask, 0, -1)
        ids[0, 0, 8, 8] = big  # one lit pixel of the sphere
        r = fit(image, g, lights, groups=ids, init="constant", optimizer="adam", steps=2)
        assert r.ids.tolist() == [0, big] and len(r.materials) == 2
        assert all(t.shape[0] == 2 for t in r.tables.values())
        assert r.groups == "ids" and r.materials[0] is not None and r.materials[1] is not None
        torch.testing.assert_close(r.material.diffuse[0, :, 8, 8].double(), r.tables["diffuse"][1].double())

    def test_ids_with_gaps_and_their_messages(self):
        g, lights, _, image = sphere_scene(16)
        ids = torch.where(g.mask, torch.where(g.position[:, :1] < 0, 5, 70), -1)
        r = fit(image, g, lights, groups=ids, steps=2)
        assert r.ids.tolist() == [5, 70] and len(r.materials) == 2
        for m in r.materials:
            assert (as3(m.diffuse) - torch.tensor([0.7, 0.4, 0.2])).abs().max() < 1e-4
        one_side = tp.Lights.directional(torch.tensor([[[-1.0, 0.0, 0.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        with pytest.raises(ValueError, match=r"material id\(s\) \[70\] have no lit pixels"):
            fit(image, g, one_side, groups=ids)

    def test_dense_ids_are_unchanged(self):
        g, lights, _, image = three_spheres(24)
        r = fit(image, g, lights, groups=g.material_id, steps=2)
        assert r.ids.tolist() == [0, 1, 2] and len(r.materials) == 3
        assert fit(image, g, lights, steps=0).ids is None


# ---------------------------------------------------------------------------------------------- uncertainty
def default_scene_fit(size, noise, seed):
    sc = tp.scene.default_scene(*size)
    g = sc.gbuffer
    clean = sc.render()
    gen = torch.Generator().manual_seed(seed)
    observed = torch.where(g.mask, clean + noise * torch.randn(clean.shape, generator=gen), clean)
    r = tp.fit.fit_material(observed, g.normal, g.position, sc.camera_position, sc.lights,
                            ambient_light=sc.ambient_light, mask=g.mask, groups=g.material_id, progress=False)
    truth = {q: torch.stack([as3(getattr(sc.materials[i], q)).double()[: r.tables[q].shape[1]]
                             for i in r.ids.tolist()]) for q in tp.fit.material_fit.QUANTITIES}
    return r, truth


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
        g, lights, true, _ = sphere_scene(16)
        lights = four_lights(per_image=True)
        image = tp.shade(g.normal, g.position, CAMERA, lights, true, ambient_light=AMBIENT, mask=g.mask)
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


# ---------------------------------------------------------------------------------------------- CLI
@dataclasses.dataclass
class StandInScene:
    """The fields of torchphong.scene.Scene that ``torchphong fit`` uses, built from analytic spheres."""

    gbuffer: object
    lights: tp.Lights
    camera: object
    camera_position: torch.Tensor
    materials: list
    ambient_light: torch.Tensor

    def render(self, model="phong", **kw):
        return self.gbuffer.shade(self.camera_position, self.lights, ambient_light=self.ambient_light, model=model,
                                  **kw)


def stand_in_scene(height, width):
    g, lights, (ka, kd, ks, alpha), _ = three_spheres(height)
    ids = g.material_id.clamp_min(0)[:, 0]
    g.material = tp.Material(ka[ids].permute(0, 3, 1, 2), kd[ids].permute(0, 3, 1, 2), ks[ids].permute(0, 3, 1, 2),
                             alpha[ids][:, None])
    materials = [tp.Material(ka[i], kd[i], ks[i], float(alpha[i])) for i in range(3)]
    return StandInScene(g, lights, None, torch.zeros(1, 3), materials, AMBIENT)


class TestCommandLine:
    def test_fit_command(self, monkeypatch, tmp_path, capsys):
        from torchphong.cli import fit as fit_cli
        from torchphong.cli import main

        monkeypatch.setattr(fit_cli, "_load_scene", stand_in_scene)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            rc = main(["fit", "--size", "48", "48", "--out", str(tmp_path / "out"), "--no-progress"])
        out = capsys.readouterr().out
        assert rc == 0
        assert "true" in out and "fitted" in out and "least-squares" in out
        rows = [line.split() for line in out.splitlines() if line.split()[:2] == ["1", "diffuse"]]
        assert len(rows) == 3 and abs(float(rows[2][3]) - 0.8) < 1e-3 and abs(float(rows[2][4]) - 0.8) < 1e-3
        with Image.open(tmp_path / "out" / "loss.png") as im:
            assert im.size == (500, 320)  # figsize (5, 3.2) at 100 dpi
            loss_plot = np.asarray(im.convert("L"))
        assert len(np.unique(loss_plot)) > 10  # axes, labels and a curve, not a blank canvas
        with Image.open(tmp_path / "out" / "images.png") as im:
            # Labelled panels upscaled to 256 pixels (item 4 of issue 12), no longer the raw 48-pixel strip.
            assert im.size[0] >= 3 * 256 and im.size[1] >= 256
            assert len(np.unique(np.asarray(im.convert("L")))) > 50
        # The panels it shows: the same checks of the pixels as before, on the arrays that are drawn.
        g = stand_in_scene(48, 48).gbuffer
        image = g.shade(torch.zeros(1, 3), four_lights(), ambient_light=AMBIENT)
        observed, fitted, error = fit_cli._panels(image[0], image[0] + 1e-4, g.mask[0])
        inside, outside = g.mask[0, 0].numpy(), ~g.mask[0, 0].numpy()
        assert np.isnan(observed[outside]).all() and observed[inside].min() > 0  # background masked
        assert np.isnan(error[outside]).all() and np.isfinite(error[inside]).all()  # error on fitted pixels only
        assert len(np.unique((observed[inside] * 255).round().reshape(-1, 3), axis=0)) > 100  # shaded, not flat
        assert np.abs(fitted[inside] - observed[inside]).max() <= 1 / 255 and error[inside].max() < 2e-4

    def test_fit_command_default_scene(self, tmp_path, capsys):
        # The real built-in mesh scene (trimesh primitives, four material ids), noise-free.
        pytest.importorskip("trimesh")
        from torchphong.cli import main

        rc = main(["fit", "--size", "48", "64", "--out", str(tmp_path), "--no-progress"])
        out = capsys.readouterr().out
        assert rc == 0
        rows = [line.split() for line in out.splitlines() if len(line.split()) == 8 and line.split()[1] == "diffuse"]
        assert len(rows) == 3 * len(tp.scene.default_scene(8, 8).materials)
        for row in rows:  # id, field, channel, true, fitted, |error|, +-sigma, determined
            assert abs(float(row[3]) - float(row[4])) < 1e-3, row

    def test_fit_command_noise(self, monkeypatch, tmp_path, capsys):
        from torchphong.cli import fit as fit_cli
        from torchphong.cli import main

        monkeypatch.setattr(fit_cli, "_load_scene", stand_in_scene)
        results = []

        def recording_fit(*args, **kwargs):
            results.append(tp.fit.material_fit.fit_material(*args, **kwargs))
            return results[-1]

        monkeypatch.setattr(tp.fit, "fit_material", recording_fit)
        rc = main(["fit", "--size", "32", "32", "--noise", "0.01", "--out", str(tmp_path), "--no-progress",
                   "--steps", "5"])
        out = capsys.readouterr().out
        assert rc == 0 and "noise 0.01" in out and len(results) == 1
        r = results[0]
        assert r.iterations <= 5 and r.groups == "ids"
        # The loss is the noise variance (sigma^2 = 1e-4, measured 0.996e-4): the noise was added, and fitted.
        assert f"final loss {r.final_loss:.3e}" in out and r.final_loss == pytest.approx(1e-4, rel=0.1)
        truth = stand_in_scene(8, 8).materials
        rows = [line.split() for line in out.splitlines() if len(line.split()) == 8 and line.split()[0].isdigit()]
        assert len(rows) == 3 * 10  # 3 ids x (3 constants x RGB + alpha)
        for row in rows:  # id, field, channel, true, fitted, error, sigma, determined: the returned values
            i, q, c = int(row[0]), row[1], "RGB".find(row[2])
            fitted = r.materials[i].shininess if q == "shininess" else float(getattr(r.materials[i], q)[c])
            true = float(truth[i].shininess) if q == "shininess" else float(getattr(truth[i], q)[c])
            assert float(row[4]) == pytest.approx(fitted, abs=5e-5) and float(row[3]) == pytest.approx(true, abs=5e-5)
            if q == "diffuse":
                assert abs(fitted - true) < 0.02, row  # measured <= 6.6e-3 with 32x32 pixels and sigma 0.01

    def test_bad_input(self, monkeypatch, tmp_path, capsys):
        from torchphong.cli import fit as fit_cli
        from torchphong.cli import main

        monkeypatch.setattr(fit_cli, "_load_scene", stand_in_scene)
        assert main(["fit", "--noise", "-1", "--out", str(tmp_path)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--noise" in err[0]

    @pytest.mark.parametrize("size", [("1", "1"), ("3", "3"), ("4", "4")])
    def test_undetermined_size_is_refused(self, monkeypatch, tmp_path, capsys, size):
        # 10 unknowns per material from 3 values per pixel: a --size that cannot determine them is refused
        # before the fit, instead of being reported "converged".
        from torchphong.cli import fit as fit_cli
        from torchphong.cli import main

        monkeypatch.setattr(fit_cli, "_load_scene", stand_in_scene)
        monkeypatch.setattr(tp.fit, "fit_material", lambda *a, **k: pytest.fail("fitted"))
        assert main(["fit", "--size", *size, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("torchphong fit: error: --size: ") and "larger --size" in err[0]
        assert not (tmp_path / "o").exists()

    @pytest.mark.parametrize("out,message", [
        ("file", "--out: expected a folder for loss.png and images.png, got the file"),
        ("missing/o", "--out: folder "),
        ("taken", "--out: expected a file to write, got the folder"),
    ])
    def test_out_is_checked_first(self, monkeypatch, tmp_path, capsys, out, message):
        from torchphong.cli import fit as fit_cli
        from torchphong.cli import main

        (tmp_path / "file").write_text("x")
        (tmp_path / "taken" / "loss.png").mkdir(parents=True)
        monkeypatch.setattr(fit_cli, "_load_scene", lambda h, w: pytest.fail("work done before --out was checked"))
        assert main(["fit", "--size", "8", "8", "--out", str(tmp_path / out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"torchphong fit: error: {message}") and err.count("\n") == 1
        assert "Errno" not in err and not (tmp_path / "missing").exists()

    def test_more_views_determine_more(self, tmp_path, capsys):
        pytest.importorskip("trimesh")
        from torchphong.cli import main

        def table(views):
            assert main(["fit", "--size", "32", "48", "--noise", "0.01", "--views", str(views), "--out",
                         str(tmp_path / str(views)), "--no-progress"]) == 0
            out = capsys.readouterr().out
            rows = [r.split() for r in out.splitlines() if len(r.split()) == 8 and r.split()[0].isdigit()]
            return out, {(r[0], r[1], r[2]): (float(r[6][2:]), r[7] == "yes") for r in rows}

        one, rows1 = table(1)
        two, rows2 = table(2)
        assert "2 views" in two and "determined:" in one
        assert sum(d for _, d in rows2.values()) > sum(d for _, d in rows1.values())
        # The red sphere's highlight: alpha and k_s better determined from two cameras than from one.
        for key in (("0", "shininess", "-"), ("0", "specular", "R")):
            assert rows2[key][0] < rows1[key][0]
        with Image.open(tmp_path / "2" / "images.png") as im:
            assert im.size[1] >= 2 * 32 * 256 / 48  # a row of panels per view, upscaled to 256 pixels wide

    def test_loss_plot_for_one_iteration(self, tmp_path):
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from torchphong.cli import fit as fit_cli

        fit_cli._save_loss(tmp_path / "loss.png", [1e-3], 1e-4, "t", "l2 loss", plt)
        with Image.open(tmp_path / "loss.png") as im:
            assert im.size == (500, 320) and len(np.unique(np.asarray(im.convert("L")))) > 10

    @pytest.mark.parametrize("module,extra", [("matplotlib", "[fit]"), ("trimesh", "[mesh]")])
    def test_missing_extra_is_one_line_before_the_fit(self, monkeypatch, tmp_path, capsys, module, extra):
        import sys

        from torchphong.cli import main

        monkeypatch.setitem(sys.modules, module, None)  # import now raises ImportError
        monkeypatch.setattr(tp.fit, "fit_material", lambda *a, **k: pytest.fail("fitted without the extra"))
        assert main(["fit", "--size", "8", "8", "--out", str(tmp_path / "o"), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and extra in err[0] and f"torchphong{extra}" in err[0]
        assert not (tmp_path / "o").exists()
