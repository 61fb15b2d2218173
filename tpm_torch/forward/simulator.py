"""The frequency route, the fused twin peaks, the :class:`Simulator` module and :func:`simulate`."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from .._batching import in_chunks
from ..acquisition import Acquisition, next_fast_len
from ..peaks import CrossPlan, TwinPeaks, cross_plan
from ..rheology import KelvinVoigt, RheologyModel, get_model
from .endpoint import ENDPOINT_TERMS, endpoint_series, endpoint_weights, kv_moments, push_integrals
from .kelvin_voigt import (
    _SMALL_BATCH,
    TimeBlocks,
    _needs_grad,
    _to_sample_times,
    kv_modal_blocks,
    kv_modal_factors,
    kv_modal_velocity,
    time_blocks,
)
from .quadrature import Quadrature, radial_kernel, wavenumber_grid

_CHUNK_ELEMENTS = 2**19


_FREQ_CHUNK_ELEMENTS = 2**18


# frequency route: (minimum period / t_end, wrap-around damping) with and without the reference
_REFERENCE_PERIOD, _PLAIN_PERIOD = (2.5, 1e4), (3.0, 1e5)


#: the modal moments' Fourier route: (period / t_end, wrap-around damping); the moments grow like
#: t^(2c + 1), so the damping is much stronger than the modal route's
_MOMENT_PERIOD = (3.0, 1e10)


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
    """The operators of the fused peaks' backward pass (:meth:`Simulator._kv_lines_grad`): the
    block rows of the samples at t > 0 ``full``, ``h_t`` [2 Nk, nk], ``e_t`` [n_full, 2 Nf] (zero
    past a range's last sample), ``k_t`` [nx, nk], the taper at t > 0 ``w_pos`` and ``n2k``."""

    full: Tensor
    h_t: Tensor
    e_t: Tensor
    k_t: Tensor
    w_pos: Tensor
    n2k: int


class _FrequencyCorrection(torch.autograd.Function):
    """m [b, nk, nt] of the frequency route (its Fourier correction plus the reference ``ref``) as a
    function of g = G*/rho at the frequencies [b, nf]; the backward pass is analytic
    (:meth:`Simulator._correction_grad`): one FFT per mode and a few elementwise passes, instead of
    the adjoint of every operation of the spectrum, and no intermediate kept for it."""

    @staticmethod
    def forward(ctx, g: Tensor, cf: Tensor, ref: Tensor, sim: Simulator):
        ctx.save_for_backward(g.detach())
        ctx.sim = sim
        return sim._correction_samples(cf, ref)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad_m: Tensor):
        (g,) = ctx.saved_tensors
        return ctx.sim._correction_grad(g, grad_m.contiguous()), None, None, None


class _KVLines(torch.autograd.Function):
    """The two lines of :meth:`Simulator.twin_peaks` (time route) as a function of the Kelvin-Voigt
    factors (:func:`kv_modal_factors`), with an analytic backward pass.

    The lines are linear in m, and m is bilinear in the factors (m[a L + beta] = U[a] C_in[beta] +
    W[a] S_in[beta]), so the gradient of each factor is a contraction of dL/dm with the other
    factor of its product. Nothing but the factors is kept for it (not m, nor the broadcast
    products autograd would keep), and the batch is chunked inside, so a chunk's gradient is
    written into the whole batch's once instead of added over zeros of its full size.
    """

    @staticmethod
    def forward(ctx, u: Tensor, w: Tensor, c_in: Tensor, s_in: Tensor, sim: Simulator, ops: CrossOperators):
        ctx.save_for_backward(u, w, c_in, s_in)
        ctx.sim, ctx.ops = sim, ops
        return sim._time_parts((u, w, c_in, s_in), lambda m: sim._lines(m, ops))

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rows: Tensor, g_cols: Tensor):
        grads = ctx.sim._kv_lines_grad(ctx.saved_tensors, ctx.ops, g_rows, g_cols)
        return (*grads, None, None)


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


class Simulator(nn.Module):
    """Forward model for one acquisition; the acquisition-only kernels are buffers.

    Parameters
    ----------
    acquisition : Acquisition
        Grid and push.
    model : str or RheologyModel
        Rheology (``"kv"``, ``"springpot"``, ...).
    dims : {2, 3}
        2 = infinitely long push (line source), 3 = finite push of axial std ``push_sigma_z``.
    method : {"auto", "time", "frequency"}
        ``"auto"`` picks the closed-form time route for Kelvin-Voigt, the frequency route otherwise.
    dtype : torch.dtype
        float32 or float64.
    frequency_reference : bool
        Frequency route only: subtract a closed-form Kelvin-Voigt oscillator matched to G* at the
        fine grid's Nyquist frequency before the inverse FFT and add it back exactly, which removes
        the slowly converging kinks at t = 0 and t = T and carries the content above the Nyquist
        frequency. ``False`` gives the plain Fourier route (on a time step fine enough for
        ``max_wave_speed * kappa_max``).
    frequency_oversample : int
        Frequency route with reference: time steps per acquisition step (1 suffices; larger values
        are for convergence checks).

    ``forward(params)`` takes a dict of [B] tensors and returns v [B, nx, nt] (m/s per N/m^3 of
    peak push force density): the radial sum of the modal velocity with ``kernel_t`` plus, in 2D,
    the quadrature's endpoint correction (:meth:`endpoint_correction`, :func:`endpoint_series`).
    """

    def __init__(
        self,
        acquisition: Acquisition,
        model: str | RheologyModel = "kv",
        dims: int = 2,
        method: str = "auto",
        dtype: torch.dtype = torch.float32,
        device: torch.device | str | None = None,
        frequency_reference: bool = True,
        frequency_oversample: int = 1,
    ) -> None:
        super().__init__()
        self.frequency_reference = bool(frequency_reference)
        self.frequency_oversample = int(frequency_oversample)
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype must be torch.float32 or torch.float64; got {dtype}")
        self.acquisition = acquisition
        self.model = get_model(model)
        self.dims = int(dims)
        self.method = _resolve_method(self.model, method)
        self._cross_cache: dict[tuple, tuple] = {}
        self.set_quadrature(wavenumber_grid(acquisition, self.dims), dtype, device)
        r = push_integrals(acquisition.t_array(), acquisition.push_duration, 2 * ENDPOINT_TERMS - 1)
        self.register_buffer("push_integrals", torch.tensor(r, dtype=torch.float64, device=device))
        self.blocks = time_blocks(acquisition.t0, acquisition.dt, acquisition.nt, acquisition.push_duration)
        # closed-form modal responses live on the block axis (the time route and the frequency
        # route's reference); the frequency route's Fourier part on the acquisition samples
        self.n_rows, self.n_zero = self.blocks.n_rows, self.blocks.n_zero
        if self.method == "frequency":
            self._build_frequency_plan(dtype, device)
            self._build_moment_plan(device)

    #: buffers kept in float64 / complex128 whatever the working dtype
    _FIXED_PRECISION = ("push_integrals", "moment_omega", "moment_lead", "moment_undo")
    #: set on the instances :func:`get_simulator` caches: those are never changed in place
    _shared = False

    def _apply(self, fn, recurse=True):
        """Device and dtype moves (``.to``, ``.double()``, ``.cuda()``...) that keep the plan whole.

        A change of the working dtype rebuilds the kernels and the frequency plan in that dtype
        (its complex buffers included), so the result equals a simulator built in it; the float64
        buffers stay float64. A simulator shared through :func:`get_simulator` is not changed:
        the move returns a new simulator.
        """
        if self._shared:
            new = self.__new__(type(self))
            new.__dict__.update(self.__dict__)
            for slot in ("_buffers", "_parameters", "_modules"):
                setattr(new, slot, dict(getattr(self, slot)))
            new._cross_cache = {}
            new._shared = False
            return new._apply(fn, recurse)
        before = self.kernel_t.dtype
        fixed = {n: b for n, b in self._buffers.items() if n in self._FIXED_PRECISION and b is not None}
        super()._apply(fn, recurse)
        device, dtype = self.kernel_t.device, self.kernel_t.dtype
        for n, b in fixed.items():
            self._buffers[n] = b.to(device)
        if dtype != before:
            if dtype not in (torch.float32, torch.float64):
                raise ValueError(f"a Simulator works in torch.float32 or torch.float64; got {dtype}")
            self.set_quadrature(self.quadrature, dtype, device)
            if self.method == "frequency":
                self._build_frequency_plan(dtype, device)
        self._cross_cache.clear()
        return self

    def set_quadrature(self, quad: Quadrature, dtype=None, device=None) -> None:
        """Use the kappa quadrature ``quad``: nodes, radial kernel and endpoint series (refinement checks)."""
        if self._shared:
            raise ValueError("this Simulator is shared through get_simulator; build a Simulator(...) to change it")
        if dtype is None:
            dtype, device = self.kernel_t.dtype, self.kernel_t.device
        self.quadrature = quad
        kern = radial_kernel(self.acquisition, quad)
        self.register_buffer("kappa", torch.tensor(quad.kappa, dtype=dtype, device=device))
        self.register_buffer("kernel_t", torch.tensor(kern.T.copy(), dtype=dtype, device=device))
        series = torch.tensor(endpoint_series(self.acquisition, quad), dtype=torch.float64, device=device)
        self.register_buffer("endpoint_series", series)
        self.register_buffer("endpoint_gram", torch.einsum("kcx,kdx->kcd", series, series))
        self._cross_cache.clear()

    # ---------------------------------------------------------------- frequency plan
    def _build_frequency_plan(self, dtype, device) -> None:
        acq = self.acquisition
        t_end = max(acq.t_max, acq.push_duration)
        if self.frequency_reference:
            # only the difference to the closed-form reference goes through the FFT: a period of
            # 2.5 t_end with wrap-around damped to 1e-4 (rounding amplified by 1e4^(1/1.5) = 464 at
            # t_end). Against a period of 6 t_end (random spring-pot, Maxwell, fractional KV and
            # Zener samples; paper grid, 3D push, delayed and finer windows; float64) the peaks stay
            # within 7e-10 in eq. 23 terms (95th percentile) and v within 2e-4 of max |v|; the FFT
            # length on the paper grid drops from 450 to 384
            factor, damping = _REFERENCE_PERIOD
            # the reference carries the content above the acquisition's Nyquist frequency (it
            # matches G* there), so the difference needs no finer time step
            dt_fine = acq.dt / max(1, self.frequency_oversample)
        else:
            # the whole response goes through the FFT
            factor, damping = _PLAIN_PERIOD
            omega_max = acq.max_wave_speed * float(self.quadrature.kappa[-1])
            dt_fine = min(acq.dt, math.pi / omega_max, acq.push_duration / 4)
        # an integer number of fine steps per acquisition step keeps the sampling exact
        sub = int(math.ceil(acq.dt / dt_fine - 1e-9))
        dt_fine = acq.dt / sub
        n = _frequency_length(int(math.ceil(factor * t_end / dt_fine)))
        period = n * dt_fine
        eta = math.log(damping) / (period - t_end)
        omega = 2 * math.pi * np.arange(n // 2 + 1) / period
        self.freq_n, self.freq_sub, self.freq_period, self.freq_eta = n, sub, period, eta
        cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        self.register_buffer("omega_c", torch.tensor(omega - 1j * eta, dtype=cdtype, device=device))
        # sampling the fine grid at the acquisition times; t0 is folded in as a phase shift of the
        # weighted signal v e^{-eta t}, whose Fourier coefficients are V(omega - i eta)
        shift = np.exp(1j * omega * acq.t0)
        self.register_buffer("shift", torch.tensor(shift, dtype=cdtype, device=device))
        # the push's spectrum with the phase shift: the numerator of every modal spectrum
        num = (1 - np.exp(-1j * (omega - 1j * eta) * acq.push_duration)) * shift
        self.register_buffer("freq_num", torch.tensor(num, dtype=cdtype, device=device))
        tt = acq.t_array()
        self.register_buffer("undo_weight", torch.tensor(np.exp(eta * tt) / dt_fine, dtype=dtype, device=device))

    def _build_moment_plan(self, device) -> None:
        """The Fourier grid of the modal moments of models without a closed form (float64)."""
        acq = self.acquisition
        t_end = max(acq.t_max, acq.push_duration)
        factor, damping = _MOMENT_PERIOD
        n = _frequency_length(int(math.ceil(factor * t_end / acq.dt)))
        period = n * acq.dt
        eta = math.log(damping) / (period - t_end)
        omega = 2 * math.pi * np.arange(n // 2 + 1) / period
        w = omega - 1j * eta
        self.moment_n = n
        self.register_buffer("moment_omega", torch.tensor(w, dtype=torch.complex128, device=device))
        num = (1 - np.exp(-1j * w * acq.push_duration)) * np.exp(1j * omega * acq.t0)
        # -num / w^(2c + 2), c = 1 .. K - 1: the factor of (g^c - r^c) in the moments' spectra
        lead = np.stack([-num / w ** (2 * c + 2) for c in range(1, ENDPOINT_TERMS)])
        self.register_buffer("moment_lead", torch.tensor(lead, dtype=torch.complex128, device=device))
        undo = np.exp(eta * acq.t_array()) / acq.dt
        self.register_buffer("moment_undo", torch.tensor(undo, dtype=torch.float64, device=device))

    # ---------------------------------------------------------------- endpoint correction
    def endpoint_moments(self, params: Mapping[str, Tensor]) -> Tensor:
        """The modal moments m_2c(t) [B, ENDPOINT_TERMS, nt] (float64, differentiable): the Taylor
        coefficients in kappa^2 of the modal velocity (:func:`endpoint_series`).

        Kelvin-Voigt in closed form (:func:`kv_moments`); any other model as that of the frequency
        route's Kelvin-Voigt reference plus the Fourier series of the difference,
        -num (g^c - r^c) / w^(2c + 2) (g = G* / rho of the model, r of the reference), which is
        smooth where the reference matches G* (at the Nyquist frequency).
        """
        rho = self.acquisition.density
        if isinstance(self.model, KelvinVoigt):
            return kv_moments(params["G0"].to(torch.float64) / rho, params["tau"], self.push_integrals)
        c2_ref, tau_ref = (t.to(torch.float64) for t in self._kv_reference(params))
        ref = kv_moments(c2_ref, tau_ref, self.push_integrals)
        w = self.moment_omega
        p = {k: v.to(torch.float64)[:, None] for k, v in params.items()}
        g = self.model.complex_modulus(w, p) / rho  # [B, nf]
        r = c2_ref[:, None] * (1 + 1j * w * tau_ref[:, None])
        # powers 1 .. K - 1 by a running product (a complex pow costs ~10x more), all c in one pass
        size = (g.shape[0], ENDPOINT_TERMS - 1, g.shape[1])
        powers = torch.cumprod(g[:, None, :].expand(size), 1) - torch.cumprod(r[:, None, :].expand(size), 1)
        fine = torch.fft.irfft(self.moment_lead * powers, n=self.moment_n, dim=-1)[..., : self.acquisition.nt]
        fine = fine * self.moment_undo
        return torch.cat([ref[:, :1], ref[:, 1:] + fine], 1)

    def endpoint_correction(self, params: Mapping[str, Tensor]) -> Tensor:
        """The 2D quadrature's endpoint correction [B, nx, nt] for ``params`` (zeros in 3D), which
        :meth:`forward` adds to the radial sum (:func:`endpoint_series`)."""
        p = self.model.check_params(params, dtype=self.kernel_t.dtype, device=self.kernel_t.device)
        return self._endpoint_field(p)

    def _endpoint_field(self, p: Mapping[str, Tensor]) -> Tensor:
        weights, moments = self._endpoint_parts(p)
        return torch.einsum("bcx,bct->bxt", weights, moments).to(self.kernel_t.dtype)

    def _endpoint_parts(self, p: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(W [B, K, nx], m [B, K, nt]) of :func:`endpoint_weights`, float64."""
        moments = self.endpoint_moments(p)
        return endpoint_weights(self.endpoint_series, self.endpoint_gram, moments), moments

    # ---------------------------------------------------------------- modal velocity
    def modal_velocity(self, params: Mapping[str, Tensor]) -> Tensor:
        """m(kappa, t_n) [B, nt, n_kappa] for the acquisition times."""
        if self.method == "time":
            return kv_modal_velocity(self.kappa, params["G0"] / self.acquisition.density, params["tau"], self.blocks)
        return self._frequency_modal(params)

    def _frequency_modal(self, params: Mapping[str, Tensor]) -> Tensor:
        """m(kappa, t_n) [B, nt, nk] of any model by the frequency route (see the module docstring)."""
        if not self.frequency_reference:
            return self._frequency_plain_parts(params).dense()
        setup = self._frequency_setup(params)
        return self._frequency_chunk(setup, 0, setup[0].shape[0]).dense()

    def _frequency_setup(self, params: Mapping[str, Tensor]) -> tuple[Tensor, Tensor, tuple[Tensor, ...]]:
        """Per-sample parts of the frequency route with its Kelvin-Voigt reference: g = G*/rho at
        the frequencies [B, nf] (complex, differentiable in the parameters), the spectrum
        coefficients [8, B, nf] (real and imaginary parts of A, Bq, C, L below; no autograd) and
        the reference's modal factors (:func:`kv_modal_factors`).

        The correction's spectrum is x (r - g) / ((g x - w^2)(r x - w^2)) = L / P(x) with x = kappa^2,
        L = num (r - g) and P(x) = A x - Bq + C / x, A = g r, Bq = w^2 (g + r), C = w^4 (the
        product divided by x, so |P|^2 stays finite in float32 at every kappa and frequency).
        """
        acq = self.acquisition
        w = self.omega_c  # [nf], complex, omega - i eta
        w2 = w * w
        p = {k: v[:, None] for k, v in params.items()}
        g = self.model.complex_modulus(w, p) / acq.density  # [B, nf]: G*(omega) / rho
        c2_ref, tau_ref = self._kv_reference(params)
        with torch.no_grad():
            gd = g.detach()
            r = c2_ref[:, None] * (1 + 1j * w * tau_ref[:, None])  # [B, nf]: the reference's G* / rho
            a, bq, c, lead = gd * r, w2 * (gd + r), (w2 * w2).expand_as(gd), self.freq_num * (r - gd)
            coefs = torch.stack([t for z in (a, bq, c, lead) for t in (z.real, z.imag)])
        return g, coefs, kv_modal_factors(self.kappa, c2_ref, tau_ref, self.blocks)

    def _frequency_chunk(self, setup: tuple[Tensor, Tensor, tuple[Tensor, ...]], lo: int, size: int) -> ModalParts:
        """m of batch rows lo .. lo + size - 1 from :meth:`_frequency_setup`, as :class:`ModalParts`:
        the Fourier correction on the samples with the closed-form reference added."""
        g, coefs, factors = setup
        ref = kv_modal_blocks(*(f.narrow(1, lo, size) for f in factors), self.blocks)  # [b, n_rows, nk]
        cf = coefs.narrow(1, lo, size).transpose(0, 1)  # [size, 8, nf]
        if _needs_grad(g):
            m = _FrequencyCorrection.apply(g.narrow(0, lo, size), cf, ref, self)
        else:
            m = self._correction_samples(cf, ref)
        return ModalParts(self.blocks, samples=m)

    def _correction_samples(self, cf: Tensor, ref: Tensor) -> Tensor:
        """m [b, nk, nt] from the spectrum coefficients cf [b, 8, nf] and the reference on the block
        axis ref [b, n_rows, nk] (no autograd): each inverse FFT's samples go straight into m."""
        x = (self.kappa * self.kappa)[None, :, None]  # [1, nk, 1]
        ix = torch.reciprocal(x)
        size, nf, nk = cf.shape[0], cf.shape[-1], self.kappa.numel()
        m = cf.new_empty(size, nk, self.acquisition.nt)
        per = int(_FREQ_CHUNK_ELEMENTS // (nf * nk)) or 1
        for i in range(0, size, per):
            ar, ai, br, bi, cr, ci, lr, li = (t[:, None, :] for t in cf[i : i + per].unbind(1))  # [b, 1, nf]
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
            fine = torch.fft.irfft(spec, n=self.freq_n, dim=-1)
            torch.mul(self._fine_samples(fine), self.undo_weight, out=m[i : i + per])
        m[..., self.blocks.n_zero :].add_(ref.transpose(1, 2))
        return m

    def _correction_grad(self, g: Tensor, grad_m: Tensor) -> Tensor:
        """The gradient with respect to g [b, nf] of sum(grad_m * m) for :meth:`_correction_samples`.

        The spectrum S = num / (g x - w^2) - num / (r x - w^2) is holomorphic in g with
        dS/dg = -num x / (g x - w^2)^2, and the sampled, weighted inverse FFT is real-linear in S,
        its adjoint a forward FFT: grad_g = sum_k conj(dS/dg) c_f FFT(undo_weight grad_m) with
        c_f = 2 / n inside the spectrum and 1 / n at its ends (PyTorch's convention for complex
        gradients, grad = dL/dRe + i dL/dIm).
        """
        n, sub, nt = self.freq_n, self.freq_sub, self.acquisition.nt
        nk, nf = self.kappa.numel(), g.shape[-1]
        x = (self.kappa * self.kappa)[None, :, None]
        w2 = self.omega_c * self.omega_c
        cfac = torch.full((nf,), 2.0 / n, dtype=x.dtype, device=x.device)
        cfac[0] = 1.0 / n
        if n % 2 == 0:
            cfac[-1] = 1.0 / n
        lead = -(self.freq_num.conj() * cfac)  # [nf]: conj(-num) c_f
        out = torch.empty_like(g)
        per = int(_FREQ_CHUNK_ELEMENTS // (nf * nk)) or 1
        for i in range(0, g.shape[0], per):
            gw = grad_m[i : i + per] * self.undo_weight  # [b, nk, nt]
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

    def _fine_samples(self, sig: Tensor) -> Tensor:
        """The acquisition samples [b, nk, nt] (a strided view) of an inverse FFT on the fine grid."""
        return sig[..., : self.acquisition.nt * self.freq_sub : self.freq_sub]

    def _frequency_plain_parts(self, params: Mapping[str, Tensor]) -> ModalParts:
        """The plain Fourier route (no reference): 1 / (x g - w^2) through the inverse FFT."""
        acq = self.acquisition
        w = self.omega_c
        p = {k: v[:, None] for k, v in params.items()}
        g = self.model.complex_modulus(w, p) / acq.density
        num = self.freq_num
        x = (self.kappa * self.kappa).to(w.real.dtype)

        def modal(g_: Tensor) -> Tensor:
            spec = num / (x[None, :, None] * g_[:, None, :] - (w * w)[None, None, :])
            return self._fine_samples(torch.fft.irfft(spec, n=self.freq_n, dim=-1)) * self.undo_weight

        per = int(_FREQ_CHUNK_ELEMENTS // (w.numel() * x.numel())) or 1
        return ModalParts(self.blocks, samples=in_chunks(modal, g.shape[0], per, g))

    def _kv_reference(self, params: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Kelvin-Voigt oscillator matching G* at the fine grid's Nyquist frequency (per sample)."""
        w_ref = torch.tensor(math.pi / (self.acquisition.dt / self.freq_sub), dtype=torch.float64)
        g = self.model.complex_modulus(w_ref.to(self.kappa.device), params).detach()
        # floor per sample (never batch-wide), so a result does not depend on its batch-mates
        gp = torch.maximum(g.real, 1e-6 * g.abs() + 1e-30)
        tau = (g.imag.clamp_min(0.0) / (w_ref * gp)).to(self.kappa.dtype)
        return (gp / self.acquisition.density).to(self.kappa.dtype), tau

    def forward(self, params: Mapping[str, Tensor]) -> Tensor:
        """v [B, nx, nt] for a dict of [B] parameter tensors."""
        p = self.model.check_params(params, dtype=self.kernel_t.dtype, device=self.kernel_t.device)
        self._check_speed(p)
        v = self._per_chunk(p, lambda m: m.right(self.kernel_t).transpose(1, 2))
        return v + self._endpoint_field(p) if self.dims == 2 else v.contiguous()

    def twin_peaks(self, params: Mapping[str, Tensor], f_range, k_range) -> TwinPeaks:
        """Twin peaks of the simulated v, without forming v.

        The same two lines of the f-k plane as :func:`tpm_torch.twin_peaks` on ``self(params)``
        (same bins, taper, padding, smoothing and refinement), reached from the modal response:
        the spatial DFT at the k bins and the taper along x are folded into the radial kernel, and
        the temporal DFT at the f bins is applied to the modal response before the radial sum.
        """
        p = self.model.check_params(params, dtype=self.kernel_t.dtype, device=self.kernel_t.device)
        self._check_speed(p)
        plan = cross_plan(self.acquisition, f_range, k_range)
        ops = CrossOperators(*self._cross_operators(plan), 2 * plan.n_k)
        if self.method == "time" and _needs_grad(p["G0"], p["tau"]):
            factors = kv_modal_factors(self.kappa, p["G0"] / self.acquisition.density, p["tau"], self.blocks)
            rows, cols = _KVLines.apply(*factors, self, ops)
        else:
            rows, cols = self._per_chunk(p, lambda m: self._lines(m, ops))
        if self.dims == 2:
            rows_e, cols_e = self._endpoint_lines(plan, p)
            rows, cols = rows + rows_e, cols + cols_e
        return plan.peaks(rows, cols)

    def _endpoint_lines(self, plan: CrossPlan, p: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The two lines of :meth:`twin_peaks` of the field :meth:`endpoint_correction`, [B, 2 Nk, nt]
        and [B, 2 Nf, nx]: a sum of K separable terms W_c(x) m_2c(t)."""
        # the parts in float64, their products in the simulator's dtype (the correction is a small
        # part of v: float32 rounding of it is far below the float32 rounding of v)
        weights, moments = (t.to(self.kernel_t.dtype) for t in self._endpoint_parts(p))
        ax, et, wx, wt = plan.tensors(self.kernel_t.dtype, self.kernel_t.device)
        mw = moments * wt
        rows = torch.bmm(((weights * wx) @ ax).transpose(1, 2), mw)
        cols = torch.bmm((mw @ et).transpose(1, 2), weights * wx)
        return rows, cols

    def _cached(self, key: tuple, owner, build):
        """``build()`` (outside inference mode, so autograd may use it), cached under ``key``, which
        holds ``id(owner)``: a hit counts only while that object is the one cached with it."""
        hit = self._cross_cache.get(key)
        if hit is not None and hit[0] is owner:
            return hit[1]
        with torch.inference_mode(False):
            value = build()
        if len(self._cross_cache) > 16:
            self._cross_cache.clear()
        self._cross_cache[key] = (owner, value)
        return value

    def _lines(self, m: ModalParts, ops: CrossOperators) -> tuple[Tensor, Tensor]:
        """The f(k) lines [b, 2 Nk, nt] and the k(f) lines [b, 2 Nf, nx] of :meth:`twin_peaks` from m."""
        h_rows, k_cols, e_rows, e_samples, w_t, n2k = (
            ops.h_rows,
            ops.k_cols,
            ops.e_rows,
            ops.e_samples,
            ops.w_t,
            ops.n2k,
        )
        # f(k) lines: the spatial DFT at the k bins is folded into the radial kernel
        rows = m.right(h_rows)[..., :n2k] * w_t[None, :, None]
        # k(f) lines: the temporal DFT of every mode at the f bins, then the radial sum
        modal_f = m.left(e_rows, e_samples)  # [b, 2 Nf, nk]
        cols = torch.bmm(modal_f, k_cols.expand(modal_f.shape[0], *k_cols.shape))  # [b, 2 Nf, nx]
        return rows.transpose(1, 2), cols

    def _time_chunk(self) -> int:
        """Batch rows per chunk: about _CHUNK_ELEMENTS elements of m."""
        return _CHUNK_ELEMENTS // (self.kappa.numel() * self.n_rows)

    def _time_parts(self, factors: tuple[Tensor, ...], fn):
        """fn(m) over chunks of the batch for the time route, m made chunk by chunk from the
        factors of the whole batch (:func:`kv_modal_factors`)."""
        n = factors[0].shape[1]

        def chunk(index: Tensor):
            lo, size = int(index[0]), index.numel()
            m = kv_modal_blocks(*(f.narrow(1, lo, size) for f in factors), self.blocks)
            return fn(ModalParts(self.blocks, blocks=m))

        return in_chunks(chunk, n, self._time_chunk(), torch.arange(n))

    def _adjoint_operators(self, ops: CrossOperators, n_full: int) -> AdjointOperators:
        """The operators of :meth:`_kv_lines_grad` for the kernels ``ops`` (cached with them)."""
        h_rows, k_cols, e_rows, w_t, n2k = ops.h_rows, ops.k_cols, ops.e_rows, ops.w_t, ops.n2k

        def build():
            full = torch.as_tensor(self.blocks.full_rows, device=h_rows.device)
            e_t = e_rows.new_zeros(n_full, e_rows.shape[0])
            e_t[full] = e_rows.T
            return AdjointOperators(
                full, h_rows[:, :n2k].T.contiguous(), e_t, k_cols.T.contiguous(), w_t[self.n_zero :], n2k
            )

        return self._cached(("adjoint", id(h_rows), n_full), h_rows, build)

    def _kv_lines_grad(
        self, factors: tuple[Tensor, ...], ops: CrossOperators, g_rows: Tensor, g_cols: Tensor
    ) -> tuple[Tensor, ...]:
        """Gradients of sum(g_rows * rows) + sum(g_cols * cols) of :meth:`_lines` with respect
        to the factors (U, W, C_in, S_in), each in its factor's layout.

        dL/dm comes from the adjoints of the two lines' products, on the full block axis (rows
        past a range's last sample are zero there); then, with G[a, beta] = dL/dm[a L + beta],
        dL/dU[a] = sum_beta G[a, beta] C_in[beta], dL/dC_in[beta] = sum_a G[a, beta] U[a], and
        likewise W and S_in.
        """
        u, w, c_in, s_in = factors
        na, n, nk = u.shape
        ln = c_in.shape[0]
        n_zero = self.n_zero
        adj = self._adjoint_operators(ops, na * ln)
        full, h_t, e_t, k_t, w_pos, n2k = adj.full, adj.h_t, adj.e_t, adj.k_t, adj.w_pos, adj.n2k
        out = [torch.empty_like(f) for f in factors]
        per = max(1, self._time_chunk())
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

    def _per_chunk(self, p: Mapping[str, Tensor], fn):
        """fn(m) over chunks of the batch, m the :class:`ModalParts` of each chunk.

        Every product is a batched GEMM of one sample's matrices, so a sample's result does not
        depend on the size or the other members of its batch (bit for bit).
        """
        if self.method == "frequency":
            if not self.frequency_reference:
                return fn(self._frequency_plain_parts(p))
            setup = self._frequency_setup(p)
            n = setup[0].shape[0]
            return in_chunks(
                lambda index: fn(self._frequency_chunk(setup, int(index[0]), index.numel())),
                n,
                self._time_chunk(),
                torch.arange(n),
            )
        # the factors are small: computed for the whole batch, m chunk by chunk
        factors = kv_modal_factors(self.kappa, p["G0"] / self.acquisition.density, p["tau"], self.blocks)
        return self._time_parts(factors, fn)

    def _cross_operators(self, plan: CrossPlan) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        """Kernels of :meth:`twin_peaks` for one plan, cached on the simulator: K^T diag(wx) Ax
        [nk, 2 Nk], K^T diag(wx) [nk, nx], the tapered temporal DFT on the block time axis
        [2 Nf, n_rows] and on the samples [2 Nf, nt], and wt [nt]."""

        def build():
            ax, et, wx, wt = plan.tensors(self.kernel_t.dtype, self.kernel_t.device)
            k_cols = self.kernel_t * wx[None, :]  # [nk, nx]
            e_samples = (et * wt[:, None]).T.contiguous()  # [2 Nf, nt]
            e_rows = e_samples[:, self.n_zero :].contiguous()  # the block axis: the samples at t > 0
            h_rows = k_cols @ ax
            # a multiple of 8 columns keeps MKL on its fast kernels
            pad = (-h_rows.shape[1]) % 8
            h_rows = torch.cat([h_rows, h_rows.new_zeros(h_rows.shape[0], pad)], 1) if pad else h_rows
            return h_rows, k_cols, e_rows, e_samples, wt

        return self._cached((id(plan), self.kernel_t.dtype, self.kernel_t.device), plan, build)

    def _check_speed(self, p: Mapping[str, Tensor]) -> None:
        c = torch.sqrt(self.model.elastic_modulus(p).detach().max() / self.acquisition.density).item()
        if c > self.acquisition.max_wave_speed * 1.0001:
            warnings.warn(
                f"shear wave speed {c:.3g} m/s exceeds Acquisition.max_wave_speed "
                f"({self.acquisition.max_wave_speed:g} m/s): late samples may carry wrap-around; "
                "raise max_wave_speed",
                stacklevel=3,
            )


def _frequency_length(n: int) -> int:
    """The frequency route's FFT length: the smallest 5-smooth multiple of 16 >= n.

    Lengths with a large power of two run two to three times faster through the inverse real FFT
    than other 5-smooth lengths such as 450 = 2 3^2 5^2 (``benchmarks/forward.py`` times both)."""
    m = next_fast_len(max(16, n))
    while m % 16:
        m = next_fast_len(m + 1)
    return m


def _resolve_method(model: RheologyModel, method: str) -> str:
    if method not in ("auto", "time", "frequency"):
        raise ValueError(f"method must be 'auto', 'time' or 'frequency'; got {method!r}")
    if method == "auto":
        return "time" if isinstance(model, KelvinVoigt) else "frequency"
    if method == "time" and not isinstance(model, KelvinVoigt):
        raise ValueError(f"method='time' exists for Kelvin-Voigt only; use method='frequency' for {model.name!r}")
    return method


_SIMULATORS: dict = {}


def get_simulator(
    acquisition: Acquisition,
    model: str | RheologyModel = "kv",
    dims: int = 2,
    method: str = "auto",
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Simulator:
    """A cached :class:`Simulator` (kernels depend only on the acquisition).

    The instance is shared by every caller with the same key: ``.to(...)``, ``.double()`` and the
    like return a new simulator and leave the cached one as it is.
    """
    mdl = get_model(model)
    meth = _resolve_method(mdl, method)
    dev = torch.device(device) if device is not None else torch.device("cpu")
    key = (acquisition.key(), _model_key(mdl), int(dims), meth, dtype, str(dev))
    sim = _SIMULATORS.get(key)
    if sim is None:
        if len(_SIMULATORS) > 64:
            _SIMULATORS.clear()
        # cached buffers must stay usable by autograd even when first built under inference_mode
        with torch.inference_mode(False):
            sim = Simulator(acquisition, mdl, dims, meth, dtype, dev)
        sim._shared = True
        _SIMULATORS[key] = sim
    return sim


def _model_key(mdl: RheologyModel):
    """Models of one class with equal settings (e.g. the spring-pot's omega0) share a simulator."""
    try:
        settings = tuple(sorted(vars(mdl).items()))
        hash(settings)
    except TypeError:
        return id(mdl)
    return (type(mdl).__module__, type(mdl).__qualname__, settings)


def simulate(
    model: str | RheologyModel,
    params: Mapping[str, Tensor | float],
    acquisition: Acquisition,
    dims: int = 2,
    method: str = "auto",
    dtype: torch.dtype | None = None,
    device: torch.device | str | None = None,
) -> Tensor:
    """Particle velocity v [B, nx, nt] (m/s for a unit peak push force density, N/m^3).

    Parameters
    ----------
    model : str or RheologyModel
        Rheology, e.g. ``"kv"`` (G0 Pa, tau s) or ``"springpot"`` (G0 Pa, alpha).
    params : dict
        Parameter tensors of shape [B] (or floats); autograd flows through them.
    acquisition : Acquisition
        Grid and push.
    dims : {2, 3}
        2D line push or 3D finite push (needs ``acquisition.push_sigma_z``).
    method : {"auto", "time", "frequency"}
        Temporal route; ``"time"`` is Kelvin-Voigt only.
    dtype, device
        Default: the dtype/device of the first floating tensor in ``params``, else float32 on CPU.
    """
    if not isinstance(acquisition, Acquisition):
        raise TypeError(f"acquisition must be a tpm_torch.Acquisition; got {type(acquisition).__name__}")
    if not isinstance(params, Mapping):
        raise TypeError(f"params must be a dict of parameter tensors; got {type(params).__name__}")
    ref = next((v for v in params.values() if isinstance(v, Tensor) and v.is_floating_point()), None)
    dtype = dtype or (ref.dtype if ref is not None else torch.float32)
    device = device or (ref.device if ref is not None else None)
    sim = get_simulator(acquisition, model, dims, method, dtype, device)
    return sim(params)
