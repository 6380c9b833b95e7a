"""tp.fit.recover_normals: photometric stereo with a Phong refinement of the Lambertian start, by each
optimiser, on sphere scenes rendered by torchphong and by the independent float64 reference."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from fitting_cases import angular_error, error_stats, random_light_scene, stereo_scene
from reference import reference_shade

import torchphong as tp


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


def test_four_lights_restart_reaches_a_far_basin():
    """With 4 lights a highlight held one pixel 34 degrees off, at a residual 1e4 times the true normal's: the
    restart's screen must reach that far (seed 11, 32x32; the other seeds' four-light cases are not as clean)."""
    g, lights, view, images = random_light_scene(32, 11)
    four = tp.Lights.directional(lights.position[:, :4, :3], torch.ones(1, 4, 3), torch.ones(1, 4, 3))
    r = tp.fit.recover_normals(images[:, :4], four, view_direction=view, mask=g.mask, progress=False)
    mean, p99, worst = error_stats(r, g)
    assert mean < 0.1 and p99 < 1.0 and worst < 10.0, (mean, p99, worst)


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
        # 8 directional lights at random directions (seeded, not chosen), alpha 50, k_s 0.5, noise-free. Seeds 0
        # and 1 hold single pixels that a refinement without the restarts from rings of candidates leaves 8-12
        # degrees off (at 96x96: p99 29.8, max 39.9 degrees). Targets: mean < 0.3, p99 < 2, max < 5 degrees.
        g, lights, view, images = random_light_scene(64, seed)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, optimizer=optimizer)
        mean, p99, worst = error_stats(r, g)
        # measured: mean <= 0.005, p99 <= 0.028, max <= 0.12 degrees (adam and lbfgs)
        assert mean < 0.3 and p99 < 2 and worst < 5, (mean, p99, worst)
        assert angular_error(r.lambertian_normal, g.normal, r.solved) > 1.5  # the classic solve: measured 1.93-1.98

    @pytest.mark.parametrize("seed", [0, 1])
    def test_lm_noise_target(self, seed):
        # The same lights with sigma 0.01: mean < 1 degree; the solver stops because it converged, not at max steps.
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
        # complement), not alternated with them: noise-free they come back to rounding (alternating leaves alpha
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

    @pytest.mark.parametrize("seed", [0, 1, 2])
    def test_cast_shadows_without_visibility_under_noise(self, seed):
        # The same shadow under noise 0.01, without the map: the cast shadows the start finds stay out of the
        # refinement's loss. Measured mean 0.83-1.16 degrees over these seeds (7.0-8.2 when they pulled the
        # normals), where the fit given the map has 0.60-0.77.
        size = 40
        vis = torch.ones(1, 8, size, size)
        vis[:, 0, :, : size // 2] = 0.0
        g, lights, view, images = random_light_scene(size, seed, noise=0.01, visibility=vis)
        blind = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False)
        mean, p99, _ = error_stats(blind, g)
        assert mean < 2.0 and p99 < 20.0, (mean, p99)

    def test_visibility(self):
        # Light 0 is hidden from the left half of the sphere (a visibility map, as tp.gbuffer.visibility casts):
        # given the map, the fit renders it and the start leaves those observations out. Without it, the start
        # finds them dark where its solve lights them (cast shadows) and the refinement leaves them out of its
        # loss too, rather than read them as a normal turned away from light 0 (40 degrees off when it did).
        size = 40
        vis = torch.ones(1, 8, size, size)
        vis[:, 0, :, : size // 2] = 0.0
        g, lights, view, images = random_light_scene(size, 0, visibility=vis)
        r = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False, visibility=vis)
        mean, p99, worst = error_stats(r, g)
        assert mean < 0.3 and p99 < 2 and worst < 5, (mean, p99, worst)  # measured 0.001 / 0.02 / 0.03
        blind = tp.fit.recover_normals(images, lights, view, mask=g.mask, progress=False)
        mean, p99, worst = error_stats(blind, g)
        assert blind.status == "converged" and mean < 0.3 and p99 < 2 and worst < 5, (mean, p99, worst)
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
