r"""Forward models: particle velocity v(x, t) along the tracking line for a Gaussian ARF push.

The push is f(r, z, t) = exp(-r^2 / (2 sigma^2)) exp(-z^2 / (2 sigma_z^2)) f_t(t) (unit peak body
force density, N/m^3; the axial factor is absent for the 2D model), with f_t the rectangular pulse of
duration T (paper eqs. 2-3). The medium is homogeneous and unbounded, so each wavenumber magnitude
kappa is an independent damped oscillator (paper eqs. 13-20). The response on the line z = 0,
y = 0 is then a single radial sum over kappa,

.. math:: v(x_j, t) = \sum_m K_{jm}\, m(\kappa_m, t),

with the acquisition-only kernel K (Hankel weights, push spectrum, density and the quadrature) and the
modal velocity m(kappa, t) = g(t) - g(t - T) H(t - T), g the impulse response of
u'' + (G*/rho) kappa^2 u = delta.

* 2D (infinitely long push): K_jm = (1/2pi) kappa_m J0(kappa_m x_j) F2(kappa_m) dkappa / rho with
  F2(k) = 2 pi sigma^2 exp(-k^2 sigma^2 / 2).
* 3D (finite push): the kz integral is folded into K over the sphere |k| = kappa,
  K_jm = (1/2pi^2) kappa_m \int_0^{min(kappa, kz_max)} F2(k_r) F_z(kz) J0(k_r x_j) dkz dkappa / rho,
  k_r = sqrt(kappa^2 - kz^2), F_z(kz) = sqrt(2 pi) sigma_z exp(-kz^2 sigma_z^2 / 2), by Gauss-Legendre
  quadrature in kz. The 3D model therefore costs the same per evaluation as the 2D model once K is
  built, and it tends to the 2D model as sigma_z grows.

Discretisation rule (:func:`wavenumber_grid`): a midpoint rule in kappa with step
dkappa = 2 pi / R where R = 1.2 (x_max + c_max t_max + 4 sigma [+ min(4 sigma_z, c_max t_max)]),
so the spurious images of a uniform radial quadrature (which sit R away) cannot reach the window
before t_max for any wave speed up to ``Acquisition.max_wave_speed`` (c_max); the sum stops where the
push spectrum has decayed to 1e-7 (kappa_max = 5.68 / sigma, and sqrt(that^2 + (5.68/sigma_z)^2) in
3D).

Two temporal routes share K:

* ``method="time"`` (Kelvin-Voigt only): closed-form g from paper eqs. 19-20, evaluated in a form that
  is finite for under-, critically and over-damped modes (no overflow, no 0/0):
  underdamped e^{-a t} sin(q t) / q; overdamped e^{-lambda_s t} (1 - e^{-2 s t}) / (2 s) with
  lambda_s = omega_n^2 / (a + s) (no cancellation); critical t e^{-a t}.
* ``method="frequency"`` (any model): M(kappa, omega) = (1 - e^{-i omega T}) / (G*(omega) kappa^2 / rho
  - omega^2) on a periodic frequency grid evaluated at omega - i eta (period P = 4 t_max, eta set so
  wrap-around is damped by 1e-5), inverse real FFT, undo the e^{-eta t} weight, and sample at the
  acquisition times (the time step resolves c_max kappa_max, so content above the acquisition Nyquist
  aliases exactly as it does in sampled data).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from scipy import special
from torch import Tensor, nn

from .acquisition import Acquisition, next_fast_len
from .rheology import KelvinVoigt, RheologyModel, get_model

__all__ = [
    "Quadrature",
    "wavenumber_grid",
    "radial_kernel",
    "kv_impulse_response",
    "in_chunks",
    "Simulator",
    "simulate",
]

_SPECTRUM_CUTOFF = math.sqrt(2 * math.log(1e7))  # exp(-(k sigma)^2 / 2) = 1e-7
_IMAGE_SAFETY = 1.2
_GL_NODES = 96
_CHUNK_ELEMENTS = 2**19


@dataclass(frozen=True)
class Quadrature:
    """Radial wavenumber quadrature: midpoint nodes kappa (rad/m) with step dkappa (rad/m)."""

    kappa: np.ndarray
    dkappa: float
    dims: int

    @property
    def n(self) -> int:
        return int(self.kappa.size)


def wavenumber_grid(acq: Acquisition, dims: int = 2, refine: float = 1.0) -> Quadrature:
    """The kappa quadrature for ``acq`` (see the module docstring for the rule).

    ``refine`` > 1 shrinks the step and widens the cut-off (used by convergence tests).
    """
    _check_dims(acq, dims)
    c_t = acq.max_wave_speed * acq.t_max
    reach = acq.x_max + c_t + 4 * acq.push_sigma
    k_max = _SPECTRUM_CUTOFF / acq.push_sigma
    if dims == 3:
        reach += min(4 * acq.push_sigma_z, c_t)
        k_max = math.hypot(k_max, _SPECTRUM_CUTOFF / acq.push_sigma_z)
    dk = 2 * math.pi / (_IMAGE_SAFETY * reach) / refine
    n = int(math.ceil(k_max * math.sqrt(refine) / dk))
    kappa = (np.arange(n) + 0.5) * dk
    return Quadrature(kappa=kappa, dkappa=dk, dims=dims)


def radial_kernel(acq: Acquisition, quad: Quadrature) -> np.ndarray:
    """K[nx, n_kappa] (float64): maps modal velocity m(kappa, t) to v(x, t) on the line."""
    x = acq.x_array()[:, None]
    k = quad.kappa[None, :]
    s2 = acq.push_sigma**2
    if quad.dims == 2:
        kern = s2 * k * special.j0(k * x) * np.exp(-0.5 * k**2 * s2)
        return kern * quad.dkappa / acq.density
    sz = acq.push_sigma_z
    kz_max = _SPECTRUM_CUTOFF / sz
    nodes, weights = np.polynomial.legendre.leggauss(_GL_NODES)
    upper = np.minimum(quad.kappa, kz_max)  # [nk]
    kz = 0.5 * (nodes[:, None] + 1.0) * upper[None, :]  # [ng, nk]
    wz = 0.5 * weights[:, None] * upper[None, :]
    kr = np.sqrt(np.clip(quad.kappa[None, :] ** 2 - kz**2, 0.0, None))
    fz = math.sqrt(2 * math.pi) * sz * np.exp(-0.5 * (kz * sz) ** 2)
    f2 = 2 * math.pi * s2 * np.exp(-0.5 * (kr**2) * s2)
    inner = wz * fz * f2  # [ng, nk]
    kern = np.einsum("gk,jgk->jk", inner, special.j0(x[:, None, :] * kr[None, :, :]))
    kern *= quad.kappa[None, :] / (2 * math.pi**2)
    return kern * quad.dkappa / acq.density


def _check_dims(acq: Acquisition, dims: int) -> None:
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 (line push) or 3 (finite push); got {dims!r}")
    if dims == 3 and acq.push_sigma_z is None:
        raise ValueError("dims=3 needs Acquisition.push_sigma_z (axial Gaussian std of the push, m)")


# ---------------------------------------------------------------------------------------------
# modal responses


def in_chunks(fn, n: int, per: int, *args: Tensor) -> Tensor:
    """``fn(*[a[i:i + per] for a in args])`` over row chunks of the batch, concatenated along dim 0.

    The forward model evaluates a few samples at a time so that its [b, times, kappa]
    intermediates stay in cache; every row is computed from its own inputs only.
    """
    per = max(1, int(per))
    if n <= per:
        return fn(*args)
    return torch.cat([fn(*(a[i : i + per] for a in args)) for i in range(0, n, per)])


def kv_impulse_response(kappa: Tensor, c2: Tensor, tau: Tensor, times: Tensor) -> Tensor:
    """Impulse response g(kappa, t) of u'' + c^2 kappa^2 tau u' + c^2 kappa^2 u = delta(t).

    Parameters
    ----------
    kappa : Tensor [nk]
        Wavenumber magnitudes, rad/m.
    c2 : Tensor [B]
        Squared shear wave speed G0 / rho, m^2/s^2.
    tau : Tensor [B]
        Kelvin-Voigt relaxation time, s (>= 0).
    times : Tensor [nte]
        Times >= 0, s.

    Returns
    -------
    Tensor [B, nte, nk]
        g, s (finite for every damping regime, including tau = 0 and critical damping).
    """
    k2 = kappa * kappa  # [nk]
    wn2 = c2[:, None] * k2[None, :]  # [B, nk]
    a = 0.5 * wn2 * tau[:, None]
    b = wn2 - a * a  # > 0 underdamped, < 0 overdamped
    under = b > 0
    one = torch.ones_like(b)
    q = torch.sqrt(torch.where(under, b, one))
    s = torch.sqrt(torch.where(under, one, -b))
    s_pos = s > 0
    s_safe = torch.where(s_pos, s, one)
    lam_s = wn2 / (a + s)  # slow overdamped rate, cancellation-free form of a - s
    rate = torch.where(under, a, lam_s)
    t = times[None, :, None]
    # exponents below -40 are clamped: the factor is then < 5e-18 (negligible) instead of a
    # subnormal float, whose arithmetic is orders of magnitude slower on CPUs
    decay = torch.exp(torch.clamp(-rate[:, None, :] * t, min=-40.0))
    osc_under = torch.sin(q[:, None, :] * t) / q[:, None, :]
    osc_over = torch.where(
        s_pos[:, None, :],
        -torch.expm1(-2.0 * s_safe[:, None, :] * t) / (2.0 * s_safe[:, None, :]),
        t,
    )
    return decay * torch.where(under[:, None, :], osc_under, osc_over)


@lru_cache(maxsize=32)
def _time_plan(t0: float, dt: float, nt: int, push_duration: float):
    """Evaluation times (>= 0) covering t_n and t_n - T, with gather indices for both."""
    t = t0 + dt * np.arange(nt)
    cand = np.concatenate([t[t > 0], (t - push_duration)[t > push_duration]])
    # merge times that coincide to within a millionth of a sample
    keys = np.round(cand / (dt * 1e-6)).astype(np.int64)
    uniq, inv = np.unique(keys, return_inverse=True)
    te = uniq * (dt * 1e-6)
    zero = len(te)  # index of an appended zero row
    n_on = int(np.sum(t > 0))
    idx_on = np.full(nt, zero)
    idx_on[t > 0] = inv[:n_on]
    idx_off = np.full(nt, zero)
    idx_off[t > push_duration] = inv[n_on:]
    return te, idx_on, idx_off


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
    peak push force density).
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
        quad = wavenumber_grid(acquisition, self.dims)
        self.quadrature = quad
        kern = radial_kernel(acquisition, quad)
        self.register_buffer("kappa", torch.tensor(quad.kappa, dtype=dtype, device=device))
        self.register_buffer("kernel_t", torch.tensor(kern.T.copy(), dtype=dtype, device=device))
        te, idx_on, idx_off = _time_plan(acquisition.t0, acquisition.dt, acquisition.nt, acquisition.push_duration)
        self.register_buffer("eval_times", torch.tensor(te, dtype=dtype, device=device))
        self.register_buffer("idx_on", torch.tensor(idx_on, dtype=torch.long, device=device))
        self.register_buffer("idx_off", torch.tensor(idx_off, dtype=torch.long, device=device))
        if self.method == "frequency":
            self._build_frequency_plan(dtype, device)

    # ---------------------------------------------------------------- frequency plan
    def _build_frequency_plan(self, dtype, device) -> None:
        acq = self.acquisition
        t_end = max(acq.t_max, acq.push_duration)
        period_min = 4.0 * t_end
        if self.frequency_reference:
            # the closed-form reference carries the content above the acquisition's Nyquist
            # frequency (it matches G* there), so the difference needs no finer time step
            dt_fine = acq.dt / max(1, self.frequency_oversample)
        else:
            omega_max = acq.max_wave_speed * float(self.quadrature.kappa[-1])
            dt_fine = min(acq.dt, math.pi / omega_max, acq.push_duration / 4)
        # an integer number of fine steps per acquisition step keeps the sampling exact
        sub = int(math.ceil(acq.dt / dt_fine - 1e-9))
        dt_fine = acq.dt / sub
        n = next_fast_len(int(math.ceil(period_min / dt_fine)))
        period = n * dt_fine
        eta = math.log(1e5) / (period - t_end)
        omega = 2 * math.pi * np.arange(n // 2 + 1) / period
        self.freq_n, self.freq_sub, self.freq_period, self.freq_eta = n, sub, period, eta
        cdtype = torch.complex128 if dtype == torch.float64 else torch.complex64
        self.register_buffer("omega_c", torch.tensor(omega - 1j * eta, dtype=cdtype, device=device))
        # sampling the fine grid at the acquisition times; t0 is folded in as a phase shift of the
        # weighted signal v e^{-eta t}, whose Fourier coefficients are V(omega - i eta)
        shift = np.exp(1j * omega * acq.t0)
        self.register_buffer("shift", torch.tensor(shift, dtype=cdtype, device=device))
        tt = acq.t_array()
        self.register_buffer("undo_weight", torch.tensor(np.exp(eta * tt) / dt_fine, dtype=dtype, device=device))

    # ---------------------------------------------------------------- modal velocity
    def modal_velocity(self, params: Mapping[str, Tensor]) -> Tensor:
        """m(kappa, t_n) [B, nt, n_kappa] for the acquisition times."""
        if self.method == "time":
            return self._kv_modal(params["G0"] / self.acquisition.density, params["tau"])
        return self._frequency_modal(params)

    def _frequency_modal(self, params: Mapping[str, Tensor]) -> Tensor:
        acq = self.acquisition
        w = self.omega_c  # [nf], complex, omega - i eta
        p = {k: v[:, None] for k, v in params.items()}
        gstar = self.model.complex_modulus(w, p)  # [B, nf]
        c2_ref, tau_ref = self._kv_reference(params)
        k2 = (self.kappa * self.kappa).to(w.dtype)  # [nk]
        iw = 1j * w
        num = (1 - torch.exp(-iw * acq.push_duration)) * self.shift  # [nf]

        def modal(gstar_b: Tensor, c2_b: Tensor, tau_b: Tensor) -> Tensor:
            gs = gstar_b[:, None, :] * k2[None, :, None] / acq.density
            # only the difference to the closed-form reference goes through the FFT; it is smooth
            # in time, so the truncated Fourier series converges fast
            diff = 1.0 / (gs - (w * w))
            if self.frequency_reference:
                wn2 = (c2_b[:, None, None] * k2[None, :, None]).to(w.dtype)
                diff = diff - 1.0 / (wn2 * (1 + iw * tau_b[:, None, None]) - (w * w))
            sig = torch.fft.irfft(num * diff, n=self.freq_n, dim=-1)  # [b, nk, n]
            sig = sig[..., : acq.nt * self.freq_sub : self.freq_sub]
            return sig.transpose(1, 2) * self.undo_weight[None, :, None]

        # the frequency grid times kappa is large: a few samples at a time
        per = 2.5e5 // (w.numel() * k2.numel())
        corr = in_chunks(modal, gstar.shape[0], per, gstar, c2_ref, tau_ref)
        if not self.frequency_reference:
            return corr
        return corr + self._kv_modal(c2_ref, tau_ref)

    def _kv_reference(self, params: Mapping[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Kelvin-Voigt oscillator matching G* at the fine grid's Nyquist frequency (per sample)."""
        w_ref = torch.tensor(math.pi / (self.acquisition.dt / self.freq_sub), dtype=torch.float64)
        g = self.model.complex_modulus(w_ref.to(self.kappa.device), params).detach()
        # floor per sample (never batch-wide), so a result does not depend on its batch-mates
        gp = torch.maximum(g.real, 1e-6 * g.abs() + 1e-30)
        tau = (g.imag.clamp_min(0.0) / (w_ref * gp)).to(self.kappa.dtype)
        return (gp / self.acquisition.density).to(self.kappa.dtype), tau

    def _kv_modal(self, c2: Tensor, tau: Tensor) -> Tensor:
        def modal(c2_b: Tensor, tau_b: Tensor) -> Tensor:
            return self._push_off(kv_impulse_response(self.kappa, c2_b, tau_b, self.eval_times))

        return in_chunks(modal, c2.shape[0], self._chunk_rows(), c2, tau)

    def forward(self, params: Mapping[str, Tensor]) -> Tensor:
        p = self.model.check_params(params, dtype=self.kernel_t.dtype, device=self.kernel_t.device)
        self._check_speed(p)
        if self.method == "time":
            return self._time_forward(p)
        m = self.modal_velocity(p)  # [B, nt, nk]
        b, nt, nk = m.shape
        return torch.mm(m.reshape(-1, nk), self.kernel_t).view(b, nt, -1).transpose(1, 2).contiguous()

    def _time_forward(self, p: Mapping[str, Tensor]) -> Tensor:
        # the elementwise chain, the push-off subtraction and the radial sum run a few samples at a
        # time, so the [b, nte, nk] intermediates stay in cache
        nk, nt, nx = self.kappa.numel(), self.acquisition.nt, self.acquisition.nx

        def velocity(c2: Tensor, tau: Tensor) -> Tensor:
            m = self._push_off(kv_impulse_response(self.kappa, c2, tau, self.eval_times))  # [b, nt, nk]
            # one 2-D GEMM (b*nt, nk) x (nk, nx): far faster than a broadcast batched matmul
            return torch.mm(m.reshape(-1, nk), self.kernel_t).view(-1, nt, nx).transpose(1, 2)

        c2 = p["G0"] / self.acquisition.density
        out = in_chunks(velocity, c2.shape[0], self._chunk_rows(), c2, p["tau"])
        return out.contiguous()

    def _chunk_rows(self) -> int:
        return int(_CHUNK_ELEMENTS // (self.kappa.numel() * self.eval_times.numel()))

    def _push_off(self, g: Tensor) -> Tensor:
        """m(t_n) = g(t_n) - g(t_n - T) H(t_n - T) from g on the evaluation times [b, nte, nk]."""
        g = torch.cat([g, g.new_zeros(g.shape[0], 1, g.shape[2])], dim=1)
        return g[:, self.idx_on] - g[:, self.idx_off]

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
    """A cached :class:`Simulator` (kernels depend only on the acquisition)."""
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
