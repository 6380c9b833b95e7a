"""The options every fit shares: optimiser, iterations, stopping, progress, callback, checkpoints, DDP, NaNs.

:class:`FitOptions` holds them; :func:`~torchphong.fit.fit_material` and :func:`~torchphong.fit.recover_normals`
take one as ``options=`` or its fields as keywords (:class:`FitOptionKeywords`, gathered in ``**overrides``).
:func:`merge_options` turns either form into one :class:`FitOptions`, :func:`lists_option_keywords` shows the
keywords in the fits' signatures, and :meth:`FitOptions.resolve` checks the options and fills in the defaults of
the fit at hand, once, before any work.
"""

from __future__ import annotations

import dataclasses
import enum
import inspect
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple, TypedDict, TypeVar

from .._checks import check_keyword_names, options_or_keywords
from .checkpoints import check_checkpoint_files
from .inputs import NAN_POLICIES, check_choice, check_steps

__all__ = ["FitOptions", "FitOptionKeywords", "FitDefaults", "merge_options", "lists_option_keywords", "UNSET"]


class _Unset(enum.Enum):
    """The default a fit's signature shows for its option keywords: "not given", told apart from every value a
    user may pass; the value is then that of ``options`` (or :class:`FitOptions`' default)."""

    UNSET = "unset"

    def __repr__(self) -> str:
        return "<FitOptions default>"


UNSET = _Unset.UNSET


@dataclass(frozen=True)
class FitOptions:
    r"""How a fit runs: the options :func:`~torchphong.fit.fit_material` and :func:`~torchphong.fit.recover_normals`
    share, as one value to pass around (``options=``), reuse between fits or vary with
    :func:`dataclasses.replace`.

    ``None`` in ``optimizer``, ``steps`` and ``lr`` means the default of the fit it is given to, since the two
    fits differ there. The fields are checked when a fit starts, before any work, against that fit's choices
    (``recover_normals`` has no ``"auto"``), with the messages of the keywords.

    Args:
        optimizer: ``"lbfgs"``, ``"adam"``, for ``fit_material`` only ``"auto"`` (L-BFGS, or Adam for the L1
            loss), for ``recover_normals`` only ``"lm"`` (its batched Levenberg-Marquardt). Default ``None``:
            ``"auto"`` for ``fit_material``, ``"lm"`` for ``recover_normals``.
        steps: refinement iterations at most, >= 0 (0 returns the start). Default ``None``: 100 (L-BFGS) or 500
            (Adam) for ``fit_material``, 100 (LM), 150 (L-BFGS) or 600 (Adam) for ``recover_normals``.
        lr: the optimiser's step size. Default ``None``: 1 for L-BFGS, 0.02 for Adam in ``fit_material`` and
            0.01 for Adam in ``recover_normals``.
        tol: stop when the loss changed by at most ``tol`` (relative) in 3 iterations in a row, or (LM, whose
            own test replaces that one) when the Gauss-Newton step predicts a decrease of at most ``tol`` and
            moves the parameters by at most ``sqrt(tol)``. Default 1e-9.
        progress: show a ``tqdm`` progress bar with the current loss. Default True.
        callback: ``callback(iteration, loss, current)`` after every iteration, ``current`` the fit's
            :class:`~torchphong.Material` (``fit_material``) or ``(B, 3, H, W)`` unit normals
            (``recover_normals``); returning True stops the fit. Default ``None``.
        checkpoint: file to save the fit to every ``checkpoint_every`` iterations and at the end (plain tensors,
            read with ``weights_only=True``), with a fingerprint of the problem (images, mask, geometry, lights,
            material-id layout); only parameters whose loss was evaluated finite are written. Its folder must
            exist and be writable: checked before any work (``ValueError``). Default ``None`` (no checkpoints).
        checkpoint_every: iterations between checkpoints. Default 25.
        resume: a checkpoint file of the same fit on the same problem to continue from (the start is skipped); a
            damaged file or another problem is one ``ValueError`` naming the file. Default ``None``.
        process_group: a ``torch.distributed`` process group: every process passes its own images and the fit
            is that of all images together (DDP). Default ``None`` (one process).
        nan_policy: ``"raise"`` (a ``ValueError`` for NaN or Inf in fitted pixels of the images) or ``"mask"``
            (leave those pixels out). Default ``"raise"``.

    Example:
        >>> import torch
        >>> import torchphong as tp
        >>> from torchphong.synthetic import sphere_gbuffer
        >>> g = sphere_gbuffer(16, 16)
        >>> lights = tp.Lights.directional(torch.tensor([[[1.0, 1.0, 1.0], [-1.0, 0.5, 1.0]]]),
        ...                                torch.ones(1, 2, 3), torch.ones(1, 2, 3))
        >>> image = tp.shade(g.normal, g.position, torch.zeros(3), lights, tp.Material(0.0, 0.6, 0.3, 20.0),
        ...                  mask=g.mask)
        >>> quick = tp.fit.FitOptions(steps=5, progress=False)
        >>> fit = tp.fit.fit_material(image, g.normal, g.position, torch.zeros(3), lights, mask=g.mask,
        ...                           options=quick)
        >>> fit.optimizer, fit.iterations <= 5
        ('lbfgs', True)
        >>> tp.fit.fit_material(image, g.normal, g.position, torch.zeros(3), lights,
        ...                     options=tp.fit.FitOptions(steps=-1))
        Traceback (most recent call last):
        ...
        ValueError: steps: expected >= 0, got -1
    """

    optimizer: str | None = None
    steps: int | None = None
    lr: float | None = None
    tol: float = 1e-9
    progress: bool = True
    callback: Callable[..., bool | None] | None = None
    checkpoint: str | Path | None = None
    checkpoint_every: int = 25
    resume: str | Path | None = None
    process_group: Any = None
    nan_policy: str = "raise"

    def resolve(self, defaults: FitDefaults, auto: str = "lbfgs") -> FitOptions:
        """These options checked, with ``optimizer`` (``"auto"`` -> ``auto``), ``steps`` and ``lr`` made the
        fit's defaults where they are ``None``: the one place a fit checks its options."""
        name = defaults.optimizer if self.optimizer is None else self.optimizer
        check_choice(name, "optimizer", defaults.optimizers)
        check_choice(self.nan_policy, "nan_policy", NAN_POLICIES)
        name = auto if name == "auto" else name
        steps = defaults.steps[name] if self.steps is None else self.steps
        check_steps(steps)
        lr = defaults.lr.get(name) if self.lr is None else self.lr
        # The files last: a fit must not run for hours to fail on a checkpoint it cannot write or resume from.
        checkpoint = None if self.checkpoint is None else _check_path_type(self.checkpoint, "checkpoint")
        resume = None if self.resume is None else _check_path_type(self.resume, "resume")
        check_checkpoint_files(checkpoint, resume, self.process_group)
        return dataclasses.replace(self, optimizer=name, steps=steps, lr=lr)


class FitDefaults(NamedTuple):
    """What one fit takes for the :class:`FitOptions` left at ``None``, and the optimisers it accepts."""

    optimizers: tuple[str, ...]
    """The accepted values of ``optimizer``."""
    optimizer: str
    """The default optimiser (may be ``"auto"``, which :meth:`FitOptions.resolve` resolves)."""
    steps: Mapping[str, int]
    """Optimiser -> default iterations."""
    lr: Mapping[str, float]
    """Optimiser -> default step size; one not in it gets ``None``, the optimiser's own (:mod:`.optimization`)."""


def _check_path_type(path: object, name: str) -> Path:
    if isinstance(path, bool) or not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"{name}: expected a file path (str or os.PathLike), got {type(path).__name__}")
    return Path(path)


class FitOptionKeywords(TypedDict, total=False):
    """The keywords :func:`~torchphong.fit.fit_material` and :func:`~torchphong.fit.recover_normals` accept in
    ``**overrides``: the fields of :class:`FitOptions`, of the same names and types (see it for their meaning)."""

    optimizer: str | None
    steps: int | None
    lr: float | None
    tol: float
    progress: bool
    callback: Callable[..., bool | None] | None
    checkpoint: str | Path | None
    checkpoint_every: int
    resume: str | Path | None
    process_group: Any
    nan_policy: str


_FIELDS = tuple(f.name for f in dataclasses.fields(FitOptions))


def merge_options(fit: str, options: FitOptions | None, overrides: Mapping[str, object]) -> FitOptions:
    """The options of a call of ``fit``: ``options``, or its option keywords ``overrides`` (those not left at
    :data:`UNSET`) as :class:`FitOptions`; both at once is an error naming the keywords, since neither can
    quietly win.

    Raises:
        TypeError: a keyword that is no field of :class:`FitOptions` (Python's message for an unexpected
            keyword argument), ``options`` that is not a :class:`FitOptions`, or ``options`` with keywords.
    """
    check_keyword_names(overrides, _FIELDS, fit)
    given = {name: value for name, value in overrides.items() if value is not UNSET}
    return options_or_keywords(FitOptions, _FIELDS, options, given, fit, "torchphong.fit.FitOptions",
                               "dataclasses.replace(options, {}=...)")


_Fit = TypeVar("_Fit", bound=Callable[..., Any])


def lists_option_keywords(fit: _Fit) -> _Fit:
    """Decorate a fit whose option keywords arrive in ``**overrides``: its :func:`inspect.signature` (what
    ``help()``, editors and documentation show) lists them instead, one keyword-only parameter per field of
    :class:`FitOptions`, annotated with the field's type and defaulting to :data:`UNSET` (not given)."""
    signature = inspect.signature(fit)
    own = [p for p in signature.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    keywords = [inspect.Parameter(f.name, inspect.Parameter.KEYWORD_ONLY, default=UNSET, annotation=f.type)
                for f in dataclasses.fields(FitOptions)]
    fit.__signature__ = signature.replace(parameters=own + keywords)
    return fit
