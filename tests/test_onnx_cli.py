"""The ``torchphong export`` and ``torchphong check`` commands, and torchphong without the [onnx] extra."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from reference import reference_shade

import torchphong as tp
from torchphong.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _needs_onnx():
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")


@pytest.fixture(scope="module")
def fast_file(tmp_path_factory):
    _needs_onnx()
    path = tmp_path_factory.mktemp("cli") / "fast.onnx"
    assert main(["export", str(path), "--model", "phong-fast", "--squarings", "4", "--lambda-form", "cross",
                 "--opset", "17"]) == 0
    return path


class TestExportCommand:
    def test_smoke(self, fast_file, capsys):
        import onnx

        meta = {p.key: json.loads(p.value) for p in onnx.load(str(fast_file)).metadata_props
                if p.key != "torchphong.version"}
        assert meta["torchphong.model"] == "phong-fast" and meta["torchphong.squarings"] == 4
        assert meta["torchphong.lambda_form"] == "cross"
        assert {o.domain: o.version for o in onnx.load(str(fast_file)).opset_import}[""] == 17

    def test_file_computes_the_reference(self, fast_file):
        # The file the command wrote shades like phong-fast n=4 cross, by the float64 reference (not torchphong).
        tponnx = tp.onnx
        x = tponnx.example_inputs(2, 4, 5, 3, seed=5)
        out = tponnx.run(tponnx.session(fast_file, threads=1), x)["image"].double().numpy()
        lights = tp.Lights(*(x[k] for k in tponnx.INPUT_NAMES[3:11]))
        material = tp.Material(x["material_ambient"], x["material_diffuse"], x["material_specular"],
                               x["material_shininess"], x["material_emission"])
        ref = reference_shade(x["normal"], x["position"], x["camera_position"], lights, material,
                              ambient_light=x["ambient_light"], mask=x["mask"], model="phong-fast", squarings=4,
                              lambda_form="cross")
        assert ref.max() > 1.0
        np.testing.assert_allclose(out, ref, rtol=0, atol=2e-6)  # measured: 6.0e-7

    def test_check_flag_and_float16(self, tmp_path, capsys):
        _needs_onnx()
        path = tmp_path / "sub" / "half.onnx"
        path.parent.mkdir()  # export refuses a missing folder, as every command does (it used to create it)
        assert main(["export", str(path), "--dtype", "float16", "--check"]) == 0
        out = capsys.readouterr().out
        assert out.startswith(f"wrote {path} (phong, opset 18, float16")
        assert "PASS: 8/8 cases" in out and "float16" in out

    def test_exception(self, tmp_path, capsys):
        _needs_onnx()
        assert main(["export", str(tmp_path / "x.onnx"), "--opset", "12"]) == 2
        err = capsys.readouterr().err
        assert err == "torchphong export: error: --opset: expected an ONNX opset in 17..20, got 12\n"
        assert main(["export", str(tmp_path / "x.onnx"), "--model", "phong-fast", "--squarings", "40"]) == 2
        assert capsys.readouterr().err == "torchphong export: error: --squarings: expected n in 0..16, got 40\n"
        with pytest.raises(SystemExit) as exc:
            main(["export", str(tmp_path / "x.onnx"), "--model", "gouraud"])
        assert exc.value.code == 2
        assert not (tmp_path / "x.onnx").exists()


    @pytest.mark.parametrize("where,message", [
        ("missing/x.onnx", "out: folder "),
        (".", "out: expected a file to write, got the folder"),
    ])
    def test_out_refused_like_render(self, tmp_path, monkeypatch, capsys, where, message):
        # No folder is created (render and demo refuse a missing one too), and it is checked before the export.
        import torchphong.cli.export as export

        monkeypatch.chdir(tmp_path)
        monkeypatch.setattr(export, "onnx_tools", lambda: pytest.fail("exported before the path was checked"))
        assert main(["export", where]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"torchphong export: error: {message}") and err.count("\n") == 1
        assert not (tmp_path / "missing").exists()


    def test_write_failure_names_the_path_given(self, tmp_path, monkeypatch, capsys):
        # The export writes a temporary file beside the target and renames it; a refusal the checks before the
        # work cannot see names the file the user gave, not the temporary one.
        _needs_onnx()
        import torchphong.onnx.exporter as exporter

        def refuse(path):
            raise FileNotFoundError(2, "No such file or directory", str(path.parent / ".x.onnx.1234.tmp.onnx"))

        monkeypatch.setattr(exporter, "_new_temporary_file", refuse)
        target = tmp_path / "x.onnx"
        assert main(["export", str(target)]) == 2
        err = capsys.readouterr().err
        assert err == f"torchphong export: error: out: cannot write {str(target)!r}: No such file or directory\n"

    @pytest.mark.skipif(not (Path("/proc").is_dir() and os.access("/proc", os.W_OK)),
                        reason="the refusal comes from the kernel when /proc looks writable (root on Linux)")
    def test_proc(self, capsys):
        _needs_onnx()
        assert main(["export", "/proc/x.onnx"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("torchphong export: error: out: cannot write '/proc/x.onnx': ") and ".tmp" not in err
        assert err.count("\n") == 1


class TestCheckCommand:
    def test_pass_table(self, fast_file, capsys):
        assert main(["check", str(fast_file), "--threads", "1"]) == 0
        out = capsys.readouterr().out.splitlines()
        assert out[0] == f"{fast_file}:"
        header = out[1].split()
        assert header[:3] == ["case", "shape", "model"] and "abs" in header and "rel" in header
        rows = [line for line in out[3:-1]]
        assert len(rows) == 8 and all(line.rstrip().endswith("pass") for line in rows)
        assert any("B=3 H=6 W=4 M=8" in r and "phong-fast n=4 cross" in r for r in rows)
        assert out[-1].startswith("PASS: 8/8 cases within rtol 0.0001, atol 1e-05 (float32, opset 17)")

    def test_fail_exits_nonzero(self, fast_file, capsys, tmp_path):
        report = tmp_path / "r.json"
        assert main(["check", str(fast_file), "--model", "blinn-phong", "--shapes", "2,8,8,4", "1x5x6x8",
                     "--json", str(report)]) == 1
        out = capsys.readouterr().out
        assert "FAIL" in out and "B=1 H=5 W=6 M=8" in out
        data = json.loads(report.read_text())
        assert data["passed"] is False and len(data["cases"]) == 4

    def test_json_refused_before_the_check(self, tmp_path, monkeypatch, capsys):
        import torchphong.cli.check as check

        monkeypatch.setattr(check, "onnx_tools", lambda: pytest.fail("checked before --json was"))
        assert main(["check", str(tmp_path / "any.onnx"), "--json", str(tmp_path / "missing" / "r.json")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("torchphong check: error: --json: folder ") and err.count("\n") == 1

    @pytest.mark.parametrize("content", [None, b"", b"\x00\xff" * 40, "truncated"])
    def test_bad_file(self, fast_file, tmp_path, capsys, content):
        path = tmp_path / "bad.onnx"
        if content == "truncated":
            path.write_bytes(fast_file.read_bytes()[:2000])
        elif content is not None:
            path.write_bytes(content)
        assert main(["check", str(path)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith(f"torchphong check: error: {path}: ")
        assert "Traceback" not in err

    @pytest.mark.parametrize("shape", ["1,2,3", "-1,2,3,4", "1,0,3,4", "1,2,3,-1"])
    def test_bad_shapes_argument(self, fast_file, capsys, shape):
        # "-1,2,3,4" is a value of --shapes, not an unknown option; argparse's refusal is one line, naming it.
        with pytest.raises(SystemExit) as exc:
            main(["check", str(fast_file), "--shapes", shape])
        assert exc.value.code == 2
        assert capsys.readouterr().err == (f"torchphong check: error: argument --shapes: expected B,H,W,M (ints, B, H, "
                                           f"W >= 1, M >= 0), got {shape!r} (see torchphong check --help)\n")

    @pytest.mark.parametrize("argv,message", [
        (["--threads", "0"], "--threads: expected a thread count >= 1, got 0"),
        (["--threads", "-2"], "--threads: expected a thread count >= 1, got -2"),
        (["--rtol", "-1"], "--rtol: expected a finite tolerance >= 0, got -1.0"),
        (["--atol", "nan"], "--atol: expected a finite tolerance >= 0, got nan"),
        (["--rtol", "inf"], "--rtol: expected a finite tolerance >= 0, got inf"),
        (["--squarings", "17"], "--squarings: expected n in 0..16, got 17"),
    ])
    def test_options_in_their_own_words(self, fast_file, monkeypatch, capsys, argv, message):
        import torchphong.cli.check as check

        monkeypatch.setattr(check, "onnx_tools", lambda: pytest.fail("checked before the options were"))
        assert main(["check", str(fast_file), *argv]) == 2
        assert capsys.readouterr().err == f"torchphong check: error: {message}\n"

    def test_subprocess_one_line(self, tmp_path):
        # The installed entry point: one line on stderr, exit 2, no traceback.
        _needs_onnx()
        bad = tmp_path / "bad.onnx"
        bad.write_bytes(b"not an onnx file at all")
        proc = subprocess.run([sys.executable, "-m", "torchphong", "check", str(bad)], cwd=ROOT,
                              capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2
        assert proc.stderr.count("\n") == 1 and "not a readable ONNX model" in proc.stderr


def test_without_the_onnx_extra(tmp_path):
    # onnx and onnxruntime hidden: torchphong imports, tp.onnx is there, using it names the extra.
    script = textwrap.dedent("""
        import sys
        class Block:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in ("onnx", "onnxruntime", "onnxscript"):
                    raise ImportError(f"No module named {name!r}", name=name)
        sys.meta_path.insert(0, Block())
        import torchphong as tp
        x = tp.onnx.example_inputs(1, 2, 3, 1)
        assert tp.onnx.ShadingGraph()(**x).shape == (1, 3, 2, 3)
        try:
            tp.onnx.export("x.onnx")
        except ImportError as exc:
            assert "pip install 'torchphong[onnx]'" in str(exc), exc
        else:
            raise AssertionError("export worked without onnx")
        from torchphong.cli import main
        sys.exit(main(["check", "x.onnx"]))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=120,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("torchphong check: error: torchphong.onnx needs onnx and onnxruntime")
    assert proc.stderr.count("\n") == 1


def test_serve_web_refuses_a_graph_that_is_not_torchphongs(tmp_path, monkeypatch, capsys):
    """A valid ONNX file without the shading interface: one line and exit 2, as ``check`` says it, before any
    server starts (the server is stubbed, so a regression fails here instead of serving forever)."""
    _needs_onnx()
    import onnx
    from onnx import TensorProto, helper

    import torchphong.onnx.js_runtime as js_runtime

    def no_server(*args, **kwargs):
        raise AssertionError("serve-web started a server for a graph the page cannot run")

    monkeypatch.setattr("torchphong.onnx.web_server.serve", no_server)
    monkeypatch.setattr(js_runtime, "node_modules", lambda kind, folder=None: tmp_path)  # no install needed
    x = helper.make_tensor_value_info("X", TensorProto.FLOAT, [1, 3])
    y = helper.make_tensor_value_info("Y", TensorProto.FLOAT, [1, 3])
    graph = helper.make_graph([helper.make_node("Relu", ["X"], ["Y"])], "relu", [x], [y])
    relu = tmp_path / "relu.onnx"
    onnx.save(helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)]), str(relu))
    assert main(["check", str(relu)]) == 2
    refused = capsys.readouterr().err
    assert refused.startswith(f"torchphong check: error: {relu}: graph inputs are not the torchphong shading "
                              "interface: missing normal")
    assert main(["serve-web", "--port", "0", "--model", str(relu)]) == 2
    err = capsys.readouterr().err
    assert err == refused.replace("torchphong check: error: ", "torchphong serve-web: error: --model: ")
