"""Fitting under shadows: ``fit_material(visibility=...)``, ``torchphong fit --shadows`` and
``torchphong render --shadows --save-gbuffer``.

The shadowed data are real cast shadows of the default scene (``tp.gbuffer.visibility``) or, for the per-pixel
fit, soft visibility maps rendered by the independent float64 reference of tests/reference.py.
"""

from __future__ import annotations

import pytest
import torch
from fitting_cases import AMBIENT, CAMERA, fit, fit_scene, four_lights, scene_truth, sphere_scene, stand_in_scene
from reference import reference_shade

import torchphong as tp
from torchphong.fit.material_fit import QUANTITIES
from torchphong.synthetic import sphere_gbuffer


def shadowed_default_scene(size=(64, 64)):
    """The default scene rendered with its cast shadows: ``(scene, visibility, observed)``."""
    sc = tp.scene.default_scene(*size)
    vis = tp.gbuffer.visibility(sc.gbuffer, sc.lights, sc.meshes)
    return sc, vis, sc.render(visibility=vis)


def sphere(size=12):
    g, lights, _, image = sphere_scene(size, material=tp.Material(0.15, torch.tensor([0.7, 0.4, 0.2]), 0.3, 35.0))
    return g, lights, image


class TestDefaultSceneShadows:
    def test_visibility_removes_the_shadow_bias(self):
        pytest.importorskip("trimesh")
        sc, vis, observed = shadowed_default_scene()
        ids = sc.gbuffer.material_id[0, 0]
        # The torus (id 1) and the ground (id 3) lie partly in cast shadows; the red sphere (id 0) does not.
        for i in (1, 3):
            assert float((vis[0][:, ids == i] == 0).float().mean()) > 0.05

        blind = fit_scene(sc, observed)
        truth = scene_truth(sc, blind)
        rel = (blind.tables["diffuse"].double() - truth["diffuse"]).abs() / truth["diffuse"]
        # Shadowed pixels read as a darker material: measured 38% (torus) and 41% (ground) k_d error at 64x64.
        assert rel[1].max() > 0.2 and rel[3].max() > 0.2, rel
        assert blind.residual_variance > 1e-6  # the model cannot explain the shadows

        told = fit_scene(sc, observed, visibility=vis)
        truth = scene_truth(sc, told)
        for q in QUANTITIES:  # the shadow-free fit's tolerance (test_fit_uncertainty.py, noise-free default scene)
            ok, error = told.determined[q], (told.tables[q].double() - truth[q]).abs()
            bound = 0.01 * truth[q] if q == "shininess" else torch.full_like(error, 1e-3)
            assert (error[ok] <= bound[ok]).all(), (q, error)
        assert told.determined["diffuse"].all()  # every k_d is determined, so the bound above holds for all
        assert told.residual_variance < 1e-10  # the Gauss-Newton residuals see the shadows too

        # The closed-form start alone (no refinement) is unbiased: shadowed pixels do not pull k_d down there.
        start = fit_scene(sc, observed, visibility=vis, steps=0)
        torch.testing.assert_close(start.tables["diffuse"].double(), truth["diffuse"], atol=1e-4, rtol=0)
        blind_start = fit_scene(sc, observed, steps=0)
        assert (blind_start.tables["diffuse"].double() - truth["diffuse"]).abs().max() > 0.1


class TestVisibilityFit:
    def test_per_pixel_soft_visibility_against_the_reference(self):
        # Four images of one view, each under one light with its own soft visibility (B = 4, M = 1), rendered by
        # the float64 reference; a per-pixel k_d texture is recovered where the pixel is lit at all.
        size = 12
        g = sphere_gbuffer(size, size)
        lights = four_lights(per_image=True)
        gen = torch.Generator().manual_seed(3)
        vis = torch.rand(4, 1, size, size, generator=gen)
        vis[torch.rand(4, 1, size, size, generator=gen) < 0.3] = 0.0  # hard shadows too
        kd = 0.2 + 0.6 * torch.rand(1, 3, size, size, generator=gen)
        truth = tp.Material(0.1, kd, 0.3, 20.0)
        observed = torch.from_numpy(reference_shade(g.normal, g.position, CAMERA.double(), lights, truth,
                                                    ambient_light=AMBIENT.double(), mask=g.mask,
                                                    visibility=vis)).float()
        fixed = {"ambient": 0.1, "specular": 0.3, "shininess": 20.0}
        told = fit(observed, g, lights, groups="pixel", fixed=fixed, visibility=vis)
        lit = told.lit.any(0, keepdim=True).expand(1, 3, size, size)
        assert lit.sum() > 150
        torch.testing.assert_close(told.material.diffuse[lit], kd[lit], atol=1e-4, rtol=0)
        blind = fit(observed, g, lights, groups="pixel", fixed=fixed)
        assert (blind.material.diffuse[lit] - kd[lit]).abs().max() > 0.1

    def test_all_ones_is_bit_identical_to_none(self):
        g, lights, image = sphere()
        image = image + 0.01 * torch.randn(image.shape, generator=torch.Generator().manual_seed(0))
        a = fit(image, g, lights, steps=10)
        b = fit(image, g, lights, steps=10, visibility=torch.ones(1, 4, 12, 12))
        assert a.loss_history == b.loss_history and a.final_loss == b.final_loss
        assert a.residual_variance == b.residual_variance
        for q in QUANTITIES:
            assert torch.equal(a.tables[q], b.tables[q]) and torch.equal(a.uncertainty[q], b.uncertainty[q])

    @pytest.mark.parametrize("bad,error,message", [
        (torch.ones(1, 3, 12, 12), ValueError, r"visibility: expected shape \(1, 4, 12, 12\).*got \(1, 3, 12"),
        (torch.ones(1, 4, 12, 11), ValueError, r"visibility: expected shape .* got \(1, 4, 12, 11\)"),
        (torch.ones(2, 4, 12, 12), ValueError, r"visibility: expected shape .* got \(2, 4, 12, 12\)"),
        (torch.ones(4, 12, 12), ValueError, r"visibility: expected shape .* got \(4, 12, 12\)"),
        (torch.ones(1, 4, 12, 12, dtype=torch.float64), TypeError, r"visibility: expected dtype torch.float32"),
        (torch.ones(1, 4, 12, 12, dtype=torch.bool), TypeError, r"visibility: expected a floating point"),
        (torch.full((1, 4, 12, 12), 1.5), ValueError, r"visibility: expected values in \[0, 1\], got 1.5"),
        (torch.full((1, 4, 12, 12), float("nan")), ValueError, r"visibility: expected values in \[0, 1\]"),
        ("ones", TypeError, r"visibility: expected a torch.Tensor, got str"),
    ])
    def test_bad_visibility_is_refused_before_work(self, monkeypatch, bad, error, message):
        g, lights, image = sphere()
        monkeypatch.setattr(tp.fit.material_fit, "_observability", lambda *a, **k: pytest.fail("work done"))
        with pytest.raises(error, match=message):
            fit(image, g, lights, visibility=bad)

    def test_batch_of_images_and_grad(self):
        # A visibility per image (B = 2 of one view) is taken; one that requires grad is used as given (its
        # .grad fills from the fit's backward passes), with the results of the detached one.
        g, lights, image = sphere()
        vis = torch.rand(2, 4, 12, 12, generator=torch.Generator().manual_seed(1))
        material = tp.Material(0.15, torch.tensor([0.7, 0.4, 0.2]), 0.3, 35.0)
        observed = tp.shade(g.normal, g.position, CAMERA, lights, material, ambient_light=AMBIENT, mask=g.mask,
                            visibility=vis)
        plain = fit(observed, g, lights, visibility=vis, steps=3)
        torch.testing.assert_close(plain.tables["diffuse"][0], material.diffuse, atol=1e-4, rtol=0)
        leaf = vis.clone().requires_grad_(True)
        graded = fit(observed, g, lights, visibility=leaf, steps=3)
        assert leaf.grad is not None and bool(leaf.grad.abs().sum() > 0)
        for q in QUANTITIES:
            assert torch.equal(plain.tables[q], graded.tables[q])

    def test_checkpoint_fingerprint_holds_the_visibility(self, tmp_path):
        g, lights, image = sphere()
        vis = torch.rand(1, 4, 12, 12, generator=torch.Generator().manual_seed(2))
        path = tmp_path / "fit.pt"
        kw = {"init": "constant", "optimizer": "adam"}
        first = fit(image, g, lights, steps=3, checkpoint=path, visibility=vis, **kw)
        assert first.iterations == 3
        for other in (None, vis.flip(-1), torch.ones_like(vis)):
            with pytest.raises(ValueError, match="fit.pt"):
                fit(image, g, lights, steps=5, resume=path, visibility=other, **kw)
        resumed = fit(image, g, lights, steps=5, resume=path, visibility=vis, **kw)
        assert resumed.resumed_from == 3 and resumed.iterations == 5


class TestCommandLine:
    @staticmethod
    def diffuse_rows(out: str) -> dict[int, list[tuple[float, float]]]:
        """id -> [(true, fitted)] of the k_d rows of the printed table."""
        rows: dict[int, list[tuple[float, float]]] = {}
        for line in out.splitlines():
            cells = line.split()
            if len(cells) == 8 and cells[1] == "diffuse":
                rows.setdefault(int(cells[0]), []).append((float(cells[3]), float(cells[4])))
        return rows

    def test_fit_shadows(self, tmp_path, capsys):
        pytest.importorskip("trimesh")
        from torchphong.cli import main

        assert main(["fit", "--size", "48", "64", "--shadows", "--out", str(tmp_path / "a"), "--no-progress"]) == 0
        out = capsys.readouterr().out
        assert "shadows, phong" in out and "in shadow; fitted with their visibility" in out
        rows = self.diffuse_rows(out)
        assert sorted(rows) == [0, 1, 2, 3]
        assert all(abs(t - f) < 1e-3 for r in rows.values() for t, f in r), rows

        assert main(["fit", "--size", "48", "64", "--shadows", "ignore", "--out", str(tmp_path / "b"),
                     "--no-progress"]) == 0
        out = capsys.readouterr().out
        assert "shadows ignored" in out and "WITHOUT their visibility" in out
        rows = self.diffuse_rows(out)
        # Without the visibility the shadowed torus and ground are fitted darker (measured 36% and 45% low).
        for i in (1, 3):
            assert max(abs(t - f) / t for t, f in rows[i]) > 0.2, rows[i]

    def test_fit_shadows_needs_meshes(self, monkeypatch, tmp_path, capsys):
        from torchphong.cli import fit as fit_cli
        from torchphong.cli import main

        monkeypatch.setattr(fit_cli, "_load_scene", stand_in_scene)
        assert main(["fit", "--size", "16", "16", "--shadows", "--out", str(tmp_path), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "--shadows" in err[0] and "meshes" in err[0]

    def test_render_saves_the_visibility(self, tmp_path):
        pytest.importorskip("trimesh")
        from torchphong.cli import main

        npz = tmp_path / "scene.npz"
        assert main(["render", "--size", "24", "32", "--views", "2", "--shadows", "--quiet", "--out",
                     str(tmp_path / "r.png"), "--save-gbuffer", str(npz)]) == 0
        x = tp.onnx.load_inputs(npz)
        assert list(x)[-1] == "light_visibility" and x["light_visibility"].shape == (2, 3, 24, 32)
        lights = tp.Lights(*(x[f"light_{n}"] for n in ("position", "diffuse", "specular", "ambient", "attenuation",
                                                           "spot_direction", "spot_cos_cutoff", "spot_exponent")))
        g = tp.GBuffer(position=x["position"], normal=x["normal"], mask=x["mask"].bool())
        expected = tp.gbuffer.visibility(g, lights, tp.scene.default_meshes())
        assert torch.equal(x["light_visibility"], expected) and bool((expected == 0).any())
        # Round trip: written again and read back, the file feeds a graph with the visibility input.
        again = tp.onnx.load_inputs(tp.onnx.save_inputs(tmp_path / "again.npz", x))
        assert all(torch.equal(again[n], x[n]) for n in x) and list(again) == list(x)
        material = tp.Material(x["material_ambient"], x["material_diffuse"], x["material_specular"],
                               x["material_shininess"], x["material_emission"])
        shaded = tp.shade(x["normal"], x["position"], x["camera_position"], lights, material,
                          ambient_light=x["ambient_light"], mask=x["mask"], visibility=x["light_visibility"])
        torch.testing.assert_close(tp.onnx.ShadingGraph("phong", visibility=True)(**again), shaded)
        # Without --shadows the file keeps the 18 inputs of the default graph.
        assert main(["render", "--size", "24", "32", "--quiet", "--out", str(tmp_path / "p.png"),
                     "--save-gbuffer", str(tmp_path / "plain.npz")]) == 0
        assert "light_visibility" not in tp.onnx.load_inputs(tmp_path / "plain.npz")
