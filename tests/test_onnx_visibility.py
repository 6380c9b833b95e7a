"""The ONNX graph with the optional input light_visibility: export, metadata, parity, inputs and the CLI; and the
interface's zero spot axis, in the default graph."""

from __future__ import annotations

import json

import pytest
import torch
from reference import reference_shade

import torchphong as tp

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

tponnx = tp.onnx


@pytest.fixture(scope="module")
def shadowed(tmp_path_factory):
    return tponnx.export(tmp_path_factory.mktemp("vis") / "vis.onnx", "blinn-phong", visibility=True)


@pytest.fixture(scope="module")
def plain(tmp_path_factory):
    return tponnx.export(tmp_path_factory.mktemp("plain") / "plain.onnx")


def test_graph_inputs_and_metadata(shadowed, plain):
    proto = onnx.load(str(shadowed))
    names = [i.name for i in proto.graph.input]
    assert names == [*tponnx.INPUT_NAMES, "light_visibility"]
    info = tponnx.check_interface(proto)
    assert info.visibility and json.loads(info.metadata["torchphong.visibility"]) is True
    vis = next(i for i in proto.graph.input if i.name == "light_visibility")
    dims = [d.dim_param for d in vis.type.tensor_type.shape.dim]
    assert dims == ["light_visibility_batch", "M", "H", "W"]
    # The default graph keeps the 18-input interface and no visibility metadata.
    default = onnx.load(str(plain))
    assert [i.name for i in default.graph.input] == list(tponnx.INPUT_NAMES) and len(tponnx.INPUT_NAMES) == 18
    assert not tponnx.check_interface(default).visibility
    assert "torchphong.visibility" not in {p.key for p in default.metadata_props}


def test_validate_both_forms(shadowed, plain):
    report = tponnx.validate(shadowed, threads=1)
    assert report.passed, report.table()
    assert len(report.cases) == 8
    assert tponnx.validate(plain, threads=1, optimize=(True,)).passed


def test_parity_with_reference_and_batch_of_one(shadowed):
    x = tponnx.example_inputs(2, 4, 5, 3, visibility=True, seed=3)
    assert set(x["light_visibility"].unique().tolist()) >= {0.0, 1.0}
    x["light_visibility"] = x["light_visibility"][:1]  # b = 1 broadcasts over B
    sess = tponnx.session(shadowed)
    out = tponnx.run(sess, x)["image"]
    lights = tp.Lights(*(x[k] for k in tponnx.INPUT_NAMES[3:11]))
    mat = tp.Material(x["material_ambient"], x["material_diffuse"], x["material_specular"], x["material_shininess"],
                      x["material_emission"])
    ref = reference_shade(x["normal"], x["position"], x["camera_position"], lights, mat, model="blinn-phong",
                          ambient_light=x["ambient_light"], mask=x["mask"], visibility=x["light_visibility"])
    torch.testing.assert_close(out.double(), torch.from_numpy(ref), rtol=1e-4, atol=1e-5)
    report = tponnx.validate(shadowed, inputs=[x], threads=1)
    assert report.passed, report.table()


def test_example_inputs_and_feed():
    plain = tponnx.example_inputs(2, 3, 4, 2, seed=5)
    vis = tponnx.example_inputs(2, 3, 4, 2, seed=5, visibility=True)
    assert list(vis) == [*plain, "light_visibility"]
    assert all(torch.equal(plain[k], vis[k]) for k in plain)
    assert vis["light_visibility"].shape == (2, 2, 3, 4)
    from torchphong.synthetic import sphere_gbuffer

    g = sphere_gbuffer(6, 8)
    lights = tp.Lights.directional(torch.tensor([[[1.0, 1.0, 1.0], [0.0, -1.0, 1.0]]]), torch.ones(1, 2, 3),
                                   torch.ones(1, 2, 3))
    v = torch.rand(1, 2, 6, 8)
    mat = tp.Material(0.1, 0.8, 0.3, 20.0)
    x = tponnx.inputs(g, camera_position=torch.tensor([0.0, 0.0, 5.0]), lights=lights, material=mat, visibility=v)
    assert list(x)[-1] == "light_visibility"
    image = tponnx.ShadingGraph(visibility=True)(**x)
    ref = tp.shade(g.normal, g.position, torch.tensor([0.0, 0.0, 5.0]), lights, mat, mask=g.mask,
                   visibility=v)
    torch.testing.assert_close(image, ref)


def test_zero_spot_axis_is_no_spot(plain):
    # The interface's "light_spot_direction ... zero: no spot" in onnxruntime and torch: point lights with a
    # zero axis shade as with no cone at all, under exponents and cutoffs that darken a zero axis taken as a spot.
    x = tponnx.example_inputs(1, 4, 5, 3, seed=11)
    x["light_position"][..., 3] = 1.0
    x["light_spot_direction"][:] = 0.0
    x["light_spot_exponent"][:] = torch.tensor([[2.0, 0.0, 2.0]])
    x["light_spot_cos_cutoff"][:] = torch.tensor([[-1.0, 0.5, 0.5]])
    no_cone = {**x, "light_spot_cos_cutoff": torch.full((1, 3), -1.0), "light_spot_exponent": torch.zeros(1, 3)}
    sess = tponnx.session(plain, threads=1)
    out = tponnx.run(sess, x)["image"]
    graph = tponnx.ShadingGraph()
    expected = graph(**no_cone)
    torch.testing.assert_close(out, tponnx.run(sess, no_cone)["image"], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(graph(**x), expected, rtol=0, atol=0)
    # and the direct light is there: without lights the image is darker everywhere in the mask
    dark = graph(**{**x, "light_diffuse": torch.zeros(1, 3, 3), "light_specular": torch.zeros(1, 3, 3)})
    inside = x["mask"].bool().expand_as(out)
    assert bool((out[inside] > dark[inside] + 1e-3).any())


def test_errors(shadowed, plain):
    x = tponnx.example_inputs(1, 3, 4, 2)
    with pytest.raises(ValueError, match="missing light_visibility"):
        tponnx.validate(shadowed, inputs=[x])
    xv = tponnx.example_inputs(1, 3, 4, 2, visibility=True)
    with pytest.raises(ValueError, match="unexpected light_visibility"):
        tponnx.validate(plain, inputs=[xv])
    with pytest.raises(ValueError, match="light_visibility"):
        tponnx.validate(shadowed, inputs=[{**xv, "light_visibility": torch.rand(1, 3, 3, 4)}])
    with pytest.raises(TypeError, match="visibility"):
        tponnx.ShadingGraph(visibility="yes")


def test_cli_export_and_check(tmp_path, capsys):
    from torchphong.cli import main

    out = tmp_path / "v.onnx"
    assert main(["export", str(out), "--visibility"]) == 0
    assert "light_visibility" in capsys.readouterr().out
    assert main(["check", str(out)]) == 0
