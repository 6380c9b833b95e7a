"""Device and dtype fixtures and tolerances keyed by dtype; the random scene builders are torchphong.testing's."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from torchphong.testing import random_gbuffer, random_lights, random_material

__all__ = ["DEVICES", "TOLERANCES", "GRAD_TOLERANCES", "tol", "grad_tol", "random_gbuffer", "random_lights",
           "random_material"]

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])

# Tolerances of torchphong against the float64 reference, by the dtype the shading ran in: a few times the
# largest error measured over the reference tests (3 seeds, every model and lambda form, shininess up to 64):
# float64 7.4e-15 relative and 1.6e-15 absolute, float32 1.6e-6 relative and 7.1e-7 absolute.
# float16 and bfloat16 are computed in float32 and compared bit-exactly with that path, so need no entry.
TOLERANCES = {
    torch.float64: {"rtol": 3e-14, "atol": 1e-14},
    torch.float32: {"rtol": 8e-6, "atol": 3e-6},
}
# Gradients of two float64 paths that sum the same terms in another order (the compiled path against the
# eager one, tiles against one pass): 5.5e-12 relative measured, where a power amplifies rounding by alpha.
GRAD_TOLERANCES = {
    torch.float64: {"rtol": 5e-11, "atol": 1e-12},
    torch.float32: {"rtol": 1e-4, "atol": 1e-5},
}


@pytest.fixture(params=DEVICES)
def device(request) -> torch.device:
    return torch.device(request.param)


@pytest.fixture(params=[torch.float32, torch.float64], ids=["float32", "float64"])
def dtype(request) -> torch.dtype:
    return request.param


def tol(dtype: torch.dtype) -> dict[str, float]:
    return TOLERANCES[dtype]


def grad_tol(dtype: torch.dtype) -> dict[str, float]:
    return GRAD_TOLERANCES[dtype]


# The exported graphs the node and browser parity tests check: every model and lambda form, opsets 17 to 20,
# float16, two-sided and the visibility input.
PARITY_EXPORTS = {
    "phong-17": {"model": "phong", "opset": 17},
    "blinn-phong-18": {"model": "blinn-phong"},
    "fast-n2-dot-19": {"model": "phong-fast", "squarings": 2, "lambda_form": "dot", "opset": 19},
    "fast-n5-difference-20": {"model": "phong-fast", "squarings": 5, "lambda_form": "difference", "opset": 20},
    "fast-n3-cross-18": {"model": "phong-fast", "squarings": 3, "lambda_form": "cross"},
    "phong-float16": {"model": "phong", "dtype": torch.float16},
    "fast-n3-cross-float16": {"model": "phong-fast", "squarings": 3, "lambda_form": "cross", "dtype": torch.float16},
    "blinn-phong-two-sided": {"model": "blinn-phong", "two_sided": True},
    "phong-visibility": {"model": "phong", "visibility": True},
}


@pytest.fixture(scope="module")
def parity_files(tmp_path_factory) -> dict[str, Path]:
    """:data:`PARITY_EXPORTS` exported once per test module: name -> ``.onnx`` path."""
    import torchphong.onnx as tponnx

    root = tmp_path_factory.mktemp("exports")
    return {name: Path(tponnx.export(root / f"{name}.onnx", **opts)) for name, opts in PARITY_EXPORTS.items()}


@pytest.fixture
def strategy():
    """Change the execution limits for one test: ``strategy(tile_elements=1, light_chunk=2, ...)`` (the fields of
    ``torchphong._execution.Limits``), through the module's documented hook; undone when the test ends."""
    import contextlib

    import torchphong._execution as execution

    with contextlib.ExitStack() as stack:
        yield lambda **limits: stack.enter_context(execution.overridden(**limits))


@pytest.fixture
def small_tiles(strategy):
    """``small_tiles(tile, chunk)``: the eager path cuts ``tile`` pixels per tile and ``chunk`` lights per chunk."""
    return lambda tile=8, chunk=2: strategy(light_chunk=chunk, min_tile_pixels=tile, tile_elements=1)


@pytest.fixture
def plans():
    """The list of every ``torchphong._execution.Plan`` chosen during the test, in order."""
    import torchphong._execution as execution

    with execution.recorded_plans() as chosen:
        yield chosen


def model_cases() -> list[tuple[str, str, int]]:
    """``(model, lambda_form, squarings)`` cases: every model of ``tp.MODELS`` with the default settings, then every
    lambda form of ``tp.LAMBDA_FORMS`` at other squarings for the model that reads them, so that a model added to
    the list is tested by default."""
    import torchphong as tp

    cases = [(model, "dot", 3) for model in tp.MODELS]
    squarings = iter((0, 1, 2, 4, 5))
    return cases + [("phong-fast", form, next(squarings)) for form in tp.LAMBDA_FORMS]
