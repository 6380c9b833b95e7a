"""torchphong: differentiable, batched Phong shading of G-buffer tensors for PyTorch.

Images are NCHW, ``(B, C, H, W)``, as in kornia. The maths lives in stateless functions
(:func:`shade`, :func:`shade_terms`); :class:`PhongShading` is a thin ``nn.Module`` over them.
"""

from . import fit  # noqa: E402  (after the names it uses)
from .lights import Lights
from .material import Material
from .shading import LAMBDA_FORMS, MODELS, PhongShading, ShadingTerms, shade, shade_terms

__version__ = "0.1.0"

__all__ = [
    "Lights",
    "Material",
    "shade",
    "shade_terms",
    "ShadingTerms",
    "PhongShading",
    "MODELS",
    "LAMBDA_FORMS",
    "fit",
    "__version__",
]
