"""Fit checkpoint files: the checks of their paths before a fit, their format, writing and reading them back.

A checkpoint is one ``torch.save`` file of plain tensors and Python scalars (read with ``weights_only=True``),
every record with its CRC-32, written to a temporary sibling and moved onto its name, so that a fit stopped
while writing never leaves a half-written file. It holds the fit's parameters and optimiser state with the
:func:`fingerprint` of the problem; :func:`load_checkpoint` resumes only a whole file of the same fit and problem.
The refinement loop (:mod:`.optimization`) decides what goes into it and when.
"""

from __future__ import annotations

import hashlib
import io
import math
import os
import pickle
import zipfile
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .._checks import first_line
from .._paths import check_output_file

__all__ = ["CHECKPOINT_FORMAT", "check_checkpoint_files", "fingerprint", "checkpoint_bytes", "write_checkpoint",
           "load_checkpoint"]

# /2: with the problem's fingerprint and the best parameters (/1 files are refused with their own message).
CHECKPOINT_FORMAT = "torchphong.fit/2"


def check_checkpoint_files(checkpoint: Path | None, resume: Path | None, process_group: Any = None) -> None:
    """Refuse a checkpoint file that cannot be written or a resume file that does not exist, before any work
    (:meth:`~.options.FitOptions.resolve`).

    The checkpoint and its temporary sibling (``<name>.tmp``, replaced onto it) are checked on the process that
    writes them, rank 0; the resume file on every process that is given one. With a process group every process
    learns the verdict (one ``all_reduce``, made by every process whatever it was given), so that none is left
    waiting in a later collective for one that has raised.

    Raises:
        ValueError: ``checkpoint:`` the path is a folder, its folder is missing or is not a folder, or it is not
            writable (the messages of :func:`torchphong._paths.check_output_file`); ``resume:`` the file does
            not exist; on the other processes, that another one refused its file.
    """
    rank, dist = 0, None
    if process_group is not None:
        import torch.distributed as dist

        if not dist.is_available() or not dist.is_initialized():
            return  # make_sync names that problem, with its own message
        rank = dist.get_rank(process_group)
    problem: ValueError | None = None
    if resume is not None and not resume.is_file():
        problem = ValueError(f"resume: checkpoint file {str(resume)!r} does not exist"
                             + (" (it is a folder)" if resume.is_dir() else ""))
    if problem is None and rank == 0 and checkpoint is not None:
        try:
            check_output_file(checkpoint, "checkpoint")
            check_output_file(_temporary(checkpoint), "checkpoint")
        except ValueError as exc:
            problem = exc
    if dist is not None:
        device = torch.device("cuda", torch.cuda.current_device()) if dist.get_backend(process_group) == "nccl" \
            else torch.device("cpu")
        flag = torch.tensor([0 if problem is None else 1], device=device)
        dist.all_reduce(flag, op=dist.ReduceOp.MAX, group=process_group)
        if int(flag) and problem is None:
            problem = ValueError("checkpoint, resume: another process of the process group refused its checkpoint "
                                 "or resume file (its error says why)")
    if problem is not None:
        raise problem


def _temporary(path: Path) -> Path:
    return path.with_name(path.name + ".tmp")


def fingerprint(tensors: Sequence[Tensor | None], sync: Callable[[Tensor], Tensor], device: torch.device) -> str:
    """A short hash of the problem a fit solves (its images, geometry, lights, group layout), saved in checkpoints
    so that a fit resumes only its own problem.

    sha256 over every tensor's dtype, shape and bytes (``None`` counts as a marker): one copy to the host, done
    only when a fit checkpoints or resumes. Under DDP each process hashes its own share and the digests are
    summed (as 16-bit words, so nothing overflows), one fingerprint for all processes together.
    """
    h = hashlib.sha256()
    for t in tensors:
        if t is None:
            h.update(b"none;")
            continue
        t = t.detach()
        h.update(f"{t.dtype};{tuple(t.shape)};".encode())
        h.update(t.cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    words = torch.tensor(list(memoryview(h.digest()).cast("H")), dtype=torch.int64, device=device)
    return hashlib.sha256(sync(words).cpu().numpy().tobytes()).hexdigest()[:32]



def checkpoint_bytes(state: Mapping[str, object]) -> bytes:
    """``state`` serialised as a checkpoint (its ``"format"`` entry first): ``state`` must hold plain tensors and
    Python scalars only, so that ``torch.load(weights_only=True)`` reads it back, with the entries
    :func:`load_checkpoint` checks."""
    buffer = io.BytesIO()
    crc = torch.serialization.get_crc32_options()
    torch.serialization.set_crc32_options(True)  # load_checkpoint checks every record's CRC-32: write them
    try:
        torch.save({"format": CHECKPOINT_FORMAT, **state}, buffer)
    finally:
        torch.serialization.set_crc32_options(crc)
    return buffer.getvalue()


def write_checkpoint(path: str | Path, data: bytes) -> None:
    """Write :func:`checkpoint_bytes` to ``path`` through its temporary sibling ``<name>.tmp``."""
    path = Path(path)
    tmp = _temporary(path)
    tmp.write_bytes(data)
    os.replace(tmp, path)  # never leave a half-written checkpoint behind


# What every checkpoint holds beside a fit's own entries, and the type each must have.
_KEYS: dict[str, type | tuple[type, ...]] = {
    "signature": dict, "fingerprint": str, "theta": dict, "optimizer": dict, "iteration": int,
    "loss_history": Tensor, "seconds": (int, float), "optimizer_name": str, "best_theta": dict,
    "best_loss": (int, float), "best_iteration": int,
}


def load_checkpoint(path: str | Path, kind: str, signature: dict, problem: str,
                    tensors: Mapping[str, Mapping[str, tuple[int, ...]]], extra: Mapping[str, type] | None = None
                    ) -> dict:
    """Read a checkpoint (``weights_only=True``: a pickled object in it is refused, never run) and check that it
    is whole and belongs to this fit and this problem.

    Args:
        path: the file.
        kind: ``"material"`` or ``"normals"``, the fit resuming.
        signature: the fit's settings, which must equal the checkpoint's.
        problem: the :func:`fingerprint` of this fit's data, which must equal the checkpoint's.
        tensors: entry -> name -> shape of the tensor dicts it must hold (``"theta"`` at least; ``"best_theta"``
            is checked against ``"theta"``'s), each finite.
        extra: the fit's own entries and their types (e.g. ``{"init": str}``).

    Returns:
        The checkpoint's dict.

    Raises:
        ValueError: one, naming the file and what is wrong: missing, empty, unreadable (corrupt or truncated),
            a record whose CRC-32 does not match (a damaged byte), not plain tensors, not a torchphong fit
            checkpoint, another kind of fit, other settings, another problem, a missing or mistyped entry,
            tensors of other names or shapes, or non-finite values.
    """
    path = Path(path)
    where = f"resume: {str(path)!r}"
    if not path.is_file():
        raise ValueError(f"resume: checkpoint file {str(path)!r} does not exist")
    if path.stat().st_size == 0:
        raise ValueError(f"{where} is empty (0 bytes), not a torchphong fit checkpoint")
    data = path.read_bytes()
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        # torch's weights-only unpickler refuses both objects (a GLOBAL it does not allow) and damaged data; its
        # own first line says neither, the "WeightsUnpickler error:" line says which.
        detail = next((line.split("WeightsUnpickler error:", 1)[1].strip() for line in str(exc).splitlines()
                       if "WeightsUnpickler error:" in line), first_line(exc))
        if "global" in detail.lower():
            raise ValueError(f"{where} holds objects other than plain tensors, which are never loaded "
                             f"(weights_only=True): {detail}") from exc
        raise ValueError(f"{where} cannot be read: corrupt or truncated (UnpicklingError: {detail})") from exc
    except Exception as exc:  # torch reports a damaged file as EOFError, RuntimeError, IndexError, ...
        raise ValueError(f"{where} cannot be read: corrupt or truncated ({type(exc).__name__}: "
                         f"{first_line(exc)})") from exc
    # torch.load does not check the records' CRC-32: a flipped bit inside a tensor loads as another value.
    damaged = _failed_record(data)
    if damaged is not None:
        raise ValueError(f"{where} cannot be read: corrupt ({damaged})")
    if isinstance(state, dict) and state.get("format") == "torchphong.fit/1":
        raise ValueError(f"{where} was written by an older torchphong, without the fingerprint of its problem, "
                         "so it cannot be told to belong to this one; start the fit afresh")
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{where} is not a torchphong fit checkpoint")
    if state.get("kind") != kind:
        raise ValueError(f"{where} holds a {state.get('kind')} fit, this is a {kind} fit")
    types = {**_KEYS, **(extra or {})}
    missing = [k for k in types if k not in state]
    if missing:
        raise ValueError(f"{where} is incomplete: it lacks {', '.join(repr(k) for k in missing)}")
    for key, expected in types.items():
        value = state[key]
        if isinstance(value, bool) or not isinstance(value, expected):
            names = " or ".join(t.__name__ for t in (expected if isinstance(expected, tuple) else (expected,)))
            raise ValueError(f"{where}: {key!r} is a {type(value).__name__}, expected {names}")
    if state["signature"] != signature:
        diff = {k: (state["signature"].get(k), v) for k, v in signature.items() if state["signature"].get(k) != v}
        raise ValueError(f"{where} was written for a different fit (checkpoint, this fit): {diff}")
    if state["fingerprint"] != problem:
        raise ValueError(f"{where} was written for a different problem: other observed images, mask, geometry, "
                         f"lights or material-id layout (fingerprint {state['fingerprint']}, this fit's {problem})")
    for key, shapes in {**tensors, "best_theta": tensors["theta"]}.items():
        _check_tensors(state[key], key, shapes, where)
    history, iteration = state["loss_history"], state["iteration"]
    if iteration < 0 or history.dim() != 1 or history.numel() != iteration or \
            not bool(torch.isfinite(history).all()):
        raise ValueError(f"{where}: expected 'iteration' >= 0 and as many finite values in 'loss_history', got "
                         f"iteration {iteration} and loss_history of shape {tuple(history.shape)}")
    if not (math.isfinite(state["best_loss"]) and 0 <= state["best_iteration"] <= iteration
            and math.isfinite(state["seconds"]) and state["seconds"] >= 0):
        raise ValueError(f"{where}: expected a finite 'best_loss', 0 <= 'best_iteration' <= 'iteration' and "
                         f"finite 'seconds' >= 0, got {state['best_loss']}, {state['best_iteration']}, "
                         f"{state['seconds']}")
    return state


def _failed_record(data: bytes) -> str | None:
    """What is wrong with the zip records of a ``torch.save`` file, or ``None`` when every CRC-32 matches."""
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as archive:
            bad = archive.testzip()
    except (zipfile.BadZipFile, OSError, EOFError) as exc:
        return f"its zip records cannot be read: {first_line(exc)}"
    return None if bad is None else f"record {bad!r} fails its CRC-32 check"


def _check_tensors(value: dict, key: str, shapes: Mapping[str, tuple[int, ...]], where: str) -> None:
    """``value`` holds exactly the floating tensors ``shapes`` names, of those shapes, finite."""
    if set(value) != set(shapes):
        raise ValueError(f"{where}: {key!r} holds {sorted(value)}, expected {sorted(shapes)}")
    for name, shape in shapes.items():
        t = value[name]
        if not isinstance(t, Tensor) or not t.is_floating_point():
            what = f"dtype {t.dtype}" if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"{where}: {key}[{name!r}] is {what}, expected a floating tensor")
        if tuple(t.shape) != tuple(shape):
            raise ValueError(f"{where}: {key}[{name!r}] has shape {tuple(t.shape)}, expected {tuple(shape)}")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{where}: {key}[{name!r}] holds NaN or Inf")
