"""``torchphong check FILE``: run an exported shading graph in onnxruntime against torchphong and print the table.

``--runtime node`` runs the same cases in onnxruntime-node, ``--runtime web`` in onnxruntime-web (WASM) inside
headless Chromium; both need ``bash export/web/setup.sh`` once. Exits 0 when every case is within tolerance, 1
when one is not (a graph the runtime cannot load or run fails, with the runtime's own message), 2 on bad input
(a missing or corrupt file, a graph without the shading interface, an unsupported opset, a runtime that is not
installed).
"""

from __future__ import annotations

import argparse
import json
import math
import re

from .._checks import MAX_SQUARINGS
from ..shading import LAMBDA_FORMS, MODELS
from ._output import check_output_file


def _shape(text: str) -> tuple[int, int, int, int]:
    parts = text.replace("x", ",").split(",")
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected B,H,W,M (ints, B, H, W >= 1, M >= 0), got {text!r}") from None
    if len(values) != 4 or min(values[:3]) < 1 or values[3] < 0:
        raise argparse.ArgumentTypeError(f"expected B,H,W,M (ints, B, H, W >= 1, M >= 0), got {text!r}")
    return values  # type: ignore[return-value]


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("check", help="check an exported ONNX file against torchphong in onnxruntime",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    # argparse reads a word that starts with '-' as an option unless it is a plain number: a B,H,W,M with a
    # negative entry is a value of --shapes, to be refused by _shape with the option's name.
    p._negative_number_matcher = re.compile(r"^-\d+$|^-\d*\.\d+$|^-\d[\d,x-]*$")
    p.add_argument("file", help="the .onnx file")
    p.add_argument("--shapes", type=_shape, nargs="+", metavar="B,H,W,M",
                   help="random scenes to run instead of the default cases")
    p.add_argument("--rtol", type=float, help="relative tolerance (default: by dtype, 1e-4 for float32)")
    p.add_argument("--atol", type=float, help="absolute tolerance (default: by dtype, 1e-5 for float32)")
    p.add_argument("--seed", type=int, default=0, help="seed of the random test inputs (default: %(default)s)")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads")
    p.add_argument("--runtime", choices=("python", "node", "web"), default="python",
                   help="onnxruntime in Python, onnxruntime-node, or onnxruntime-web in headless Chromium "
                        "(default: %(default)s)")
    p.add_argument("--node-modules", metavar="DIR",
                   help="node_modules folder with onnxruntime-node/-web (default: $TORCHPHONG_WEB_MODULES, "
                        "else export/web/node_modules)")
    p.add_argument("--json", metavar="OUT", help="also write the report as JSON")
    g = p.add_argument_group("model options", "for files without torchphong metadata (override it otherwise)")
    g.add_argument("--model", choices=MODELS, help="the reflection model the graph computes")
    g.add_argument("--squarings", type=int, help="n of phong-fast")
    g.add_argument("--lambda-form", choices=LAMBDA_FORMS, help="lambda of phong-fast")
    p.set_defaults(run=run)


def onnx_tools():
    """``torchphong.onnx`` once onnx and onnxruntime are known to import (else a one-line ``OSError``)."""
    from .. import onnx as tponnx
    from ..onnx._optional import require

    try:
        require()
    except ImportError as exc:
        raise OSError(str(exc)) from None
    return tponnx


def check_options(args: argparse.Namespace) -> None:
    """Refuse the options tp.onnx.validate would refuse, in the options' own words (it names its arguments)."""
    if args.threads is not None and args.threads < 1:
        raise ValueError(f"--threads: expected a thread count >= 1, got {args.threads}")
    for name in ("rtol", "atol"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise ValueError(f"--{name}: expected a finite tolerance >= 0, got {value}")
    if args.squarings is not None and not 0 <= args.squarings <= MAX_SQUARINGS:
        raise ValueError(f"--squarings: expected n in 0..{MAX_SQUARINGS}, got {args.squarings}")


def run(args: argparse.Namespace) -> int:
    check_options(args)
    report_path = check_output_file(args.json, "--json") if args.json else None
    tponnx = onnx_tools()
    runtime = None
    if args.runtime != "python" or args.node_modules is not None:
        from ..onnx import js_runtime

        runtime = js_runtime.runtime(args.runtime, args.node_modules)  # OSError: what to install, exit 2
    report = tponnx.validate(args.file, shapes=args.shapes, rtol=args.rtol, atol=args.atol, seed=args.seed,
                             model=args.model, squarings=args.squarings, lambda_form=args.lambda_form,
                             threads=args.threads, runtime=runtime)
    print(f"{args.file}:")
    print(report.table())
    if report_path is not None:
        with open(report_path, "w") as f:
            json.dump(report.to_dict(), f, indent=2)
    return 0 if report.passed else 1
