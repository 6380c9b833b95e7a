"""Parity of an exported graph: onnxruntime against torch on the same inputs, as a report with a verdict.

:func:`validate` checks a shading graph file (its interface, then onnxruntime against
:class:`~torchphong.onnx.ShadingGraph` on random and edge-case inputs); :func:`compare` does the comparison for
any module and file, such as a network that ends in the shading.

The runtime is pluggable: a :class:`ParityRuntime` takes a list of :class:`RunJob` (a file, its input sets, the
optimization levels) and gives back the outputs, nothing else. :class:`PythonRuntime` is onnxruntime in this
process; :mod:`torchphong.onnx.js_runtime` has onnxruntime-node and onnxruntime-web in headless Chromium. The
cases, the torch references, the comparison, the table and the verdict are the same for every runtime.

Example:
    >>> import os, tempfile, pytest
    >>> _ = pytest.importorskip("onnxruntime")
    >>> from torchphong.onnx import export
    >>> report = validate(export(os.path.join(tempfile.mkdtemp(), "phong.onnx")), shapes=[(1, 2, 3, 1)])
    >>> report.passed, len(report.cases), report.cases[0].shape
    (True, 2, 'B=1 H=2 W=3 M=1')
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import numbers
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from .._checks import check_options, check_two_sided
from ..shading import MODELS
from ..testing import example_inputs
from .exporter import ShadingGraph
from .interface import META_PREFIX, GraphInfo, check_inputs, check_interface
from .runtime import check_path, load, run, session

__all__ = ["TOLERANCES", "ParityCase", "ParityReport", "ParityRuntime", "PythonRuntime", "RunFailure", "RunJob",
           "RunResult", "compare", "validate", "validate_many", "level_label"]

TOLERANCES: dict[torch.dtype, dict[str, float]] = {
    torch.float32: {"rtol": 1e-4, "atol": 1e-5},
    # Both sides compute in float32 and round to float16 once, so they differ by at most an ulp or two of the
    # result (2^-10 relative); atol covers subnormal results.
    torch.float16: {"rtol": 2e-3, "atol": 1e-4},
}
"""Parity tolerances of onnxruntime against torch, keyed by the exported dtype (``allclose`` semantics)."""


@dataclass(frozen=True)
class ParityCase:
    """One comparison of onnxruntime against torch: one input set at one optimization level."""

    case: str
    shape: str
    model: str
    optimization: str
    max_abs_error: float
    max_rel_error: float
    finite: bool
    passed: bool
    error: str = ""  # the runtime's own message when it could not load the graph or run the case


@dataclass
class ParityReport:
    """The result of :func:`compare` / :func:`validate`; ``str(report)`` is the table ``torchphong check`` prints.

    ``max_rel_error`` is ``max |ort - torch| / |torch|`` over elements with ``|torch| > atol`` (smaller ones
    are judged by ``atol``); a case passes when every element satisfies ``|ort - torch| <= atol + rtol |torch|``
    and onnxruntime's output has no NaN or Inf.
    """

    path: str
    dtype: str
    opset: int
    rtol: float
    atol: float
    cases: list[ParityCase] = field(default_factory=list)
    runtime: str = "onnxruntime (Python)"

    @property
    def passed(self) -> bool:
        return bool(self.cases) and all(c.passed for c in self.cases)

    @property
    def max_abs_error(self) -> float:
        return max((c.max_abs_error for c in self.cases), default=0.0)

    @property
    def max_rel_error(self) -> float:
        return max((c.max_rel_error for c in self.cases), default=0.0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary and every case."""
        return {"path": self.path, "runtime": self.runtime, "dtype": self.dtype, "opset": self.opset,
                "rtol": self.rtol, "atol": self.atol, "passed": self.passed,
                "max_abs_error": self.max_abs_error, "max_rel_error": self.max_rel_error,
                "cases": [dataclasses.asdict(c) for c in self.cases]}

    def table(self) -> str:
        head = ("case", "shape", "model", "ort opt", "max abs err", "max rel err", "result")
        rows = [(c.case, c.shape, c.model, c.optimization, f"{c.max_abs_error:.2e}", f"{c.max_rel_error:.2e}",
                 "pass" if c.passed else ("FAIL (runtime error)" if c.error else
                                          "FAIL (non-finite)" if not c.finite else "FAIL")) for c in self.cases]
        widths = [max(len(r[i]) for r in (head, *rows)) for i in range(len(head))]
        fmt = "  ".join(f"{{:<{w}}}" for w in widths)
        lines = [fmt.format(*r).rstrip() for r in (head, tuple("-" * w for w in widths), *rows)]
        # A runtime's error is printed once per distinct message, exactly as the runtime gave it.
        errors = list(dict.fromkeys((c.optimization, c.error) for c in self.cases if c.error))
        lines += [f"runtime error (ort opt {level}): {message}" for level, message in errors]
        verdict = "PASS" if self.passed else "FAIL"
        lines.append(f"{verdict}: {sum(c.passed for c in self.cases)}/{len(self.cases)} cases within rtol "
                     f"{self.rtol:g}, atol {self.atol:g} ({self.dtype}, opset {self.opset}); max abs err "
                     f"{self.max_abs_error:.2e}, max rel err {self.max_rel_error:.2e}; {self.runtime}")
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.table()


def _check_tolerances(rtol: object, atol: object) -> tuple[float, float]:
    """``(rtol, atol)`` as floats; ``ValueError`` unless both are finite and ``>= 0`` (``inf`` would pass anything)."""
    for name, value in (("rtol", rtol), ("atol", atol)):
        if isinstance(value, bool) or not isinstance(value, numbers.Real):
            raise TypeError(f"{name}: expected a float, got {type(value).__name__}")
    rtol, atol = float(rtol), float(atol)
    if not (rtol >= 0 and atol >= 0):
        raise ValueError(f"rtol, atol: expected >= 0, got {rtol}, {atol}")
    if not (math.isfinite(rtol) and math.isfinite(atol)):
        raise ValueError(f"rtol, atol: expected finite tolerances (inf passes every output), got {rtol}, {atol}")
    return rtol, atol


def _describe_shape(inputs: Mapping[str, Tensor]) -> str:
    b, _, h, w = inputs["normal"].shape if "normal" in inputs else next(iter(inputs.values())).shape
    text = f"B={b} H={h} W={w}"
    if "light_position" in inputs:
        text += f" M={inputs['light_position'].shape[1]}"
    return text


def _errors(out: Tensor, ref: Tensor, rtol: float, atol: float) -> tuple[float, float, bool, bool]:
    out64, ref64 = out.double(), ref.double()
    finite = bool(torch.isfinite(out64).all()) and bool(torch.isfinite(ref64).all())
    if out.shape != ref.shape:
        return math.inf, math.inf, finite, False
    diff = (out64 - ref64).abs()
    diff = torch.where(torch.isfinite(diff), diff, torch.full_like(diff, math.inf))
    big = ref64.abs() > atol
    rel = float((diff[big] / ref64.abs()[big]).max()) if bool(big.any()) else 0.0
    ok = finite and bool((diff <= atol + rtol * ref64.abs()).all())
    return float(diff.max()) if diff.numel() else 0.0, rel, finite, ok


def level_label(level: bool | str) -> str:
    """The name of an onnxruntime optimization level: ``False`` -> ``"disabled"``, ``True`` -> ``"all"``.

    Example:
        >>> level_label(False), level_label(True), level_label("basic")
        ('disabled', 'all', 'basic')
    """
    if isinstance(level, bool):
        return "all" if level else "disabled"
    if level not in ("disabled", "basic", "extended", "all"):
        raise ValueError(f"optimize: expected a bool or 'disabled', 'basic', 'extended', 'all', got {level!r}")
    return level


@dataclass(frozen=True)
class RunJob:
    """One graph file for a runtime to run: each input set at each optimization level.

    ``levels`` are names of ``level_label``; ``repeats > 0`` asks the runtime to time that many more runs
    of each set (after the first, which is the warm-up whose outputs are compared).
    """

    path: Path
    input_sets: tuple[Mapping[str, Tensor], ...]
    levels: tuple[str, ...] = ("disabled", "all")
    threads: int | None = None
    repeats: int = 0


@dataclass(frozen=True)
class RunFailure:
    """A runtime that could not load the graph or run one input set; ``message`` is the runtime's own error."""

    message: str


@dataclass
class RunResult:
    """What a runtime gives back for one :class:`RunJob`.

    ``outputs[level][i]`` is the list of output tensors of input set ``i`` (in the graph's output order, on the
    CPU, in the graph's dtype) or a :class:`.RunFailure`; ``times_ms[level][i]`` the timed runs (empty unless
    the job asked for ``repeats``).
    """

    outputs: dict[str, list[list[Tensor] | RunFailure]]
    times_ms: dict[str, list[list[float]]] = field(default_factory=dict)


class ParityRuntime(Protocol):
    """A runtime for :func:`.compare`: ``runtime(jobs)`` returns one :class:`.RunResult` per job, in order.

    ``name`` (for the report) says which runtime and version ran the graph. It raises ``OSError`` when the runtime
    is not installed (one line that says what to install) and ``ValueError`` on a file it cannot read; a graph
    the runtime cannot load or run is a :class:`.RunFailure` in the result, which fails those cases.
    """

    name: str

    def __call__(self, jobs: Sequence[RunJob]) -> list[RunResult]: ...


class PythonRuntime:
    """onnxruntime in this process (CPU execution provider), through :func:`.session` and :func:`.run`.

    A graph onnxruntime cannot load raises ``ValueError`` (the file is the problem: ``torchphong check`` exits
    2), as it always did; the JavaScript runtimes report a :class:`.RunFailure` instead, since the Python one
    has loaded the same file.
    """

    def __init__(self) -> None:
        from ._optional import require

        _, ort = require()
        self.name = f"onnxruntime {ort.__version__} (Python, CPU)"

    def __call__(self, jobs: Sequence[RunJob]) -> list[RunResult]:
        results = []
        for job in jobs:
            result = RunResult(outputs={}, times_ms={})
            for level in job.levels:
                sess = session(job.path, optimize=level, threads=job.threads)
                outs: list[list[Tensor] | RunFailure] = []
                times: list[list[float]] = []
                for x in job.input_sets:
                    outs.append(list(run(sess, x).values()))
                    feed = {k: v.detach().cpu().numpy() for k, v in x.items()}
                    laps = []
                    for _ in range(job.repeats):
                        t0 = time.perf_counter()
                        sess.run(None, feed)
                        laps.append((time.perf_counter() - t0) * 1e3)
                    times.append(laps)
                result.outputs[level] = outs
                result.times_ms[level] = times
            results.append(result)
        return results


@dataclass
class _Plan:
    """Everything of one parity check but the runtime's outputs: the file, its cases and the torch references."""

    path: Path
    input_sets: list[Mapping[str, Tensor]]
    case_names: list[str]
    refs: list[tuple[Tensor, ...]]
    levels: tuple[str, ...]
    rtol: float
    atol: float
    model_name: str
    opset: int
    dtype: str


def _plan(module: nn.Module | Callable[..., Tensor], path: str | os.PathLike,
          input_sets: Sequence[Mapping[str, Tensor]], rtol: float, atol: float, optimize: Sequence[bool | str],
          case_names: Sequence[str] | None, model_name: str) -> _Plan:
    rtol, atol = _check_tolerances(rtol, atol)
    proto = load(path)
    opset = {o.domain: o.version for o in proto.opset_import}.get("", 0)
    if case_names is None:
        case_names = [f"set {i}" for i in range(len(input_sets))]
    if len(case_names) != len(input_sets):
        raise ValueError(f"case_names: expected {len(input_sets)} names, got {len(case_names)}")
    levels = tuple(level_label(level) for level in optimize)
    refs = []
    with torch.no_grad():
        for x in input_sets:
            out = module(**x)
            refs.append(tuple(out) if isinstance(out, (tuple, list)) else (out,))
    elem = proto.graph.output[0].type.tensor_type.elem_type if proto.graph.output else 0
    return _Plan(Path(path), list(input_sets), list(case_names), refs, levels, float(rtol), float(atol),
                 model_name, opset, "float16" if elem == 10 else "float32")


def _judge(plan: _Plan, result: RunResult, runtime_name: str) -> ParityReport:
    report = ParityReport(str(plan.path), plan.dtype, plan.opset, plan.rtol, plan.atol, runtime=runtime_name)
    for level in plan.levels:
        outs = result.outputs.get(level)
        if outs is None or len(outs) != len(plan.input_sets):
            raise ValueError(f"{runtime_name}: returned no outputs for optimization level {level!r} "
                             f"({0 if outs is None else len(outs)} of {len(plan.input_sets)} sets)")
        for name, x, ref, out in zip(plan.case_names, plan.input_sets, plan.refs, outs):
            shape = _describe_shape(x)
            if isinstance(out, RunFailure):
                report.cases.append(ParityCase(case=name, shape=shape, model=plan.model_name, optimization=level,
                                               max_abs_error=math.inf, max_rel_error=math.inf, finite=False,
                                               passed=False, error=out.message))
                continue
            if len(out) != len(ref):
                raise ValueError(f"{plan.path}: the graph has {len(out)} outputs, the module returned {len(ref)}")
            stats = [_errors(o, r, plan.rtol, plan.atol) for o, r in zip(out, ref)]
            report.cases.append(ParityCase(
                case=name, shape=shape, model=plan.model_name, optimization=level,
                max_abs_error=max(s[0] for s in stats), max_rel_error=max(s[1] for s in stats),
                finite=all(s[2] for s in stats), passed=all(s[3] for s in stats)))
    return report


def _run_plans(plans: Sequence[_Plan], runtime: ParityRuntime | None, threads: int | None) -> list[ParityReport]:
    runtime = PythonRuntime() if runtime is None else runtime
    jobs = [RunJob(p.path, tuple(p.input_sets), p.levels, threads) for p in plans]
    results = runtime(jobs)
    if len(results) != len(jobs):
        raise ValueError(f"{runtime.name}: returned {len(results)} results for {len(jobs)} files")
    return [_judge(p, r, runtime.name) for p, r in zip(plans, results)]


def compare(
    module: nn.Module | Callable[..., Tensor],
    path: str | os.PathLike,
    input_sets: Sequence[Mapping[str, Tensor]],
    *,
    rtol: float,
    atol: float,
    optimize: Sequence[bool | str] = (False, True),
    case_names: Sequence[str] | None = None,
    model_name: str = "",
    threads: int | None = None,
    runtime: ParityRuntime | None = None,
) -> ParityReport:
    """Run an ONNX file in onnxruntime and ``module`` in torch on the same inputs, and compare every output.

    Args:
        module: the torch side, called as ``module(**inputs)``; returns a tensor or a tuple of tensors in the
            graph's output order.
        path: the ``.onnx`` file (checked with :func:`load`).
        input_sets: input dicts (name -> tensor) to run, each once per optimization level.
        rtol, atol: ``allclose`` tolerances, finite and ``>= 0``.
        optimize: onnxruntime optimization levels (see :func:`session`): by default none, then all.
        case_names: a label per input set (default ``"set 0"``, ...).
        model_name: the model column of the report.
        threads: onnxruntime intra-op threads.
        runtime: the :class:`.ParityRuntime` that runs the file (default: :class:`.PythonRuntime`).

    Returns:
        :class:`ParityReport`, one case per input set and level.
    """
    plan = _plan(module, path, input_sets, rtol, atol, optimize, case_names, model_name)
    return _run_plans([plan], runtime, threads)[0]


# Default validation cases: (name, B, H, W, M, materials, edge_cases).
_CASES = (
    ("random, per-pixel materials", 1, 5, 7, 1, "per-pixel", False),
    ("random, per-batch materials", 3, 6, 4, 8, "per-batch", False),
    ("random, shared materials", 2, 3, 9, 3, "shared", False),
    ("edge cases", 3, 4, 6, 8, "per-pixel", True),
)


def _model_label(opts: Mapping[str, Any]) -> str:
    label = str(opts["model"])
    if opts["model"] == "phong-fast":
        label += f" n={opts['squarings']} {opts['lambda_form']}"
    return label + (" two-sided" if opts.get("two_sided") else "")


def _read_options(info: GraphInfo, where: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    opts: dict[str, Any] = {}
    for key in ("model", "squarings", "lambda_form", "two_sided"):
        raw = info.metadata.get(f"{META_PREFIX}{key}")
        if raw is not None:
            try:
                opts[key] = json.loads(raw)
            except ValueError:
                raise ValueError(f"{where}: metadata {META_PREFIX}{key} is not valid JSON: {raw!r}") from None
    opts.update({k: v for k, v in overrides.items() if v is not None})
    opts.setdefault("two_sided", False)
    check_two_sided(opts["two_sided"])
    if "model" not in opts:
        raise ValueError(f"{where}: has no torchphong metadata naming its model; pass model= "
                         f"(and squarings=, lambda_form= for 'phong-fast')")
    if opts["model"] != "phong-fast":
        opts.setdefault("squarings", 3)
        opts.setdefault("lambda_form", "dot")
    for key in ("squarings", "lambda_form"):
        if key not in opts:
            raise ValueError(f"{where}: has no torchphong metadata for {key}; pass {key}=")
    if opts["model"] not in MODELS:
        raise ValueError(f"{where}: model: expected one of {', '.join(MODELS)}, got {opts['model']!r}")
    check_options(opts["model"], opts["squarings"], opts["lambda_form"])
    return opts


def validate(
    path: str | os.PathLike,
    *,
    shapes: Sequence[Sequence[int]] | None = None,
    inputs: Sequence[Mapping[str, Tensor]] | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    seed: int = 0,
    optimize: Sequence[bool | str] = (False, True),
    model: str | None = None,
    squarings: int | None = None,
    lambda_form: str | None = None,
    two_sided: bool | None = None,
    threads: int | None = None,
    runtime: ParityRuntime | None = None,
) -> ParityReport:
    """Check an exported shading graph against torchphong in onnxruntime, on random and edge-case inputs.

    The file is loaded with onnx and must pass the checker and strict shape inference and have the shading
    interface; its model options are read from its metadata (arguments override them, for files written by
    other tools). Then onnxruntime (CPU, with graph optimizations off and all on) runs each input set and its
    output is compared with :class:`ShadingGraph` in torch on the same inputs.

    Args:
        path: the ``.onnx`` file.
        shapes: ``(B, H, W, M)`` tuples of random scenes to run (``M`` may be 0); default: four cases covering
            B=1 and 3, H != W, M=1 and 8, per-pixel, per-batch and shared (batch-1) materials, shininess up to
            256, masked pixels and the edge cases of :func:`example_inputs`.
        inputs: your own input dicts instead (checked against the interface first).
        rtol, atol: default from :data:`.TOLERANCES` for the graph's dtype; finite and ``>= 0``.
        seed: seed of the random inputs.
        optimize: onnxruntime optimization levels to check.
        model, squarings, lambda_form, two_sided: override the file's metadata.
        threads: onnxruntime intra-op threads.
        runtime: the :class:`.ParityRuntime` that runs the file (default: :class:`.PythonRuntime`; see
            :mod:`torchphong.onnx.js_runtime` for onnxruntime-node and onnxruntime-web).

    Returns:
        :class:`ParityReport`; ``report.passed`` and ``print(report)``.

    Raises:
        FileNotFoundError, ValueError: a missing, corrupt or truncated file, a graph that is not the shading
            interface, an opset outside :data:`.OPSETS`, or inputs of the wrong shape; the message names which.
        OSError: ``runtime`` is not installed (the message says what to install).
    """
    plan = _validation_plan(path, shapes=shapes, inputs=inputs, rtol=rtol, atol=atol, seed=seed, optimize=optimize,
                            model=model, squarings=squarings, lambda_form=lambda_form, two_sided=two_sided)
    return _run_plans([plan], runtime, threads)[0]


def validate_many(
    paths: Sequence[str | os.PathLike],
    *,
    runtime: ParityRuntime | None = None,
    threads: int | None = None,
    **options: Any,
) -> list[ParityReport]:
    """:func:`validate` for several files, handed to the runtime as one batch (one browser, one node process).

    Args:
        paths: the ``.onnx`` files.
        runtime: as for :func:`validate`.
        threads: runtime intra-op threads.
        options: the other keywords of :func:`validate` (``shapes``, ``rtol``, ``seed``, ...), for every file.

    Returns:
        One :class:`ParityReport` per file, in order.
    """
    # The keywords of one file's plan (those of validate), less its path.
    unknown = set(options) - (set(inspect.signature(_validation_plan).parameters) - {"path"})
    if unknown:
        raise TypeError(f"validate_many: unexpected keyword {', '.join(sorted(unknown))}")
    if isinstance(paths, (str, os.PathLike)) or not paths:
        raise ValueError(f"paths: expected a non-empty list of .onnx files, got {paths!r}")
    plans = [_validation_plan(p, **options) for p in paths]
    return _run_plans(plans, runtime, threads)


def _validation_plan(
    path: str | os.PathLike,
    *,
    shapes: Sequence[Sequence[int]] | None = None,
    inputs: Sequence[Mapping[str, Tensor]] | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    seed: int = 0,
    optimize: Sequence[bool | str] = (False, True),
    model: str | None = None,
    squarings: int | None = None,
    lambda_form: str | None = None,
    two_sided: bool | None = None,
) -> _Plan:
    """The cases, tolerances and torch references :func:`validate` checks ``path`` on."""
    path = check_path(path)
    proto = load(path)
    info = check_interface(proto, str(path))
    opts = _read_options(info, str(path),
                         {"model": model, "squarings": squarings, "lambda_form": lambda_form, "two_sided": two_sided})
    dtype = info.dtype
    tol = TOLERANCES[dtype]
    rtol, atol = _check_tolerances(tol["rtol"] if rtol is None else rtol, tol["atol"] if atol is None else atol)
    if shapes is not None and inputs is not None:
        raise ValueError("shapes, inputs: expected at most one of them, got both")
    if inputs is not None:
        if isinstance(inputs, Mapping):
            inputs = [inputs]
        sets = list(inputs)
        if not sets:
            raise ValueError("inputs: expected at least one input set, got none")
        for i, x in enumerate(sets):
            check_inputs(x, dtype, f"inputs[{i}]", visibility=info.visibility)
        names = [f"given set {i}" for i in range(len(sets))]
    elif shapes is not None:
        sets, names = [], []
        for i, s in enumerate(shapes):
            if (not isinstance(s, Sequence) or len(s) != 4
                    or any(isinstance(v, bool) or not isinstance(v, int) or v < (0 if j == 3 else 1)
                           for j, v in enumerate(s))):
                raise ValueError(f"shapes[{i}]: expected (B, H, W, M) with B, H, W >= 1 and M >= 0, got {s!r}")
            sets.append(example_inputs(*s, dtype=dtype, seed=seed + i, visibility=info.visibility))
            names.append("random, per-pixel materials")
        if not sets:
            raise ValueError("shapes: expected at least one (B, H, W, M), got none")
    else:
        sets = [example_inputs(b, h, w, m, materials=mat, edge_cases=edge, dtype=dtype, seed=seed + i,
                               visibility=info.visibility)
                for i, (_, b, h, w, m, mat, edge) in enumerate(_CASES)]
        names = [c[0] for c in _CASES]
    graph = ShadingGraph(opts["model"], opts["squarings"], opts["lambda_form"], opts["two_sided"], info.visibility)
    return _plan(graph, path, sets, rtol, atol, optimize, names, _model_label(opts))
