"""The command line: sub-commands run, write what they say, and fail on bad input with one line and exit 2."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from torchphong.cli import main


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
