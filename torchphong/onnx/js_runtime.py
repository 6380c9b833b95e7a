"""The parity check's JavaScript runtimes: onnxruntime-node, and onnxruntime-web in headless Chromium.

Both are :class:`~torchphong.onnx.parity.ParityRuntime`\\ s: :func:`~torchphong.onnx.validate` (and
``torchphong check --runtime node|web``) hands them the same cases as the Python runtime, and compares, tabulates
and decides exactly as for it. The cases cross as files in a fresh temporary folder: ``manifest.json``
(names, dtypes, shapes, file names), the model, and every input and output tensor as raw little-endian bytes
(float32, or float16 for a float16 export), never as text. ``js/cases.mjs`` runs them in both runtimes:

- node: ``node js/node_runner.mjs NODE_MODULES FOLDER`` (onnxruntime-node, CPU);
- web: a server on ``127.0.0.1`` (``torchphong.onnx.web_server``) serves ``js/runner.html``, onnxruntime-web's
  WASM build and the folder; ``torchphong.onnx.cdp.Chromium`` opens the page headless; the page ``PUT``\\ s
  the raw outputs back. The server and the browser are stopped in ``finally``, with deadlines on everything.

The npm packages are pinned in the repository's ``export/web/package.json`` and installed, with Chromium, by
``bash export/web/setup.sh``; :func:`node_modules` finds them (``TORCHPHONG_WEB_MODULES`` points elsewhere).
A missing piece is an ``OSError`` of one line that says what to install (``torchphong check`` exits 2).

Example:
    >>> import os, tempfile, pytest
    >>> try:
    ...     runtime = NodeRuntime()
    ... except OSError:
    ...     pytest.skip("onnxruntime-node not installed")
    >>> from torchphong.onnx import export, validate
    >>> report = validate(export(os.path.join(tempfile.mkdtemp(), "p.onnx")), shapes=[(1, 2, 3, 1)], runtime=runtime)
    >>> report.passed, report.runtime.startswith("onnxruntime-node")
    (True, True)
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .cdp import BrowserError, Chromium
from .parity import RunFailure, RunJob, RunResult
from .web_server import Route, serve

__all__ = ["NodeRuntime", "WebRuntime", "node_modules", "find_chromium", "find_node", "JS_DIR", "SETUP",
           "MODULES_ENV", "runtime"]

JS_DIR = Path(__file__).resolve().parent / "js"
"""The JavaScript this package ships (``cases.mjs``, ``node_runner.mjs``, ``runner.html``)."""

SETUP = "bash export/web/setup.sh"
"""The one command that installs Chromium (apt) and the pinned npm packages (``npm ci`` in ``export/web``)."""

MODULES_ENV = "TORCHPHONG_WEB_MODULES"
"""Environment variable naming a ``node_modules`` folder holding onnxruntime-web and onnxruntime-node."""

CHROMIUM_ENV = "TORCHPHONG_CHROMIUM"
"""Environment variable naming the Chromium binary (default: ``chromium`` on the ``PATH``)."""

_PACKAGES = {"node": ("onnxruntime-node", "package.json"), "web": ("onnxruntime-web", "dist/ort.wasm.min.js")}
_NUMPY = {"float32": np.float32, "float16": np.float16, "float64": np.float64, "int64": np.int64,
          "int32": np.int32, "bool": np.bool_}
_TORCH_DTYPES = {torch.float32: "float32", torch.float16: "float16", torch.float64: "float64",
                 torch.int64: "int64", torch.int32: "int32", torch.bool: "bool"}


def _install_hint(what: str) -> str:
    return f"{what}: run `{SETUP}` (installs Chromium with apt and the pinned npm packages with npm ci)"


def node_modules(package: str = "web", where: str | os.PathLike | None = None) -> Path:
    """The ``node_modules`` folder holding ``onnxruntime-web`` (``package="web"``) or ``onnxruntime-node``.

    Looks in ``where``, then ``$TORCHPHONG_WEB_MODULES``, then ``export/web/node_modules`` below the current
    folder and below the checkout this package is in.

    Raises:
        OSError: not found; one line naming the places looked and the command that installs it.
    """
    name, marker = _PACKAGES[package]
    if where is not None:
        candidates = [Path(where)]
    elif os.environ.get(MODULES_ENV):
        candidates = [Path(os.environ[MODULES_ENV])]
    else:
        candidates = list(dict.fromkeys([Path.cwd() / "export/web/node_modules",
                                         Path(__file__).resolve().parents[2] / "export/web/node_modules"]))
    for folder in candidates:
        if (folder / name / marker).is_file():
            return folder
    looked = ", ".join(str(c) for c in candidates)
    raise OSError(_install_hint(f"{name} is not installed (looked in {looked})"))


def find_node() -> str:
    """The ``node`` binary; ``OSError`` (one line, what to install) when there is none."""
    node = shutil.which("node")
    if node is None:
        raise OSError(_install_hint("node is not installed (not on PATH)"))
    return node


def find_chromium() -> str:
    """The Chromium binary (``$TORCHPHONG_CHROMIUM``, else ``chromium`` on the ``PATH``); ``OSError`` if none."""
    given = os.environ.get(CHROMIUM_ENV)
    if given:
        if not (os.path.isfile(given) and os.access(given, os.X_OK)):
            raise OSError(f"{CHROMIUM_ENV}={given}: not an executable file")
        return given
    for name in ("chromium", "chromium-browser"):
        found = shutil.which(name)
        if found:
            return found
    raise OSError(_install_hint("Chromium is not installed (no chromium on PATH)"))


def _write_cases(jobs: Sequence[RunJob], folder: Path, provider: str, threads: int | None) -> None:
    """The manifest, the models and every input tensor as raw bytes, into ``folder``."""
    manifest: dict = {"provider": provider, "threads": threads, "jobs": []}
    for j, job in enumerate(jobs):
        model = f"model_{j}.onnx"
        shutil.copyfile(job.path, folder / model)
        cases = []
        for i, x in enumerate(job.input_sets):
            specs = []
            for name, value in x.items():
                if not isinstance(value, Tensor) or value.dtype not in _TORCH_DTYPES:
                    raise TypeError(f"{name}: expected a float32 or float16 torch.Tensor, got {value!r:.60}")
                file = f"in_{j}_{i}_{name}.bin"
                # Raw little-endian bytes of a C-contiguous array: what the JS typed array reads back.
                arr = np.ascontiguousarray(value.detach().cpu().numpy())
                arr.astype(arr.dtype.newbyteorder("<"), copy=False).tofile(folder / file)
                specs.append({"name": name, "dtype": _TORCH_DTYPES[value.dtype], "shape": list(arr.shape),
                              "file": file})
            cases.append({"inputs": specs})
        manifest["jobs"].append({"model": model, "levels": list(job.levels), "repeats": job.repeats,
                                 "cases": cases})
    (folder / "manifest.json").write_text(json.dumps(manifest))


def _read_results(jobs: Sequence[RunJob], folder: Path, runtime: str) -> list[RunResult]:
    """result.json and the raw output tensors back into :class:`RunResult`\\ s."""
    try:
        data = json.loads((folder / "result.json").read_text())
    except (OSError, ValueError) as exc:
        raise OSError(f"{runtime}: wrote no readable result.json: {exc}") from None
    if len(data.get("jobs", [])) != len(jobs):
        raise OSError(f"{runtime}: result.json has {len(data.get('jobs', []))} jobs, expected {len(jobs)}")
    results = []
    for job, got in zip(jobs, data["jobs"]):
        result = RunResult(outputs={}, times_ms={})
        for level in job.levels:
            outs: list[list[Tensor] | RunFailure] = []
            times: list[list[float]] = []
            for case in got["levels"].get(level, []):
                if "error" in case:
                    outs.append(RunFailure(str(case["error"])))
                    times.append([])
                    continue
                tensors = []
                for spec in case["outputs"]:
                    dtype = np.dtype(_NUMPY[spec["dtype"]]).newbyteorder("<")
                    arr = np.fromfile(folder / spec["file"], dtype=dtype)
                    count = int(np.prod(spec["shape"])) if spec["shape"] else 1
                    if arr.size != count:
                        raise OSError(f"{runtime}: {spec['file']} holds {arr.size} values, its shape "
                                      f"{spec['shape']} has {count}")
                    tensors.append(torch.from_numpy(arr.astype(arr.dtype.newbyteorder("="))
                                                    .reshape(spec["shape"])))
                outs.append(tensors)
                times.append([float(t) for t in case.get("times_ms", [])])
            result.outputs[level] = outs
            result.times_ms[level] = times
        results.append(result)
    return results


class NodeRuntime:
    """onnxruntime-node (CPU), in one ``node`` process per batch of jobs.

    Args:
        modules: the ``node_modules`` folder (default: :func:`node_modules`).
        timeout: seconds the node process may take.

    Raises:
        OSError: node or onnxruntime-node is missing (one line: what to install).
    """

    def __init__(self, modules: str | os.PathLike | None = None, timeout: float = 300.0) -> None:
        self.node = find_node()
        self.modules = node_modules("node", modules)
        self.timeout = timeout
        version = json.loads((self.modules / "onnxruntime-node/package.json").read_text())["version"]
        self.name = f"onnxruntime-node {version} (CPU)"

    def __call__(self, jobs: Sequence[RunJob]) -> list[RunResult]:
        threads = next((j.threads for j in jobs if j.threads), None)
        with tempfile.TemporaryDirectory(prefix="torchphong-node-") as tmp:
            folder = Path(tmp)
            _write_cases(jobs, folder, "cpu", threads)
            proc = subprocess.Popen([self.node, str(JS_DIR / "node_runner.mjs"), str(self.modules), str(folder)],
                                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    start_new_session=True)
            try:
                out, err = proc.communicate(timeout=self.timeout)
            except subprocess.TimeoutExpired:
                raise OSError(f"{self.name}: did not finish within {self.timeout:g} s") from None
            finally:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)  # node and anything it started
                    proc.wait()
            if proc.returncode != 0:
                lines = [ln for ln in (err or out).splitlines() if ln.strip()]
                detail = next((ln for ln in lines if "Error" in ln), lines[-1] if lines else "no output")
                raise OSError(f"{self.name}: node exited with status {proc.returncode}: {detail.strip()[:400]}")
            results = _read_results(jobs, folder, self.name)
        return results


class WebRuntime:
    """onnxruntime-web (WASM execution provider) in headless Chromium, one browser per batch of jobs.

    Args:
        modules: the ``node_modules`` folder holding onnxruntime-web (default: :func:`node_modules`).
        chromium: the browser binary (default: :func:`find_chromium`).
        timeout: seconds the page may take to run every case.

    Raises:
        OSError: Chromium or onnxruntime-web is missing (one line: what to install).
    """

    def __init__(self, modules: str | os.PathLike | None = None, chromium: str | None = None,
                 timeout: float = 300.0) -> None:
        self.chromium = chromium or find_chromium()
        self.modules = node_modules("web", modules)
        self.timeout = timeout
        version = json.loads((self.modules / "onnxruntime-web/package.json").read_text())["version"]
        self.name = f"onnxruntime-web {version} (WASM, Chromium)"

    def routes(self, data: Path) -> dict[str, Route]:
        """What the check's server serves: the runner page, onnxruntime-web's WASM build, the case folder."""
        dist = self.modules / "onnxruntime-web" / "dist"
        return {
            "/": Route(files={"runner.html": JS_DIR / "runner.html", "cases.mjs": JS_DIR / "cases.mjs"}),
            "/ort/": Route(dist, allow=lambda rest: rest.startswith("ort") and rest.endswith((".js", ".mjs", ".wasm"))
                           and "/" not in rest),
            "/data/": Route(data, writable=True),
        }

    def __call__(self, jobs: Sequence[RunJob]) -> list[RunResult]:
        threads = next((j.threads for j in jobs if j.threads), None)
        with tempfile.TemporaryDirectory(prefix="torchphong-web-") as tmp:
            folder = Path(tmp)
            _write_cases(jobs, folder, "wasm", threads)
            try:
                with serve(self.routes(folder)) as url, Chromium(self.chromium, timeout=60) as browser:
                    product = browser.version()
                    page = browser.open(f"{url}/runner.html")
                    done = browser.wait_for(page, "window.tpResult", timeout=self.timeout)
                    isolated = browser.evaluate(page, "self.crossOriginIsolated")
                    runtime = browser.evaluate(page, "ort.env.versions.web")
            except BrowserError as exc:
                raise OSError(f"{self.name}: {exc}") from None
            if not done.get("ok"):
                raise OSError(f"{self.name}: the page failed: {done.get('error', '')[:600]}")
            self.name = f"onnxruntime-web {runtime} (WASM, {product}, cross-origin isolated: {isolated})"
            return _read_results(jobs, folder, self.name)


def runtime(name: str, modules: str | os.PathLike | None = None):
    """The :class:`~torchphong.onnx.parity.ParityRuntime` called ``name``: ``"python"``, ``"node"`` or ``"web"``.

    Raises:
        ValueError: another name. OSError: the runtime is not installed.
    """
    if name == "python":
        from .parity import PythonRuntime

        return PythonRuntime()
    if name == "node":
        return NodeRuntime(modules)
    if name == "web":
        return WebRuntime(modules)
    raise ValueError(f"runtime: expected 'python', 'node' or 'web', got {name!r}")
