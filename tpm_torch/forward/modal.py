"""The modal velocity m(kappa, t) of a chunk of samples in the layout each route makes it in."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .._batching import in_chunks
from .kelvin_voigt import TimeBlocks, _to_sample_times, kv_modal_blocks

__all__ = ["ModalParts", "CHUNK_ELEMENTS", "time_chunk", "time_parts"]

#: elements of m per chunk of the batch
CHUNK_ELEMENTS = 2**19


@dataclass(frozen=True)
class ModalParts:
    """The modal velocity m(kappa, t) of a chunk of samples, kept in the layout it is made in.

    Either ``blocks`` (the time route: m on the block axis of ``time_blocks``, [b, n_rows, nk]) or
    ``samples`` (the frequency route: m on the acquisition samples, [b, nk, nt]). The forward only
    needs products of m with acquisition-only operators, and each layout is multiplied as it is
    (no gather or transpose of the full m).
    """

    time_blocks: TimeBlocks
    blocks: Tensor | None = None
    samples: Tensor | None = None

    def right(self, op: Tensor) -> Tensor:
        """sum_kappa m(t, kappa) op[kappa, c] on the acquisition samples, [b, nt, c]."""
        if self.blocks is not None:
            return _to_sample_times(
                torch.bmm(self.blocks, op.expand(self.blocks.shape[0], *op.shape)), self.time_blocks
            )
        return torch.bmm(self.samples.transpose(1, 2), op.expand(self.samples.shape[0], *op.shape))

    def left(self, op_rows: Tensor, op_samples: Tensor) -> Tensor:
        """sum_t op(r, t) m(t, kappa), [b, r, nk], for an operator given on the block axis
        (``op_rows`` [r, n_rows]) and on the acquisition samples (``op_samples`` [r, nt])."""
        if self.blocks is not None:
            return torch.bmm(op_rows.expand(self.blocks.shape[0], *op_rows.shape), self.blocks)
        return torch.bmm(op_samples.expand(self.samples.shape[0], *op_samples.shape), self.samples.transpose(1, 2))

    def dense(self) -> Tensor:
        """m [b, nt, nk] on the acquisition samples."""
        if self.blocks is not None:
            return _to_sample_times(self.blocks, self.time_blocks)
        return self.samples.transpose(1, 2)


def time_chunk(n_kappa: int, blocks: TimeBlocks) -> int:
    """Batch rows per chunk: about :data:`CHUNK_ELEMENTS` elements of m."""
    return CHUNK_ELEMENTS // (n_kappa * blocks.n_rows)


def time_parts(factors: tuple[Tensor, ...], blocks: TimeBlocks, fn):
    """fn(m) over chunks of the batch for the time route, m made chunk by chunk from the factors
    of the whole batch (:func:`kv_modal_factors`)."""
    n = factors[0].shape[1]

    def chunk(index: Tensor):
        lo, size = int(index[0]), index.numel()
        m = kv_modal_blocks(*(f.narrow(1, lo, size) for f in factors), blocks)
        return fn(ModalParts(blocks, blocks=m))

    return in_chunks(chunk, n, time_chunk(factors[0].shape[-1], blocks), torch.arange(n))
