"""The :class:`Simulator` module (an acquisition's buffers and the routes that use them), the cache of
simulators (:func:`get_simulator`) and :func:`simulate`."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor, nn

from .._batching import in_chunks
from ..acquisition import Acquisition
from ..peaks import CrossPlan, TwinPeaks, cross_plan
from ..rheology import KelvinVoigt, RheologyModel, get_model
from .endpoint import ENDPOINT_TERMS, endpoint_series, endpoint_weights, kv_moments, push_integrals
from .frequency import (
    MOMENT_PERIOD,
    FrequencyCorrection,
    FrequencyPlan,
    SpectrumCoefficients,
    correction_samples,
    damped_grid,
    frequency_grid,
    plain_samples,
)
from .fused import AdjointOperators, CrossOperators, KVLines, KVLinesPlan, adjoint_operators, cross_lines
from .kelvin_voigt import _needs_grad, kv_modal_blocks, kv_modal_factors, kv_modal_velocity, time_blocks
from .modal import ModalParts, time_chunk, time_parts
from .quadrature import Quadrature, radial_kernel, wavenumber_grid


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
        grid, sub = frequency_grid(
            acq, self.frequency_reference, self.frequency_oversample, float(self.quadrature.kappa[-1])
        )
        omega, eta = grid.omega, grid.eta
        self.freq_n, self.freq_sub = grid.n, sub
        cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        self.register_buffer("omega_c", torch.tensor(omega - 1j * eta, dtype=cdtype, device=device))
        # sampling the fine grid at the acquisition times; t0 is folded in as a phase shift of the
        # weighted signal v e^{-eta t}, whose Fourier coefficients are V(omega - i eta)
        shift = np.exp(1j * omega * acq.t0)
        # the push's spectrum with the phase shift: the numerator of every modal spectrum
        num = (1 - np.exp(-1j * (omega - 1j * eta) * acq.push_duration)) * shift
        self.register_buffer("freq_num", torch.tensor(num, dtype=cdtype, device=device))
        undo = np.exp(eta * acq.t_array()) / grid.dt
        self.register_buffer("undo_weight", torch.tensor(undo, dtype=dtype, device=device))

    def frequency_plan(self) -> FrequencyPlan:
        """The frequency route's plan on this simulator's current buffers (device and dtype)."""
        return FrequencyPlan(
            self.freq_n,
            self.freq_sub,
            self.acquisition.nt,
            self.n_zero,
            self.omega_c,
            self.freq_num,
            self.undo_weight,
            self.kappa,
        )

    def _build_moment_plan(self, device) -> None:
        """The Fourier grid of the modal moments of models without a closed form (float64)."""
        acq = self.acquisition
        grid = damped_grid(max(acq.t_max, acq.push_duration), acq.dt, *MOMENT_PERIOD)
        w = grid.omega - 1j * grid.eta
        self.moment_n = grid.n
        self.register_buffer("moment_omega", torch.tensor(w, dtype=torch.complex128, device=device))
        num = (1 - np.exp(-1j * w * acq.push_duration)) * np.exp(1j * grid.omega * acq.t0)
        # -num / w^(2c + 2), c = 1 .. K - 1: the factor of (g^c - r^c) in the moments' spectra
        lead = np.stack([-num / w ** (2 * c + 2) for c in range(1, ENDPOINT_TERMS)])
        self.register_buffer("moment_lead", torch.tensor(lead, dtype=torch.complex128, device=device))
        undo = np.exp(grid.eta * acq.t_array()) / acq.dt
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

    def _frequency_setup(self, params: Mapping[str, Tensor]) -> tuple[Tensor, SpectrumCoefficients, tuple[Tensor, ...]]:
        """Per-sample parts of the frequency route with its Kelvin-Voigt reference: g = G*/rho at
        the frequencies [B, nf] (complex, differentiable in the parameters), the spectrum
        coefficients (:class:`SpectrumCoefficients` of A, Bq, C, L below; no autograd) and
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
            coefs = SpectrumCoefficients.of(a, bq, c, lead)
        return g, coefs, kv_modal_factors(self.kappa, c2_ref, tau_ref, self.blocks)

    def _frequency_chunk(
        self, setup: tuple[Tensor, SpectrumCoefficients, tuple[Tensor, ...]], lo: int, size: int
    ) -> ModalParts:
        """m of batch rows lo .. lo + size - 1 from :meth:`_frequency_setup`, as :class:`ModalParts`:
        the Fourier correction on the samples with the closed-form reference added."""
        g, coefs, factors = setup
        ref = kv_modal_blocks(*(f.narrow(1, lo, size) for f in factors), self.blocks)  # [b, n_rows, nk]
        cf = coefs.narrow(lo, size)
        if _needs_grad(g):
            m = FrequencyCorrection.apply(g.narrow(0, lo, size), cf, ref, self.frequency_plan())
        else:
            m = correction_samples(self.frequency_plan(), cf, ref)
        return ModalParts(self.blocks, samples=m)

    def _frequency_plain_parts(self, params: Mapping[str, Tensor]) -> ModalParts:
        """The plain Fourier route (no reference): 1 / (x g - w^2) through the inverse FFT."""
        p = {k: v[:, None] for k, v in params.items()}
        g = self.model.complex_modulus(self.omega_c, p) / self.acquisition.density
        return ModalParts(self.blocks, samples=plain_samples(self.frequency_plan(), g))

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
            adjoint = self._adjoint_operators(ops, factors[0].shape[0] * factors[2].shape[0])
            rows, cols = KVLines.apply(*factors, KVLinesPlan(self.blocks, ops, adjoint))
        else:
            rows, cols = self._per_chunk(p, lambda m: cross_lines(m, ops))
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

    def _adjoint_operators(self, ops: CrossOperators, n_full: int) -> AdjointOperators:
        """The operators of the fused peaks' adjoint for the kernels ``ops`` (cached with them)."""
        build = lambda: adjoint_operators(ops, self.blocks, n_full)  # noqa: E731
        return self._cached(("adjoint", id(ops.h_rows), n_full), ops.h_rows, build)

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
                time_chunk(self.kappa.numel(), self.blocks),
                torch.arange(n),
            )
        # the factors are small: computed for the whole batch, m chunk by chunk
        factors = kv_modal_factors(self.kappa, p["G0"] / self.acquisition.density, p["tau"], self.blocks)
        return time_parts(factors, self.blocks, fn)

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
