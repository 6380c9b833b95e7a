"""The refinement loop shared by every fit: Adam, L-BFGS or a fit's own solver (the batched Levenberg-Marquardt of
``recover_normals``), progress bar, NaN guard, checkpoints (what they hold and when; the files are
:mod:`.checkpoints`'), DDP.

The fitted quantities live in a small ``nn.Module`` whose ``forward`` renders through the shading layer and
returns the loss. With a ``torch.distributed`` process group the module is wrapped in
:class:`torch.nn.parallel.DistributedDataParallel`: every process holds part of the images, DDP averages the
gradients, and each process's loss is scaled so that the average is the gradient of the loss over all images.
The loss value handed to the optimiser (L-BFGS's line search reads it) is summed over processes too, so every
process takes the same step.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, Protocol

import torch
from torch import Tensor, nn

from .._checks import first_line
from .checkpoints import checkpoint_bytes, write_checkpoint
from .options import FitOptions

__all__ = ["Objective", "Outcome", "Job", "Solver", "run_optimizer", "make_sync", "rounding_floor"]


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


class Solver(Protocol):
    """A fit's own iteration (optimizer ``"lm"``): run by :func:`run_optimizer` like a torch optimiser.

    ``step(state)`` advances the parameters one iteration in place and returns the loss of the parameters it
    started from (as ``loss_fn``'s ``total`` computes it) and, when those were converged by its own test, the
    message saying so (the step then leaves them as they are). ``state`` is a dict of tensors the solver keeps
    between iterations (e.g. its damping), empty at the start; it is checkpointed and restored with the fit.
    """

    def step(self, state: dict[str, Tensor]) -> tuple[Tensor, str | None]: ...


class _SolverStep(torch.optim.Optimizer):
    """A :class:`Solver` behind the interface of a torch optimiser, so that the loop, checkpoints and resume treat
    it as they treat Adam and L-BFGS; its state lives in the optimiser's state of the first parameter."""

    def __init__(self, params, solver: Solver):
        super().__init__(params, {})
        self.solver = solver
        self.converged: str | None = None

    @torch.no_grad()
    def step(self, closure=None) -> Tensor:  # noqa: ARG002  (the solver evaluates its own model, not the closure)
        loss, self.converged = self.solver.step(self.state[self.param_groups[0]["params"][0]])
        return loss


class Objective(nn.Module):
    """The fitted quantities (``theta``, unconstrained) and the function that turns them into a loss.

    ``loss_fn(theta)`` returns ``(local, total)``: ``local`` is this process's share, to differentiate,
    ``total`` the (detached) loss over all processes. ``solver``: the fit's own iteration, for ``"lm"``.
    """

    def __init__(self, theta: dict[str, Tensor], loss_fn: Callable[[nn.ParameterDict], tuple[Tensor, Tensor]],
                 solver: Solver | None = None):
        super().__init__()
        self.solver = solver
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


def _make_optimizer(name: str, params, lr: float | None, solver: Solver | None = None) -> torch.optim.Optimizer:
    if name == "lm":
        if solver is None:
            raise ValueError("optimizer: 'lm' is the batched Levenberg-Marquardt of recover_normals; this fit has none")
        return _SolverStep(params, solver)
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


class _Best(NamedTuple):
    """The parameters with the lowest finite loss evaluated so far, after ``iteration`` iterations."""

    loss: float = math.inf
    values: dict[str, Tensor] | None = None
    iteration: int = 0


def _checkpoint_bytes(job: Job, theta: dict[str, Tensor], optimizer: dict, outcome: Outcome, best: _Best) -> bytes:
    """The checkpoint of this moment, serialised: plain tensors and Python scalars only, so that
    ``torch.load(weights_only=True)`` reads it back. A snapshot, since the next step changes the state in place."""
    return checkpoint_bytes({
        "kind": job.kind,
        "signature": job.signature,
        "fingerprint": job.fingerprint,
        "theta": theta,
        "optimizer": optimizer,
        "iteration": outcome.iterations,
        "loss_history": torch.tensor(outcome.loss_history, dtype=torch.float64),
        "seconds": outcome.seconds,
        "optimizer_name": outcome.optimizer,
        "best_theta": theta if best.values is None else best.values,
        "best_loss": best.loss,
        "best_iteration": best.iteration,
        **job.extra,
    })


class Job(NamedTuple):
    """What one fit hands :func:`run_optimizer` beside its (resolved) :class:`~.options.FitOptions`."""

    kind: str
    """``"material"`` or ``"normals"``: what its checkpoints hold, checked on resume."""
    desc: str
    """The progress bar's label."""
    signature: dict
    """What a checkpoint must match to be resumed by this fit (see :func:`~.checkpoints.load_checkpoint`)."""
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
    fingerprint: str = ""
    """The :func:`~.checkpoints.fingerprint` of the problem, saved with every checkpoint (empty when none is
    written)."""
    started: float | None = None
    """``time.perf_counter()`` when the fit was called: ``Outcome.seconds`` and the checkpoints' seconds count
    from it (``None``: from the start of :func:`run_optimizer`)."""


def run_optimizer(objective: Objective, options: FitOptions, job: Job) -> Outcome:
    """Refine ``objective.theta`` for up to ``options.steps`` iterations (counted from the start of the fit).

    Stops early when the loss is at most ``job.floor`` (what rounding alone leaves), when the loss changed by
    at most ``options.tol`` (relative) in 3 iterations in a row, when the callback returns True, or when the
    loss is not finite (status ``"nan"``). In every case ``objective`` is left at the parameters with the
    lowest finite loss evaluated (the last ones, unless a step made the loss worse or not finite), and
    ``final_loss`` is their loss; the message says when they are not the last.

    A checkpoint is written only once its parameters have been evaluated to a finite loss: the one due after
    an iteration is held (serialised) until the next iteration's evaluation, the last one after the final
    evaluation. ``options`` must be resolved (:meth:`~.options.FitOptions.resolve`): a concrete optimiser and
    steps.
    """
    from tqdm.auto import tqdm

    outcome = Outcome(optimizer=options.optimizer)
    model: nn.Module = objective
    if options.process_group is not None:
        model = nn.parallel.DistributedDataParallel(objective, process_group=options.process_group)
    opt = _make_optimizer(options.optimizer, list(objective.theta.values()), options.lr, objective.solver)
    best = _Best()
    if job.resume_state is not None:
        best = _restore(job.resume_state, objective, opt, outcome, options.resume)
    callback = _iteration_callback(options.callback, objective, job.current)
    writes = options.checkpoint is not None and job.rank == 0

    def closure() -> Tensor:
        opt.zero_grad(set_to_none=False)
        local, total = model()
        local.backward()
        return total

    pending: bytes | None = None  # a checkpoint whose parameters the next evaluation will tell finite or not
    nan_loss: float | None = None
    quiet = 0
    # Counted from the fit's entry: the optimiser's construction above can take seconds (its first use
    # imports torch._dynamo). A resumed fit adds on the seconds its checkpoint recorded.
    start = (time.perf_counter() if job.started is None else job.started) - outcome.seconds
    steps = options.steps
    bar = tqdm(total=steps, initial=min(outcome.iterations, steps), desc=job.desc,
               disable=not options.progress or job.rank != 0, leave=False, dynamic_ncols=True)
    try:
        while outcome.iterations < steps:
            before = objective.values()
            loss = float(opt.step(closure))  # the loss of ``before``
            if not math.isfinite(loss):
                nan_loss = loss
                outcome.status = "nan"
                break
            if pending is not None:
                write_checkpoint(options.checkpoint, pending)
                pending = None
            if loss < best.loss:
                best = _Best(loss, before, outcome.iterations)
            prev = outcome.loss_history[-1] if outcome.loss_history else None
            outcome.loss_history.append(loss)
            outcome.iterations += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.3e}", refresh=False)
            if writes and outcome.iterations % max(options.checkpoint_every, 1) == 0:
                outcome.seconds = time.perf_counter() - start
                pending = _checkpoint_bytes(job, objective.values(), opt.state_dict(), outcome, best)
            if callback is not None and callback(outcome.iterations, loss):
                outcome.status, outcome.message = "callback", "stopped by the callback"
                break
            quiet = quiet + 1 if prev is not None and abs(prev - loss) <= options.tol * max(abs(prev), 1e-300) else 0
            if _converged(outcome, loss, job.floor, quiet, options.tol, _own_test(opt)):
                break
        resumable = _finish(objective, outcome, best, nan_loss)
        if outcome.status == "max_steps":
            outcome.message = f"ran the {steps} iterations asked for" + outcome.message
    finally:
        # A fit that stopped early (converged in 1 of 100 steps) ends its bar at what was done, drawn once more:
        # tqdm redraws at most every 0.1 s, and on a stream that is no terminal (a log, a pipe) the clearing
        # at close (leave=False) erases nothing, so the first draw ("0/100") would be what stays.
        if 0 < outcome.iterations < bar.total:
            bar.total = outcome.iterations
        bar.refresh()
        bar.close()
    outcome.seconds = time.perf_counter() - start
    if outcome.status == "nan":
        warnings.warn(f"fit stopped: {outcome.message}", RuntimeWarning, stacklevel=3)
    if writes and resumable is not None:
        # (the pending periodic checkpoint, if any, is this one's past: the final one replaces it)
        write_checkpoint(options.checkpoint, _checkpoint_bytes(job, resumable, _finite_state(opt, options),
                                                                outcome, best))
    return outcome


def _finish(objective: Objective, outcome: Outcome, best: _Best, nan_loss: float | None) -> dict[str, Tensor] | None:
    """Evaluate the parameters after the last step (no iteration has yet), then leave ``objective`` at the best
    parameters and say so in ``outcome``.

    Returns the parameters a checkpoint may hold, evaluated finite (the last ones, else the best), or ``None``
    when no finite loss was ever seen."""
    last = objective.values()
    total = math.nan
    if nan_loss is None:
        with torch.no_grad():
            _, value = objective()
        total = float(value)
    last_ok = math.isfinite(total) and _finite(last)
    if last_ok and total <= best.loss:
        outcome.final_loss = total
        return last
    where = f"kept the parameters after iteration {best.iteration}, the lowest finite loss ({best.loss:.3e})" \
        if best.values is not None else "no finite loss was seen; returned the start"
    if best.values is not None:
        objective.assign(best.values)
        outcome.final_loss = best.loss
    if nan_loss is not None:
        outcome.message = f"loss became {nan_loss} at iteration {outcome.iterations}; {where}"
    elif not last_ok:
        outcome.status = "nan"
        outcome.message = f"loss became non-finite after the last step; {where}"
    else:
        # appended to the reason the fit stopped ("ran the ... iterations" is put before it by the caller)
        outcome.message += f"; the loss rose to {total:.3e} after the last step: {where}"
    return last if last_ok else best.values


def _finite_state(opt: torch.optim.Optimizer, options: FitOptions) -> dict:
    """The optimiser's state to checkpoint: its own, or after a step that went NaN (which leaves NaN moments
    behind) that of a fresh optimiser, so that a resumed fit restarts cleanly from the best parameters."""
    state = opt.state_dict()
    tensors = [t for per in opt.state.values() for v in per.values() for t in (v if isinstance(v, list) else [v])
               if isinstance(t, Tensor)]
    if all(bool(torch.isfinite(t).all()) for t in tensors):
        return state
    params = [p.detach().clone() for group in opt.param_groups for p in group["params"]]
    return _make_optimizer(options.optimizer, params, options.lr, getattr(opt, "solver", None)).state_dict()


def _restore(state: dict, objective: Objective, opt: torch.optim.Optimizer, outcome: Outcome,
             path: str | Path | None) -> _Best:
    """Continue from a checkpoint (checked by :func:`~.checkpoints.load_checkpoint`): its parameters, optimiser
    state, history, iteration count, seconds and best parameters; returns the best."""
    where = f"resume: {str(path)!r}"
    params = objective.theta
    if set(state["theta"]) != set(params) or any(tuple(v.shape) != tuple(params[k].shape)
                                                 for k, v in state["theta"].items()):
        raise ValueError(f"{where}: 'theta' holds {_shapes(state['theta'])}, this fit's parameters are "
                         f"{_shapes(dict(params))}")
    objective.assign({k: v.to(params[k]) for k, v in state["theta"].items()})
    try:
        opt.load_state_dict(state["optimizer"])
    except (KeyError, ValueError, RuntimeError, TypeError, IndexError) as exc:
        raise ValueError(f"{where}: its optimizer state does not fit this fit ({type(exc).__name__}: "
                         f"{first_line(exc)})") from exc
    _check_optimizer_state(opt, where)
    outcome.loss_history = [float(x) for x in state["loss_history"]]
    outcome.iterations = outcome.resumed_from = int(state["iteration"])
    outcome.seconds = float(state["seconds"])
    best_values = {k: v.to(params[k]) for k, v in state["best_theta"].items()}
    return _Best(float(state["best_loss"]), best_values, int(state["best_iteration"]))


def _shapes(values: dict) -> dict[str, tuple[int, ...]]:
    return {k: tuple(v.shape) if isinstance(v, Tensor) else type(v).__name__ for k, v in values.items()}


def _check_optimizer_state(opt: torch.optim.Optimizer, where: str) -> None:
    """The loaded optimiser state is finite and shaped for these parameters: torch checks neither when loading,
    and would fail (or go NaN) at the first step instead."""
    params = [p for group in opt.param_groups for p in group["params"]]
    total = sum(p.numel() for p in params)
    for p in params:
        for key, value in opt.state.get(p, {}).items():
            for t in value if isinstance(value, list) else [value]:
                if not isinstance(t, Tensor):
                    continue
                if not bool(torch.isfinite(t).all()):
                    raise ValueError(f"{where}: its optimizer state {key!r} holds NaN or Inf")
                # Adam keeps moments the shape of each parameter; L-BFGS flat vectors of all of them.
                size = p.numel() if key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq") else total if key in (
                    "d", "prev_flat_grad", "old_dirs", "old_stps") else None
                if size is not None and t.numel() != size:
                    raise ValueError(f"{where}: its optimizer state {key!r} has {t.numel()} values, this fit's "
                                     f"parameters need {size}")


def _iteration_callback(user: Callable[..., bool | None] | None, objective: Objective,
                        current: Callable[[dict[str, Tensor]], object]) -> Callable[[int, float], bool | None] | None:
    """The user's ``callback(iteration, loss, current)`` as the loop's ``(iteration, loss)``."""
    if user is None:
        return None

    def callback(iteration: int, value: float) -> bool | None:
        return user(iteration, value, current(objective.values()))

    return callback


def _own_test(opt: torch.optim.Optimizer) -> tuple[bool, str | None]:
    """The optimiser's own convergence test after a step: ``(whether the loss rule applies, message if met)``.

    A :class:`Solver` judges itself (its test replaces the loss rule: a loss unchanged because every step was
    rejected is a stall, not convergence); Adam and L-BFGS are judged by the loss rule and the rounding floor.
    """
    if isinstance(opt, _SolverStep):
        return False, opt.converged
    return True, None


def _converged(outcome: Outcome, loss: float, floor: float, quiet: int, tol: float,
               own: tuple[bool, str | None] = (True, None)) -> bool:
    """Whether to stop after an iteration: the loss reached the rounding floor, the optimiser's own test was met
    (:func:`_own_test`), or, where the loss rule applies, the loss was ``quiet`` (changed by at most ``tol``) 3
    iterations in a row; says why in ``outcome``."""
    loss_rule, message = own
    if loss <= floor:
        outcome.status = "converged"
        outcome.message = f"loss {loss:.3e} reached the rounding floor of the data type ({floor:.1e})"
        return True
    if message is not None:
        outcome.status, outcome.message = "converged", message
        return True
    if loss_rule and quiet >= 3:
        outcome.status = "converged"
        # (for L-BFGS this includes a stalled line search, which finds no decrease either)
        outcome.message = f"loss changed by at most {tol:g} (relative) in 3 iterations"
        return True
    return False
