"""onnxruntime-web (WASM) in headless Chromium: the parity check (``torchphong check --runtime web``), the live
page (``export/web/index.html``) against torch, ``torchphong serve-web``, and that no browser or server is left.

These tests need Chromium and ``bash export/web/setup.sh`` (part of the README's test command); without them
they fail with the install line, never skip. Each test that needs a browser starts one, for all its cases.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import torch

import torchphong as tp
from torchphong.cli import main
from torchphong.cli.serve_web import demo_inputs, page_routes
from torchphong.onnx import js_runtime, parity
from torchphong.onnx.cdp import BrowserError, Chromium
from torchphong.onnx.web_server import Route, serve

pytest.importorskip("onnxruntime")
pytestmark = pytest.mark.xdist_group("web")  # one worker: the exported set is built once

ROOT = Path(__file__).resolve().parents[1]
tponnx = tp.onnx

@pytest.fixture(scope="module")
def web() -> js_runtime.WebRuntime:
    try:
        return js_runtime.WebRuntime()
    except OSError as exc:  # a failure, not a skip: CI installs these through the README's test command
        pytest.fail(f"onnxruntime-web in Chromium is not set up: {exc}")


def _group_alive(pgid: int) -> list[int]:
    """Processes of process group ``pgid`` still running (from /proc, zombies excluded)."""
    alive = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            alive.append(int(stat.parent.name))
    return alive


def test_every_model_form_opset_and_dtype_in_one_browser(parity_files, web):
    reports = tponnx.validate_many(list(parity_files.values()), runtime=web)
    for name, report in zip(parity_files, reports):
        assert report.passed, f"{name}\n{report.table()}"
        assert re.match(r"onnxruntime-web 1\.31\.1 \(WASM, Chrome/\d+", report.runtime), report.runtime
        assert len(report.cases) == 8 and {c.optimization for c in report.cases} == {"disabled", "all"}
        assert all(c.finite and not c.error for c in report.cases)
        if report.dtype == "float32":
            assert report.max_abs_error <= 5e-6, name  # measured: 4.8e-7 at most, the tolerance's atol is 1e-5
    assert {r.opset for r in reports} == {17, 18, 19, 20} and {r.dtype for r in reports} == {"float32", "float16"}
    assert "cross-origin isolated: True" in reports[0].runtime  # the server's COOP/COEP headers took effect


def test_dynamic_shapes_and_a_wrong_model(parity_files, web):
    shapes = [(1, 3, 11, 1), (4, 7, 5, 8), (2, 16, 16, 20), (1, 3, 4, 0)]
    pair = [parity_files["fast-n5-difference-20"], parity_files["fast-n3-cross-18"]]
    good, wrong = tponnx.validate_many(pair, shapes=shapes, runtime=web, model="phong-fast", squarings=5,
                                       lambda_form="difference")
    assert good.passed, good.table()
    assert {c.shape for c in good.cases} == {"B=1 H=3 W=11 M=1", "B=4 H=7 W=5 M=8", "B=2 H=16 W=16 M=20",
                                             "B=1 H=3 W=4 M=0"}
    assert not wrong.passed  # n=3 cross checked as n=5 difference: the web outputs are really compared


def test_unloadable_graph_is_a_failure_with_the_runtime_s_error(parity_files, web, tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x08\x07" + b"\xff" * 64)
    x = tponnx.example_inputs(1, 2, 3, 1)
    good_job = parity.RunJob(parity_files["phong-17"], (x,), ("all",))
    results = web([parity.RunJob(bad, (x, x), ("disabled", "all")), good_job])
    failures = results[0].outputs["disabled"] + results[0].outputs["all"]
    assert all(isinstance(f, parity.RunFailure) for f in failures)
    assert failures[0].message.startswith("cannot load the graph: ") and len(failures[0].message) > 30
    assert isinstance(results[1].outputs["all"][0], list)  # the other file still ran, in the same page
    plan = parity._plan(tponnx.ShadingGraph(), parity_files["phong-17"], [x, x], 1e-4, 1e-5, (False, True), None,
                        "phong")
    report = parity._judge(plan, results[0], web.name)
    assert not report.passed and "FAIL (runtime error)" in report.table()
    assert f"runtime error (ort opt all): {failures[0].message}" in report.table()


def test_cli_web_pass_and_missing_chromium(parity_files, tmp_path, monkeypatch, capsys):
    out_json = tmp_path / "r.json"
    assert main(["check", str(parity_files["phong-float16"]), "--runtime", "web", "--json", str(out_json)]) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    assert last.startswith("PASS: 8/8 cases within rtol 0.002, atol 0.0001 (float16, opset 18)")
    assert "onnxruntime-web 1.31.1 (WASM" in last and json.loads(out_json.read_text())["passed"]
    monkeypatch.setenv("PATH", str(tmp_path))  # no chromium on it
    monkeypatch.delenv(js_runtime.CHROMIUM_ENV, raising=False)
    assert main(["check", str(parity_files["phong-float16"]), "--runtime", "web"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Chromium is not installed" in err and "bash export/web/setup.sh" in err


def _wait_group_exit(pgid: int, timeout: float) -> list[int]:
    """Wait until every process of group ``pgid`` has exited, or ``timeout`` s; the ones still running.

    Each wait is on a process's own exit (a pidfd turns readable when it exits, child or not), so the timeout is
    only a bound for a browser that never goes: the call returns as soon as the group is gone.
    """
    deadline = time.monotonic() + timeout
    while (alive := _group_alive(pgid)) and time.monotonic() < deadline:
        try:
            fd = os.pidfd_open(alive[0])
        except ProcessLookupError:  # exited between the listing and here
            continue
        except (AttributeError, OSError):  # no pidfd (before Linux 5.3): poll
            time.sleep(0.05)
            continue
        try:
            select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        finally:
            os.close(fd)
    return alive


def test_browser_never_outlives_its_block():
    # No wall-clock guess can fail this test on a loaded machine: the deadlines are bounds for a browser that
    # never answers (a generous 120 s) and a command that cannot be answered (a promise that never settles,
    # given 1 s), and the exit of the group is waited for process by process (up to 60 s).
    pid = None
    with pytest.raises(BrowserError, match="did not answer"):
        with Chromium(js_runtime.find_chromium(), timeout=120) as browser:
            pid = browser.pid
            page = browser.open("about:blank")
            assert browser.evaluate(page, "1 + 1") == 2
            assert len(_group_alive(pid)) >= 2  # the browser and its helpers, one process group
            browser.evaluate(page, "new Promise(() => {})", timeout=1)  # raises out of the block
    assert pid is not None and browser.pid is None
    assert _wait_group_exit(pid, timeout=60) == []


def _srgb8(linear: torch.Tensor) -> np.ndarray:
    """(1, 3, H, W) linear -> (H, W, 3) 8-bit sRGB, from IEC 61966-2-1 (written here, not the page's code)."""
    x = linear[0].permute(1, 2, 0).double().clamp(0, 1).numpy()
    s = np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)
    return np.floor(s * 255 + 0.5).astype(int)


def _torch_render(x: dict, model: str, light: list[float], shininess: float) -> np.ndarray:
    pos = x["light_position"].clone()
    pos[:, 0, :3] = torch.tensor(light)
    lights = tp.Lights(pos, *(x[f"light_{n}"] for n in ("diffuse", "specular", "ambient", "attenuation",
                                                           "spot_direction", "spot_cos_cutoff", "spot_exponent")))
    material = tp.Material(x["material_ambient"], x["material_diffuse"], x["material_specular"],
                           torch.full((1, 1, 1, 1), float(shininess)), x["material_emission"])
    image = tp.shade(x["normal"], x["position"], x["camera_position"], lights, material,
                     ambient_light=x["ambient_light"], mask=x["mask"], model=model)
    return _srgb8(image)


def _canvas(browser: Chromium, page: str, upload: Path, name: str) -> np.ndarray:
    """The page's canvas pixels, PUT by the page as raw RGBA bytes (no text encoding)."""
    w, h = browser.evaluate(page, f"""(async () => {{
        const c = document.getElementById('canvas');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        const r = await fetch('upload/{name}', {{method: 'PUT', body: d}});
        if (!r.ok) throw new Error('upload: ' + r.status);
        return [c.width, c.height]; }})()""")
    rgba = np.frombuffer((upload / name).read_bytes(), np.uint8).reshape(h, w, 4)
    return rgba[..., :3].astype(int)


def _move(browser: Chromium, page: str, slider: str, value: float, frames: int) -> None:
    browser.evaluate(page, f"""(() => {{ const e = document.getElementById('{slider}');
        e.value = '{value}'; e.dispatchEvent(new Event('input')); }})()""")
    browser.wait_for(page, f"window.tpPage.frames >= {frames} || window.tpPage.error", timeout=60)
    assert browser.evaluate(page, "window.tpPage.error") is None


def test_live_page_shades_like_torch(tmp_path):
    x = demo_inputs(48, 64)
    gbuffer = Path(tponnx.save_inputs(tmp_path / "scene.npz", x))
    models = {"phong": Path(tponnx.export(tmp_path / "phong.onnx", model="phong")),
              "blinn-phong": Path(tponnx.export(tmp_path / "blinn.onnx", model="blinn-phong")),
              "phong float16": Path(tponnx.export(tmp_path / "half.onnx", model="phong", dtype=torch.float16))}
    upload = tmp_path / "upload"
    upload.mkdir()
    with serve(page_routes(models, gbuffer, tmp_path, upload=upload)) as url, \
            Chromium(js_runtime.find_chromium(), timeout=60) as browser:
        page = browser.open(f"{url}/")
        browser.wait_for(page, "window.tpPage && (window.tpPage.frames >= 1 || window.tpPage.error)", timeout=60)
        assert browser.evaluate(page, "window.tpPage.error") is None
        first = _canvas(browser, page, upload, "first.rgba")
        settings = browser.evaluate(page, "window.tpPage.settings")
        assert settings == {"model": 0, "light": [2, 2, 0], "shininess": 32}  # the G-buffer's light 0, alpha
        np.testing.assert_allclose(first, _torch_render(x, "phong", [2, 2, 0], 32), atol=1, rtol=0)

        _move(browser, page, "light-x", -1.5, 2)
        moved = _canvas(browser, page, upload, "moved.rgba")
        assert browser.evaluate(page, "window.tpPage.settings") == {"model": 0, "light": [-1.5, 2, 0],
                                                                    "shininess": 32}
        assert (np.abs(moved - first).max(-1) > 8).mean() > 0.05  # the highlight moved: the canvas changed
        want = _torch_render(x, "phong", [-1.5, 2, 0], 32)
        assert np.abs(moved - want).max() <= 1  # 8-bit rounding at most (measured: identical)

        _move(browser, page, "shininess", 4, 3)
        _move(browser, page, "model", 1, 4)
        blinn = _canvas(browser, page, upload, "blinn.rgba")
        assert np.abs(blinn - _torch_render(x, "blinn-phong", [-1.5, 2, 0], 4)).max() <= 1
        assert np.abs(blinn - _torch_render(x, "phong", [-1.5, 2, 0], 4)).max() > 8  # really the other model

        _move(browser, page, "model", 2, 5)  # a float16 export: the page casts its float32 G-buffer
        half = _canvas(browser, page, upload, "half.rgba")
        assert np.abs(half - _torch_render(x, "phong", [-1.5, 2, 0], 4)).max() <= 2  # float16 (measured: 1 level)


def _get(url: str) -> tuple[int, dict, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, dict(exc.headers), b""


def test_serve_web_serves_only_the_page(tmp_path):
    model = Path(tponnx.export(tmp_path / "p.onnx", model="phong"))
    gbuffer = Path(tponnx.save_inputs(tmp_path / "g.npz", demo_inputs(8, 8)))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "torchphong", "serve-web", "--port", "0", "--model", str(model),
                             "--gbuffer", str(gbuffer)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=tmp_path)
    try:
        line = proc.stdout.readline()
        url = re.search(r"http://127\.0\.0\.1:\d+", line).group(0)
        status, headers, body = _get(f"{url}/")
        assert status == 200 and b"page.mjs" in body
        assert headers["Cross-Origin-Opener-Policy"] == "same-origin"
        assert headers["Cross-Origin-Embedder-Policy"] == "require-corp"
        config = json.loads(_get(f"{url}/config.json")[2])
        assert config["models"][0]["name"] == "p" and _get(f"{url}/{config['models'][0]['url']}")[2] == \
            model.read_bytes()
        assert _get(f"{url}/ort/ort.wasm.min.js")[0] == 200
        assert _get(f"{url}/ort/ort-wasm-simd-threaded.wasm")[1]["Content-Type"] == "application/wasm"
        for path in ("/package.json", "/setup.sh", "/ort/../package.json", "/ort/%2e%2e/package.json",
                     "/ort/../../onnxruntime-node/package.json", "/models/../g.npz", "/node_modules/"):
            assert _get(url + path)[0] == 404, path
        put = urllib.request.Request(f"{url}/models/x.bin", data=b"1", method="PUT")
        with pytest.raises(urllib.error.HTTPError, match="405"):
            urllib.request.urlopen(put, timeout=10)
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0  # SIGTERM stops it as Ctrl-C does


def test_serve_web_without_onnxruntime_web(tmp_path, capsys):
    assert main(["serve-web", "--node-modules", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "onnxruntime-web is not installed" in err and "bash export/web/setup.sh" in err


def test_serve_web_reads_its_files_before_serving(tmp_path, parity_files, capsys, monkeypatch):
    """A file the page could not use is one line and exit 2 before any server starts, never a broken page."""

    def no_server(*args, **kwargs):
        raise AssertionError("serve-web started a server for a file the page cannot use")

    monkeypatch.setattr("torchphong.onnx.web_server.serve", no_server)
    x = tponnx.example_inputs(1, 4, 5, 2)
    good = Path(tponnx.save_inputs(tmp_path / "good.npz", x))
    (tmp_path / "text.npz").write_text("not a zip")
    np.savez_compressed(tmp_path / "packed.npz", **{k: v.numpy() for k, v in x.items()})
    np.savez(tmp_path / "partial.npz", normal=x["normal"].numpy())
    np.savez(tmp_path / "double.npz", **{k: v.double().numpy() for k, v in x.items()})
    (tmp_path / "bad.onnx").write_bytes(b"garbage")
    cases = {
        ("--gbuffer", "text.npz"): "is not a .npz of graph inputs",
        ("--gbuffer", "packed.npz"): "is compressed",
        ("--gbuffer", "partial.npz"): "missing position",
        ("--gbuffer", "double.npz"): "expected float32 or float16",
        ("--model", "bad.onnx"): "not a readable ONNX model",
    }
    for (option, name), message in cases.items():
        assert main(["serve-web", "--port", "0", option, str(tmp_path / name)]) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, (name, err)
    # A visibility graph needs a G-buffer with the visibility.
    args = ["serve-web", "--port", "0", "--gbuffer", str(good), "--model", str(parity_files["phong-visibility"])]
    assert main(args) == 2
    assert "takes light_visibility" in capsys.readouterr().err


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    command = re.search(r"Install the test extras and run the tests:\n\n```bash\n(.+)\n```", readme).group(1)
    assert "bash export/web/setup.sh" in command  # the browser and node pieces are part of the test command
    ci = (ROOT / ".ci" / "run").read_text().splitlines()
    assert ci[ci.index("# README test command:") + 1] == command


def test_server_keeps_to_its_folders(tmp_path):
    inside, outside = tmp_path / "served", tmp_path / "secret.txt"
    inside.mkdir()
    (inside / "a.bin").write_bytes(b"\x00\x01")
    outside.write_text("not for the page")
    (inside / "link.txt").symlink_to(outside)
    with serve({"/data/": Route(inside, writable=True)}) as url:
        assert _get(f"{url}/data/a.bin")[2] == b"\x00\x01"
        for path in ("/data/../secret.txt", "/data/%2e%2e/secret.txt", "/data/link.txt", "/secret.txt"):
            assert _get(url + path)[0] == 404, path
        for name, code in (("b.bin", 201), ("..%2fescape.bin", 400), ("sub/c.bin", 400)):
            req = urllib.request.Request(f"{url}/data/{name}", data=b"xyz", method="PUT")
            try:
                with urllib.request.urlopen(req, timeout=10) as r:
                    status = r.status
            except urllib.error.HTTPError as exc:
                status = exc.code
            assert status == code, name
    assert (inside / "b.bin").read_bytes() == b"xyz" and sorted(p.name for p in tmp_path.iterdir()) == \
        ["secret.txt", "served"]


def test_serve_web_and_check_help_is_plain(capsys):
    from torchphong.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, type(parser._subparsers._group_actions[0])))
    for command in ("serve-web", "check"):
        assert all(a.help for a in sub.choices[command]._actions), command
        with pytest.raises(SystemExit):
            parser.parse_args([command, "--help"])
        text = capsys.readouterr().out
        assert "``" not in text and ":func:" not in text and "--node-modules" in text
