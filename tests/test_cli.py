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
        assert "wrote" in capsys.readouterr().out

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
