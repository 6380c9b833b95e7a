r"""The graph's input dict from the library's own objects: G-buffer tensors, ``Lights`` and ``Material``.

:func:`inputs` fills every default the way :func:`torchphong.shade` does (unset light fields, float materials,
no mask, no ambient light) and shapes each tensor as :data:`~torchphong.onnx.INPUTS` says, so
``tp.onnx.run(sess, tp.onnx.inputs(...))["image"]`` is ``tp.shade(...)`` on the same arguments.
:func:`save_inputs` and :func:`load_inputs` keep such a dict in a ``.npz`` file, one float array per input name:
the layout ``export/run_numpy.py`` reads without torch.

Example:
    >>> import torch
    >>> import torchphong as tp
    >>> normal = torch.randn(2, 3, 4, 5)
    >>> lights = tp.Lights.point(torch.tensor([[[0.0, 1.0, 3.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
    >>> camera, material = torch.tensor([0.0, 0.0, 4.0]), tp.Material(0.1, 0.7, 0.3, 16.0)
    >>> x = inputs(normal, torch.rand(2, 3, 4, 5), camera, lights, material)
    >>> x["camera_position"].shape, x["light_attenuation"][0, 0], x["material_diffuse"].shape
    (torch.Size([2, 3]), tensor([1., 0., 0.]), torch.Size([1, 1, 1, 1]))
"""

from __future__ import annotations

import os
import zipfile
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .._checks import check_arguments, check_constant_range, first_line
from ..gbuffer import GBuffer
from ..lights import Lights
from ..material import Material
from ..shading import CallArguments, ShadingOptions
from .interface import INPUT_NAMES, INPUTS, VISIBILITY, Port, check_inputs, dtype_name

__all__ = ["inputs", "save_inputs", "load_inputs"]


def _as_tensor(value: Any, name: str) -> Tensor:
    if isinstance(value, Tensor):
        return value.detach()
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return torch.tensor(float(value))
    raise TypeError(f"{name}: expected a tensor or a float, got {type(value).__name__}")


def _four_d(value: Tensor, port: Port) -> Tensor:
    """A material value as the graph's ``(b, c, h, w)``: a 0-d or ``(3,)`` tensor becomes ``(1, C, 1, 1)``."""
    if value.dim() == 0:
        return value.reshape(1, 1, 1, 1)
    if value.dim() == 1:
        return value.reshape(1, -1, 1, 1)
    if value.dim() != 4:
        raise ValueError(f"{port.name}: expected a float, a (3,) tensor or a 4-D tensor, got shape "
                         f"{tuple(value.shape)}")
    return value


def _shared(value: Tensor, port: Port, sizes: Mapping[str, int]) -> Tensor:
    """A value with shared axes only (``B``, ``M``, ``H``, ``W``, fixed sizes), broadcast to the graph's shape.

    The graph's shared axes are exactly sized (``tp.shade`` broadcasts a batch of 1, the graph does not), so a
    ``(3,)`` camera or a light batch of 1 is expanded to ``B`` here.
    """
    shape = [sizes[s] if isinstance(s, str) else s for s in port.shape]
    if value.dim() < len(shape):
        value = value.reshape((1,) * (len(shape) - value.dim()) + tuple(value.shape))
    return value.expand(shape)


def inputs(
    normal: Tensor | GBuffer,
    position: Tensor | None = None,
    camera_position: Tensor | None = None,
    lights: Lights | None = None,
    material: Material | None = None,
    *,
    ambient_light: Tensor | None = None,
    mask: Tensor | None = None,
    visibility: Tensor | None = None,
    dtype: torch.dtype = torch.float32,
) -> dict[str, Tensor]:
    r"""The shading graph's 18 inputs from the arguments of :func:`torchphong.shade`, every default filled.

    Unset :class:`~torchphong.Lights` fields get their neutral values (no ambient, attenuation ``(1, 0, 0)``, no
    spot); float and ``(3,)`` material values become ``(1, C, 1, 1)`` tensors (4-D ones are kept);
    ``emission=None`` becomes 0; a missing ``ambient_light`` 0 and a missing ``mask`` all foreground. Batch sizes
    of 1 (a ``(3,)`` camera, a light batch of 1) are expanded to ``B``, as the graph's shared axes require.
    The result is checked against the interface (``torchphong.onnx.interface``).

    Args:
        normal: ``(B, 3, H, W)``; or a :class:`~torchphong.gbuffer.GBuffer`, which supplies ``position``,
            ``mask`` and (unless ``material`` is given) its material maps. With a G-buffer pass
            ``camera_position=`` and ``lights=`` by keyword.
        position: ``(B, 3, H, W)``.
        camera_position: ``(B, 3)`` or ``(3,)``. The graph has no ``view_direction`` input (orthographic views
            are not part of the interface).
        lights: the scene's lights.
        material: constants, ``(3,)`` tensors or maps, as :func:`~torchphong.shade` takes them.
        ambient_light: ``(B, 3)`` or ``(3,)``; default 0.
        mask: ``(B, 1, H, W)`` bool or 0/1; default all foreground. ``shade``'s ``background`` is not a graph
            input: the graph writes 0 outside the mask.
        visibility: ``(B, M, H, W)`` or ``(1, M, H, W)`` in [0, 1], for a graph exported with
            ``visibility=True``: adds the input ``light_visibility`` (last). Default: none (the 18 inputs).
        dtype: the graph's dtype, float32 or float16.

    Returns:
        Input name -> detached tensor, in :data:`~torchphong.onnx.INPUT_NAMES` order, ready for
        :func:`~torchphong.onnx.run` and :class:`~torchphong.onnx.ShadingGraph`.

    Raises:
        TypeError, ValueError: what :func:`torchphong.shade` refuses, checked by the same code with the same
            messages (a missing argument or one of the wrong kind, shapes, dtypes, devices, Python numbers); a
            material constant beyond the range of ``dtype``; shapes the graph cannot take.

    Example:
        >>> import torch
        >>> import torchphong as tp
        >>> from torchphong.synthetic import sphere_gbuffer
        >>> g = sphere_gbuffer(8, 8)
        >>> lights = tp.Lights.directional(torch.tensor([[[1.0, 1.0, 1.0]]]), torch.ones(1, 1, 3), torch.ones(1, 1, 3))
        >>> x = inputs(g.normal, g.position, torch.tensor([0.0, 0.0, 5.0]), lights, tp.Material(0.1, 0.8, 0.3, 20.0),
        ...            mask=g.mask)
        >>> image = tp.onnx.ShadingGraph("phong")(**x)
        >>> ref = tp.shade(g.normal, g.position, torch.tensor([0.0, 0.0, 5.0]), lights,
        ...                tp.Material(0.1, 0.8, 0.3, 20.0), mask=g.mask)
        >>> torch.allclose(image, ref)
        True
    """
    dtype_name(dtype)
    if isinstance(normal, GBuffer):
        if position is not None:
            raise TypeError("inputs: with a GBuffer, pass camera_position= and lights= by keyword")
        material = material if material is not None else normal.material
        mask = mask if mask is not None else normal.mask
        normal, position = normal.normal, normal.position
    if not isinstance(camera_position, Tensor):
        # tp.shade would take view_direction instead; the graph has no such input.
        raise TypeError(f"camera_position: expected a torch.Tensor, got {type(camera_position).__name__}")
    # tp.shade's own checks, so that what it refuses is refused here with the same message.
    check_arguments(CallArguments(normal, position, camera_position, lights, material, None, ambient_light, mask,
                               None, ShadingOptions(), visibility))
    check_constant_range(material, dtype)
    full = lights.resolved()
    batch = max(normal.shape[0], position.shape[0], full.batch_size,
                camera_position.shape[0] if camera_position.dim() == 2 else 1,
                ambient_light.shape[0] if isinstance(ambient_light, Tensor) and ambient_light.dim() == 2 else 1)
    sizes = {"B": batch, "H": normal.shape[2], "W": normal.shape[3], "M": full.num_lights}
    raw: dict[str, Any] = {
        "normal": normal, "position": position, "camera_position": camera_position,
        **{f"light_{name}": getattr(full, name) for name in ("position", "diffuse", "specular", "ambient",
                                                                 "attenuation", "spot_direction",
                                                                 "spot_cos_cutoff", "spot_exponent")},
        **{f"material_{name}": getattr(material, name) for name in ("ambient", "diffuse", "specular", "emission",
                                                                      "shininess")},
        "ambient_light": ambient_light if ambient_light is not None else 0.0,
        "mask": mask if mask is not None else torch.ones(1, 1, sizes["H"], sizes["W"]),
    }
    if raw["material_emission"] is None:
        raw["material_emission"] = 0.0
    out: dict[str, Tensor] = {}
    # One rule per kind of port, read from the spec: ports with own axes (materials, mask) keep their
    # broadcastable shape, the others are expanded to the shared sizes.
    for port in INPUTS:
        value = _as_tensor(raw[port.name], port.name)
        if port.name == "mask":
            value = value.to(torch.bool)
        value = _four_d(value, port) if port.broadcasts else _shared(value, port, sizes)
        out[port.name] = value.to(dtype)
    if visibility is not None:
        value = _as_tensor(visibility, VISIBILITY.name)
        if value.dim() != 4:
            raise ValueError(f"visibility: expected (B, M, H, W), got shape {tuple(value.shape)}")
        out[VISIBILITY.name] = value.to(dtype)
    check_inputs(out, dtype, "inputs", visibility=visibility is not None)
    return out


def save_inputs(path: str | os.PathLike, graph_inputs: Mapping[str, Tensor | np.ndarray], *,
                material_id: Tensor | np.ndarray | None = None) -> str:
    """Write graph inputs to a ``.npz`` file: one C-contiguous array per name of :data:`~torchphong.onnx.INPUT_NAMES`.

    This is the file ``export/run_numpy.py`` reads (with numpy alone), ``torchphong render --save-gbuffer``
    writes and ``torchphong fit --gbuffer`` / ``torchphong normals --gbuffer`` read as the geometry of photographs.

    Args:
        path: the file, written as named (``.npz`` by convention).
        graph_inputs: from :func:`inputs`.
        material_id: ``(B, 1, H, W)`` integer material id of each pixel (-1 on background), stored as an extra
            int64 array ``material_id`` that the graph does not read: ``torchphong fit`` fits one material per id.

    Returns:
        The path written.

    Example:
        >>> import os, tempfile
        >>> from torchphong.testing import example_inputs
        >>> path = save_inputs(os.path.join(tempfile.mkdtemp(), "g.npz"), example_inputs(1, 2, 3, 1))
        >>> sorted(load_inputs(path)) == sorted(INPUT_NAMES)
        True
    """
    missing = [n for n in INPUT_NAMES if n not in graph_inputs]
    if missing:
        raise ValueError(f"graph_inputs: missing {', '.join(missing)}")
    names = (*INPUT_NAMES, VISIBILITY.name)  # light_visibility kept when given (a graph with visibility)
    arrays = {n: np.ascontiguousarray(v.detach().cpu().numpy() if isinstance(v, Tensor) else np.asarray(v))
              for n, v in graph_inputs.items() if n in names}
    if material_id is not None:
        ids = material_id.detach().cpu().numpy() if isinstance(material_id, Tensor) else np.asarray(material_id)
        normal = arrays["normal"]
        if ids.dtype.kind not in "iu" or ids.shape != (normal.shape[0], 1, *normal.shape[2:]):
            raise ValueError(f"material_id: expected a ({normal.shape[0]}, 1, {normal.shape[2]}, {normal.shape[3]}) "
                             f"integer array, got {ids.dtype} {tuple(ids.shape)}")
        arrays["material_id"] = np.ascontiguousarray(ids.astype(np.int64))
    path = os.fspath(path)
    with open(path, "wb") as f:  # a file object: numpy would append ".npz" to a name without it
        np.savez(f, **arrays)
    return path


def load_inputs(path: str | os.PathLike) -> dict[str, Tensor]:
    """Read a file written by :func:`save_inputs` as tensors in :data:`~torchphong.onnx.INPUT_NAMES` order.

    ``light_visibility`` follows when the file has it. Arrays are read without pickle.

    Raises:
        FileNotFoundError, IsADirectoryError, PermissionError: the path cannot be opened.
        ValueError: the file is not a graph-input ``.npz`` (not a zip archive, a member that is not a readable
            ``.npy``, pickled object arrays, non-numeric arrays, or one of the inputs missing); the message
            names the file and the reason.
    """
    path = os.fspath(path)
    where = f"{path}: not a graph-input .npz"
    with open(path, "rb") as f:  # a missing file or a folder raises as it is
        # Checked first: numpy takes any other file for a pickle and suggests loading it with pickle.
        if not zipfile.is_zipfile(f):
            raise ValueError(f"{where}: not a zip archive (np.savez writes one)")
    try:
        data = np.load(path, allow_pickle=False)
    except Exception as exc:  # numpy's reasons for an unreadable archive vary: zip, format and EOF errors
        raise ValueError(f"{where}: {first_line(exc, 200)}") from None
    with data:
        missing = [n for n in INPUT_NAMES if n not in data.files]
        if missing:
            raise ValueError(f"{where}: missing {', '.join(missing)}")
        names = [*INPUT_NAMES, *([VISIBILITY.name] if VISIBILITY.name in data.files else [])]
        out = {}
        for name in names:
            try:
                array = data[name]
            except Exception as exc:
                raise ValueError(f"{where}: {name}: {first_line(exc, 200)}") from None
            if not isinstance(array, np.ndarray):  # numpy returns a member without the .npy header as bytes
                raise ValueError(f"{where}: {name}: not a .npy array")
            if array.dtype.kind not in "biuf":
                raise ValueError(f"{where}: {name}: expected a numeric array, got dtype {array.dtype}")
            out[name] = torch.from_numpy(array.copy())
        return out
