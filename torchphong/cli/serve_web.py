"""``torchphong serve-web``: the live shading page (``export/web/index.html``) on ``http://127.0.0.1:PORT/``.

The page shades a G-buffer with exported graphs in the browser (onnxruntime-web, WASM), with sliders for
light 0's position, the shininess and the model. Without ``--model`` it exports phong, blinn-phong and
phong-fast into a temporary folder; without ``--gbuffer`` it serves a 512x512 analytic sphere lit by 4
lights. The server serves only the page, onnxruntime-web's WASM build and the named files, with the headers
that make the page cross-origin isolated (threads). It runs until Ctrl-C. Needs ``bash export/web/setup.sh``
(onnxruntime-web) and, without ``--model``, the ``[onnx]`` extra.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import tempfile
import threading
import zipfile
from collections.abc import Mapping
from pathlib import Path

import torch

__all__ = ["register", "run", "page_routes", "page_folder", "demo_inputs"]


def page_folder() -> Path:
    """``export/web`` (holding ``index.html``) below the current folder or the checkout of this package.

    Raises:
        OSError: not found (an installed package without the repository).
    """
    candidates = list(dict.fromkeys([Path.cwd() / "export/web", Path(__file__).resolve().parents[2] / "export/web"]))
    for folder in candidates:
        if (folder / "index.html").is_file() and (folder / "page.mjs").is_file():
            return folder
    raise OSError(f"the live page export/web/index.html is not here (looked in {', '.join(map(str, candidates))}): "
                  "run from a checkout of the torchphong repository")


def demo_inputs(height: int = 512, width: int = 512) -> dict[str, torch.Tensor]:
    """The graph's inputs for an analytic sphere lit by 4 lights (2 point, 1 directional, 1 spot).

    This is the scene of the deployment speeds of ``docs/onnx.md`` and of ``serve-web`` without ``--gbuffer``.

    Example:
        >>> x = demo_inputs(8, 8)
        >>> x["normal"].shape, x["light_position"].shape
        (torch.Size([1, 3, 8, 8]), torch.Size([1, 4, 4]))
    """
    from .. import Lights, Material
    from ..onnx.feed import inputs
    from ..synthetic import sphere_gbuffer

    g = sphere_gbuffer(height, width, centers=((0.0, 0.0, -3.0),), radii=(1.0,))
    position = torch.tensor([[[2.0, 2.0, 0.0, 1.0], [-2.0, 1.0, -1.0, 1.0], [0.0, 1.0, 1.0, 0.0],
                              [0.0, 3.0, -3.0, 1.0]]])
    lights = Lights(position,
                    diffuse=torch.tensor([[[0.9, 0.85, 0.8], [0.3, 0.35, 0.5], [0.2, 0.2, 0.2], [0.6, 0.6, 0.4]]]),
                    specular=torch.tensor([[[1.0, 1.0, 1.0], [0.4, 0.4, 0.6], [0.1, 0.1, 0.1], [0.5, 0.5, 0.5]]]),
                    spot_direction=torch.tensor([[[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                                                  [0.0, -1.0, 0.0]]]),
                    spot_cos_cutoff=torch.tensor([[-1.0, -1.0, -1.0, 0.95]]),
                    spot_exponent=torch.tensor([[0.0, 0.0, 0.0, 8.0]]))
    material = Material(0.1, torch.tensor([0.8, 0.3, 0.2]), 0.5, 32.0)
    return inputs(g.normal, g.position, torch.zeros(3), lights, material, ambient_light=torch.full((3,), 0.1),
                  mask=g.mask)


def page_routes(models: Mapping[str, Path], gbuffer: Path, config_dir: Path, modules: Path | None = None,
                upload: Path | None = None) -> dict:
    """The server's routes for the page: the page files, onnxruntime-web's WASM build, the models and G-buffer.

    Writes ``config.json`` (which models and G-buffer the page loads) into ``config_dir``. ``upload``: also
    accept ``PUT /upload/NAME`` into that folder (tests read the canvas back that way).
    """
    from ..onnx.js_runtime import node_modules
    from ..onnx.web_server import Route

    web = page_folder()
    modules = node_modules("web", modules) if modules is None or not (Path(modules) / "onnxruntime-web").is_dir() \
        else Path(modules)
    dist = modules / "onnxruntime-web" / "dist"
    names = {f"{i}-{Path(p).name}": Path(p) for i, p in enumerate(models.values())}
    config = {"models": [{"name": label, "url": f"models/{key}"} for label, key in zip(models, names)],
              "gbuffer": f"models/{Path(gbuffer).name}"}
    (config_dir / "config.json").write_text(json.dumps(config, indent=1))
    routes = {
        "/": Route(files={"": web / "index.html", "index.html": web / "index.html", "page.mjs": web / "page.mjs",
                          "npz.mjs": web / "npz.mjs", "config.json": config_dir / "config.json"}),
        "/ort/": Route(dist, allow=lambda rest: rest.startswith("ort") and rest.endswith((".js", ".mjs", ".wasm"))
                       and "/" not in rest),
        "/models/": Route(files={**names, Path(gbuffer).name: Path(gbuffer)}),
    }
    if upload is not None:
        routes["/upload/"] = Route(upload, writable=True)
    return routes


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve-web", help="serve the live shading page (onnxruntime-web) on 127.0.0.1",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", nargs="+", metavar="FILE", help="exported .onnx graphs (default: phong, "
                   "blinn-phong and phong-fast, exported now)")
    p.add_argument("--gbuffer", metavar="FILE", help="a .npz of the graph inputs (torchphong render "
                   "--save-gbuffer; default: a 512x512 sphere, 4 lights)")
    p.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1; 0 picks a free one "
                   "(default: %(default)s)")
    p.add_argument("--open", action="store_true", help="also open the page in the default browser")
    p.add_argument("--node-modules", metavar="DIR", help="node_modules folder with onnxruntime-web "
                   "(default: $TORCHPHONG_WEB_MODULES, else export/web/node_modules)")
    p.set_defaults(run=run)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _check_gbuffer(path: Path) -> bool:
    """Raise ``ValueError`` unless ``path`` is a graph-input ``.npz`` the page can read; whether it has the visibility.

    The page reads ``np.savez``'s layout: a zip of stored (uncompressed) ``.npy`` arrays, float32 or float16.
    """
    from ..onnx.feed import load_inputs

    try:
        with zipfile.ZipFile(path) as archive:
            packed = [i.filename for i in archive.infolist() if i.compress_type != zipfile.ZIP_STORED]
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(f"--gbuffer: {path} is not a .npz of graph inputs ({exc})") from None
    if packed:
        raise ValueError(f"--gbuffer: {path} is compressed (np.savez_compressed); the page reads np.savez's "
                         f"stored arrays: write it with tp.onnx.save_inputs or np.savez")
    try:
        x = load_inputs(path)
    except (ValueError, OSError) as exc:
        raise ValueError(f"--gbuffer: {exc}") from None
    bad = [k for k, v in x.items() if v.dtype not in (torch.float32, torch.float16)]
    if bad:
        raise ValueError(f"--gbuffer: {path}: expected float32 or float16 arrays, got {x[bad[0]].dtype} for {bad[0]}")
    return "light_visibility" in x


def _check_models(paths: list[Path], has_visibility: bool) -> None:
    """Raise ``ValueError`` unless every path is a shading graph the G-buffer can feed, by the checks ``torchphong
    check`` runs first (a readable ONNX model with the shading interface); with onnx installed; without it the
    browser is the first to read them."""
    try:
        from .check import onnx_tools

        tponnx = onnx_tools()
    except OSError:
        return
    for path in paths:
        try:
            # ValueError naming the file: not a readable ONNX model, or not the shading interface (another graph
            # would load in the page and fail there with the runtime's error about its inputs).
            info = tponnx.check_interface(tponnx.load(path), str(path))
        except ValueError as exc:
            raise ValueError(f"--model: {exc}") from None
        if info.visibility and not has_visibility:
            raise ValueError(f"--model: {path} takes light_visibility: give a --gbuffer written with it "
                             "(torchphong render --shadows --save-gbuffer)")


def run(args: argparse.Namespace) -> int:
    from ..onnx.js_runtime import node_modules
    from ..onnx.web_server import serve

    if not 0 <= args.port <= 65535:
        raise ValueError(f"--port: expected 0..65535, got {args.port}")
    modules = node_modules("web", args.node_modules)  # OSError: what to install, before any work
    page_folder()
    for f in [*(args.model or []), *([args.gbuffer] if args.gbuffer else [])]:
        if not os.path.isfile(f):
            raise FileNotFoundError(f"{f}: no such file")
    # Every file is read here, before the server starts: a bad one is one line now, not a broken page later.
    has_visibility = _check_gbuffer(Path(args.gbuffer)) if args.gbuffer else False
    if args.model:
        _check_models([Path(m) for m in args.model], has_visibility)
    with tempfile.TemporaryDirectory(prefix="torchphong-serve-") as tmp:
        folder = Path(tmp)
        if args.model:
            models = {Path(m).stem: Path(m) for m in args.model}
        else:
            from .check import onnx_tools

            tponnx = onnx_tools()
            models = {"phong": Path(tponnx.export(folder / "phong.onnx", model="phong")),
                      "blinn-phong": Path(tponnx.export(folder / "blinn-phong.onnx", model="blinn-phong")),
                      "phong-fast n=3 dot": Path(tponnx.export(folder / "phong-fast.onnx", model="phong-fast",
                                                               squarings=3, lambda_form="dot"))}
        if args.gbuffer:
            gbuffer = Path(args.gbuffer)
        else:
            from ..onnx.feed import save_inputs

            gbuffer = Path(save_inputs(folder / "sphere.npz", demo_inputs()))
        with serve(page_routes(models, gbuffer, folder, modules), port=args.port) as url:
            print(f"serving the live page on {url}/ (Ctrl-C stops it)", flush=True)
            if args.open:
                import webbrowser

                webbrowser.open(f"{url}/")
            if threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, _interrupt)  # kill PID stops it as Ctrl-C does: files removed
            try:
                threading.Event().wait()
            except KeyboardInterrupt:
                print("stopped", file=sys.stderr)
    return 0
