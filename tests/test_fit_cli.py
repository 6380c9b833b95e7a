"""``torchphong fit``: the table, the loss plot and the image panels it writes, and its refusals of bad input
(one line, exit 2, before any fit)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from fitting_cases import AMBIENT, four_lights, stand_in_scene
from PIL import Image

import torchphong as tp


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
            # Labelled panels upscaled to 256 pixels, so that a 48-pixel fit can be read by eye.
            assert im.size[0] >= 3 * 256 and im.size[1] >= 256
            assert len(np.unique(np.asarray(im.convert("L")))) > 50
        # The panels' pixels, checked on the arrays that are drawn: background masked, error on fitted pixels.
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

        monkeypatch.setitem(sys.modules, module, None)  # importing it raises ImportError
        monkeypatch.setattr(tp.fit, "fit_material", lambda *a, **k: pytest.fail("fitted without the extra"))
        assert main(["fit", "--size", "8", "8", "--out", str(tmp_path / "o"), "--no-progress"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and extra in err[0] and f"torchphong{extra}" in err[0]
        assert not (tmp_path / "o").exists()
