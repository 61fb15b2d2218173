"""The frequency route (any complex modulus): functions of a frozen :class:`FrequencyPlan`.

With the closed-form Kelvin-Voigt reference, only the difference S between the modal spectrum of
G* and that of a matched Kelvin-Voigt oscillator goes through the inverse FFT
(:func:`correction_samples`); its gradient with respect to g = G*/rho is written out
(:func:`correction_grad`) and carried by :class:`FrequencyCorrection`, which holds only the plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor
from torch.autograd.function import once_differentiable

from .._batching import in_chunks
from ..acquisition import Acquisition, next_fast_len

__all__ = [
    "FrequencyPlan",
    "SpectrumCoefficients",
    "DampedGrid",
    "damped_grid",
    "correction_samples",
    "correction_grad",
    "plain_samples",
    "FrequencyCorrection",
]

#: elements of the spectrum per chunk of the batch
FREQ_CHUNK_ELEMENTS = 2**18

# (minimum period / t_end, wrap-around damping) with and without the reference
REFERENCE_PERIOD, PLAIN_PERIOD = (2.5, 1e4), (3.0, 1e5)

#: the modal moments' Fourier route: (period / t_end, wrap-around damping); the moments grow like
#: t^(2c + 1), so the damping is much stronger than the modal route's
MOMENT_PERIOD = (3.0, 1e10)


class DampedGrid(NamedTuple):
    """A periodic time grid of ``n`` steps of ``dt`` whose wrap-around is damped by e^{-eta t}:
    the period, eta (1/s) and the angular frequencies ``omega`` [n // 2 + 1] (rad/s)."""

    n: int
    dt: float
    period: float
    eta: float
    omega: np.ndarray


def frequency_length(n: int) -> int:
    """The frequency route's FFT length: the smallest 5-smooth multiple of 16 >= n.

    Lengths with a large power of two run two to three times faster through the inverse real FFT
    than other 5-smooth lengths such as 450 = 2 3^2 5^2 (``benchmarks/forward.py`` times both)."""
    m = next_fast_len(max(16, n))
    while m % 16:
        m = next_fast_len(m + 1)
    return m


def damped_grid(t_end: float, dt: float, factor: float, damping: float) -> DampedGrid:
    """The grid of step ``dt`` whose period is at least ``factor * t_end`` and whose weight
    e^{-eta t} falls by ``damping`` between t_end and the period (what wraps around)."""
    n = frequency_length(int(math.ceil(factor * t_end / dt)))
    period = n * dt
    eta = math.log(damping) / (period - t_end)
    return DampedGrid(n, dt, period, eta, 2 * math.pi * np.arange(n // 2 + 1) / period)


@dataclass(frozen=True)
class FrequencyPlan:
    """What the frequency route needs beside the samples: the FFT length ``n``, fine steps per
    acquisition step ``sub``, the acquisition's ``nt``, the complex frequencies ``omega_c`` = omega -
    i eta [nf], the push spectrum with the t0 phase ``num`` [nf], the weight e^{eta t} / dt_fine at
    the samples ``undo`` [nt], the nodes ``kappa`` [nk] and the first sample at t > 0 ``n_zero``."""

    n: int
    sub: int
    nt: int
    n_zero: int
    omega_c: Tensor
    num: Tensor
    undo: Tensor
    kappa: Tensor

    def fine_samples(self, sig: Tensor) -> Tensor:
        """The acquisition samples [b, nk, nt] (a strided view) of an inverse FFT on the fine grid."""
        return sig[..., : self.nt * self.sub : self.sub]


class SpectrumCoefficients(NamedTuple):
    """Real and imaginary parts, each [B, nf], of the correction's spectrum L / P(x) with
    P(x) = A x - Bq + C / x (see :meth:`Simulator._frequency_setup`)."""

    a_re: Tensor
    a_im: Tensor
    b_re: Tensor
    b_im: Tensor
    c_re: Tensor
    c_im: Tensor
    l_re: Tensor
    l_im: Tensor

    @classmethod
    def of(cls, a: Tensor, bq: Tensor, c: Tensor, lead: Tensor) -> SpectrumCoefficients:
        return cls(*(t.contiguous() for z in (a, bq, c, lead) for t in (z.real, z.imag)))

    def narrow(self, lo: int, size: int) -> SpectrumCoefficients:
        return SpectrumCoefficients(*(t.narrow(0, lo, size) for t in self))


def correction_samples(plan: FrequencyPlan, cf: SpectrumCoefficients, ref: Tensor) -> Tensor:
    """m [b, nk, nt] from the spectrum coefficients and the reference on the block axis ref
    [b, n_rows, nk] (no autograd): each inverse FFT's samples go straight into m."""
    x = (plan.kappa * plan.kappa)[None, :, None]  # [1, nk, 1]
    ix = torch.reciprocal(x)
    size, nf, nk = cf.a_re.shape[0], cf.a_re.shape[-1], plan.kappa.numel()
    m = cf.a_re.new_empty(size, nk, plan.nt)
    per = int(FREQ_CHUNK_ELEMENTS // (nf * nk)) or 1
    for i in range(0, size, per):
        ar, ai, br, bi, cr, ci, lr, li = (t[i : i + per, None, :] for t in cf)  # [b, 1, nf]
        # P from separate real and imaginary parts (contiguous, vectorised passes)
        pr = torch.addcmul(torch.addcmul(-br, ar, x), cr, ix)  # [b, nk, nf]
        pi = torch.addcmul(torch.addcmul(-bi, ai, x), ci, ix)
        if pr.dtype == torch.float64:
            # one complex division: in float64 faster than the real passes below, in float32 not
            spec = torch.complex(lr, li) / torch.complex(pr, pi)
        else:
            inv = torch.reciprocal(torch.addcmul(pr * pr, pi, pi))
            sr = torch.addcmul(pr * lr, pi, li).mul_(inv)  # L conj(P) / |P|^2
            si = torch.addcmul(pr * li, pi, lr, value=-1.0).mul_(inv)
            spec = torch.complex(sr, si)
        # only the difference to the closed-form reference goes through the FFT; it is smooth
        # in time, so the truncated Fourier series converges fast
        fine = torch.fft.irfft(spec, n=plan.n, dim=-1)
        torch.mul(plan.fine_samples(fine), plan.undo, out=m[i : i + per])
    m[..., plan.n_zero :].add_(ref.transpose(1, 2))
    return m


def correction_grad(plan: FrequencyPlan, g: Tensor, grad_m: Tensor) -> Tensor:
    """The gradient with respect to g [b, nf] of sum(grad_m * m) for :func:`correction_samples`.

    The spectrum S = num / (g x - w^2) - num / (r x - w^2) is holomorphic in g with
    dS/dg = -num x / (g x - w^2)^2, and the sampled, weighted inverse FFT is real-linear in S,
    its adjoint a forward FFT: grad_g = sum_k conj(dS/dg) c_f FFT(undo grad_m) with
    c_f = 2 / n inside the spectrum and 1 / n at its ends (PyTorch's convention for complex
    gradients, grad = dL/dRe + i dL/dIm).
    """
    n, sub, nt = plan.n, plan.sub, plan.nt
    nk, nf = plan.kappa.numel(), g.shape[-1]
    x = (plan.kappa * plan.kappa)[None, :, None]
    w2 = plan.omega_c * plan.omega_c
    cfac = torch.full((nf,), 2.0 / n, dtype=x.dtype, device=x.device)
    cfac[0] = 1.0 / n
    if n % 2 == 0:
        cfac[-1] = 1.0 / n
    lead = -(plan.num.conj() * cfac)  # [nf]: conj(-num) c_f
    out = torch.empty_like(g)
    per = int(FREQ_CHUNK_ELEMENTS // (nf * nk)) or 1
    for i in range(0, g.shape[0], per):
        gw = grad_m[i : i + per] * plan.undo  # [b, nk, nt]
        if sub == 1:
            gs = torch.fft.rfft(gw, n=n, dim=-1)
        else:
            full = gw.new_zeros(*gw.shape[:-1], n)
            full[..., : nt * sub : sub] = gw
            gs = torch.fft.rfft(full, dim=-1)
        gb = g[i : i + per, None, :]
        # conj(1 / Q1) = Q1 / |Q1|^2 with Q1 = g x - w^2 = qr + i qi
        qr = torch.addcmul(-w2.real, gb.real, x)
        qi = torch.addcmul(-w2.imag, gb.imag, x)
        if qr.dtype == torch.float64:
            # FFT(grad) / conj(Q1)^2 by one complex division (float64: faster than real passes)
            cq = torch.complex(qr, qi.neg_())
            prod = gs.div_(cq.mul_(cq))
        else:
            inv = torch.reciprocal(torch.addcmul(qr * qr, qi, qi))
            cq = torch.complex(qr.mul_(inv), qi.mul_(inv))
            prod = gs.mul_(cq).mul_(cq)  # FFT(grad) conj(1 / Q1)^2
        # the sum over kappa with the weight x: one matrix product on the real view
        red = torch.matmul(x[0, :, 0], torch.view_as_real(prod).reshape(prod.shape[0], nk, 2 * nf))
        out[i : i + per] = torch.view_as_complex(red.view(-1, nf, 2).contiguous()) * lead
    return out


def plain_samples(plan: FrequencyPlan, g: Tensor) -> Tensor:
    """m [B, nk, nt] of the plain Fourier route (no reference): 1 / (x g - w^2) through the inverse
    FFT, for g = G*/rho [B, nf] (differentiable by autograd)."""
    w = plan.omega_c
    x = (plan.kappa * plan.kappa).to(w.real.dtype)

    def modal(g_: Tensor) -> Tensor:
        spec = plan.num / (x[None, :, None] * g_[:, None, :] - (w * w)[None, None, :])
        return plan.fine_samples(torch.fft.irfft(spec, n=plan.n, dim=-1)) * plan.undo

    per = int(FREQ_CHUNK_ELEMENTS // (w.numel() * x.numel())) or 1
    return in_chunks(modal, g.shape[0], per, g)


class FrequencyCorrection(torch.autograd.Function):
    """m [b, nk, nt] of the frequency route (its Fourier correction plus the reference ``ref``) as a
    function of g = G*/rho at the frequencies [b, nf]; the backward pass is analytic
    (:func:`correction_grad`): one FFT per mode and a few elementwise passes, instead of the
    adjoint of every operation of the spectrum, and no intermediate kept for it."""

    @staticmethod
    def forward(ctx, g: Tensor, cf: SpectrumCoefficients, ref: Tensor, plan: FrequencyPlan):
        ctx.save_for_backward(g.detach())
        ctx.plan = plan
        return correction_samples(plan, cf, ref)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_m: Tensor):
        (g,) = ctx.saved_tensors
        return correction_grad(ctx.plan, g, grad_m.contiguous()), None, None, None


def frequency_grid(acq: Acquisition, reference: bool, oversample: int, kappa_max: float) -> tuple[DampedGrid, int]:
    """The frequency route's fine grid and its steps per acquisition step.

    With the reference, only the difference to the closed-form reference goes through the FFT: a
    period of 2.5 t_end with wrap-around damped to 1e-4 (rounding amplified by 1e4^(1/1.5) = 464 at
    t_end), and the reference carries the content above the acquisition's Nyquist frequency (it
    matches G* there), so the difference needs no finer time step. Without it, the whole response
    goes through the FFT, on a step that resolves ``max_wave_speed * kappa_max``.
    """
    t_end = max(acq.t_max, acq.push_duration)
    if reference:
        factor, damping = REFERENCE_PERIOD
        dt_fine = acq.dt / max(1, oversample)
    else:
        factor, damping = PLAIN_PERIOD
        dt_fine = min(acq.dt, math.pi / (acq.max_wave_speed * kappa_max), acq.push_duration / 4)
    # an integer number of fine steps per acquisition step keeps the sampling exact
    sub = int(math.ceil(acq.dt / dt_fine - 1e-9))
    return damped_grid(t_end, acq.dt / sub, factor, damping), sub
