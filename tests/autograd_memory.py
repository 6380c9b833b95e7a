"""What autograd keeps for backward: the bytes of the tensors a forward pass saves, for the tests that bound them."""

from __future__ import annotations

from collections.abc import Callable, Iterable

import torch

__all__ = ["saved_bytes"]


def saved_bytes(forward: Callable[[], object], not_counted: Iterable[torch.Tensor] = ()) -> int:
    """Bytes of the storages autograd saves for backward while ``forward()`` runs.

    Each storage counts once, however many saved tensors view it; the storages of ``not_counted`` (inputs the
    caller holds anyway) count not at all.
    """
    total = 0
    seen = {(t.untyped_storage().data_ptr(), t.dtype) for t in not_counted}

    def pack(t):
        nonlocal total
        key = (t.untyped_storage().data_ptr(), t.dtype)
        if key not in seen:
            seen.add(key)
            total += t.untyped_storage().nbytes()
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        forward()
    return total
