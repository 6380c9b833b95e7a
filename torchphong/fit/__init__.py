"""The inverse model: fit materials (and normals) to images through the differentiable shading layer.

- :func:`fit_material`: :math:`k_a, k_d, k_s` per RGB channel and :math:`\\alpha`, for the whole image, per
  material id or per pixel, from a closed-form least-squares start refined with L-BFGS or Adam.
- :func:`recover_normals`: photometric stereo with the Phong model, from K >= 3 images under known
  directional lights; the Lambertian least-squares start is kept beside the refined normals.

Both run under ``torch.distributed`` (DDP) when given a process group, each process holding part of the images.
How they run (optimiser, iterations, progress, callback, checkpoints, process group, NaN policy) is one
:class:`FitOptions`, given as ``options=`` or as keywords of the same names.
"""

from .material_fit import MaterialFit, fit_material
from .normal_recovery import NormalFit, recover_normals
from .options import FitOptions

__all__ = ["fit_material", "MaterialFit", "recover_normals", "NormalFit", "FitOptions"]
