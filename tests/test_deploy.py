"""Deployment without torch (``export/run_numpy.py``), ``render --save-gbuffer``, the annotated --compare grid,
progress over shading and plain ``--help`` text."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import torchphong as tp
import torchphong.onnx as tponnx
from torchphong.cli import build_parser, main

pytest.importorskip("onnxruntime")

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "export" / "run_numpy.py"
# Runs the script with torch and torchphong unimportable: an import of either fails at once.
NO_TORCH = ("import runpy, sys\n"
            "sys.modules['torch'] = None\n"
            "sys.modules['torchphong'] = None\n"
            "sys.argv = sys.argv[1:]\n"
            "runpy.run_path(sys.argv[0], run_name='__main__')\n")


def png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB")).astype(int)


def run_without_torch(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", NO_TORCH, str(SCRIPT), *map(str, args)], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


def shade_inputs(x: dict, visibility=None):
    """``tp.shade`` on a file of graph inputs (``tponnx.load_inputs``): what the graph must give for them."""
    lights = tp.Lights(*(x[f"light_{n}"] for n in ("position", "diffuse", "specular", "ambient", "attenuation",
                                                       "spot_direction", "spot_cos_cutoff", "spot_exponent")))
    material = tp.Material(x["material_ambient"], x["material_diffuse"], x["material_specular"],
                           x["material_shininess"], x["material_emission"])
    return tp.shade(x["normal"], x["position"], x["camera_position"], lights, material,
                    ambient_light=x["ambient_light"], mask=x["mask"], visibility=visibility)


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return Path(tponnx.export(str(tmp_path_factory.mktemp("deploy") / "phong.onnx"), model="phong"))


def test_input_names_match_the_interface():
    namespace: dict = {}
    source = SCRIPT.read_text()
    exec(compile(source.split("def sphere_gbuffer")[0], str(SCRIPT), "exec"), namespace)  # constants only
    assert namespace["INPUT_NAMES"] == tponnx.INPUT_NAMES


def test_torch_is_really_blocked(tmp_path):
    r = subprocess.run([sys.executable, "-c", "import sys; sys.modules['torch'] = None; import torch"],
                       capture_output=True, text=True)
    assert r.returncode != 0 and "ModuleNotFoundError" in r.stderr


def test_builtin_sphere(tmp_path, model):
    r = run_without_torch(model, "--out", "sphere.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    image = png(tmp_path / "sphere.png")
    assert image.shape == (96, 128, 3)
    assert image[48, 64].sum() > 100 and image[0, 0].sum() == 0  # a lit sphere, black outside the mask


def test_render_gbuffer_end_to_end(tmp_path, model):
    """render --save-gbuffer, then run_numpy.py without torch, equals tp.shade on the same inputs, in 8-bit sRGB."""
    npz = tmp_path / "scene.npz"
    assert main(["render", "--size", "24", "32", "--views", "2", "--quiet", "--out", str(tmp_path / "r.png"),
                 "--save-gbuffer", str(npz)]) == 0
    x = tponnx.load_inputs(npz)
    assert x["normal"].shape == (2, 3, 24, 32) and x["light_position"].shape[:2] == (2, 3)
    r = run_without_torch(model, "--gbuffer", npz, "--out", "out.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    expected = shade_inputs(x)
    reference = tp.color.to_uint8(tp.color.image_grid(tp.color.to_srgb(expected), columns=2, pad=0))
    assert np.abs(png(tmp_path / "out.png") - reference.astype(int)).max() <= 1
    assert reference.astype(int).sum() > 0


def test_shadowed_gbuffer_end_to_end(tmp_path):
    """render --shadows --save-gbuffer, then run_numpy.py on a visibility graph, equals tp.shade with it."""
    npz = tmp_path / "scene.npz"
    assert main(["render", "--size", "24", "32", "--shadows", "--quiet", "--out", str(tmp_path / "r.png"),
                 "--save-gbuffer", str(npz)]) == 0
    x = tponnx.load_inputs(npz)
    visibility = x["light_visibility"]
    assert visibility.shape == (1, 3, 24, 32) and 0 < visibility.mean() < 1  # some pixel-lights are shadowed
    graph = Path(tponnx.export(str(tmp_path / "vis.onnx"), model="phong", visibility=True))
    r = run_without_torch(graph, "--gbuffer", npz, "--out", "out.png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    expected, unshadowed = shade_inputs(x, visibility=visibility), shade_inputs(x)
    reference = tp.color.to_uint8(tp.color.to_srgb(expected)[0]).astype(int)
    lit = tp.color.to_uint8(tp.color.to_srgb(unshadowed)[0]).astype(int)
    out = png(tmp_path / "out.png")
    assert np.abs(out - reference).max() <= 1
    assert np.abs(out - lit).max() > 10  # the shadows are in the picture
    # A visibility graph with a G-buffer that lacks the visibility: one clear error, not a crash in onnxruntime.
    np.savez(tmp_path / "plain.npz", **{k: v.numpy() for k, v in x.items() if k != "light_visibility"})
    r = run_without_torch(graph, "--gbuffer", tmp_path / "plain.npz", cwd=tmp_path)
    assert r.returncode != 0 and "light_visibility" in r.stderr


def test_annotated_compare_and_auto_gain(tmp_path, capsys, monkeypatch):
    from torchphong.cli import _output

    monkeypatch.setattr(_output, "PROGRESS_DELAY", 0.0)  # bars show from the start, as for a stage over a second
    out = tmp_path / "compare.png"
    assert main(["render", "--size", "48", "64", "--compare", "--views", "2", "--diff-gain", "auto",
                 "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "shading" in captured.err and "6/6" in captured.err  # the bar over the six images
    assert "|phong - phong-fast| x" in captured.out and "gain" in captured.out
    image = png(out)
    assert image.shape[0] > 2 * 48 + 2 and image.shape[1] == 4 * 64 + 3 * 2
    assert (image[:14] < 128).any()  # the label strip holds dark text
    diff = image[14:14 + 48, 3 * 66:]
    assert (diff[..., 0] != diff[..., 2]).any()  # colour-mapped, not grey


def test_bad_gain_and_gbuffer_folder(tmp_path, capsys):
    assert main(["render", "--diff-gain", "x", "--out", str(tmp_path / "a.png")]) == 2
    assert "--diff-gain" in capsys.readouterr().err
    assert main(["render", "--save-gbuffer", str(tmp_path / "missing" / "g.npz"), "--out",
                 str(tmp_path / "a.png")]) == 2
    assert "--save-gbuffer" in capsys.readouterr().err


@pytest.mark.parametrize("command", ["render", "export", "check", "demo", "fit"])
def test_help_is_plain_text(command, capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args([command, "--help"])
    text = capsys.readouterr().out
    assert "``" not in text and ":func:" not in text


@pytest.mark.parametrize("command", ["render", "export", "check", "demo"])
def test_every_option_has_help(command):
    parser = build_parser()
    sub = next(a for a in parser._actions if hasattr(a, "choices") and isinstance(a.choices, dict))
    missing = [a.option_strings or a.dest for a in sub.choices[command]._actions if not a.help]
    assert not missing
