"""tp.fit.fit_material: the closed-form start, the fitted materials per group, losses, lights, NaN handling,
the best parameters kept, sparse material ids, checkpoints of the material fit and its progress bar.

Most data are rendered by torchphong itself from known materials (tests/fitting_cases.py); the accuracy targets
are checked on small images (the benchmark reports them at 128x128 with iterations and seconds). The tests named
``*_reference_*`` fit images rendered by the independent float64 reference of tests/reference.py instead, so that
an error in the shading layer, shared by the data and the model fitted to them, cannot cancel out.
"""

from __future__ import annotations

import dataclasses
import math
import types
import warnings

import pytest
import torch
from fitting_cases import AMBIENT, CAMERA, as3, fit, four_lights, sphere_scene, stereo_scene, three_spheres
from reference import reference_shade
from scipy.optimize import nnls as scipy_nnls

import torchphong as tp
from torchphong.fit.least_squares import _solve_small, nnls_small
from torchphong.fit.losses import pixel_loss
from torchphong.synthetic import sphere_gbuffer


def reference_image(g, lights, material, **kw) -> torch.Tensor:
    """``tests/reference.py``'s float64 render of the sphere scene (camera at the origin, ambient), as float32."""
    return torch.from_numpy(reference_shade(g.normal, g.position, CAMERA.double(), lights, material,
                                            ambient_light=AMBIENT.double(), mask=g.mask, **kw)).float()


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
        # The target: every k within 1e-3 absolute, alpha within 1% (128x128, 4 lights). Checked far tighter:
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


class TestBestParameters:
    """The fit returns the parameters with the lowest finite loss, and reports that loss."""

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
    """Cost follows the number of distinct material ids, not their largest value, and the result says which."""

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
