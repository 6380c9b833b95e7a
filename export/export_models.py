"""Export the standard set of shading graphs into export/models/ with manifest.json and parity_report.txt.

Every model ("phong", "blinn-phong", "phong-fast" with each lambda form and two values of squarings) at each
opset and dtype is exported, checked with onnx's checker and strict shape inference, and validated in
onnxruntime (CPU, graph optimizations off and on) against torchphong. The composed network of
``material_net.py`` (a CNN followed by the shading, one graph) is added unless ``--no-composed``.

    python export/export_models.py [--out export/models] [--opsets 17 18] [--dtypes float32 float16]

Exit status 0 when every file passes its parity check, 1 otherwise. The work is done by
``export_standard_set`` of ``manifest.py`` beside this script; this script only chooses the folder and prints
progress.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from manifest import export_standard_set, manifest_entry  # noqa: E402  (a script beside this one, not a package)

_DTYPES = {"float32": torch.float32, "float16": torch.float16}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=HERE / "models", help="folder to write (default: %(default)s)")
    parser.add_argument("--opsets", type=int, nargs="+", default=[17, 18])
    parser.add_argument("--dtypes", choices=sorted(_DTYPES), nargs="+", default=["float32", "float16"])
    parser.add_argument("--no-composed", action="store_true", help="skip the CNN + shading network")
    args = parser.parse_args(argv)

    t0 = time.perf_counter()
    manifest = export_standard_set(args.out, opsets=args.opsets, dtypes=[_DTYPES[d] for d in args.dtypes],
                                   progress=print)
    if not args.no_composed:
        from material_net import export_and_check

        path, report = export_and_check(args.out / "material-net.onnx", max(args.opsets))
        manifest["models"].append(manifest_entry(path, report, args.out))
        manifest["passed"] = manifest["passed"] and report.passed
        with open(args.out / "parity_report.txt", "a") as f:
            f.write(f"\n== {path.name}\n{report.table()}\n")
        (args.out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        print(f"{path.name} {'pass' if report.passed else 'FAIL'}")
    n = len(manifest["models"])
    verdict = "all pass" if manifest["passed"] else "FAILURES (see parity_report.txt)"
    print(f"{n} files in {args.out} ({time.perf_counter() - t0:.0f} s): {verdict}")
    return 0 if manifest["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
