"""Evaluating a batch a few rows at a time (one helper for the forward model and the peaks)."""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["in_chunks"]


def in_chunks(fn: Callable[..., Tensor | tuple[Tensor, ...]], n: int, per: int, *args: Tensor):
    """``fn(*[a[i:i + per] for a in args])`` over row chunks of the batch, concatenated along dim 0
    (each element concatenated separately when ``fn`` returns a tuple).

    Chunks keep large intermediates in cache and let the allocator reuse their memory; every row
    is computed from its own inputs only, so the result does not depend on the chunk size beyond
    rounding.
    """
    per = max(1, int(per))
    if n <= per:
        return fn(*args)
    parts = [fn(*(a[i : i + per] for a in args)) for i in range(0, n, per)]
    if isinstance(parts[0], tuple):
        return tuple(torch.cat(col) for col in zip(*parts))
    return torch.cat(parts)
