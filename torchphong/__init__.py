"""torchphong: differentiable, batched Phong shading of G-buffer tensors for PyTorch.

Images are NCHW, ``(B, C, H, W)``, as in kornia. The maths lives in stateless functions
(:func:`shade`, :func:`shade_terms`); :class:`PhongShading` is a thin ``nn.Module`` over them.
"""

from . import camera as camera
from . import color as color
from . import compiled as compiled
from . import fit as fit
from . import gbuffer as gbuffer
from . import scene as scene
from .compiled import shade_compiled
from .gbuffer import GBuffer
from .lights import Lights
from .material import Material
from .shading import LAMBDA_FORMS, MODELS, PhongShading, ShadingOptions, ShadingTerms, shade, shade_terms

__version__ = "0.1.0"

from . import onnx  # noqa: E402  (after __version__, which it records; onnx itself is imported lazily)

__all__ = [
    "GBuffer",
    "Lights",
    "Material",
    "shade",
    "shade_terms",
    "shade_compiled",
    "ShadingOptions",
    "ShadingTerms",
    "PhongShading",
    "MODELS",
    "LAMBDA_FORMS",
    "onnx",
    "fit",
    "__version__",
]
