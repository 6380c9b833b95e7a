"""Deployment without torch: shade a G-buffer with an exported graph in onnxruntime, numpy and Pillow only.

This is what a deployed service does. It never imports torch or torchphong; it needs ``onnxruntime``,
``numpy`` and ``Pillow``::

    python export/run_numpy.py phong.onnx                       # a built-in analytic sphere
    python export/run_numpy.py phong.onnx --gbuffer scene.npz --out scene.png

``--gbuffer`` reads a ``.npz`` with one float32 array per graph input (the 18 names of the
interface in docs/onnx.md, and ``light_visibility`` ``(B, M, H, W)`` for a graph exported with visibility):
``torchphong render --save-gbuffer scene.npz`` writes one for a mesh scene (``--shadows`` adds the visibility),
and ``tp.onnx.save_inputs(path, tp.onnx.inputs(...))`` for any. Without it the script builds an analytic sphere
G-buffer with numpy: normals, positions, a mask, per-pixel material maps, a camera and two lights. The output is
the graph's linear ``image`` encoded to 8-bit sRGB (a batch side by side), written with Pillow.

Errors (a model that is missing or that onnxruntime cannot load, a ``--gbuffer`` that is not a graph-input
``.npz``, an ``--out`` that cannot be written) print one line on stderr and exit with status 2; the model file
and ``--out`` are checked before any work.
"""

from __future__ import annotations

import argparse
import os
import sys
import zipfile

import numpy as np
import onnxruntime as ort
from PIL import Image

# The graph's inputs, in its argument order (torchphong.onnx.INPUT_NAMES; a test checks this copy).
INPUT_NAMES = (
    "normal", "position", "camera_position",
    "light_position", "light_diffuse", "light_specular", "light_ambient", "light_attenuation",
    "light_spot_direction", "light_spot_cos_cutoff", "light_spot_exponent",
    "material_ambient", "material_diffuse", "material_specular", "material_emission", "material_shininess",
    "ambient_light", "mask",
)
# The one optional input: per-light visibility, in graphs exported with visibility=True.
VISIBILITY = "light_visibility"


def sphere_gbuffer(height: int = 96, width: int = 128) -> dict[str, np.ndarray]:
    """The graph's inputs for a unit sphere at the origin seen from ``z = 5``, built with numpy alone.

    The G-buffer is orthographic (one ray per pixel along ``-z``), which is all a deployed shader needs to be
    tested on; the shading itself is perspective, from the camera at ``(0, 0, 5)``.
    """
    aspect = width / height
    y, x = np.meshgrid(np.linspace(1.2, -1.2, height), np.linspace(-1.2 * aspect, 1.2 * aspect, width),
                       indexing="ij")
    r2 = x * x + y * y
    mask = r2 <= 1.0
    z = np.sqrt(np.clip(1.0 - r2, 0.0, None))
    normal = np.where(mask, np.stack([x, y, z]), 0.0)  # a unit sphere's normal is its point
    diffuse = np.stack([0.75 + 0.0 * x, 0.25 + 0.5 * (y + 1.2) / 2.4, 0.2 + 0.0 * x])  # a vertical gradient
    f32 = np.float32
    return {
        "normal": normal[None].astype(f32),
        "position": normal[None].astype(f32),
        "camera_position": np.array([[0.0, 0.0, 5.0]], f32),
        "light_position": np.array([[[2.0, 2.5, 4.0, 1.0], [-1.0, 0.5, 1.0, 0.0]]], f32),  # a point, a sun
        "light_diffuse": np.array([[[1.0, 0.95, 0.9], [0.25, 0.3, 0.4]]], f32),
        "light_specular": np.array([[[1.0, 1.0, 1.0], [0.2, 0.2, 0.2]]], f32),
        "light_ambient": np.zeros((1, 2, 3), f32),
        "light_attenuation": np.array([[[1.0, 0.0, 0.0]] * 2], f32),  # (c, l, q) = (1, 0, 0): none
        "light_spot_direction": np.zeros((1, 2, 3), f32),  # zero: not a spot light
        "light_spot_cos_cutoff": np.full((1, 2), -1.0, f32),  # -1: no cone
        "light_spot_exponent": np.zeros((1, 2), f32),
        "material_ambient": np.full((1, 1, 1, 1), 0.2, f32),
        "material_diffuse": diffuse[None].astype(f32),
        "material_specular": np.full((1, 1, 1, 1), 0.5, f32),
        "material_emission": np.zeros((1, 1, 1, 1), f32),
        "material_shininess": np.full((1, 1, 1, 1), 32.0, f32),
        "ambient_light": np.array([[0.1, 0.1, 0.12]], f32),
        "mask": mask[None, None].astype(f32),
    }


def _first_line(exc: BaseException) -> str:
    """An exception's message on one line (onnxruntime's and numpy's can run to several)."""
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0][:300]


def load_gbuffer(path: str) -> dict[str, np.ndarray]:
    """The graph's inputs from a ``.npz`` (``torchphong render --save-gbuffer``, ``tp.onnx.save_inputs``).

    Read without pickle. ``ValueError`` naming the file for one that is not a graph-input ``.npz``; ``OSError``
    (from ``open``) for one that cannot be opened.
    """
    where = f"{path}: not a graph-input .npz"
    with open(path, "rb") as f:
        # Checked first: numpy takes any other file for a pickle and suggests loading it with pickle.
        if not zipfile.is_zipfile(f):
            raise ValueError(f"{where}: not a zip archive (np.savez writes one)")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy's reasons for an unreadable archive vary: zip, format and EOF errors
        raise ValueError(f"{where}: {_first_line(exc)}") from None
    with data:
        missing = [n for n in INPUT_NAMES if n not in data.files]
        if missing:
            raise ValueError(f"{where}: missing {', '.join(missing)}")
        names = INPUT_NAMES + ((VISIBILITY,) if VISIBILITY in data.files else ())
        out = {}
        for name in names:
            try:
                array = data[name]
            except Exception as exc:
                raise ValueError(f"{where}: {name}: {_first_line(exc)}") from None
            if not isinstance(array, np.ndarray):  # numpy returns a member without the .npy header as bytes
                raise ValueError(f"{where}: {name}: not a .npy array")
            if array.dtype.kind not in "biuf":
                raise ValueError(f"{where}: {name}: expected a numeric array, got dtype {array.dtype}")
            out[name] = np.ascontiguousarray(array)
        return out


def to_srgb8(image: np.ndarray, exposure: float = 1.0) -> np.ndarray:
    """Linear ``(B, 3, H, W)`` radiance to one ``(H, B * W, 3)`` uint8 sRGB picture (IEC 61966-2-1), clamped."""
    x = np.clip(image.astype(np.float64) * exposure, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    tiles = np.concatenate(list(srgb.transpose(0, 2, 3, 1)), axis=1)  # the batch side by side
    return (tiles * 255 + 0.5).astype(np.uint8)


def shade(model: str, inputs: dict[str, np.ndarray]) -> np.ndarray:
    """Run the exported graph on CPU; the inputs are cast to the graph's dtype (float32 or float16).

    ``ValueError`` naming the model, on one line, when onnxruntime cannot load it or fails on the inputs.
    """
    opts = ort.SessionOptions()
    opts.log_severity_level = 3  # errors only: onnxruntime's warnings would go to stderr unasked
    try:
        sess = ort.InferenceSession(model, sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime's own exception types derive from Exception only
        raise ValueError(f"{model}: onnxruntime cannot load it as a model: {_first_line(exc)}") from None
    wanted = [meta.name for meta in sess.get_inputs()]
    if VISIBILITY in wanted and VISIBILITY not in inputs:
        raise ValueError(f"{model} takes {VISIBILITY} (B, M, H, W): give a --gbuffer written with it "
                         "(torchphong render --shadows --save-gbuffer)")
    unknown = [n for n in wanted if n not in inputs]
    if unknown:
        raise ValueError(f"{model}: not a torchphong shading graph: it takes {', '.join(unknown)}")
    feed = {}
    for meta in sess.get_inputs():
        dtype = np.float16 if meta.type == "tensor(float16)" else np.float32
        feed[meta.name] = np.ascontiguousarray(inputs[meta.name], dtype=dtype)
    try:
        return sess.run(["image"], feed)[0].astype(np.float32)
    except Exception as exc:
        raise ValueError(f"{model}: onnxruntime failed on the inputs: {_first_line(exc)}") from None


def check_model(path: str) -> None:
    """``ValueError`` unless ``path`` is a file (onnxruntime says whether it is a model)."""
    if not os.path.exists(path):
        raise ValueError(f"{path}: no such file")
    if not os.path.isfile(path):
        raise ValueError(f"{path}: not a file, expected an .onnx model")


def check_out(path: str) -> None:
    """``ValueError`` unless a PNG (or another format Pillow writes) can be written at ``path``, before any work."""
    folder = os.path.dirname(path) or "."
    if os.path.isdir(path):
        raise ValueError(f"--out {path}: is a folder, expected an image file")
    if not os.path.isdir(folder):
        reason = "is not a folder" if os.path.exists(folder) else "does not exist"
        raise ValueError(f"--out {path}: {folder} {reason}")
    if Image.registered_extensions().get(os.path.splitext(path)[1].lower()) not in Image.SAVE:
        raise ValueError(f"--out {path}: not an image file name Pillow can write (use .png)")
    # Opened for appending, which changes nothing, and removed again if new: permissions alone do not say
    # (root, read-only mounts, /proc).
    existed = os.path.exists(path)
    try:
        with open(path, "ab"):
            pass
    except OSError as exc:
        raise ValueError(f"--out {path}: not writable: {exc.strerror or exc}") from None
    if not existed:
        os.remove(path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("model", help="an exported shading graph (torchphong export, tp.onnx.export)")
    p.add_argument("--gbuffer", help="a .npz of the 18 graph inputs (default: a built-in analytic sphere)")
    p.add_argument("--out", default="image.png", help="PNG file to write (default: %(default)s)")
    p.add_argument("--exposure", type=float, default=1.0, help="multiplies the linear image before sRGB encoding")
    args = p.parse_args(argv)
    # A deployed service's errors: one line on stderr and exit status 2, never a traceback.
    try:
        check_model(args.model)
        check_out(args.out)
        try:
            inputs = load_gbuffer(args.gbuffer) if args.gbuffer else sphere_gbuffer()
        except OSError as exc:
            raise ValueError(f"--gbuffer {args.gbuffer}: cannot read it: {exc.strerror or exc}") from None
        image = shade(args.model, inputs)
        try:
            Image.fromarray(to_srgb8(image, args.exposure)).save(args.out)
        except OSError as exc:
            raise ValueError(f"--out {args.out}: cannot write it: {_first_line(exc)}") from None
    except (OSError, ValueError) as exc:
        print(f"{p.prog}: error: {_first_line(exc)}", file=sys.stderr)
        return 2
    b, _, h, w = image.shape
    print(f"wrote {args.out}: {b} image{'s' if b > 1 else ''} of {w}x{h}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
