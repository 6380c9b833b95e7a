"""The parity check in onnxruntime-node (``torchphong check --runtime node``): the same cases, comparison, table
and exit codes as the Python runtime, on every model and lambda form, float16, opsets 17-20 and dynamic shapes.

These tests need node and ``bash export/web/setup.sh`` (part of the README's test command); without them they
fail with the install line, never skip.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import torchphong as tp
from torchphong.cli import main
from torchphong.onnx import js_runtime, parity

pytest.importorskip("onnxruntime")
pytestmark = pytest.mark.xdist_group("node")  # one worker: the exported set and the runtime are built once

tponnx = tp.onnx

@pytest.fixture(scope="module")
def node() -> js_runtime.NodeRuntime:
    try:
        return js_runtime.NodeRuntime()
    except OSError as exc:  # a failure, not a skip: CI installs these through the README's test command
        pytest.fail(f"onnxruntime-node is not set up: {exc}")


def test_every_model_form_opset_and_dtype(parity_files, node):
    reports = tponnx.validate_many(list(parity_files.values()), runtime=node)
    for name, report in zip(parity_files, reports):
        assert report.passed, f"{name}\n{report.table()}"
        assert report.runtime.startswith("onnxruntime-node 1.31.1")
        assert len(report.cases) == 8 and {c.optimization for c in report.cases} == {"disabled", "all"}
        assert all(c.finite and not c.error for c in report.cases)
        # The Python runtime's tolerances hold with a wide margin: measured max abs error 4.8e-7 (float32).
        if report.dtype == "float32":
            assert report.max_abs_error <= 5e-6, name
    assert {r.opset for r in reports} == {17, 18, 19, 20}
    assert {r.dtype for r in reports} == {"float32", "float16"}
    assert {c.model for r in reports for c in r.cases} >= {"phong", "blinn-phong", "phong-fast n=2 dot",
                                                           "phong-fast n=5 difference", "phong-fast n=3 cross"}


def test_outputs_are_node_s_own(parity_files, node):
    """The tensors come back from node, as raw bytes: equal to Python onnxruntime's to float32 rounding, and
    in the graph's dtype (float16 for a float16 export)."""
    for name in ("fast-n3-cross-18", "fast-n3-cross-float16"):
        dtype = torch.float16 if "float16" in name else torch.float32
        x = tponnx.example_inputs(2, 6, 5, 4, dtype=dtype, seed=3)
        job = parity.RunJob(parity_files[name], (x,), ("all",))
        got = node([job])[0].outputs["all"][0]
        want = parity.PythonRuntime()([job])[0].outputs["all"][0]
        assert got[0].dtype == dtype and got[0].shape == (2, 3, 6, 5)
        torch.testing.assert_close(got[0].float(), want[0].float(), rtol=1e-5, atol=1e-6)
        assert got[0].float().abs().max() > 0.1  # not an empty image


def test_inputs_cross_as_raw_binaries(tmp_path, parity_files):
    x = tponnx.example_inputs(1, 3, 4, 2, dtype=torch.float16)
    js_runtime._write_cases([parity.RunJob(parity_files["phong-float16"], (x,))], tmp_path, "cpu", None)
    manifest = json.loads((tmp_path / "manifest.json").read_text())
    spec = {s["name"]: s for s in manifest["jobs"][0]["cases"][0]["inputs"]}
    normal = spec["normal"]
    assert normal["dtype"] == "float16" and normal["shape"] == [1, 3, 3, 4]
    raw = (tmp_path / normal["file"]).read_bytes()
    assert len(raw) == 2 * 36  # two bytes a value: binary float16, not text
    np.testing.assert_array_equal(np.frombuffer(raw, "<f2").reshape(1, 3, 3, 4), x["normal"].numpy())


def test_dynamic_shapes(parity_files, node):
    # One session per level runs every shape: B, H, W and M all change between runs.
    shapes = [(1, 3, 11, 1), (4, 7, 5, 8), (2, 16, 16, 20), (1, 3, 4, 0)]
    report = tponnx.validate(parity_files["blinn-phong-18"], shapes=shapes, runtime=node)
    assert report.passed, report.table()
    assert {c.shape for c in report.cases} == {"B=1 H=3 W=11 M=1", "B=4 H=7 W=5 M=8", "B=2 H=16 W=16 M=20",
                                               "B=1 H=3 W=4 M=0"}


def test_no_lights_in_a_batch_is_reported(parity_files, node):
    """onnxruntime 1.31.1 (node, web, and Python alike; Python's 1.32.0 is right) returns garbage for M = 0 with
    B >= 2 once its "extended" optimizations run: the check must say so, not pass. If this starts passing, the
    pinned onnxruntime fixed it: update the "Deploying" section of docs/onnx.md."""
    report = tponnx.validate(parity_files["blinn-phong-18"], shapes=[(2, 3, 4, 0), (3, 3, 4, 0)],
                             optimize=("disabled", "basic", "all"), runtime=node)
    failed = {(c.optimization, c.shape) for c in report.cases if not c.passed}
    assert failed == {("all", "B=2 H=3 W=4 M=0"), ("all", "B=3 H=3 W=4 M=0")}, report.table()
    assert not report.passed and report.table().splitlines()[-1].startswith("FAIL: 4/6 cases")


def test_wrong_model_fails(parity_files, node):
    report = tponnx.validate(parity_files["fast-n3-cross-18"], model="phong", runtime=node)
    assert not report.passed and "FAIL" in report.table()


class Broken:
    """A runtime that hands node a corrupt model in place of the file (the Python side checked the real one)."""

    def __init__(self, inner, bad: Path):
        self.inner, self.bad, self.name = inner, bad, inner.name

    def __call__(self, jobs):
        return self.inner([parity.RunJob(self.bad, j.input_sets, j.levels, j.threads) for j in jobs])


def test_unloadable_graph_is_a_failure_with_node_s_error(parity_files, node, tmp_path, monkeypatch, capsys):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07" + b"\xff" * 64)
    monkeypatch.setattr(js_runtime, "runtime", lambda name, modules=None: Broken(node, bad))
    assert main(["check", str(parity_files["phong-17"]), "--runtime", "node"]) == 1
    out = capsys.readouterr().out
    assert "FAIL (runtime error)" in out and "runtime error (ort opt disabled): cannot load the graph: " in out
    assert out.splitlines()[-1].startswith("FAIL: 0/8 cases")


def test_cli_pass_and_json(parity_files, tmp_path, capsys):
    report = tmp_path / "r.json"
    assert main(["check", str(parity_files["fast-n5-difference-20"]), "--runtime", "node", "--json", str(report)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[-1].startswith("PASS: 8/8 cases within rtol 0.0001, atol 1e-05 (float32, opset 20)")
    assert "onnxruntime-node 1.31.1" in out[-1]
    data = json.loads(report.read_text())
    assert data["passed"] and data["runtime"].startswith("onnxruntime-node")


def test_cli_fail_exits_1(parity_files, capsys):
    assert main(["check", str(parity_files["phong-17"]), "--runtime", "node", "--model", "blinn-phong"]) == 1
    assert "FAIL" in capsys.readouterr().out


def test_missing_node_says_what_to_install(parity_files, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("PATH", str(tmp_path))  # no node on it
    assert main(["check", str(parity_files["phong-17"]), "--runtime", "node"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "node is not installed" in err and "bash export/web/setup.sh" in err


def test_missing_modules_says_what_to_install(parity_files, tmp_path, capsys):
    assert shutil.which("node")
    assert main(["check", str(parity_files["phong-17"]), "--runtime", "node", "--node-modules", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"onnxruntime-node is not installed (looked in {tmp_path})" in err
    assert "bash export/web/setup.sh" in err
