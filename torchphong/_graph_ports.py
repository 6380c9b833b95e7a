"""The shading graph's ports: the one spec of its inputs and output, and the dtypes it may have.

Deployed code binds to this interface. :mod:`torchphong.onnx.interface` presents it (everything here is
re-exported there, and documented with the shape symbols) together with the checks built on it. The spec is a
module of its own, below both :mod:`torchphong.onnx` (which exports, feeds and checks graphs with it) and
:mod:`torchphong.testing` (whose :func:`~torchphong.testing.example_inputs` follow it), so that each of them
imports it downward: :mod:`torchphong.onnx` builds on :mod:`torchphong.testing`, and not the other way round.

Example:
    >>> INPUT_NAMES[-2:], OUTPUT_NAMES, VISIBILITY.name
    (('ambient_light', 'mask'), ('image',), 'light_visibility')
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["Port", "INPUTS", "OUTPUTS", "INPUT_NAMES", "OUTPUT_NAMES", "VISIBILITY", "OWN_AXES", "dtype_name"]

# An input's own broadcast axis: the suffix of its ONNX axis name, and the size it broadcasts to (a shared axis
# or a fixed size) besides 1.
OWN_AXES: dict[str, tuple[str, str | int]] = {"b": ("batch", "B"), "c": ("channels", 3), "h": ("height", "H"),
                                              "w": ("width", "W")}


@dataclass(frozen=True)
class Port:
    """One input or output of the graph.

    Args:
        name: the ONNX name, also the keyword of :class:`~torchphong.onnx.ShadingGraph`.
        shape: ints are fixed sizes; ``"B"``, ``"H"``, ``"W"``, ``"M"`` shared axes; ``"b"``, ``"c"``, ``"h"``,
            ``"w"`` the port's own axes, 1 or ``B`` / 3 / ``H`` / ``W``.
        meaning: what the tensor holds (Markdown, one line: a cell of the table in ``docs/onnx.md``).
        dtype: ``"T"``, the graph's one float dtype.

    Example:
        >>> Port("mask", ("b", 1, "H", "W"), "0: background").dims
        ('mask_batch', 1, 'H', 'W')
    """

    name: str
    shape: tuple[int | str, ...]
    meaning: str
    dtype: str = "T"

    @property
    def dims(self) -> tuple[int | str, ...]:
        """The shape as the ONNX file records it, with fixed sizes and dynamic axis names."""
        return tuple(f"{self.name}_{OWN_AXES[s][0]}" if isinstance(s, str) and s in OWN_AXES else s
                     for s in self.shape)

    @property
    def broadcasts(self) -> bool:
        """Whether the port has axes of its own (checked after the shared axes are known)."""
        return any(isinstance(s, str) and s in OWN_AXES for s in self.shape)


def _material(name: str, channels: int | str, meaning: str) -> Port:
    return Port(f"material_{name}", ("b", channels, "h", "w"), meaning)


INPUTS: tuple[Port, ...] = (
    Port("normal", ("B", 3, "H", "W"), "world frame, any length (normalised inside)"),
    Port("position", ("B", 3, "H", "W"), "world frame, like every position and direction"),
    Port("camera_position", ("B", 3), "the eye"),
    Port("light_position", ("B", "M", 4), "`w = 1` point or spot, `w = 0` directional"),
    Port("light_diffuse", ("B", "M", 3), "diffuse intensity per RGB channel"),
    Port("light_specular", ("B", "M", 3), "specular intensity per RGB channel"),
    Port("light_ambient", ("B", "M", 3), "the light's own ambient intensity"),
    Port("light_attenuation", ("B", "M", 3), "`(c, l, q)` of `1 / (c + l d + q d^2)`; `(1, 0, 0)`: none"),
    Port("light_spot_direction", ("B", "M", 3), "any length; zero: no spot"),
    Port("light_spot_cos_cutoff", ("B", "M"), "cosine of the cone's half angle; `-1`: no cone"),
    Port("light_spot_exponent", ("B", "M"), "`0`: hard-edged cone"),
    _material("ambient", "c", "`k_a`"),
    _material("diffuse", "c", "`k_d`"),
    _material("specular", "c", "`k_s`"),
    _material("emission", "c", "`k_e`, added unlit"),
    _material("shininess", 1, "`alpha >= 0`"),
    Port("ambient_light", ("B", 3), "global ambient intensity"),
    Port("mask", ("b", 1, "H", "W"), "0 marks background (output 0)"),
)
"""The graph's inputs, in argument order: the default graph's, which deployed code binds to."""

VISIBILITY = Port("light_visibility", ("b", "M", "H", "W"), "light `m` reaching each pixel, in [0, 1] (shadows)")
"""The one extra input of a graph exported with ``visibility=True``, after :data:`INPUTS`.

Optional rather than part of :data:`INPUTS`, so that the default graph keeps its interface (a graph input cannot
be omitted in ONNX, and feeding ones would cost a full ``(B, M, H, W)`` tensor per call).
"""

OUTPUTS: tuple[Port, ...] = (Port("image", ("B", 3, "H", "W"), "linear radiance, not clamped"),)
"""The graph's outputs."""

INPUT_NAMES: tuple[str, ...] = tuple(p.name for p in INPUTS)
"""The input names, in the graph's (and :class:`~torchphong.onnx.ShadingGraph`'s) argument order."""
OUTPUT_NAMES: tuple[str, ...] = tuple(p.name for p in OUTPUTS)

_DTYPE_NAMES: dict[torch.dtype, str] = {torch.float32: "float32", torch.float16: "float16"}


def dtype_name(dtype: torch.dtype) -> str:
    """The name of an exportable dtype (``T``), or ``ValueError`` for any other.

    Example:
        >>> dtype_name(torch.float16)
        'float16'
    """
    if dtype not in _DTYPE_NAMES:
        raise ValueError(f"dtype: expected torch.float32 or torch.float16, got {dtype}")
    return _DTYPE_NAMES[dtype]
