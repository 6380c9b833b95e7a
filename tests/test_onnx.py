"""ONNX export and onnxruntime parity (torchphong.onnx): every model, both optimization levels, dynamic shapes,
the checker, a composed network, and the error cases. onnxruntime is the reference runtime here."""

from __future__ import annotations

import collections
import os
import pickle
import stat

import numpy as np
import pytest
import torch
from export_scripts import export_script
from reference import reference_shade
from torch import nn

import torchphong as tp

onnx = pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

tponnx = tp.onnx


manifest_tools = export_script("manifest.py", "torchphong_release_manifest")  # the release tooling

MODELS = [
    {"model": "phong", "squarings": 3, "lambda_form": "dot"},
    {"model": "blinn-phong", "squarings": 3, "lambda_form": "dot"},
    *({"model": "phong-fast", "squarings": n, "lambda_form": lf} for lf in tp.LAMBDA_FORMS for n in (2, 5)),
]


def _id(opts: dict) -> str:
    fast = f"-n{opts['squarings']}-{opts['lambda_form']}" if opts["model"] == "phong-fast" else ""
    return opts["model"] + fast + ("-two-sided" if opts.get("two_sided") else "")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Export each (options, opset, dtype) once per test session (per xdist worker) and hand out the path."""
    root = tmp_path_factory.mktemp("onnx")
    cache: dict[tuple, object] = {}

    def get(opts: dict, opset: int = 18, dtype: torch.dtype = torch.float32):
        key = (tuple(sorted(opts.items())), opset, dtype)
        if key not in cache:
            name = f"{_id(opts)}-{opset}-{str(dtype).split('.')[-1]}.onnx"
            cache[key] = tponnx.export(root / name, **opts, opset=opset, dtype=dtype)
        return cache[key]

    return get


def _graph(path):
    return onnx.load(str(path)).graph


def _scene(x: dict) -> tuple[tp.Lights, tp.Material]:
    """The Lights and Material that the interface's tensors describe."""
    lights = tp.Lights(*(x[k] for k in tponnx.INPUT_NAMES[3:11]))
    material = tp.Material(x["material_ambient"], x["material_diffuse"], x["material_specular"],
                           x["material_shininess"], x["material_emission"])
    return lights, material


def _reference(x: dict, **opts) -> np.ndarray:
    lights, material = _scene(x)
    return reference_shade(x["normal"], x["position"], x["camera_position"], lights, material,
                           ambient_light=x["ambient_light"], mask=x["mask"], **opts)


# Parity of onnxruntime with torch (both float32), measured on these tests' inputs: at most 1.7e-6 absolute on
# values up to 11, 2.5e-6 relative; these bounds are a few times that (tponnx.TOLERANCES, 1e-4 and 1e-5, are
# what a release promises on any input).
PARITY = {"rtol": 1e-5, "atol": 1e-7}


class TestExport:
    def test_smoke(self, exported):
        path = exported(MODELS[0])
        assert path.exists() and path.stat().st_size > 0
        meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
        assert meta["torchphong.model"] == '"phong"'
        assert meta["torchphong.dtype"] == '"float32"'
        assert meta["torchphong.version"] == tp.__version__

    @pytest.mark.parametrize("opset", [17, 18])
    @pytest.mark.parametrize("dtype", [torch.float32, torch.float16], ids=["float32", "float16"])
    def test_checker(self, exported, opset, dtype):
        model = onnx.load(str(exported(MODELS[-1], opset, dtype)))
        onnx.checker.check_model(model, full_check=True)
        onnx.shape_inference.infer_shapes(model, check_type=True, strict_mode=True)
        assert {o.domain: o.version for o in model.opset_import}[""] == opset

    def test_interface(self, exported):
        g = _graph(exported(MODELS[2]))
        assert [i.name for i in g.input] == list(tponnx.INPUT_NAMES)
        assert [o.name for o in g.output] == ["image"]

        def dims(vi):
            return [d.dim_param or d.dim_value for d in vi.type.tensor_type.shape.dim]

        shapes = {i.name: dims(i) for i in g.input}
        assert shapes["normal"] == ["B", 3, "H", "W"]
        assert shapes["camera_position"] == ["B", 3]
        assert shapes["light_position"] == ["B", "M", 4]
        assert shapes["light_spot_cos_cutoff"] == ["B", "M"]
        assert shapes["material_diffuse"] == ["material_diffuse_batch", "material_diffuse_channels",
                                              "material_diffuse_height", "material_diffuse_width"]
        assert shapes["material_shininess"][1] == 1
        assert shapes["mask"] == ["mask_batch", 1, "H", "W"]
        assert dims(g.output[0]) == ["B", 3, "H", "W"]
        assert {i.type.tensor_type.elem_type for i in g.input} == {onnx.TensorProto.FLOAT}

    def test_every_input_is_used_and_nothing_is_baked(self, exported):
        g = _graph(exported(MODELS[0]))
        consumed = {name for node in g.node for name in node.input}
        assert set(tponnx.INPUT_NAMES) <= consumed
        # No data baked in as initializers or big constants: only scalars and small shape vectors.
        sizes = [int(torch.tensor(list(t.dims)).prod()) if t.dims else 1 for t in g.initializer]
        for node in g.node:
            if node.op_type == "Constant":
                t = node.attribute[0].t
                sizes.append(int(torch.tensor(list(t.dims)).prod()) if t.dims else 1)
        assert max(sizes, default=1) <= 4

    def test_no_loop_over_lights(self, tmp_path):
        # The same graph whichever M the trace saw: nothing per light is unrolled into it.
        graph = tponnx.ShadingGraph("phong-fast", 3, "cross")
        histograms = []
        for m in (2, 6):
            path = tponnx.export_module(graph, tmp_path / f"m{m}.onnx", tponnx.example_inputs(2, 5, 7, m),
                                        dynamic_axes=tponnx.DYNAMIC_AXES)
            histograms.append(collections.Counter(n.op_type for n in _graph(path).node))
        assert histograms[0] == histograms[1]
        # Ambient, diffuse and specular are summed over all M lights at once by matrix products.
        assert histograms[0]["MatMul"] + histograms[0]["Einsum"] >= 3
        assert not {"Loop", "Scan", "If", "SequenceConstruct"} & set(histograms[0])

    def test_standard_ops_only(self, exported):
        g = _graph(exported(MODELS[1]))
        assert {n.domain for n in g.node} <= {"", "ai.onnx"}

    @pytest.mark.parametrize("opset", [19, 20])
    def test_higher_opsets(self, exported, opset):
        report = tponnx.validate(exported(MODELS[0], opset), threads=1)
        assert report.passed, report.table()


class TestParity:
    @pytest.mark.parametrize("opset", [17, 18])
    @pytest.mark.parametrize("opts", MODELS, ids=_id)
    def test_every_model(self, exported, opts, opset):
        report = tponnx.validate(exported(opts, opset), threads=1)
        assert report.passed, report.table()
        assert {c.optimization for c in report.cases} == {"disabled", "all"}
        assert len(report.cases) == 8
        assert all(c.finite for c in report.cases)
        assert report.max_abs_error <= 5e-6  # measured: 1.4e-6 at most over every model and opset

    def test_cases_cover_sizes_and_materials(self, exported):
        report = tponnx.validate(exported(MODELS[0]), threads=1)
        shapes = {c.shape for c in report.cases}
        assert {"B=1 H=5 W=7 M=1", "B=3 H=6 W=4 M=8"} <= shapes
        names = {c.case for c in report.cases}
        assert {"random, per-pixel materials", "random, per-batch materials", "edge cases"} <= names

    def test_example_inputs_exercise_the_models(self):
        # The parity check can only catch a wrong model if the models differ on its inputs. "dot" and
        # "difference" are the same function for unit R and V ((R-V).(R-V)/2 = 1 - R.V), so they may agree.
        x = tponnx.example_inputs(3, 6, 4, 8)
        images = [tponnx.ShadingGraph(**o)(**x) for o in MODELS]
        same = {"dot", "difference"}
        for i in range(len(images)):
            for j in range(i + 1, len(images)):
                a, b = MODELS[i], MODELS[j]
                if a["model"] == b["model"] == "phong-fast" and a["squarings"] == b["squarings"] and \
                        {a["lambda_form"], b["lambda_form"]} == same:
                    continue
                assert (images[i] - images[j]).abs().max() > 1e-3, (a, b)
        assert x["material_shininess"].max() > 128 and x["mask"].min() == 0

    def test_edge_cases_are_finite(self):
        x = tponnx.example_inputs(3, 4, 6, 8, edge_cases=True)
        assert x["material_shininess"].min() == 0 and x["material_shininess"].max() == 256
        assert (x["normal"].flatten(2).norm(dim=1) == 0).any()
        for opts in MODELS:
            assert torch.isfinite(tponnx.ShadingGraph(**opts)(**x)).all()

    def test_wrong_model_fails(self, exported):
        # Checking a phong-fast file against plain Phong must fail: the check is not vacuous.
        report = tponnx.validate(exported(MODELS[-1]), model="phong", threads=1)
        assert not report.passed
        assert "FAIL" in report.table()

    def test_dynamic_shapes(self, exported):
        # One file, three different B/H/W/M, against torch directly.
        path = exported(MODELS[3])
        sess = tponnx.session(path, optimize=True, threads=1)
        graph = tponnx.ShadingGraph(**MODELS[3])
        for b, h, w, m in [(1, 3, 11, 1), (4, 7, 5, 8), (2, 16, 16, 20), (2, 3, 4, 0)]:
            x = tponnx.example_inputs(b, h, w, m, seed=b + m)
            out = tponnx.run(sess, x)["image"]
            assert out.shape == (b, 3, h, w)
            torch.testing.assert_close(out, graph(**x), **PARITY)

    @pytest.mark.parametrize("materials", ["per-batch", "shared"])
    def test_size_one_material_dims(self, exported, materials):
        sess = tponnx.session(exported(MODELS[1]), optimize=False, threads=1)
        x = tponnx.example_inputs(3, 4, 5, 2, materials=materials)
        torch.testing.assert_close(tponnx.run(sess, x)["image"], tponnx.ShadingGraph(**MODELS[1])(**x), **PARITY)

    @pytest.mark.parametrize("opts", [MODELS[0], MODELS[-1]], ids=_id)
    def test_float16(self, exported, opts):
        path = exported(opts, 18, torch.float16)
        report = tponnx.validate(path, threads=1)
        assert report.passed, report.table()
        assert report.dtype == "float16" and report.rtol == tponnx.TOLERANCES[torch.float16]["rtol"]
        # And against float32 torch on the same (float16-rounded) inputs: one rounding of the result apart.
        x = tponnx.example_inputs(2, 6, 5, 4, dtype=torch.float16)
        out = tponnx.run(tponnx.session(path, threads=1), x)["image"]
        assert out.dtype == torch.float16
        ref32 = tponnx.ShadingGraph(**opts)(**{k: v.float() for k, v in x.items()})
        torch.testing.assert_close(out.float(), ref32, rtol=1e-3, atol=1e-4)

    def test_optimization_levels_agree(self, exported):
        path = exported(MODELS[4])
        x = tponnx.example_inputs(2, 6, 6, 5)
        outs = [tponnx.run(tponnx.session(path, optimize=level, threads=1), x)["image"]
                for level in (False, "basic", "extended", True)]
        for o in outs[1:]:
            torch.testing.assert_close(o, outs[0], rtol=1e-6, atol=1e-7)  # measured: identical

    def test_two_sided(self, exported):
        opts = {**MODELS[0], "two_sided": True}
        report = tponnx.validate(exported(opts), threads=1)
        assert report.passed, report.table()
        assert "two-sided" in report.cases[0].model
        assert not tponnx.validate(exported(opts), two_sided=False, threads=1).passed

    def test_user_inputs(self, exported):
        x = tponnx.example_inputs(2, 3, 4, 5, seed=7)
        report = tponnx.validate(exported(MODELS[0]), inputs=[x], threads=1)
        assert report.passed and [c.case for c in report.cases] == ["given set 0"] * 2


class TestNonFinite:
    """One rule in torch and onnxruntime: a NaN or Inf input gives NaN (or Inf) in exactly the pixels it reaches,
    and nowhere else (docs/tensors.md, "Numerics")."""

    KEYS = ["material_shininess", "camera_position", "position", "normal", "light_position", "material_specular"]

    @pytest.mark.parametrize("opts", MODELS[:2] + [MODELS[2], MODELS[4], MODELS[6]], ids=_id)
    def test_nan_and_inf_propagate_alike(self, exported, opts):
        path = exported(opts)
        graph = tponnx.ShadingGraph(opts["model"], opts["squarings"], opts["lambda_form"])
        sessions = [tponnx.session(path, optimize=level, threads=1) for level in (False, True)]
        for key in self.KEYS:
            for value in (float("nan"), float("inf")):
                for layout in ("per-pixel", "shared"):
                    x = tponnx.example_inputs(2, 3, 4, 3, materials=layout, dtype=torch.float32, seed=3)
                    x[key] = x[key].clone()
                    x[key].view(-1)[x[key].numel() // 2] = value
                    with torch.no_grad():
                        ref = graph(**x)
                    for sess in sessions:
                        out = tponnx.run(sess, x)["image"]
                        assert torch.equal(torch.isnan(out), torch.isnan(ref)), (key, value, layout)
                        assert torch.equal(torch.isinf(out), torch.isinf(ref)), (key, value, layout)
                        torch.testing.assert_close(out.nan_to_num(0, 0, 0), ref.nan_to_num(0, 0, 0), **PARITY)
                    per_pixel = key in ("material_shininess", "position", "normal", "material_specular")
                    if per_pixel and layout == "per-pixel":
                        # A per-pixel input reaches its own pixel only (if it is not masked): the others stay finite.
                        assert int((~torch.isfinite(ref)).any(1).sum()) <= 1, (key, value)

    def test_whole_nan_camera_and_shininess(self, exported):
        # One input NaN in every value (the shininess, the camera), in phong-fast with each lambda form.
        for opts in MODELS[2::2]:
            path = exported(opts)
            graph = tponnx.ShadingGraph(opts["model"], opts["squarings"], opts["lambda_form"])
            for key in ("material_shininess", "camera_position"):
                x = tponnx.example_inputs(2, 3, 4, 3, dtype=torch.float32)
                x[key] = torch.full_like(x[key], float("nan"))
                with torch.no_grad():
                    ref = graph(**x)
                out = tponnx.run(tponnx.session(path, optimize=True, threads=1), x)["image"]
                fg = x["mask"].bool().expand_as(ref)
                assert torch.isnan(ref[fg]).all() and torch.isnan(out[fg]).all(), (opts, key)
                assert torch.equal(torch.isnan(out), torch.isnan(ref))


class TestReference:
    """onnxruntime against the independent float64 reference, not against torchphong itself."""

    @pytest.mark.parametrize("opts", [MODELS[0], MODELS[1], MODELS[-1]], ids=_id)
    @pytest.mark.parametrize("materials", ["per-pixel", "shared"])
    def test_matches_reference(self, exported, opts, materials):
        sess = tponnx.session(exported(opts), threads=1)
        x = tponnx.example_inputs(2, 4, 5, 3, materials=materials, seed=3)
        out = tponnx.run(sess, x)["image"].double().numpy()
        ref = _reference(x, **opts)
        assert ref.max() > 1.0 and x["mask"].min() == 0
        # measured: 3.1e-7 at most (float32 graph against float64)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6)

    @pytest.mark.parametrize("opts", [MODELS[0], MODELS[-1]], ids=_id)
    def test_edge_cases_match_reference(self, exported, opts):
        # Every guarded case of example_inputs(edge_cases=True), light 0 exactly on surface pixel 3 included: the
        # vector to the light is formed explicitly, so it is exactly 0 there in both runtimes (a matmul form of
        # L.N = x.N - P.N left a residual in onnxruntime that lit the pixel).
        sess = tponnx.session(exported(opts), threads=1)
        x = tponnx.example_inputs(2, 4, 5, 3, edge_cases=True)
        out = tponnx.run(sess, x)["image"].double().numpy()
        ref = _reference(x, **opts)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6)


class TestStandardSet:
    def test_manifest(self, tmp_path):
        import json

        manifest = manifest_tools.export_standard_set(tmp_path, opsets=(17,), dtypes=(torch.float16,),
                                                      models=manifest_tools.STANDARD_MODELS[-1:], threads=1)
        assert manifest == json.loads((tmp_path / "manifest.json").read_text())
        assert manifest["passed"] and len(manifest["models"]) == 1
        entry = manifest["models"][0]
        assert entry["file"] == "phong-fast-n6-cross-opset17-float16.onnx" and (tmp_path / entry["file"]).exists()
        assert entry["options"] == {"model": "phong-fast", "squarings": 6, "lambda_form": "cross",
                                    "two_sided": False, "dtype": "float16"}
        assert entry["opset"] == 17
        assert [i["name"] for i in entry["inputs"]] == list(tponnx.INPUT_NAMES)
        assert entry["inputs"][3] == {"name": "light_position", "shape": ["B", "M", 4], "dtype": "float16"}
        assert entry["outputs"] == [{"name": "image", "shape": ["B", 3, "H", "W"], "dtype": "float16"}]
        assert set(entry["versions"]) >= {"torch", "onnx", "onnxruntime", "torchphong"}
        assert entry["parity"]["passed"] and len(entry["parity"]["cases"]) == 8
        assert entry["parity"]["rtol"] == tponnx.TOLERANCES[torch.float16]["rtol"]
        assert "PASS: 8/8" in (tmp_path / "parity_report.txt").read_text()

    def test_exception(self, tmp_path):
        with pytest.raises(ValueError, match="opsets"):
            manifest_tools.export_standard_set(tmp_path, opsets=(15,))
        with pytest.raises(ValueError, match="dtype"):
            manifest_tools.export_standard_set(tmp_path, dtypes=(torch.bfloat16,))


class MaterialNet(nn.Module):
    """A small CNN predicting material maps from an image, followed by the shading layer: one graph."""

    def __init__(self) -> None:
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(3, 8, 3, padding=1), nn.ReLU(), nn.Conv2d(8, 8, 3, padding=1))
        self.shading = tponnx.ShadingGraph("blinn-phong")

    def forward(self, photo, normal, position, camera_position, light_position, light_diffuse, light_specular,
                light_ambient, light_attenuation, light_spot_direction, light_spot_cos_cutoff, light_spot_exponent,
                ambient_light, mask):
        h = self.body(photo)
        kd, ks = torch.sigmoid(h[:, 0:3]), torch.sigmoid(h[:, 3:6])
        shininess = 1.0 + 255.0 * torch.sigmoid(h[:, 6:7])
        emission = 0.05 * torch.sigmoid(h[:, 7:8])
        return self.shading(normal, position, camera_position, light_position, light_diffuse, light_specular,
                            light_ambient, light_attenuation, light_spot_direction, light_spot_cos_cutoff,
                            light_spot_exponent, 0.2 * kd, kd, ks, emission, shininess, ambient_light, mask)


def _net_inputs(b, h, w, m, seed=0):
    x = tponnx.example_inputs(b, h, w, m, seed=seed)
    photo = torch.rand(b, 3, h, w, generator=torch.Generator().manual_seed(seed))
    keep = [k for k in tponnx.INPUT_NAMES if not k.startswith("material_")]
    return {"photo": photo, **{k: x[k] for k in keep}}


@pytest.fixture(scope="module")
def net_file(tmp_path_factory):
    torch.manual_seed(0)
    net = MaterialNet().eval()
    axes = {k: v for k, v in tponnx.DYNAMIC_AXES.items() if not k.startswith("material_")}
    axes["photo"] = {0: "B", 2: "H", 3: "W"}
    path = tponnx.export_module(net, tmp_path_factory.mktemp("net") / "net.onnx", _net_inputs(2, 6, 9, 3),
                                dynamic_axes=axes, opset=18, metadata={"torchphong.network": "MaterialNet"})
    return net, path


class TestComposed:
    def test_one_checked_graph(self, net_file):
        _, path = net_file
        model = tponnx.load(path)  # checker (full_check) and strict shape inference
        ops = collections.Counter(n.op_type for n in model.graph.node)
        shading = collections.Counter(n.op_type for n in _graph(tponnx.export_module(
            tponnx.ShadingGraph("phong"), path.parent / "alone.onnx", tponnx.example_inputs(2, 6, 9, 3),
            dynamic_axes=tponnx.DYNAMIC_AXES)).node)
        assert ops["Conv"] == 2 and ops["MatMul"] == shading["MatMul"] >= 3
        assert model.graph.input[0].name == "photo" and [o.name for o in model.graph.output] == ["image"]

    def test_parity(self, net_file):
        net, path = net_file
        sets = [_net_inputs(1, 5, 7, 1, seed=1), _net_inputs(3, 8, 6, 8, seed=2)]
        report = tponnx.compare(net, path, sets, **tponnx.TOLERANCES[torch.float32], model_name="MaterialNet",
                                threads=1)
        assert report.passed, report.table()
        assert len(report.cases) == 4 and all(c.finite for c in report.cases)


@pytest.fixture(scope="module")
def sess(tmp_path_factory):
    path = tponnx.export(tmp_path_factory.mktemp("run") / "p.onnx")
    return tponnx.session(path, threads=1)


class TestSessionRun:
    def test_smoke(self, sess):
        x = tponnx.example_inputs(1, 2, 3, 3)  # 3 lights: with 1, these 6 pixels get no highlight
        out = tponnx.run(sess, x)
        assert list(out) == ["image"] and out["image"].shape == (1, 3, 2, 3)
        assert isinstance(out["image"], torch.Tensor)
        # the values: tp.shade of the same inputs (float32 parity), and the float64 reference
        lights, material = _scene(x)
        ref = tp.shade(x["normal"], x["position"], x["camera_position"], lights, material,
                       ambient_light=x["ambient_light"], mask=x["mask"])
        assert float(ref.abs().max()) > 0.1
        torch.testing.assert_close(out["image"], ref, **PARITY)
        np.testing.assert_allclose(out["image"].double().numpy(), _reference(x), rtol=0, atol=1e-6)

    def test_numpy_and_noncontiguous_inputs(self, sess):
        x = tponnx.example_inputs(2, 4, 3, 2)
        ref = tponnx.run(sess, x)["image"]
        y = {k: v.numpy() for k, v in x.items()}
        y["normal"] = x["normal"].transpose(2, 3).contiguous().transpose(2, 3)  # same values, other strides
        torch.testing.assert_close(tponnx.run(sess, y)["image"], ref, rtol=0, atol=0)

    def test_exception(self, sess):
        x = tponnx.example_inputs(1, 2, 3, 1)
        with pytest.raises(ValueError, match="missing mask"):
            tponnx.run(sess, {k: v for k, v in x.items() if k != "mask"})
        with pytest.raises(ValueError, match="unexpected colour"):
            tponnx.run(sess, {**x, "colour": x["mask"]})
        with pytest.raises(TypeError, match="normal: expected dtype float32"):
            tponnx.run(sess, {**x, "normal": x["normal"].double()})
        with pytest.raises(ValueError, match=r"normal: expected shape \(B, 3, H, W\), got \(1, 4, 2, 3\)"):
            tponnx.run(sess, {**x, "normal": torch.zeros(1, 4, 2, 3)})
        with pytest.raises(ValueError, match=r"light_position: expected shape"):
            tponnx.run(sess, {**x, "light_position": torch.zeros(1, 4)})
        with pytest.raises(TypeError, match="mask: expected a torch.Tensor or numpy array"):
            tponnx.run(sess, {**x, "mask": [[1.0]]})
        with pytest.raises(ValueError, match="onnxruntime: "):  # sizes that do not broadcast at run time
            tponnx.run(sess, {**x, "position": torch.zeros(1, 3, 5, 5)})

    def test_session_exception(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="no such file"):
            tponnx.session(tmp_path / "none.onnx")
        (tmp_path / "bad.onnx").write_bytes(b"\x08\x07garbage")
        with pytest.raises(ValueError, match="onnxruntime cannot load it"):
            tponnx.session(tmp_path / "bad.onnx")
        with pytest.raises(ValueError, match="optimize"):
            tponnx.session(tmp_path / "bad.onnx", optimize="fast")
        with pytest.raises(ValueError, match="threads"):
            tponnx.session(tmp_path / "bad.onnx", threads=0)


class TestErrors:
    def test_missing_file(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="none.onnx: no such file"):
            tponnx.validate(tmp_path / "none.onnx")
        with pytest.raises(IsADirectoryError, match="is a folder"):
            tponnx.validate(tmp_path)

    def test_empty_corrupt_truncated(self, exported, tmp_path):
        (tmp_path / "empty.onnx").write_bytes(b"")
        with pytest.raises(ValueError, match="empty file"):
            tponnx.validate(tmp_path / "empty.onnx")
        (tmp_path / "corrupt.onnx").write_bytes(b"\xff" * 64)
        with pytest.raises(ValueError, match="corrupt.onnx: not a readable ONNX model"):
            tponnx.validate(tmp_path / "corrupt.onnx")
        data = exported(MODELS[0]).read_bytes()
        for cut in (len(data) // 2, len(data) - 7, 100):
            (tmp_path / "cut.onnx").write_bytes(data[:cut])
            with pytest.raises(ValueError, match=r"cut.onnx: (not a readable ONNX model|fails the ONNX checker)"):
                tponnx.validate(tmp_path / "cut.onnx")

    def test_wrong_graph_inputs(self, tmp_path):
        class Other(nn.Module):
            def forward(self, normal, colour):
                return normal * colour

        path = tponnx.export_module(Other(), tmp_path / "other.onnx",
                                    {"normal": torch.rand(1, 3, 2, 2), "colour": torch.rand(1, 3, 2, 2)},
                                    dynamic_axes={"normal": {0: "B"}})
        with pytest.raises(ValueError, match=r"not the torchphong shading interface: missing position, .*"
                                             r"; unexpected colour"):
            tponnx.validate(path)

    def test_fixed_axes_are_rejected(self, tmp_path):
        path = tponnx.export_module(tponnx.ShadingGraph(), tmp_path / "fixed.onnx", tponnx.example_inputs())
        with pytest.raises(ValueError, match=r"normal: axis 0 \(B\) is fixed to 2; expected a dynamic axis"):
            tponnx.validate(path)

    @pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning", "ignore::DeprecationWarning")
    def test_opset_out_of_range(self, tmp_path):
        for opset in (16, 21, "18"):
            with pytest.raises((ValueError, TypeError), match="opset"):
                tponnx.export(tmp_path / "x.onnx", opset=opset)
        assert not (tmp_path / "x.onnx").exists()
        # A file written by another tool at opset 16, otherwise the interface: named as an opset problem.
        path = tmp_path / "o16.onnx"
        torch.onnx.export(tponnx.ShadingGraph(), tuple(tponnx.example_inputs().values()), str(path), dynamo=False,
                          input_names=list(tponnx.INPUT_NAMES), output_names=["image"],
                          dynamic_axes=tponnx.DYNAMIC_AXES, opset_version=16)
        with pytest.raises(ValueError, match=r"opset 16 is outside the supported range 17\.\.20"):
            tponnx.validate(path, model="phong")

    def test_wrong_input_shapes(self, exported):
        path = exported(MODELS[0])
        x = tponnx.example_inputs(2, 3, 4, 5)
        with pytest.raises(ValueError, match=r"inputs\[0\]: normal: expected shape \(B, 3, H, W\), got \(2, 3, 3\)"):
            tponnx.validate(path, inputs=[{**x, "normal": x["normal"][..., 0]}])
        with pytest.raises(ValueError, match=r"material_diffuse: expected shape .* each axis 1 or"):
            tponnx.validate(path, inputs=[{**x, "material_diffuse": torch.rand(2, 3, 2, 4)}])
        with pytest.raises(ValueError, match=r"light_diffuse: expected shape \(B, M, 3\) with M=5"):
            tponnx.validate(path, inputs=[{**x, "light_diffuse": torch.rand(2, 4, 3)}])
        with pytest.raises(ValueError, match="missing mask"):
            tponnx.validate(path, inputs=[{k: v for k, v in x.items() if k != "mask"}])
        with pytest.raises(TypeError, match="expected dtype torch.float32"):
            tponnx.validate(path, inputs=[{k: v.double() for k, v in x.items()}])
        with pytest.raises(ValueError, match=r"shapes\[0\]: expected \(B, H, W, M\)"):
            tponnx.validate(path, shapes=[(1, 2, 3)])
        with pytest.raises(ValueError, match=r"shapes\[1\]: expected \(B, H, W, M\)"):
            tponnx.validate(path, shapes=[(1, 2, 3, 4), (0, 2, 3, 4)])

    def test_no_metadata(self, exported, tmp_path):
        model = onnx.load(str(exported(MODELS[0])))
        del model.metadata_props[:]
        path = tmp_path / "bare.onnx"
        onnx.save(model, str(path))
        with pytest.raises(ValueError, match="no torchphong metadata naming its model; pass model="):
            tponnx.validate(path)
        with pytest.raises(ValueError, match="no torchphong metadata for squarings"):
            tponnx.validate(path, model="phong-fast")
        assert tponnx.validate(path, model="phong", threads=1).passed

    def test_bad_export_arguments(self, tmp_path):
        with pytest.raises(ValueError, match="model: expected one of"):
            tponnx.export(tmp_path / "x.onnx", model="gouraud")
        with pytest.raises(ValueError, match="squarings"):
            tponnx.export(tmp_path / "x.onnx", model="phong-fast", squarings=17)
        with pytest.raises(ValueError, match="dtype: expected torch.float32 or torch.float16"):
            tponnx.export(tmp_path / "x.onnx", dtype=torch.float64)
        with pytest.raises(TypeError, match="path: expected a str or os.PathLike"):
            tponnx.export(3)

    @pytest.mark.parametrize("tolerances,match", [
        ({"atol": float("inf")}, "expected finite tolerances"), ({"rtol": float("inf")}, "expected finite"),
        ({"atol": float("nan")}, "expected >= 0"), ({"rtol": float("nan")}, "expected >= 0"),
        ({"atol": -1e-9}, r"rtol, atol: expected >= 0, got 0.0001, -1e-09"), ({"rtol": -1.0}, "expected >= 0")])
    def test_tolerances_must_be_finite_and_non_negative(self, exported, tolerances, match):
        path = exported(MODELS[0])
        with pytest.raises(ValueError, match=match):
            tponnx.validate(path, **tolerances)
        x = tponnx.example_inputs(1, 2, 3, 1, dtype=torch.float32)
        with pytest.raises(ValueError, match=match):
            tponnx.compare(tponnx.ShadingGraph(), path, [x], **{"rtol": 1e-4, "atol": 1e-5, **tolerances})
        with pytest.raises(TypeError, match="atol: expected a float, got str"):
            tponnx.validate(path, atol="1e-5")
        assert tponnx.validate(path, rtol=0, atol=1e-5, shapes=[(1, 2, 3, 1)], threads=1).passed

    def test_two_sided_override_must_be_a_bool(self, exported):
        with pytest.raises(TypeError, match="two_sided: expected a bool, got str"):
            tponnx.validate(exported(MODELS[0]), two_sided="no")

    @pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
    def test_written_files_follow_the_umask(self, tmp_path, umask):
        old = os.umask(umask)
        try:
            path = tponnx.export(tmp_path / "m.onnx")
            tponnx.export(path)  # replacing an existing file gives it the same mode
        finally:
            os.umask(old)
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
        assert [p.name for p in tmp_path.iterdir()] == ["m.onnx"]  # no temporary file left behind
        assert tponnx.validate(path, shapes=[(1, 2, 3, 1)], threads=1).passed

    def test_failed_export_leaves_nothing(self, tmp_path):
        class Broken(nn.Module):
            def forward(self, *x):
                raise RuntimeError("broken")

        with pytest.raises(RuntimeError, match="broken"):
            tponnx.export_module(Broken(), tmp_path / "b.onnx", tponnx.example_inputs())
        assert list(tmp_path.iterdir()) == []

    def test_never_unpickles(self, exported, monkeypatch):
        def refuse(*args, **kwargs):
            raise AssertionError("pickle must not be used to load models")

        monkeypatch.setattr(pickle, "load", refuse)
        monkeypatch.setattr(pickle, "loads", refuse)
        monkeypatch.setattr(torch, "load", refuse)
        assert tponnx.validate(exported(MODELS[0]), shapes=[(1, 2, 3, 2)], threads=1).passed


class TestModule:
    def test_module(self):
        # ShadingGraph is tp.shade with the interface's tensors gathered into Lights and Material.
        x = tponnx.example_inputs(2, 3, 5, 4, dtype=torch.float32)
        names = tponnx.INPUT_NAMES
        lights = tp.Lights(*(x[k] for k in names[3:11]))
        material = tp.Material(x["material_ambient"], x["material_diffuse"], x["material_specular"],
                               x["material_shininess"], x["material_emission"])
        ref = tp.shade(x["normal"], x["position"], x["camera_position"], lights, material,
                       ambient_light=x["ambient_light"], mask=x["mask"], model="phong-fast", squarings=2,
                       lambda_form="difference")
        out = tponnx.ShadingGraph("phong-fast", 2, "difference")(**x)
        torch.testing.assert_close(out, ref, rtol=0, atol=0)
        assert "phong-fast" in repr(tponnx.ShadingGraph("phong-fast"))

    def test_exception(self):
        with pytest.raises(ValueError, match="lambda_form"):
            tponnx.ShadingGraph("phong-fast", 3, "sum")
        with pytest.raises(TypeError, match="two_sided"):
            tponnx.ShadingGraph(two_sided=1)
        with pytest.raises(ValueError, match="num_lights: expected an int >= 0"):
            tponnx.example_inputs(num_lights=-1)
        with pytest.raises(ValueError, match="height: expected an int >= 1"):
            tponnx.example_inputs(height=0)
        with pytest.raises(ValueError, match="materials"):
            tponnx.example_inputs(materials="texture")
