"""``torchphong export``: write the shading layer as an ONNX graph with the fixed interface (``docs/onnx.md``)."""

from __future__ import annotations

import argparse

import torch

from .._checks import MAX_SQUARINGS
from ..shading import LAMBDA_FORMS, MODELS
from ._output import check_output_file
from .check import onnx_tools

_DTYPES = {"float32": torch.float32, "float16": torch.float16}


def register(sub: argparse._SubParsersAction) -> None:
    from ..onnx import DEFAULT_OPSET, OPSETS

    p = sub.add_parser("export", help="export the shading layer to ONNX", description=__doc__)
    p.add_argument("out", help="the .onnx file to write (its folder must exist)")
    p.add_argument("--model", choices=MODELS, default="phong", help="reflection model baked into the graph "
                   "(default: %(default)s)")
    p.add_argument("--squarings", type=int, default=3, help=f"n for phong-fast, 0..{MAX_SQUARINGS} (default: 3)")
    p.add_argument("--lambda-form", choices=LAMBDA_FORMS, default="dot", help="lambda for phong-fast")
    p.add_argument("--two-sided", action="store_true", help="flip normals that face away from the viewer")
    p.add_argument("--opset", type=int, default=DEFAULT_OPSET,
                   help=f"ONNX opset, {OPSETS[0]}..{OPSETS[-1]} (default: %(default)s)")
    p.add_argument("--dtype", choices=sorted(_DTYPES), default="float32", help="input and output dtype")
    p.add_argument("--visibility", action="store_true", help="add the input light_visibility (B, M, H, W), "
                   "each light's visibility per pixel (shadows)")
    p.add_argument("--check", action="store_true", help="then run the parity check (as torchphong check)")
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    # Checked first, as every command does: a missing folder is refused, not created (tp.onnx.export would).
    out = check_output_file(args.out, "out")
    from ..onnx import OPSETS

    if args.opset not in OPSETS:
        raise ValueError(f"--opset: expected an ONNX opset in {OPSETS[0]}..{OPSETS[-1]}, got {args.opset}")
    if not 0 <= args.squarings <= MAX_SQUARINGS:
        raise ValueError(f"--squarings: expected n in 0..{MAX_SQUARINGS}, got {args.squarings}")
    tponnx = onnx_tools()
    try:
        path = tponnx.export(out, args.model, args.squarings, args.lambda_form, two_sided=args.two_sided,
                             opset=args.opset, dtype=_DTYPES[args.dtype], visibility=args.visibility)
    except OSError as exc:
        # The export writes a temporary file beside the target and renames it: name the file the user gave,
        # not the temporary one. The checks above cannot see every refusal (a /proc folder, a full disk).
        raise OSError(f"out: cannot write {str(out)!r}: {exc.strerror or exc}") from None
    extra = f", squarings={args.squarings}, lambda_form={args.lambda_form}" if args.model == "phong-fast" else ""
    extra += ", with light_visibility" if args.visibility else ""
    print(f"wrote {path} ({args.model}{extra}, opset {args.opset}, {args.dtype}, "
          f"{path.stat().st_size / 1024:.1f} KiB)")
    if not args.check:
        return 0
    report = tponnx.validate(path)
    print(report.table())
    return 0 if report.passed else 1
