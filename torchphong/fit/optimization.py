"""The refinement loop shared by every fit: Adam or L-BFGS, progress bar, NaN guard, checkpoints, DDP.

The fitted quantities live in a small ``nn.Module`` whose ``forward`` renders through the shading layer and
returns the loss. With a ``torch.distributed`` process group the module is wrapped in
:class:`torch.nn.parallel.DistributedDataParallel`: every process holds part of the images, DDP averages the
gradients, and each process's loss is scaled so that the average is the gradient of the loss over all images.
The loss value handed to the optimiser (L-BFGS's line search reads it) is summed over processes too, so every
process takes the same step.
"""

from __future__ import annotations

import math
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import torch
from torch import Tensor, nn

if TYPE_CHECKING:
    from .options import FitOptions

__all__ = ["Objective", "Outcome", "Job", "run_optimizer", "load_checkpoint", "make_sync", "rounding_floor"]

CHECKPOINT_FORMAT = "torchphong.fit/1"


def make_sync(process_group) -> tuple[Callable[[Tensor], Tensor], int, int]:
    """``(sum over processes, world size, rank)``; the identity, 1 and 0 without a process group."""
    if process_group is None:
        return (lambda t: t), 1, 0
    import torch.distributed as dist

    if not dist.is_available() or not dist.is_initialized():
        raise ValueError("process_group: torch.distributed is not initialised (call init_process_group first)")

    def sync(t: Tensor) -> Tensor:
        t = t.clone()
        dist.all_reduce(t, op=dist.ReduceOp.SUM, group=process_group)
        return t

    return sync, dist.get_world_size(process_group), dist.get_rank(process_group)


def rounding_floor(target: Tensor, weight: Tensor, count: float, sync: Callable[[Tensor], Tensor]) -> float:
    """The mean squared error that rounding alone leaves when the model fits exactly: (100 eps)^2 times the
    mean squared observation, eps that of the data type. Below it a fit has nothing left to gain."""
    eps = torch.finfo(target.dtype).eps
    mean_sq = float(sync(((target.double() * weight.double()) ** 2).sum())) / max(count, 1.0)
    return (100 * eps) ** 2 * mean_sq


class Objective(nn.Module):
    """The fitted quantities (``theta``, unconstrained) and the function that turns them into a loss.

    ``loss_fn(theta)`` returns ``(local, total)``: ``local`` is this process's share, to differentiate,
    ``total`` the (detached) loss over all processes.
    """

    def __init__(self, theta: dict[str, Tensor], loss_fn: Callable[[nn.ParameterDict], tuple[Tensor, Tensor]]):
        super().__init__()
        # Contiguous copies: L-BFGS flattens gradients with .view(-1).
        self.theta = nn.ParameterDict({k: nn.Parameter(v.detach().clone(memory_format=torch.contiguous_format))
                                       for k, v in theta.items()})
        self._loss_fn = loss_fn

    def forward(self) -> tuple[Tensor, Tensor]:
        return self._loss_fn(self.theta)

    def values(self) -> dict[str, Tensor]:
        return {k: v.detach().clone() for k, v in self.theta.items()}

    def assign(self, values: dict[str, Tensor]) -> None:
        with torch.no_grad():
            for k, v in values.items():
                self.theta[k].copy_(v)


@dataclass
class Outcome:
    loss_history: list[float] = field(default_factory=list)
    iterations: int = 0
    seconds: float = 0.0
    status: str = "max_steps"
    message: str = ""
    optimizer: str = ""
    resumed_from: int | None = None
    final_loss: float = math.nan


def _finite(values: dict[str, Tensor]) -> bool:
    return all(bool(torch.isfinite(v).all()) for v in values.values())


def _make_optimizer(name: str, params, lr: float | None) -> torch.optim.Optimizer:
    if name == "lbfgs":
        # Our own stopping rule decides; L-BFGS's absolute tolerances would stop at the tiny losses of
        # noise-free fits before the parameters have converged. max_eval: with max_iter=1 torch's default
        # (max_iter * 5 // 4 = 1 evaluation, spent on the closure) leaves the strong-Wolfe line search no
        # evaluation of its own: it can only take the unit step or none, and once the unit step fails to lower
        # the loss it returns t = 0 on every later iteration (the same direction again), a stall the stopping
        # rule then reports as converged.
        return torch.optim.LBFGS(params, lr=1.0 if lr is None else lr, max_iter=1, max_eval=25, history_size=20,
                                 line_search_fn="strong_wolfe", tolerance_grad=0.0, tolerance_change=0.0)
    return torch.optim.Adam(params, lr=0.02 if lr is None else lr)


def save_checkpoint(path: str | Path, job: Job, objective: Objective, optimizer: torch.optim.Optimizer,
                    outcome: Outcome) -> None:
    """Plain tensors and Python scalars only, so that ``torch.load(weights_only=True)`` reads it back."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "kind": job.kind,
        "signature": job.signature,
        "theta": objective.values(),
        "optimizer": optimizer.state_dict(),
        "iteration": outcome.iterations,
        "loss_history": torch.tensor(outcome.loss_history, dtype=torch.float64),
        "seconds": outcome.seconds,
        "optimizer_name": outcome.optimizer,
        **job.extra,
    }
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)  # never leave a half-written checkpoint behind


def load_checkpoint(path: str | Path, kind: str, signature: dict) -> dict:
    """Read a checkpoint (``weights_only=True``) and check it belongs to a fit like this one."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"resume: checkpoint file {str(path)!r} does not exist")
    state = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"resume: {str(path)!r} is not a torchphong fit checkpoint")
    if state.get("kind") != kind:
        raise ValueError(f"resume: {str(path)!r} holds a {state.get('kind')} fit, this is a {kind} fit")
    if state.get("signature") != signature:
        diff = {k: (state["signature"].get(k), v) for k, v in signature.items() if state["signature"].get(k) != v}
        raise ValueError(f"resume: {str(path)!r} was written for a different fit (checkpoint, this fit): {diff}")
    return state


class Job(NamedTuple):
    """What one fit hands :func:`run_optimizer` beside its (resolved) :class:`~.options.FitOptions`."""

    kind: str
    """``"material"`` or ``"normals"``: what its checkpoints hold, checked on resume."""
    desc: str
    """The progress bar's label."""
    signature: dict
    """What a checkpoint must match to be resumed by this fit (see :func:`load_checkpoint`)."""
    extra: dict
    """Saved with every checkpoint (e.g. the start, which a resumed fit reports)."""
    floor: float
    """The loss below which there is nothing left to gain (:func:`rounding_floor`)."""
    rank: int
    """This process's rank (0 without a process group): only rank 0 shows progress and writes checkpoints."""
    resume_state: dict | None
    """A loaded checkpoint to continue from, or ``None``."""
    current: Callable[[dict[str, Tensor]], object]
    """Parameters -> what the user's callback receives as its third argument."""


def run_optimizer(objective: Objective, options: FitOptions, job: Job) -> Outcome:
    """Refine ``objective.theta`` for up to ``options.steps`` iterations (counted from the start of the fit).

    Stops early when the loss is at most ``job.floor`` (what rounding alone leaves), when the loss changed by
    at most ``options.tol`` (relative) in 3 iterations in a row, when the callback returns True, or when the
    loss is not finite: then the last parameters whose loss was finite are kept and the outcome says so.
    ``options`` must be resolved (:meth:`~.options.FitOptions.resolve`): a concrete optimiser and steps.
    """
    from tqdm.auto import tqdm

    outcome = Outcome(optimizer=options.optimizer)
    model: nn.Module = objective
    if options.process_group is not None:
        model = nn.parallel.DistributedDataParallel(objective, process_group=options.process_group)
    opt = _make_optimizer(options.optimizer, list(objective.theta.values()), options.lr)
    if job.resume_state is not None:
        _restore(job.resume_state, objective, opt, outcome)
    callback = _iteration_callback(options.callback, objective, job.current)

    def closure() -> Tensor:
        opt.zero_grad(set_to_none=False)
        local, total = model()
        local.backward()
        return total

    last_good = objective.values()
    quiet = 0
    start = time.perf_counter() - outcome.seconds
    steps = options.steps
    bar = tqdm(total=steps, initial=min(outcome.iterations, steps), desc=job.desc,
               disable=not options.progress or job.rank != 0, leave=False, dynamic_ncols=True)
    try:
        while outcome.iterations < steps:
            before = objective.values()
            loss = float(opt.step(closure))
            if not math.isfinite(loss):
                objective.assign(last_good)
                outcome.status = "nan"
                outcome.message = (f"loss became {loss} at iteration {outcome.iterations}; kept the parameters of "
                                   f"the last finite loss")
                break
            last_good = before
            prev = outcome.loss_history[-1] if outcome.loss_history else None
            outcome.loss_history.append(loss)
            outcome.iterations += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3e}", refresh=False)
            if options.checkpoint is not None and job.rank == 0 and \
                    outcome.iterations % max(options.checkpoint_every, 1) == 0:
                outcome.seconds = time.perf_counter() - start
                save_checkpoint(options.checkpoint, job, objective, opt, outcome)
            if callback is not None and callback(outcome.iterations, loss):
                outcome.status, outcome.message = "callback", "stopped by the callback"
                break
            quiet = quiet + 1 if prev is not None and abs(prev - loss) <= options.tol * max(abs(prev), 1e-300) else 0
            if _converged(outcome, loss, job.floor, quiet, options.tol):
                break
        if outcome.status != "nan":
            _check_last(objective, outcome, last_good)
        if outcome.status == "max_steps":
            outcome.message = f"ran the {steps} iterations asked for"
    finally:
        bar.close()
    outcome.seconds = time.perf_counter() - start
    if outcome.status == "nan":
        warnings.warn(f"fit stopped: {outcome.message}", RuntimeWarning, stacklevel=3)
    if options.checkpoint is not None and job.rank == 0:
        save_checkpoint(options.checkpoint, job, objective, opt, outcome)
    return outcome


def _restore(state: dict, objective: Objective, opt: torch.optim.Optimizer, outcome: Outcome) -> None:
    """Continue from a checkpoint: its parameters, optimiser state, history, iteration count and seconds."""
    objective.assign({k: v.to(p) for k, v in state["theta"].items() for p in [objective.theta[k]]})
    opt.load_state_dict(state["optimizer"])
    outcome.loss_history = [float(x) for x in state["loss_history"]]
    outcome.iterations = outcome.resumed_from = int(state["iteration"])
    outcome.seconds = float(state["seconds"])


def _iteration_callback(user: Callable[..., bool | None] | None, objective: Objective,
                        current: Callable[[dict[str, Tensor]], object]) -> Callable[[int, float], bool | None] | None:
    """The user's ``callback(iteration, loss, current)`` as the loop's ``(iteration, loss)``."""
    if user is None:
        return None

    def callback(iteration: int, value: float) -> bool | None:
        return user(iteration, value, current(objective.values()))

    return callback


def _converged(outcome: Outcome, loss: float, floor: float, quiet: int, tol: float) -> bool:
    """Whether to stop after an iteration: the loss reached the rounding floor, or it was ``quiet`` (changed by at
    most ``tol``) 3 iterations in a row; says why in ``outcome``."""
    if loss <= floor:
        outcome.status = "converged"
        outcome.message = f"loss {loss:.3e} reached the rounding floor of the data type ({floor:.1e})"
        return True
    if quiet >= 3:
        outcome.status = "converged"
        # (for L-BFGS this includes a stalled line search, which finds no decrease either)
        outcome.message = f"loss changed by at most {tol:g} (relative) in 3 iterations"
        return True
    return False


def _check_last(objective: Objective, outcome: Outcome, last_good: dict[str, Tensor]) -> None:
    """The parameters after the last step have not been evaluated yet: their loss is the final one, and if it
    (or they) are not finite, the previous parameters are restored."""
    with torch.no_grad():
        _, total = objective()
    outcome.final_loss = float(total)
    if not math.isfinite(outcome.final_loss) or not _finite(objective.values()):
        objective.assign(last_good)
        outcome.status = "nan"
        outcome.message = "loss became non-finite after the last step; kept the previous parameters"
        outcome.final_loss = outcome.loss_history[-1] if outcome.loss_history else math.nan
