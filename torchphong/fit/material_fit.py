r"""Material fitting: recover :math:`k_a`, :math:`k_d`, :math:`k_s` (per RGB channel) and :math:`\alpha` from images.

The fit has two stages. The closed-form start (:mod:`.least_squares`) uses that the image is linear in the
constants for a fixed shininess; the refinement then renders through :func:`torchphong.shade` and minimises the
chosen loss with L-BFGS or Adam (:mod:`.optimization`), optionally with the light intensities free too.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import torch
from torch import Tensor

from .._checks import check_options
from ..lights import Lights
from ..material import Material
from ..shading import ShadingTerms, shade, shade_terms
from .checkpoints import fingerprint, load_checkpoint
from .groups import Grouping
from .inputs import check_choice, check_mask, check_observed, check_visibility, finite_weight
from .least_squares import residual_per_group, search_alpha, solve_constants
from .losses import LOSSES, pixel_loss
from .optimization import Job, Objective, Outcome, make_sync, rounding_floor, run_optimizer
from .options import FitDefaults, FitOptionKeywords, FitOptions, lists_option_keywords, merge_options
from .parameterization import from_alpha, from_positive, to_alpha, to_gain, to_positive
from .uncertainty import gauss_newton_uncertainty

if sys.version_info >= (3, 11):
    from typing import Unpack
else:  # a requirement of torch's, so present wherever torch is
    from typing_extensions import Unpack

__all__ = ["MaterialFit", "fit_material", "QUANTITIES"]

CONSTANTS = ("ambient", "diffuse", "specular")
QUANTITIES = (*CONSTANTS, "shininess")
INITS = ("least-squares", "constant")
# The "constant" start: a plain guess, what gradient descent without the closed form would begin from.
_GUESS = {"ambient": 0.1, "diffuse": 0.5, "specular": 0.5, "shininess": 10.0}


@dataclass(eq=False)
class MaterialFit:
    """What :func:`fit_material` found, and how.

    Attributes:
        material: the fitted :class:`~torchphong.Material`, fields broadcastable to ``(B, 3, H, W)``
            (shininess ``(B, 1, H, W)``): ``(1, 3, 1, 1)`` for a global fit, maps for per-pixel and per-id fits
            (0 on pixels outside every group).
        materials: one :class:`~torchphong.Material` per group (fields ``(3,)`` tensors and a float
            shininess) for ``"global"`` (one entry) and material-id fits (entry ``i`` for id ``ids[i]``;
            ``None`` for an id whose pixels are all masked out); empty for ``"pixel"``.
        tables: quantity -> ``(G, 3)`` (``(G, 1)`` for shininess) fitted values, one row per group (row ``i``
            for id ``ids[i]`` in a material-id fit).
        lights: the lights with fitted intensities when ``fit_lights=True``, else ``None``.
        loss_history: the loss at the start of every refinement iteration.
        final_loss: the loss of the returned parameters: the lowest finite loss evaluated (the last, unless a
            step made the loss worse or not finite; ``message`` then says so).
        iterations: refinement iterations run (in total, when resumed).
        seconds: wall-clock seconds of the whole call, from entry to return: checks, start, refinement,
            checkpoints and uncertainty, with whatever torch does on first use inside them (imports, thread
            pools); after ``resume``, plus the seconds the checkpoint recorded (the earlier calls' up to it).
        init: how the fit started: ``"least-squares"``, ``"constant"`` or ``"given"``.
        init_seconds: seconds spent on the start.
        init_material: the material the refinement started from (same layout as ``material``).
        optimizer: ``"lbfgs"`` or ``"adam"``.
        status: ``"converged"``, ``"max_steps"``, ``"callback"`` or ``"nan"`` (the loss became NaN or Inf; the
            parameters with the lowest finite loss were kept).
        message: the status in words.
        groups: ``"global"``, ``"pixel"`` or ``"ids"``.
        lit: ``(N, 1, H, W)`` bool, pixels that were fitted and are lit by at least one light, where
            :math:`k_d` is observed.
        notes: anything the fit could not do as asked (e.g. :math:`k_a` without ambient light).
        resumed_from: the iteration a resumed fit started at, else ``None``.
        ids: ``(G,)`` int64 for a material-id fit: the distinct ids >= 0 of the map (over all processes),
            ascending, one per entry of ``materials`` and row of ``tables``; else ``None``. For ids ``0..K-1``
            that all occur, entry ``i`` is id ``i``; sparse ids cost what their number does, not their value.
        uncertainty: quantity -> 1-sigma standard errors in the layout of ``tables[quantity]``, from the
            Gauss-Newton approximation at the solution (``fit.uncertainty``): ``s^2 (J^T J)^-1`` with ``J`` the
            Jacobian of the residuals through :func:`torchphong.shade` with respect to the fitted values in their
            natural units (k and alpha, by autograd over per-pixel material maps; not the softplus / log
            parameters the optimiser moves) and ``s^2`` the residual variance ``RSS / (n - p)``, as
            :func:`scipy.optimize.curve_fit` does. The residuals are those of an L2 fit (also for ``"l1"`` and
            ``"huber"``); with ``fit_lights`` the errors are conditional on the fitted lights, and per-pixel
            errors with ``shared`` quantities on the shared values. 0 for quantities given in ``fixed``,
            ``inf`` for a value the images do not determine at all (a flat direction, k_a without ambient light).
        determined: quantity -> bool, the layout of ``tables[quantity]``: False where the images do not pin the
            value down: it takes part in a near-singular direction of the scale-normalised ``J^T J`` (relative
            eigenvalue below 1e-9, e.g. k_s and alpha without a visible highlight), or its standard error exceeds
            2.5% of the value (so that 4 sigma stay within 10%). Noise-free data (``s ~ 0``) are judged at the
            noise of an 8-bit image, ``1 / 255 / sqrt(12)``, so that a weakly determined value is not reported
            determined because the residual happens to vanish. Nothing is determined when the fit did not
            converge (``status`` other than ``"converged"``): its values are where the optimiser stopped, not an
            optimum, so their standard errors (still reported) do not bound their error.
        residual_variance: ``s^2 = RSS / (n - p)`` of the linear (or sRGB, with ``srgb``) residuals, over the
            observations that carry information: ``n`` the fitted values (pixel and channel) whose prediction some
            fitted parameter moves (a background or never-lit pixel adds none), ``p`` the fitted parameters that
            some fitted pixel depends on (a per-pixel k_d of a background pixel is none).
    """

    material: Material
    materials: list[Material | None]
    tables: dict[str, Tensor]
    lights: Lights | None
    loss_history: list[float]
    final_loss: float
    iterations: int
    seconds: float
    init: str
    init_seconds: float
    init_material: Material
    optimizer: str
    status: str
    message: str
    groups: str
    lit: Tensor
    notes: list[str] = field(default_factory=list)
    resumed_from: int | None = None
    ids: Tensor | None = None
    uncertainty: dict[str, Tensor] = field(default_factory=dict)
    determined: dict[str, Tensor] = field(default_factory=dict)
    residual_variance: float = math.nan

    def __repr__(self) -> str:
        return (f"MaterialFit(groups={self.groups!r}, init={self.init!r}, optimizer={self.optimizer!r}, "
                f"iterations={self.iterations}, final_loss={self.final_loss:.3e}, seconds={self.seconds:.2f}, "
                f"status={self.status!r})")

    def __str__(self) -> str:
        """The one-line summary, then the fitted values ``value +- sigma`` per row and channel; ``?`` marks the
        values the images do not determine (``determined`` False). Per-pixel fits list a summary only."""
        lines = [repr(self)]
        if not self.uncertainty:
            return lines[0]
        if self.groups == "pixel":
            for q in QUANTITIES:
                d = self.determined[q]
                lines.append(f"{q}: {int(d.sum())} of {d.numel()} values determined")
            return "\n".join(lines + [f"note: {n}" for n in self.notes])
        names = self.ids.tolist() if self.ids is not None else [0]
        for q in QUANTITIES:
            table, sd, ok = self.tables[q], self.uncertainty[q], self.determined[q]
            for row in range(table.shape[0]):
                cells = [f"{float(v):.4f} +- {float(e):.1e}{'' if bool(k) else ' ?'}"
                         for v, e, k in zip(table[row], sd[row], ok[row])]
                label = "all" if table.shape[0] == 1 and len(names) > 1 else names[row]
                lines.append(f"{label!s:>4} {q:<10} " + ", ".join(cells))
        if self.status != "converged":
            lines.append(f"?: not determined: the fit did not converge (status {self.status!r})")
        elif not all(bool(d.all()) for d in self.determined.values()):
            lines.append("?: not determined by the images (see MaterialFit.determined)")
        return "\n".join(lines + [f"note: {n}" for n in self.notes])


def _groupings(groups: object, shared: Sequence[str], batch: int, bg: int, height: int, width: int,
               device: torch.device, process_group) -> tuple[str, dict[str, Grouping], Grouping, Tensor]:
    """The grouping of every quantity, the main one, and the ``(N, 1, H, W)`` pixels that belong to a group."""
    repeat = batch // bg
    all_pixels = torch.ones(batch, 1, height, width, dtype=torch.bool, device=device)
    if isinstance(groups, str):
        check_choice(groups, "groups", ("global", "pixel"))
        main = Grouping.make(groups, bg, repeat, height, width)
        kind, member = groups, all_pixels
    elif isinstance(groups, Tensor):
        if groups.is_floating_point() or groups.dtype == torch.bool or groups.is_complex():
            raise TypeError(f"groups: expected an integer material-id map, got dtype {groups.dtype}")
        if groups.dim() != 4 or groups.shape[1] != 1 or tuple(groups.shape[2:]) != (height, width) or \
                groups.shape[0] not in (1, bg, batch):
            raise ValueError(f"groups: expected a ({batch} or 1, 1, {height}, {width}) material-id map, "
                             f"got shape {tuple(groups.shape)}")
        if groups.device != device:
            raise ValueError(f"groups: expected device {device}, got {groups.device}")
        ids = groups.long()
        if ids.shape[0] != batch:
            ids = ids.repeat_interleave(batch // ids.shape[0], 0)
        # One row per distinct id, not per id up to the largest: cost follows the number of materials.
        labels = torch.unique(ids[ids >= 0])
        if process_group is not None:
            import torch.distributed as dist

            every: list[list[int] | None] = [None] * dist.get_world_size(process_group)
            dist.all_gather_object(every, labels.tolist(), group=process_group)
            labels = torch.tensor(sorted({i for part in every for i in part or []}), dtype=torch.int64,
                                  device=device)
        if labels.numel() == 0:
            raise ValueError("groups: the material-id map holds no id >= 0 (negative ids mark pixels without one)")
        main = Grouping.from_ids(ids, labels, bg, repeat)
        kind, member = "ids", ids >= 0
    else:
        raise TypeError(f"groups: expected 'global', 'pixel' or an integer (B, 1, H, W) tensor, got "
                        f"{type(groups).__name__}")
    shared_group = main if kind == "global" else Grouping.make("global", bg, repeat, height, width)
    return kind, {q: shared_group if q in shared else main for q in QUANTITIES}, main, member


@lists_option_keywords
def fit_material(
    observed: Tensor,
    normal: Tensor,
    position: Tensor,
    camera_position: Tensor,
    lights: Lights,
    *,
    ambient_light: Tensor | None = None,
    mask: Tensor | None = None,
    visibility: Tensor | None = None,
    model: str = "phong",
    squarings: int = 3,
    lambda_form: str = "dot",
    groups: str | Tensor = "global",
    shared: Sequence[str] = (),
    fixed: Mapping[str, float | Tensor] | None = None,
    loss: str = "l2",
    srgb: bool = False,
    huber_delta: float = 0.01,
    init: str | Material = "least-squares",
    fit_lights: bool = False,
    alpha_range: tuple[float, float] = (0.5, 1000.0),
    options: FitOptions | None = None,
    **overrides: Unpack[FitOptionKeywords],
) -> MaterialFit:
    r"""Fit Phong material constants to images whose geometry and lighting are known.

    Args:
        observed: ``(B, 3, H, W)`` linear radiance images (not sRGB-encoded).
        normal: ``(B, 3, H, W)`` or ``(1, 3, H, W)`` surface normals of the G-buffer, world frame; a batch size of 1
            means every image shows the same view (e.g. under different lights).
        position: surface points, the shape of ``normal``.
        camera_position: ``(B, 3)`` or ``(3,)`` the eye, world frame.
        lights: :class:`~torchphong.Lights` that lit the images (batch size 1 or ``B``).
        ambient_light: ``(B, 3)`` or ``(3,)`` global ambient intensity; without it (and without light ambient
            terms) :math:`k_a` cannot be observed and stays 0 (said in ``notes``).
        mask: ``(B, 1, H, W)`` bool or 0/1; only pixels where it is set are fitted.
        visibility: ``(B, M, H, W)`` or ``(1, M, H, W)`` in [0, 1], the shadows the images were taken with
            (``M`` the lights; e.g. :func:`torchphong.gbuffer.visibility`), in the dtype and on the device of
            ``normal``: light ``m``'s diffuse and specular light at each pixel is multiplied by it, as in
            :func:`torchphong.shade`, in every render of the fit (loss, closed-form start, uncertainty), so a
            light hidden at a pixel contributes nothing there and its shadow does not pull :math:`k_d` down. A
            pixel hidden from every light is not lit (``lit``) and tells only about :math:`k_a`. Known, not
            fitted; it is used as given, not detached: if it requires grad, the fit's backward passes add to its
            ``.grad`` as they do to ``normal``'s. Part of the checkpoint fingerprint. Default ``None`` (no
            shadows).
        model: the shading model the images are fitted with: ``"phong"``, ``"blinn-phong"`` or
            ``"phong-fast"`` (with ``squarings`` and ``lambda_form``, as in :func:`torchphong.shade`).
        groups: the granularity: ``"global"`` (one material for all images), ``"pixel"`` (one per pixel of the
            G-buffer, shared by the images of one view), or a ``(B, 1, H, W)`` (or ``(1, 1, H, W)``) integer
            material-id map, one material per distinct id >= 0 shared by all images (negative ids are not
            fitted; the result's ``ids`` lists the ids, any int64 values).
        shared: quantities among ``"ambient"``, ``"diffuse"``, ``"specular"``, ``"shininess"`` fitted as one
            value for all images instead of per group. A single image per pixel determines one constant per
            pixel, so a per-pixel fit needs several images of the view (under different lights) or ``fixed``.
        fixed: known quantities, held and not fitted: name -> a float, a ``(3,)`` tensor or a map broadcastable
            to ``(B, 3, H, W)`` (``(B, 1, H, W)`` for shininess), e.g. ``fixed={"specular": 0.4, "shininess": 30.0}``
            to recover a per-pixel diffuse texture from one image.
        loss: ``"l2"``, ``"l1"`` or ``"huber"`` (``huber_delta`` is its threshold), averaged over fitted
            pixels and channels; ``srgb=True`` compares sRGB-encoded values.
        init: ``"least-squares"`` (the closed-form start: non-negative least squares for the constants and a
            1-D search over alpha in ``alpha_range``, always in L2 and linear radiance), ``"constant"`` (a
            plain guess) or a :class:`~torchphong.Material` to start from. The refinement is local: from a start
            near the solution (e.g. the closed form with the constants 30% and alpha 40% off) L-BFGS returns to
            it, but a constant started at or near 0 stays there, since it is fitted as ``softplus(theta)``,
            floored at 1e-4, whose gradient is about the constant itself (from a 0 start L-BFGS leaves k_a and k_s
            at the floor, and neither optimiser reaches the solution). Adam converges far more slowly than L-BFGS
            from a poor start; the closed-form start is the one that reaches the accuracy of the data.
        fit_lights: also fit each light's diffuse and specular intensity, as per-channel gains whose geometric
            mean over the lights is 1 (an overall scale cannot be told apart from the material's).
        options: how the fit runs, as one :class:`~torchphong.fit.FitOptions`. Default ``None``: the option
            keywords given, the others at their defaults (below).
        **overrides: the option keywords, ``optimizer`` to ``nan_policy`` below: the fields of
            :class:`~torchphong.fit.FitOptions` (:class:`~torchphong.fit.options.FitOptionKeywords`), shorthand
            for ``options=FitOptions(...)``. Give either ``options`` or these keywords, not both (a ``TypeError``
            names the keywords; :func:`dataclasses.replace` varies a given ``options``); any other keyword is a
            ``TypeError`` naming it, as Python's own.
        optimizer: ``"lbfgs"``, ``"adam"`` or ``"auto"`` (default: L-BFGS, or Adam for the L1 loss).
        steps: refinement iterations at most; default 100 (L-BFGS) or 500 (Adam). 0 returns the start.
        lr: the optimiser's step size; default 1 (L-BFGS) or 0.02 (Adam, in parameter space).
        tol: stop when the loss changed by at most ``tol`` (relative) in 3 iterations in a row; default 1e-9.
        progress: show a ``tqdm`` progress bar with the current loss; default True.
        callback: ``callback(iteration, loss, material)`` after every iteration; returning True stops.
        checkpoint: file to save the fit to every ``checkpoint_every`` (default 25) iterations and at the end.
        checkpoint_every: see ``checkpoint``.
        resume: a checkpoint file to continue from (the closed-form start is skipped).
        process_group: a ``torch.distributed`` process group (e.g. ``torch.distributed.group.WORLD``): every
            process passes its own images, the fit is that of all images together (DDP averages the gradients).
            Per-pixel fits need one shared view (``normal`` of batch size 1) there.
        nan_policy: ``"raise"`` (default: a ``ValueError`` for NaN or Inf in fitted pixels of ``observed``) or
            ``"mask"`` (leave those pixels out).

    Returns:
        :class:`MaterialFit`.

    Raises:
        ValueError: images and G-buffer of different shapes, a ``visibility`` of another shape or device or with
            values outside [0, 1], a group without lit pixels, NaN observations, an under-determined per-pixel
            fit, unknown options.
        TypeError: ``options`` not a :class:`~torchphong.fit.FitOptions` or together with option keywords, a
            keyword that is no field of it, a ``visibility`` of another dtype.

    Example:
        >>> from torchphong.synthetic import sphere_gbuffer
        >>> g = sphere_gbuffer(32, 32)
        >>> lights = Lights.directional(torch.tensor([[[1.0, 1.0, 1.0], [-1.0, 0.5, 1.0]]]),
        ...                             torch.ones(1, 2, 3), torch.ones(1, 2, 3))
        >>> true = Material(0.1, torch.tensor([0.7, 0.4, 0.2]), 0.3, 20.0)
        >>> ia = torch.full((3,), 0.5)
        >>> image = shade(g.normal, g.position, torch.zeros(3), lights, true, ambient_light=ia, mask=g.mask)
        >>> fit = fit_material(image, g.normal, g.position, torch.zeros(3), lights, ambient_light=ia,
        ...                    mask=g.mask, progress=False)
        >>> [round(v, 3) for v in fit.material.diffuse.flatten().tolist()], round(float(fit.material.shininess), 1)
        ([0.7, 0.4, 0.2], 20.0)
    """
    t_start = time.perf_counter()
    request = _Request(ambient_light, mask, model, squarings, lambda_form, groups, shared, fixed, loss, srgb,
                       huber_delta, init, fit_lights, alpha_range, visibility)
    run = _check_request(request, lights, merge_options("fit_material", options, overrides))
    scene, px = _fitted_pixels(observed, _Scene(normal, position, camera_position, lights, {}), request, run)

    t_init = time.perf_counter()
    seen = _observability(scene, px)
    signature = {"groups": px.kind, "shape": list(px.target.shape), "model": model, "loss": loss, "srgb": bool(srgb),
                 "optimizer": run.optimizer, "fit_lights": bool(fit_lights), "shared": sorted(shared),
                 "fitted": seen.fitted, "rows": {q: px.grouping[q].size for q in QUANTITIES}}
    problem = _fingerprint(scene, px, request) if run.checkpoint is not None or run.resume is not None else ""
    resume_state = None
    if run.resume is not None:
        rows = {q: (px.grouping[q].size, 1 if q == "shininess" else 3) for q in seen.fitted}
        theta = dict(rows)
        if fit_lights and lights.num_lights >= 2:
            theta |= {"light_diffuse": (lights.num_lights, 3), "light_specular": (lights.num_lights, 3)}
        resume_state = load_checkpoint(run.resume, "material", signature, problem,
                                       {"theta": theta, "init_tables": rows}, {"init": str, "init_tables": dict})
    start = _initial_tables(scene, px, seen, request, resume_state)
    init_seconds = time.perf_counter() - t_init

    params = _Parameters(px.grouping, px.held, lights)
    objective = _objective(scene, px, seen, request, params, start)
    job = Job("material", "fit_material", signature, {"init": start.name, "init_tables": start.tables},
              rounding_floor(px.target, px.weight, px.count, px.sync), px.rank, resume_state, params.material,
              problem, t_start)
    outcome = run_optimizer(objective, run, job)
    fit = _result(objective.values(), px, seen, params, start, outcome, init_seconds)
    _add_uncertainty(fit, scene, px, seen, params, objective.values(), request)
    fit.seconds = time.perf_counter() - t_start + (0.0 if resume_state is None else float(resume_state["seconds"]))
    return fit


# The phases of fit_material, in order, and the small structures they hand on.

_DEFAULTS = FitDefaults(optimizers=("auto", "lbfgs", "adam"), optimizer="auto", steps={"lbfgs": 100, "adam": 500},
                        lr={})


class _Request(NamedTuple):
    """What :func:`fit_material` was asked besides the data and the :class:`FitOptions` (its keywords)."""

    ambient_light: Tensor | None
    mask: Tensor | None
    model: str
    squarings: int
    lambda_form: str
    groups: str | Tensor
    shared: Sequence[str]
    fixed: Mapping[str, float | Tensor] | None
    loss: str
    srgb: bool
    huber_delta: float
    init: str | Material
    fit_lights: bool
    alpha_range: tuple[float, float]
    visibility: Tensor | None = None


class _Scene(NamedTuple):
    """The known geometry and lights, and the keywords every render of the fit passes to the shading layer."""

    normal: Tensor
    position: Tensor
    camera_position: Tensor
    lights: Lights
    shade_kw: dict[str, Any]

    def terms(self, material: Material) -> ShadingTerms:
        return shade_terms(self.normal, self.position, self.camera_position, self.lights, material, **self.shade_kw)

    def render(self, lights: Lights, material: Material) -> Tensor:
        return shade(self.normal, self.position, self.camera_position, lights, material, **self.shade_kw)


@dataclass
class _Pixels:
    """The fitted pixels, how they are grouped, what is held, and how the processes of a DDP fit add up."""

    target: Tensor  # (N, 3, H, W) the observations, 0 outside ``valid``
    weight: Tensor  # ``valid`` as 0/1 in the images' dtype
    valid: Tensor  # (N, 1, H, W) bool
    count: float  # fitted values (pixels x 3) over all processes
    kind: str  # "global", "pixel" or "ids"
    grouping: dict[str, Grouping]  # quantity -> its grouping (the shared ones global)
    main: Grouping
    held: dict[str, Tensor]  # quantity -> its known map, not fitted
    sync: Callable[[Tensor], Tensor]
    world: int
    rank: int


class _Seen(NamedTuple):
    """What the images observe: the basis images and the pixels, groups and quantities they tell about."""

    unit: ShadingTerms  # the terms of the constants 1 (alpha 1)
    lit: Tensor  # (N, 1, H, W) fitted pixels lit by at least one light
    present: Tensor  # (G,) bool: main groups with fitted pixels
    fitted: list[str]  # the quantities fitted (not held)
    notes: list[str]


class _Start(NamedTuple):
    """Where the refinement starts: ``"least-squares"``, ``"constant"`` or ``"given"``, and the fitted rows."""

    name: str
    tables: dict[str, Tensor]  # fitted quantity -> (G, 3) or (G, 1) float64


class _Parameters(NamedTuple):
    """The unconstrained parameters ``theta`` of the refinement -> the material and lights they stand for."""

    grouping: dict[str, Grouping]
    held: dict[str, Tensor]
    lights: Lights

    def material(self, theta: Mapping[str, Tensor]) -> Material:
        k = {q: self.held[q] if q in self.held else
             self.grouping[q].gather((to_alpha if q == "shininess" else to_positive)(theta[q])) for q in QUANTITIES}
        return Material(k["ambient"], k["diffuse"], k["specular"], k["shininess"])

    def lights_of(self, theta: Mapping[str, Tensor]) -> Lights:
        if "light_diffuse" not in theta:
            return self.lights
        return dataclasses.replace(self.lights, diffuse=self.lights.diffuse * to_gain(theta["light_diffuse"]),
                                   specular=self.lights.specular * to_gain(theta["light_specular"]))

    @staticmethod
    def theta(tables: Mapping[str, Tensor], fitted: Sequence[str], dtype: torch.dtype) -> dict[str, Tensor]:
        """Fitted rows -> the parameters that stand for them, in the order of ``fitted`` (which L-BFGS flattens
        them in, so that a resumed fit sums its dot products as the original did)."""
        return {q: (from_alpha if q == "shininess" else from_positive)(tables[q]).to(dtype) for q in fitted}


def _check_request(request: _Request, lights: Lights, options: FitOptions) -> FitOptions:
    """Check the options and the metadata of the request before any work; ``options`` resolved for this fit."""
    check_options(request.model, request.squarings, request.lambda_form)
    check_choice(request.loss, "loss", LOSSES)
    run = options.resolve(_DEFAULTS, auto="adam" if request.loss == "l1" else "lbfgs")
    if not isinstance(request.init, Material):
        check_choice(request.init, "init", INITS)
    shared, alpha_range = request.shared, request.alpha_range
    if isinstance(shared, str) or any(q not in QUANTITIES for q in shared):
        raise ValueError(f"shared: expected a sequence of names among {QUANTITIES}, got {shared!r}")
    if not (len(alpha_range) == 2 and 0 < alpha_range[0] < alpha_range[1]):
        raise ValueError(f"alpha_range: expected (lo, hi) with 0 < lo < hi, got {alpha_range!r}")
    if not isinstance(lights, Lights):
        raise TypeError(f"lights: expected torchphong.Lights, got {type(lights).__name__}")
    return run


def _fitted_pixels(observed: Tensor, scene: _Scene, request: _Request, run: FitOptions) -> tuple[_Scene, _Pixels]:
    """Check the data against each other and choose the pixels to fit: groups, mask, non-finite observations.

    Returns the scene with the keywords of its renders, and the fitted pixels."""
    batch, bg, height, width = check_observed(observed, scene.normal, scene.position)
    lights = scene.lights
    if lights.batch_size not in (1, batch):
        raise ValueError(f"lights: batch size {lights.batch_size} does not match observed (batch size {batch})")
    device, dtype = observed.device, observed.dtype
    visibility = check_visibility(request.visibility, batch, lights.num_lights, height, width, scene.normal)
    held = _check_fixed(request.fixed, batch, height, width, dtype, device)
    sync, world, rank = make_sync(run.process_group)
    kind, grouping, main, member = _groupings(request.groups, request.shared, batch, bg, height, width, device,
                                              run.process_group)
    if kind == "pixel":
        if run.process_group is not None and bg > 1 and world > 1:
            raise ValueError("groups='pixel' with process_group: every process must fit the same view "
                             f"(normal of batch size 1), got normal of batch size {bg}")
        ambient = request.ambient_light is not None or lights.ambient is not None
        _check_pixel_unknowns(request.shared, held, batch // bg, ambient)
    valid = member if request.mask is None else member & check_mask(request.mask, batch, height, width, device)
    valid = finite_weight(observed, valid, run.nan_policy)
    count = float(sync(valid.sum().to(torch.float64) * 3))
    if count == 0:
        raise ValueError("mask: no pixel left to fit (mask, groups and non-finite observations exclude all)")
    target = torch.where(valid, observed, torch.zeros((), dtype=dtype, device=device))
    shade_kw = {"ambient_light": request.ambient_light, "model": request.model, "squarings": request.squarings,
                "lambda_form": request.lambda_form, "mask": valid}
    if visibility is not None:  # only when given: a fit without it renders exactly as before
        shade_kw["visibility"] = visibility
    return scene._replace(shade_kw=shade_kw), _Pixels(target, valid.to(dtype), valid, count, kind, grouping, main,
                                                      held, sync, world, rank)


def _fingerprint(scene: _Scene, px: _Pixels, request: _Request) -> str:
    """The :func:`~.checkpoints.fingerprint` of the problem: the fitted observations, the geometry, the
    lights, the ambient light, the material-id layout, the held quantities and the visibility (when given, so
    that the checkpoints of fits without one keep their fingerprints)."""
    lights = scene.lights
    tensors = [px.target, px.valid, scene.normal, scene.position, scene.camera_position,
               *(getattr(lights, f.name) for f in dataclasses.fields(lights)), request.ambient_light,
               px.main.ids, px.main.labels, *(px.held[q] for q in sorted(px.held))]
    if "visibility" in scene.shade_kw:
        tensors += [scene.shade_kw["visibility"]]
    return fingerprint(tensors, px.sync, px.target.device)


def _ids_of(grouping: Grouping, rows: Tensor) -> list[int]:
    """The material ids of ``rows`` of an id grouping (the rows themselves for the others)."""
    return (rows if grouping.labels is None else grouping.labels[rows]).tolist()


def _observability(scene: _Scene, px: _Pixels) -> _Seen:
    """Render the basis images and find what they observe: every group needs lit pixels for :math:`k_d`; a
    :math:`k_a` no ambient light reaches is held at 0 (added to ``px.held``), unseen highlights are noted."""
    with torch.no_grad():
        unit = scene.terms(Material(1.0, 1.0, 1.0, 1.0))
    valid, main, sync, held = px.valid, px.main, px.sync, px.held
    lit = valid & (unit.diffuse > 0).any(1, keepdim=True)
    members = sync(main.reduce(valid.to(torch.float64)))[:, 0]
    lit_rows = sync(main.reduce(lit.to(torch.float64)))[:, 0]
    present = members > 0
    if px.kind != "pixel":
        unlit = _ids_of(main, (present & (lit_rows == 0)).nonzero().flatten())
        if unlit:
            what = "the fitted pixels have" if px.kind == "global" else f"material id(s) {unlit} have"
            raise ValueError(f"groups: {what} no lit pixels (no light reaches them): k_d cannot be fitted")
    elif float(lit_rows.sum()) == 0:
        raise ValueError("groups: no fitted pixel is lit by any light: k_d cannot be fitted")
    notes: list[str] = []
    ambient_seen = float(sync((unit.ambient.abs() * px.weight).sum().to(torch.float64))) > 0
    if not ambient_seen and "ambient" not in held:
        held["ambient"] = torch.zeros(1, 3, 1, 1, dtype=px.target.dtype, device=px.target.device)
        notes.append("k_a is not observable (no ambient light reaches the fitted pixels); it is held at 0")
    if "specular" not in held or "shininess" not in held:
        spec_group = px.grouping["specular" if "specular" not in held else "shininess"]
        seen = (valid & (unit.specular > 0).any(1, keepdim=True)).to(torch.float64)
        highlight = sync(spec_group.reduce(seen))[:, 0]
        rows = sync(spec_group.reduce(valid.to(torch.float64)))[:, 0]
        blind = _ids_of(spec_group, ((rows > 0) & (highlight == 0)).nonzero().flatten())
        if blind:
            where = "any fitted pixel" if spec_group.kind == "global" else (
                f"{len(blind)} pixel(s)" if spec_group.kind == "pixel" else f"material id(s) {blind}")
            notes.append(f"k_s and alpha are not observable in {where}: no highlight can be seen there "
                         "(their values are arbitrary)")
    return _Seen(unit, lit, present, [q for q in QUANTITIES if q not in held], notes)


def _initial_tables(scene: _Scene, px: _Pixels, seen: _Seen, request: _Request, resume_state: dict | None) -> _Start:
    """The start of the refinement: a resumed fit's, the rows of a given material, a plain guess or the closed
    form (:func:`_least_squares_start`)."""
    init, grouping = request.init, px.grouping
    if resume_state is not None:
        name = str(resume_state["init"])
        tables = {q: t.to(px.target.device) for q, t in resume_state["init_tables"].items()}
    elif isinstance(init, Material):
        name = "given"
        tables = _tables_from_material(init, grouping, px.valid, px.sync)
    elif init == "constant":
        name = "constant"
        tables = {q: torch.full((grouping[q].size, 1 if q == "shininess" else 3), _GUESS[q], dtype=torch.float64,
                                device=px.target.device) for q in QUANTITIES}
    else:
        name = "least-squares"
        # A closed form: no graph to build, even through inputs that require grad (a predicted visibility).
        with torch.no_grad():
            tables = _least_squares_start(scene, px, seen.unit, seen.fitted, request.alpha_range)
    return _Start(name, {q: t.clone() for q, t in tables.items() if q in seen.fitted})


def _objective(scene: _Scene, px: _Pixels, seen: _Seen, request: _Request, params: _Parameters,
               start: _Start) -> Objective:
    """The parameters to refine (the light gains too with ``fit_lights``) and the loss of their render."""
    dtype, device = px.target.dtype, px.target.device
    theta = params.theta(start.tables, seen.fitted, dtype)
    num_lights = scene.lights.num_lights
    if request.fit_lights:
        if num_lights < 2:
            seen.notes.append("fit_lights: a single light's intensity cannot be told apart from the material's; "
                              "kept")
        else:
            theta["light_diffuse"] = torch.zeros(num_lights, 3, dtype=dtype, device=device)
            theta["light_specular"] = torch.zeros(num_lights, 3, dtype=dtype, device=device)
    loss, srgb, delta = request.loss, request.srgb, request.huber_delta

    def loss_fn(th) -> tuple[Tensor, Tensor]:
        prediction = scene.render(params.lights_of(th), params.material(th))
        # Summed in float64: L-BFGS's line search compares losses that differ in their 7th digit.
        local = (pixel_loss(prediction, px.target, loss, srgb=srgb, delta=delta) * px.weight).double().sum()
        total = px.sync(local.detach()) / px.count
        return local * (px.world / px.count), total

    return Objective(theta, loss_fn)


def _result(final: dict[str, Tensor], px: _Pixels, seen: _Seen, params: _Parameters, start: _Start,
            outcome: Outcome, init_seconds: float) -> MaterialFit:
    """The refined parameters as a :class:`MaterialFit` (``seconds`` up to the refinement's end)."""
    with torch.no_grad():
        material = params.material(final).detach()
        fitted_lights = params.lights_of(final).detach() if "light_diffuse" in final else None
        init_material = params.material(params.theta(start.tables, seen.fitted, px.target.dtype)).detach()
        tables = _tables_from_material(material, px.grouping, px.valid, px.sync)
        for q in seen.fitted:
            tables[q] = (to_alpha if q == "shininess" else to_positive)(final[q]).detach().to(torch.float64)
        tables = {q: t.to(px.target.dtype) for q, t in tables.items()}
    materials: list[Material | None] = []
    if px.kind != "pixel":
        for row in range(px.main.size):
            if not bool(seen.present[row]):
                materials.append(None)
                continue
            pick = {q: tables[q][0 if px.grouping[q].size == 1 else row] for q in QUANTITIES}
            materials.append(Material(pick["ambient"], pick["diffuse"], pick["specular"], float(pick["shininess"])))
    return MaterialFit(
        material=material, materials=materials, tables=tables, lights=fitted_lights,
        loss_history=outcome.loss_history, final_loss=outcome.final_loss, iterations=outcome.iterations,
        seconds=outcome.seconds, init=start.name, init_seconds=init_seconds,
        init_material=init_material, optimizer=outcome.optimizer, status=outcome.status, message=outcome.message,
        groups=px.kind, lit=seen.lit, notes=seen.notes, resumed_from=outcome.resumed_from, ids=px.main.labels)


def _add_uncertainty(fit: MaterialFit, scene: _Scene, px: _Pixels, seen: _Seen, params: _Parameters,
                     final: dict[str, Tensor], request: _Request) -> None:
    """Fill ``fit.uncertainty`` and ``fit.determined`` (:func:`~.uncertainty.gauss_newton_uncertainty`): the
    fitted quantities from the Jacobian at the solution, the held ones known (sigma 0) when the user gave them
    and undetermined (sigma inf) when the images could not show them (k_a without ambient light)."""
    with torch.no_grad():
        lights = params.lights_of(final).detach() if "light_diffuse" in final else scene.lights
    tables64 = {q: t.to(torch.float64) for q, t in fit.tables.items()}
    sigma, determined, s2 = gauss_newton_uncertainty(
        lambda material: scene.render(lights, material), tables64, seen.fitted, px.held, px.grouping, px.main,
        px.target, px.weight, px.sync, srgb=request.srgb)
    given = set(request.fixed or {})
    for q in QUANTITIES:
        if q in sigma:
            continue
        known = q in given
        shape = fit.tables[q].shape
        sigma[q] = torch.full(shape, 0.0 if known else math.inf, dtype=torch.float64, device=px.target.device)
        determined[q] = torch.full(shape, known, dtype=torch.bool, device=px.target.device)
    fit.uncertainty = {q: sigma[q].to(fit.tables[q].dtype) for q in QUANTITIES}
    # Where the optimiser stopped short of an optimum the Gauss-Newton errors do not bound the error: nothing
    # fitted is determined then (given values stay known).
    converged = fit.status == "converged"
    fit.determined = {q: determined[q] if converged or q in given else torch.zeros_like(determined[q])
                      for q in QUANTITIES}
    fit.residual_variance = s2


def _check_fixed(fixed, batch: int, height: int, width: int, dtype: torch.dtype,
                 device: torch.device) -> dict[str, Tensor]:
    """Known quantities -> maps in the layout of a Material field, ``(1 or B, C, 1 or H, 1 or W)``."""
    if fixed is None:
        return {}
    if not isinstance(fixed, Mapping):
        raise TypeError(f"fixed: expected a dict of quantity -> value, got {type(fixed).__name__}")
    out = {}
    for q, value in fixed.items():
        if q not in QUANTITIES:
            raise ValueError(f"fixed: expected keys among {QUANTITIES}, got {q!r}")
        c = 1 if q == "shininess" else 3
        if isinstance(value, bool) or not isinstance(value, (int, float, Tensor)):
            raise TypeError(f"fixed[{q!r}]: expected a float or a tensor, got {type(value).__name__}")
        v = value if isinstance(value, Tensor) else torch.tensor(float(value))
        v = v.to(device=device, dtype=dtype)
        if v.dim() == 0:
            v = v.reshape(1, 1, 1, 1)
        elif v.dim() == 1 and v.shape[0] == c:
            v = v.reshape(1, c, 1, 1)
        ok = v.dim() == 4 and v.shape[0] in (1, batch) and v.shape[1] in (1, c) and v.shape[2] in (1, height) \
            and v.shape[3] in (1, width)
        if not ok:
            raise ValueError(f"fixed[{q!r}]: expected a float, a ({c},) tensor or a map broadcastable to "
                             f"({batch}, {c}, {height}, {width}), got shape {tuple(value.shape)}")
        out[q] = v
    if len(out) == len(QUANTITIES):
        raise ValueError("fixed: every quantity is fixed; there is nothing left to fit")
    return out


def _check_pixel_unknowns(shared: Sequence[str], held: dict[str, Tensor], images: int, ambient: bool) -> None:
    """One view seen in ``images`` images gives ``3 * images`` values per pixel; more unknowns cannot be fitted."""
    free = [q for q in QUANTITIES if q not in held and (q != "ambient" or ambient)]
    per_pixel = [q for q in free if q not in shared]
    size = {"ambient": 3, "diffuse": 3, "specular": 3, "shininess": 1}
    unknowns = sum(size[q] for q in per_pixel)
    global_unknowns = sum(size[q] for q in free if q in shared)
    values = 3 * images
    if unknowns > values or (unknowns == values and global_unknowns > 0):
        raise ValueError(
            f"groups='pixel': {images} image(s) of the view give {values} values per pixel, fewer than the "
            f"{unknowns} unknowns per pixel ({', '.join(per_pixel)})"
            + (f" plus {', '.join(q for q in free if q in shared)} for all pixels" if global_unknowns else "")
            + "; give more images of the view (under other lights), share quantities with shared=(...) or hold "
            "known ones with fixed={...}"
        )


def _least_squares_start(scene: _Scene, px: _Pixels, unit: ShadingTerms, fitted: list[str],
                         alpha_range: tuple[float, float]) -> dict[str, Tensor]:
    """Variable projection: NNLS constants for every alpha tried, alpha by grid and golden section."""
    target, weight, held, grouping, sync = px.target, px.weight, px.held, px.grouping, px.sync
    names = [q for q in CONSTANTS if q in fitted]
    alpha_group = grouping["shininess"]
    blocks = len({id(grouping[q]) for q in names})
    state: dict[str, dict[str, Tensor] | None] = {"tables": None}
    known = target
    for q in ("ambient", "diffuse"):
        if q in held:
            known = known - held[q] * getattr(unit, q) * weight

    def solve(alpha_map: Tensor, sweeps: int) -> tuple[dict[str, Tensor], dict[str, Tensor], Tensor]:
        spec = scene.terms(Material(0.0, 0.0, 1.0, alpha_map)).specular
        y = known - held["specular"] * spec * weight if "specular" in held else known
        bases = {q: spec if q == "specular" else getattr(unit, q) for q in names}
        tables = solve_constants(y, weight, bases, {q: grouping[q] for q in names}, start=state["tables"],
                                 sweeps=sweeps, sync=sync)
        return tables, bases, y

    def alpha_map_of(alpha_rows: Tensor) -> Tensor:
        return held["shininess"] if "shininess" in held else alpha_group.gather(
            alpha_rows.reshape(-1, 1).to(target.dtype))

    def evaluate(alpha_rows: Tensor) -> Tensor:
        # Several blocks alternate; starting from the last solution keeps the sweeps per alpha few.
        tables, bases, y = solve(alpha_map_of(alpha_rows), sweeps=8)
        state["tables"] = tables if blocks > 1 else None
        return residual_per_group(y, weight, bases, {q: grouping[q] for q in names}, tables, alpha_group, sync)

    if "shininess" in held:
        alpha = torch.ones(alpha_group.size, dtype=torch.float64, device=target.device)
    else:
        alpha, _ = search_alpha(evaluate, alpha_group.size, alpha_range, device=target.device)
    tables, _, _ = solve(alpha_map_of(alpha), sweeps=200)
    tables["shininess"] = alpha.reshape(-1, 1)
    return tables


def _tables_from_material(material: Material, grouping: dict[str, Grouping], valid: Tensor,
                          sync: Callable[[Tensor], Tensor]) -> dict[str, Tensor]:
    """Rows of a user's starting material: the mean of its maps over each group's fitted pixels."""
    batch, _, height, width = valid.shape
    w = valid.to(torch.float64)
    out = {}
    for q in QUANTITIES:
        value = getattr(material, q)
        c = 1 if q == "shininess" else 3
        v = value.detach().to(torch.float64) if isinstance(value, Tensor) else torch.tensor(float(value),
                                                                                            dtype=torch.float64)
        v = v.to(valid.device)
        if v.dim() == 1:
            v = v.reshape(1, -1, 1, 1)
        v = v.reshape(*v.shape, *([1] * (4 - v.dim()))) if v.dim() < 4 else v
        v = v.expand(batch, c, height, width)
        g = grouping[q]
        total, n = sync(g.reduce(v * w)), sync(g.reduce(w.expand(batch, c, height, width)))
        out[q] = torch.where(n > 0, total / n.clamp_min(1), torch.full_like(total, _GUESS[q]))
    return out

