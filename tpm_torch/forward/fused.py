"""The fused twin peaks: the two lines of the f-k plane reached from the modal response, and the
Kelvin-Voigt time route's analytic adjoint (:class:`KVLines`, which holds only its operators)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .kelvin_voigt import _SMALL_BATCH, TimeBlocks
from .modal import ModalParts, time_chunk, time_parts

__all__ = [
    "CrossOperators",
    "AdjointOperators",
    "KVLinesPlan",
    "cross_lines",
    "adjoint_operators",
    "kv_lines_grad",
    "KVLines",
]


class CrossOperators(NamedTuple):
    """The kernels of the fused twin peaks (:meth:`Simulator.twin_peaks`) for one cross plan:
    ``h_rows`` K^T diag(wx) Ax on the block axis' right side, ``k_cols`` K^T diag(wx), the temporal
    DFT at the f bins ``e_rows`` (block axis) and ``e_samples`` (sample axis), the taper along t
    ``w_t`` and ``n2k`` = 2 Nk."""

    h_rows: Tensor
    k_cols: Tensor
    e_rows: Tensor
    e_samples: Tensor
    w_t: Tensor
    n2k: int


class AdjointOperators(NamedTuple):
    """The operators of the fused peaks' backward pass (:func:`kv_lines_grad`): the block rows of
    the samples at t > 0 ``full``, ``h_t`` [2 Nk, nk], ``e_t`` [n_full, 2 Nf] (zero past a range's
    last sample), ``k_t`` [nx, nk], the taper at t > 0 ``w_pos`` and ``n2k``."""

    full: Tensor
    h_t: Tensor
    e_t: Tensor
    k_t: Tensor
    w_pos: Tensor
    n2k: int


@dataclass(frozen=True)
class KVLinesPlan:
    """What :class:`KVLines` needs: the time blocks and the forward and adjoint operators."""

    blocks: TimeBlocks
    ops: CrossOperators
    adjoint: AdjointOperators


def cross_lines(m: ModalParts, ops: CrossOperators) -> tuple[Tensor, Tensor]:
    """The f(k) lines [b, 2 Nk, nt] and the k(f) lines [b, 2 Nf, nx] of the fused twin peaks from m."""
    # f(k) lines: the spatial DFT at the k bins is folded into the radial kernel
    rows = m.right(ops.h_rows)[..., : ops.n2k] * ops.w_t[None, :, None]
    # k(f) lines: the temporal DFT of every mode at the f bins, then the radial sum
    modal_f = m.left(ops.e_rows, ops.e_samples)  # [b, 2 Nf, nk]
    cols = torch.bmm(modal_f, ops.k_cols.expand(modal_f.shape[0], *ops.k_cols.shape))  # [b, 2 Nf, nx]
    return rows.transpose(1, 2), cols


def adjoint_operators(ops: CrossOperators, blocks: TimeBlocks, n_full: int) -> AdjointOperators:
    """The operators of :func:`kv_lines_grad` for the kernels ``ops`` on a block axis of ``n_full`` rows."""
    full = torch.as_tensor(blocks.full_rows, device=ops.h_rows.device)
    e_t = ops.e_rows.new_zeros(n_full, ops.e_rows.shape[0])
    e_t[full] = ops.e_rows.T
    return AdjointOperators(
        full,
        ops.h_rows[:, : ops.n2k].T.contiguous(),
        e_t,
        ops.k_cols.T.contiguous(),
        ops.w_t[blocks.n_zero :],
        ops.n2k,
    )


def kv_lines_grad(factors: tuple[Tensor, ...], plan: KVLinesPlan, g_rows: Tensor, g_cols: Tensor) -> tuple[Tensor, ...]:
    """Gradients of sum(g_rows * rows) + sum(g_cols * cols) of :func:`cross_lines` with respect to
    the Kelvin-Voigt factors (U, W, C_in, S_in), each in its factor's layout.

    dL/dm comes from the adjoints of the two lines' products, on the full block axis (rows past a
    range's last sample are zero there); then, with G[a, beta] = dL/dm[a L + beta],
    dL/dU[a] = sum_beta G[a, beta] C_in[beta], dL/dC_in[beta] = sum_a G[a, beta] U[a], and
    likewise W and S_in.
    """
    u, w, c_in, s_in = factors
    na, n, nk = u.shape
    ln = c_in.shape[0]
    n_zero = plan.blocks.n_zero
    full, h_t, e_t, k_t, w_pos, n2k = plan.adjoint
    out = [torch.empty_like(f) for f in factors]
    per = max(1, time_chunk(nk, plan.blocks))
    for lo in range(0, n, per):
        b = min(per, n - lo)
        gr = u.new_zeros(b, na * ln, n2k)
        gr[:, full] = (g_rows[lo : lo + b, :, n_zero:] * w_pos).transpose(1, 2)
        gm = torch.bmm(gr, h_t.expand(b, *h_t.shape))  # [b, na L, nk]
        gmf = torch.bmm(g_cols[lo : lo + b], k_t.expand(b, *k_t.shape))  # [b, 2 Nf, nk]
        gm.baddbmm_(e_t.expand(b, *e_t.shape), gmf)
        g4 = gm.view(b, na, ln, nk)
        cu, cw, cc, cs = (o.narrow(1, lo, b) for o in out)  # [na | L, b, nk] views
        fu, fw, fc, fs = (f.narrow(1, lo, b) for f in factors)
        if b <= _SMALL_BATCH:
            # fewest operations: a product and a sum per factor
            cu.copy_((g4 * fc.transpose(0, 1)[:, None]).sum(2).transpose(0, 1))
            cw.copy_((g4 * fs.transpose(0, 1)[:, None]).sum(2).transpose(0, 1))
            cc.copy_((g4 * fu.transpose(0, 1)[:, :, None]).sum(1).transpose(0, 1))
            cs.copy_((g4 * fw.transpose(0, 1)[:, :, None]).sum(1).transpose(0, 1))
            continue
        # one slice at a time: no temporary of the size of G
        ga = g4.transpose(0, 1)  # [na, b, L, nk]
        torch.mul(ga[:, :, 0], fc[0], out=cu)
        torch.mul(ga[:, :, 0], fs[0], out=cw)
        for beta in range(1, ln):
            cu.addcmul_(ga[:, :, beta], fc[beta])
            cw.addcmul_(ga[:, :, beta], fs[beta])
        torch.mul(ga[0].transpose(0, 1), fu[0], out=cc)
        torch.mul(ga[0].transpose(0, 1), fw[0], out=cs)
        for a in range(1, na):
            cc.addcmul_(ga[a].transpose(0, 1), fu[a])
            cs.addcmul_(ga[a].transpose(0, 1), fw[a])
    return tuple(out)


class KVLines(torch.autograd.Function):
    """The two lines of the fused twin peaks (time route) as a function of the Kelvin-Voigt factors
    (:func:`kv_modal_factors`), with an analytic backward pass.

    The lines are linear in m, and m is bilinear in the factors (m[a L + beta] = U[a] C_in[beta] +
    W[a] S_in[beta]), so the gradient of each factor is a contraction of dL/dm with the other
    factor of its product. Nothing but the factors is kept for it (not m, nor the broadcast
    products autograd would keep), and the batch is chunked inside, so a chunk's gradient is
    written into the whole batch's once instead of added over zeros of its full size.
    """

    @staticmethod
    def forward(ctx, u: Tensor, w: Tensor, c_in: Tensor, s_in: Tensor, plan: KVLinesPlan):
        ctx.save_for_backward(u, w, c_in, s_in)
        ctx.plan = plan
        return time_parts((u, w, c_in, s_in), plan.blocks, lambda m: cross_lines(m, plan.ops))

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rows: Tensor, g_cols: Tensor):
        grads = kv_lines_grad(ctx.saved_tensors, ctx.plan, g_rows, g_cols)
        return (*grads, None)
