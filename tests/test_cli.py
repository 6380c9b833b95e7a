"""The command line: sub-commands run, write what they say, and fail on bad input with one line and exit 2."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image
from reference import reference_shade

from torchphong.cli import main
from torchphong.cli.demo import demo_inputs


def srgb8(x: np.ndarray) -> np.ndarray:
    """Linear values to 8-bit sRGB (IEC 61966-2-1), written plainly."""
    x = np.clip(x, 0.0, 1.0)
    return np.round(255 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055))


class TestDemo:
    def test_smoke(self, tmp_path, capsys):
        out = tmp_path / "demo.png"
        assert main(["demo", "--out", str(out), "--size", "24", "40"]) == 0
        image = np.asarray(Image.open(out))
        assert image.shape == (24, 40, 3)
        assert image.std() > 10  # a picture, not a blank
        assert f"wrote {out}: 24 x 40 (H x W), phong" in capsys.readouterr().out  # in the order of --size

    @pytest.mark.parametrize("model", ["phong", "blinn-phong", "phong-fast"])
    def test_each_model_writes_an_image(self, tmp_path, model):
        out = tmp_path / f"{model}.png"
        assert main(["demo", "--out", str(out), "--size", "16", "24", "--model", model]) == 0
        with Image.open(out) as im:
            image = np.asarray(im).astype(int)
        # the picture is the demo scene shaded by the float64 reference, encoded to 8-bit sRGB: float32 shading
        # may round the other way at a level boundary, so a pixel may be one level off
        g, lights, material = demo_inputs(16, 24)
        ref = reference_shade(g.normal, g.position, torch.zeros(3), lights, material, model=model, mask=g.mask,
                              ambient_light=torch.tensor([0.1, 0.1, 0.12]),
                              background=torch.tensor([0.02, 0.02, 0.03]))
        expected = srgb8(ref[0].transpose(1, 2, 0))
        assert image.shape == expected.shape == (16, 24, 3) and expected.std() > 10
        assert np.abs(image - expected).max() <= 1  # measured: 0 (every pixel exact)

    @pytest.mark.parametrize("argv,message", [
        (["demo", "--size", "0", "8"], "--size: expected positive"),
        (["demo", "--out", "/nonexistent-folder/x.png", "--size", "8", "8"], "does not exist"),
    ])
    def test_exception(self, argv, message, capsys):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1

    def test_entry_point_module(self, tmp_path):
        # `python -m torchphong` runs the same command line; a bad option exits 2 (argparse's own message).
        res = subprocess.run([sys.executable, "-m", "torchphong", "demo", "--model", "gouraud"],
                             capture_output=True, text=True)
        assert res.returncode == 2 and "invalid choice" in res.stderr


@pytest.mark.parametrize("out,message", [
    ("missing/x.png", "--out: folder "),
    (".", "--out: expected a file to write, got the folder"),
])
def test_demo_out_is_checked_first(tmp_path, monkeypatch, capsys, out, message):
    import torchphong.cli.demo as demo

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(demo, "demo_inputs", lambda h, w: pytest.fail("work done before --out was checked"))
    assert main(["demo", "--out", out, "--size", "8", "8"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"torchphong demo: error: {message}") and err.count("\n") == 1
    assert not (tmp_path / "missing").exists()


def one_error_line(capsys, command: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"torchphong {command}: error: ") and "Traceback" not in err
    return err.strip()


@pytest.mark.parametrize("command,work", [("demo", "demo_inputs"), ("fit", "_load_scene")])
def test_size_beyond_memory_is_refused_before_any_work(tmp_path, monkeypatch, capsys, command, work):
    # 10^10 pixels: terabytes, refused in one line from the estimate (it used to allocate and die with a traceback).
    import importlib

    module = importlib.import_module(f"torchphong.cli.{command}")
    monkeypatch.setattr(module, work, lambda *a, **k: pytest.fail("work done before the memory was estimated"))
    out = tmp_path / ("x.png" if command == "demo" else "o")
    assert main([command, "--size", "100000", "100000", "--out", str(out)]) == 2
    line = one_error_line(capsys, command)
    assert line.startswith(f"torchphong {command}: error: --size: 100000 x 100000 (H x W) pixels, 1 ")
    assert "GiB of memory" in line and "available" in line and not out.exists()


def test_fit_views_beyond_memory_blame_views(tmp_path, monkeypatch, capsys):
    import torchphong.cli._output as output
    import torchphong.cli.fit as fit

    monkeypatch.setattr(output, "available_memory", lambda: 2 ** 30)
    monkeypatch.setattr(output, "cast_bytes_per_pixel", lambda backend: 0)
    monkeypatch.setattr(fit, "_load_scene", lambda *a, **k: pytest.fail("work done before the memory was estimated"))
    # One 256 x 256 view fits in 1 GiB by the estimate, 100 do not: the count is at fault.
    assert main(["fit", "--size", "256", "256", "--views", "100", "--out", str(tmp_path / "o")]) == 2
    assert one_error_line(capsys, "fit").startswith("torchphong fit: error: --views: 256 x 256 (H x W) pixels, "
                                                   "100 views needs about")


@pytest.mark.parametrize("noise", ["nan", "inf", "-1"])
def test_fit_noise_in_the_options_words(tmp_path, monkeypatch, capsys, noise):
    import torchphong.cli.fit as fit

    monkeypatch.setattr(fit, "_load_scene", lambda *a, **k: pytest.fail("work done before --noise was checked"))
    assert main(["fit", "--noise", noise, "--out", str(tmp_path / "o")]) == 2
    assert one_error_line(capsys, "fit") == f"torchphong fit: error: --noise: expected a finite sigma >= 0, " \
                                            f"got {float(noise)}"


@pytest.mark.parametrize("command,default", [("render", "256 384"), ("demo", "256 384"), ("fit", "128 128")])
def test_help_shows_the_default_size_as_it_is_typed(command, default, capsys):
    from torchphong.cli import build_parser

    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"--size H W image height and width in pixels (default: {default})" in text
    assert "(256, 384)" not in text and "(128, 128)" not in text


def test_argparse_errors_are_one_line(capsys):
    # argparse prints its whole usage before the error; the command line keeps to one line.
    with pytest.raises(SystemExit) as exc:
        main(["render", "--views", "many"])
    assert exc.value.code == 2
    assert capsys.readouterr().err == ("torchphong render: error: argument --views: invalid int value: 'many' "
                                       "(see torchphong render --help)\n")
