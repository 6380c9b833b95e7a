"""``tp.onnx.inputs``: the graph's input dict from Lights, Material and G-buffer tensors equals ``tp.shade`` and
refuses what it refuses; ``load_inputs`` and ``export/run_numpy.py`` on files that are not graph-input ``.npz``."""

from __future__ import annotations

import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from export_scripts import EXPORT, export_script

import torchphong as tp
import torchphong.onnx as tponnx
from torchphong.synthetic import sphere_gbuffer

pytest.importorskip("onnxruntime")

B, H, W = 2, 6, 7


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> Path:
    return Path(tponnx.export(str(tmp_path_factory.mktemp("onnx") / "phong.onnx"), model="phong"))


@pytest.fixture(scope="module")
def sess(model):
    return tponnx.session(model, optimize=True)


def _gbuffer() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    normal = torch.randn(B, 3, H, W, generator=g)
    normal[:, 2] = normal[:, 2].abs() + 0.2  # mostly toward the camera, so that the specular term is exercised
    position = torch.rand(B, 3, H, W, generator=g) - 0.5
    mask = torch.rand(B, 1, H, W, generator=g) > 0.2
    return normal, position, mask


def _lights(optional: bool) -> tp.Lights:
    point = tp.Lights.point(torch.tensor([[[1.0, 2.0, 3.0]]]), torch.full((1, 1, 3), 0.9), torch.ones(1, 1, 3))
    sun = tp.Lights.directional(torch.tensor([[[-1.0, 1.0, 1.0]]]), torch.full((1, 1, 3), 0.4),
                                torch.full((1, 1, 3), 0.2))
    if not optional:
        return tp.Lights.cat([point, sun])  # the constructors leave ambient, attenuation and spot fields unset
    spot = tp.Lights.spot(torch.tensor([[[0.0, 0.0, 3.0]]]), torch.tensor([[[0.0, 0.0, -1.0]]]), 30.0, 4.0,
                          torch.full((1, 1, 3), 0.8), torch.ones(1, 1, 3))
    both = tp.Lights.cat([point, sun, spot]).resolved()
    return tp.Lights(both.position.expand(B, -1, -1), both.diffuse, both.specular,
                     ambient=torch.full((1, 3, 3), 0.05), attenuation=torch.tensor([[[1.0, 0.1, 0.02]] * 3]),
                     spot_direction=both.spot_direction, spot_cos_cutoff=both.spot_cos_cutoff,
                     spot_exponent=both.spot_exponent)


MATERIALS = {
    "floats": lambda: tp.Material(0.1, 0.7, 0.4, 24.0),
    "rgb": lambda: tp.Material(torch.tensor([0.1, 0.05, 0.0]), torch.tensor([0.8, 0.3, 0.2]),
                               torch.tensor([0.5, 0.5, 0.6]), 12.0, emission=torch.tensor([0.0, 0.02, 0.0])),
    "maps": lambda: tp.Material(torch.rand(B, 3, 1, 1), torch.rand(B, 3, H, W), torch.rand(1, 1, H, W),
                                torch.rand(B, 1, H, W) * 40, emission=0.01),
}


@pytest.mark.parametrize("optional", [False, True], ids=["lights-bare", "lights-all-fields"])
@pytest.mark.parametrize("material", list(MATERIALS))
@pytest.mark.parametrize("extras", [False, True], ids=["no-mask-no-ambient", "mask-and-ambient"])
def test_run_on_inputs_equals_shade(sess, optional, material, extras):
    normal, position, mask = _gbuffer()
    lights, mat = _lights(optional), MATERIALS[material]()
    camera = torch.tensor([0.2, 0.1, 4.0])  # (3,): expanded to (B, 3) for the graph
    kw = {"ambient_light": torch.tensor([0.1, 0.1, 0.12]), "mask": mask} if extras else {}
    x = tponnx.inputs(normal, position, camera, lights, mat, **kw)
    assert list(x) == list(tponnx.INPUT_NAMES)
    image = tponnx.run(sess, x)["image"]
    expected = tp.shade(normal, position, camera, lights, mat, model="phong", **kw)
    torch.testing.assert_close(image, expected, rtol=1e-4, atol=1e-5)


def test_gbuffer_and_alias(sess):
    g = sphere_gbuffer(9, 11)
    g = tp.GBuffer(g.position, g.normal, g.mask, material=tp.Material(0.1, torch.rand(1, 3, 9, 11), 0.3, 20.0))
    lights = _lights(False)
    camera = torch.tensor([[0.0, 0.0, 5.0]])
    x = tponnx.graph_inputs(g, camera_position=camera, lights=lights, ambient_light=torch.full((3,), 0.2))
    expected = g.shade(camera, lights, ambient_light=torch.full((3,), 0.2))
    torch.testing.assert_close(tponnx.run(sess, x)["image"], expected, rtol=1e-4, atol=1e-5)
    with pytest.raises(TypeError, match="by keyword"):
        tponnx.inputs(g, camera, lights)


def test_float16_and_npz_round_trip(tmp_path):
    normal, position, mask = _gbuffer()
    x = tponnx.inputs(normal, position, torch.zeros(3), _lights(True), MATERIALS["rgb"](), mask=mask,
                      dtype=torch.float16)
    assert all(v.dtype == torch.float16 for v in x.values())
    path = tponnx.save_inputs(tmp_path / "g.npz", x)
    back = tponnx.load_inputs(path)
    assert list(back) == list(tponnx.INPUT_NAMES)
    assert all(torch.equal(back[n], x[n]) for n in x)


def test_bad_arguments():
    normal, position, _ = _gbuffer()
    with pytest.raises(TypeError, match="lights"):
        tponnx.inputs(normal, position, torch.zeros(3), None, tp.Material(0.1, 0.5, 0.5, 1.0))
    with pytest.raises(ValueError, match="float32 or torch.float16"):
        tponnx.inputs(normal, position, torch.zeros(3), _lights(False), tp.Material(0.1, 0.5, 0.5, 1.0),
                      dtype=torch.float64)


def _bad_arguments() -> dict[str, tuple]:
    """Arguments ``tp.shade`` refuses, by case: (normal, position, camera, lights, material, keywords)."""
    normal, position, mask = _gbuffer()
    camera, lights, material = torch.zeros(3), _lights(False), MATERIALS["maps"]()
    ok = (normal, position, camera, lights, material)

    def but(index, value, **kw):
        args = list(ok)
        if index is not None:
            args[index] = value
        return (*args, kw)

    soft = mask.float()
    soft[0, 0, 0, 0] = 0.5
    return {
        "4-channel normal": but(0, torch.randn(B, 4, H, W)),
        "3-d normal": but(0, normal[0]),
        "position size": but(1, torch.rand(B, 3, H + 1, W)),
        "position dtype": but(1, position.double()),
        "camera (4,)": but(2, torch.zeros(4)),
        "camera batch": but(2, torch.zeros(3, 3)),
        "lights None": but(3, None),
        "material str": but(4, "shiny"),
        "material map size": but(4, tp.Material(0.1, torch.rand(B, 3, H, W + 1), 0.3, 8.0)),
        "material 1e39": but(4, tp.Material(0.1, 0.5, 1e39, 8.0)),
        "mask size": but(None, None, mask=mask[..., :-1]),
        "soft mask": but(None, None, mask=soft),
        "ambient (4,)": but(None, None, ambient_light=torch.zeros(4)),
        "visibility lights": but(None, None, visibility=torch.ones(B, 3, H, W)),  # the scene has 2 lights
    }


@pytest.mark.parametrize("case", list(_bad_arguments()))
def test_inputs_refuse_what_shade_refuses_with_its_message(case):
    *args, kw = _bad_arguments()[case]
    with pytest.raises((TypeError, ValueError)) as shade_error:
        tp.shade(*args, **kw)
    with pytest.raises((TypeError, ValueError)) as inputs_error:
        tponnx.inputs(*args, **kw)
    assert type(inputs_error.value) is type(shade_error.value)
    assert str(inputs_error.value) == str(shade_error.value)


def _not_graph_inputs(folder: Path) -> dict[str, Path]:
    """Files that are not graph-input .npz, by case; each named .npz."""
    good = {n: v.numpy() for n, v in tponnx.example_inputs(1, 2, 3, 1).items()}
    files = {}

    def path(case: str) -> Path:
        files[case] = folder / f"{case}.npz"
        return files[case]

    path("text").write_text("normal,position\n1,2\n")
    path("empty").write_bytes(b"")
    with open(path("pickled object array"), "wb") as f:  # a file object: numpy appends .npy to a name
        np.save(f, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with open(path("object array member"), "wb") as f:
        np.savez(f, **{**good, "normal": np.array([{"a": 1}], dtype=object)})
    with zipfile.ZipFile(path("zip of other files"), "w") as z:
        z.writestr("readme.txt", "not arrays")
    with zipfile.ZipFile(path("members not .npy"), "w") as z:
        for name in good:
            z.writestr(f"{name}.npy", "not an array")
    with open(path("string array member"), "wb") as f:
        np.savez(f, **{**good, "mask": np.array(["yes"])})
    with open(folder / "whole.npz", "wb") as f:
        np.savez(f, **good)
    whole = (folder / "whole.npz").read_bytes()
    path("truncated").write_bytes(whole[: len(whole) // 2])
    return files


CASES = ["text", "empty", "pickled object array", "object array member", "zip of other files",
         "members not .npy", "string array member", "truncated"]


@pytest.fixture(scope="module")
def bad_files(tmp_path_factory) -> dict[str, Path]:
    files = _not_graph_inputs(tmp_path_factory.mktemp("npz"))
    assert sorted(files) == sorted(CASES)
    return files


def _run_numpy_module():
    """``export/run_numpy.py`` imported as a module (it needs onnxruntime, numpy and Pillow only)."""
    return export_script("run_numpy.py", "run_numpy")


SCRIPT = EXPORT / "run_numpy.py"


@pytest.mark.parametrize("case", CASES)
def test_load_inputs_names_a_file_that_is_not_graph_inputs(bad_files, case):
    path = bad_files[case]
    for load in (tponnx.load_inputs, _run_numpy_module().load_gbuffer):
        with pytest.raises(ValueError, match=f"^{re.escape(str(path))}: not a graph-input .npz: ") as info:
            load(path)
        assert "\n" not in str(info.value) and "unsafely" not in str(info.value)  # no advice to unpickle it


def test_load_inputs_open_errors_stay_os_errors(tmp_path):
    with pytest.raises(FileNotFoundError):
        tponnx.load_inputs(tmp_path / "missing.npz")
    with pytest.raises(IsADirectoryError):
        tponnx.load_inputs(tmp_path)


def _run_numpy(*args, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


@pytest.mark.parametrize("case", ["missing model", "text model", "bad npz", "out in a file", "out a folder"])
def test_run_numpy_errors_are_one_line_and_exit_2(tmp_path, model, bad_files, case):
    (tmp_path / "text.onnx").write_text("not a model\n")
    (tmp_path / "plain").write_text("")
    args, named = {
        "missing model": ((tmp_path / "missing.onnx",), "missing.onnx: no such file"),
        "text model": ((tmp_path / "text.onnx",), "text.onnx: onnxruntime cannot load it as a model"),
        "bad npz": ((model, "--gbuffer", bad_files["object array member"]),
                    "object array member.npz: not a graph-input .npz: normal: "),
        "out in a file": ((model, "--out", tmp_path / "plain" / "x.png"), "x.png: "),
        "out a folder": ((model, "--out", tmp_path), "is a folder"),
    }[case]
    r = _run_numpy(*args, cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stdout == "" and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith("run_numpy.py: error: ") and named in r.stderr, r.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["plain", "text.onnx"]  # nothing written
