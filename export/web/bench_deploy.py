"""The figures of the "Deploying" section of docs/onnx.md: parity and speed of each way to run an exported graph.

    python export/web/bench_deploy.py [--repeats 20] [--threads 1]

Parity: ``tp.onnx.validate`` (the cases of ``torchphong check``) on every model and lambda form, opsets 17-20,
float16, two-sided and a visibility graph, in Python onnxruntime, onnxruntime-node and onnxruntime-web (WASM,
headless Chromium); the largest error over every case, float32 and float16 apart. Speed: the median of
``--repeats`` timed runs after a warm-up of one 512x512 frame lit by 4 lights (``serve_web.demo_inputs``) with
the phong graph, in each runtime at ``--threads`` intra-op threads, and for ``export/run_numpy.py`` (onnxruntime,
numpy, no torch) the graph plus its 8-bit sRGB encoding. Needs ``bash export/web/setup.sh``.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import torchphong as tp
from torchphong.cli.serve_web import demo_inputs
from torchphong.onnx import js_runtime, parity

EXPORTS = [
    {"model": "phong", "opset": 17}, {"model": "blinn-phong"},
    {"model": "phong-fast", "squarings": 2, "lambda_form": "dot", "opset": 19},
    {"model": "phong-fast", "squarings": 5, "lambda_form": "difference", "opset": 20},
    {"model": "phong-fast", "squarings": 3, "lambda_form": "cross"},
    {"model": "phong", "dtype": torch.float16},
    {"model": "phong-fast", "squarings": 3, "lambda_form": "cross", "dtype": torch.float16},
    {"model": "blinn-phong", "two_sided": True}, {"model": "phong", "visibility": True},
]


def run_numpy_module():
    path = Path(__file__).resolve().parents[1] / "run_numpy.py"
    spec = importlib.util.spec_from_file_location("run_numpy", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    runtimes = {"python": parity.PythonRuntime(), "node": js_runtime.NodeRuntime(), "web": js_runtime.WebRuntime()}
    with tempfile.TemporaryDirectory() as tmp:
        files = [tp.onnx.export(Path(tmp) / f"m{i}.onnx", **o) for i, o in enumerate(EXPORTS)]
        for name, rt in runtimes.items():
            reports = tp.onnx.validate_many(files, runtime=rt, threads=args.threads)
            for dtype in ("float32", "float16"):
                rs = [r for r in reports if r.dtype == dtype]
                worst = max(c.max_abs_error for r in rs for c in r.cases)
                # the largest fraction of the allowed error, atol + rtol |torch|, is at most this
                tol = parity.TOLERANCES[getattr(torch, dtype)]
                print(f"parity {name:6s} {dtype}: {sum(r.passed for r in rs)}/{len(rs)} files pass, "
                      f"max abs err {worst:.2e} (atol {tol['atol']:g}, rtol {tol['rtol']:g})")
        x = demo_inputs(512, 512)
        phong = tp.onnx.export(Path(tmp) / "phong.onnx", model="phong")
        job = parity.RunJob(phong, (x,), ("all",), threads=args.threads, repeats=args.repeats)
        for name, rt in runtimes.items():
            laps = rt([job])[0].times_ms["all"][0]
            print(f"speed  {name:6s}: {statistics.median(laps):7.1f} ms per 512x512 frame, 4 lights "
                  f"(median of {len(laps)}; {rt.name})")
        rn = run_numpy_module()
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = args.threads
        sess = ort.InferenceSession(str(phong), sess_options=opts, providers=["CPUExecutionProvider"])
        feed = {k: np.ascontiguousarray(v.numpy()) for k, v in x.items()}
        rn.to_srgb8(sess.run(["image"], feed)[0])
        laps = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            rn.to_srgb8(sess.run(["image"], feed)[0])
            laps.append((time.perf_counter() - t0) * 1e3)
        print(f"speed  numpy : {statistics.median(laps):7.1f} ms per 512x512 frame, 4 lights, with the 8-bit sRGB "
              f"encoding (median of {len(laps)}; export/run_numpy.py, onnxruntime {ort.__version__})")


if __name__ == "__main__":
    main()
