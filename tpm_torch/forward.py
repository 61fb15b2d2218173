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
before t_max for any wave speed up to ``Acquisition.max_wave_speed`` (c_max). In 2D the integrand is
odd in kappa, and the midpoint rule's endpoint error (the Euler-Maclaurin series in dkappa^2, whose
first term is uniform in x and the same for every rheology and whose later terms hold the medium's
modal moments) is subtracted up to six terms (:func:`endpoint_series`); the sum stops where the
push spectrum has decayed to 1e-4 (kappa_max = 4.29 / sigma, and sqrt(that^2 + (4.29/sigma_z)^2) in
3D): on the paper grid, a cut-off at 1e-7 instead changes v by < 2e-5 and the twin peaks by < 5e-6
in eq. 23 terms.

Two temporal routes share K:

* ``method="time"`` (Kelvin-Voigt only): closed-form g from paper eqs. 19-20, evaluated in a form that
  is finite for under-, critically and over-damped modes (no overflow, no 0/0):
  underdamped e^{-a t} sin(q t) / q; overdamped e^{-lambda_s t} (1 - e^{-2 s t}) / (2 s) with
  lambda_s = omega_n^2 / (a + s) (no cancellation); critical t e^{-a t}. Its gradient in G0 and tau
  is analytic: with C = e^{-a t} cos(q t) and S = g, dC/da = -t C, dS/da = -t S, dC/db = -t S / 2,
  dS/db = (t C - S) / (2 b) (b = q^2; a power series where |b| t^2 < 1), evaluated on the values
  the forward pass made, so the backward pass costs a few elementwise passes. Through the fused
  twin peaks, the gradient of each factor of the modal response is a contraction of the lines'
  adjoint with the other factor (:class:`_KVLines`), so the modal response is never kept.
* ``method="frequency"`` (any model): M(kappa, omega) = (1 - e^{-i omega T}) / (G*(omega) kappa^2 / rho
  - omega^2) on a periodic frequency grid evaluated at omega - i eta (period P >= 2.5 t_max with the
  closed-form reference, 3 t_max without; eta set so wrap-around is damped by 1e-4, 1e-5), inverse
  real FFT, undo the e^{-eta t} weight, and sample at the acquisition times (without the reference,
  the time step resolves c_max kappa_max, so content above the acquisition Nyquist aliases exactly
  as it does in sampled data). With the closed-form reference (the default) only the
  difference S to a matched Kelvin-Voigt oscillator goes through the FFT; its gradient is analytic:
  S is holomorphic in g = G*/rho with dS/dg = -num kappa^2 / (g kappa^2 - omega^2)^2, and the adjoint
  of the sampled inverse FFT is a forward FFT, so the backward pass costs about what the forward does.
  The reference is held constant in the gradient (m depends on where it sits only through the
  truncation of the Fourier series): on the paper grid the gradients of spring-pot twin peaks agree
  with central differences of the forward to 7e-4 relative.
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
from torch.autograd.function import once_differentiable

from ._batching import in_chunks
from .acquisition import Acquisition, next_fast_len
from .peaks import CrossPlan, TwinPeaks, cross_plan
from .rheology import KelvinVoigt, RheologyModel, get_model

__all__ = [
    "Quadrature",
    "wavenumber_grid",
    "radial_kernel",
    "endpoint_series",
    "endpoint_correction",
    "push_integrals",
    "kv_moments",
    "ENDPOINT_TERMS",
    "kv_impulse_response",
    "kv_modal_velocity",
    "damped_pair",
    "time_blocks",
    "Simulator",
    "simulate",
]

_SPECTRUM_CUTOFF = math.sqrt(2 * math.log(1e4))  # exp(-(k sigma)^2 / 2) = 1e-4
_IMAGE_SAFETY = 1.2
#: wavenumbers x time samples of one acquisition's modal field: 70x the paper grid's at 20 m/s, so that
#: batches of starts and problems stay within memory (a 0.15 mm push over 35 mm and 30 ms needs 2e6)
MAX_MODAL_ELEMENTS = 1e7
_CHUNK_ELEMENTS = 2**19
_FREQ_CHUNK_ELEMENTS = 2**18
#: batches up to this size form m and its gradient in one broadcast expression (fewest operations)
_SMALL_BATCH = 4
# frequency route: (minimum period / t_end, wrap-around damping) with and without the reference
_REFERENCE_PERIOD, _PLAIN_PERIOD = (2.5, 1e4), (3.0, 1e5)
#: terms of the 2D endpoint correction's series (:func:`endpoint_series`), and the factor by which
#: each must fall below the one before to be kept
ENDPOINT_TERMS, _ENDPOINT_RATIO = 6, 0.8
#: B_2k(1/2), k = 1..6: the Bernoulli polynomials at 1/2 of the midpoint rule's Euler-Maclaurin series
_MIDPOINT_BERNOULLI = (-1 / 12, 7 / 240, -31 / 1344, 127 / 3840, -2555 / 33792, 1414477 / 5591040)
#: the modal moments' Fourier route: (period / t_end, wrap-around damping); the moments grow like
#: t^(2c + 1), so the damping is much stronger than the modal route's
_MOMENT_PERIOD = (3.0, 1e10)
_TINY_ROOT = {dt: math.sqrt(torch.finfo(dt).tiny) for dt in (torch.float32, torch.float64)}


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
        reach += min(4 * acq.push_sigma_z, c_t) + abs(acq.line_depth)
        k_max = math.hypot(k_max, _SPECTRUM_CUTOFF / acq.push_sigma_z)
    dk = 2 * math.pi / (_IMAGE_SAFETY * reach) / refine
    n = int(math.ceil(k_max * math.sqrt(refine) / dk))
    if n * acq.nt > MAX_MODAL_ELEMENTS * refine:
        raise ValueError(
            f"this acquisition needs {n} wavenumbers x {acq.nt} time samples in its simulation (at most "
            f"{MAX_MODAL_ELEMENTS:.0e}): a push std of {acq.push_sigma * 1e3:.3g} mm resolved over a reach of "
            f"{reach * 1e3:.4g} mm (x_max + wave speed x t_max); shorten the record (a t window) or check the "
            "push width (0.1-1 mm is usual)"
        )
    kappa = (np.arange(n) + 0.5) * dk
    return Quadrature(kappa=kappa, dkappa=dk, dims=dims)


def gl_nodes(acq: Acquisition) -> int:
    """Gauss-Legendre nodes of the 3D kernel's kz integral for ``acq``.

    The integrand's fastest oscillation is J0(k_r x): over kz in [0, kz_max] its phase turns by
    at most x_max kz_max (and the cos(kz z) of a line at depth z by z kz_max more), and the rule's
    nodes grow with that phase (16 to 160; agreement with 256 nodes to ~1e-14 from 1.5 to 20 mm
    axial stds, tested).
    """
    phase = (abs(acq.x_max) + abs(acq.line_depth)) * _SPECTRUM_CUTOFF / acq.push_sigma_z
    return int(min(160, max(16, math.ceil(0.5 * phase) + 12)))


def radial_kernel(acq: Acquisition, quad: Quadrature, n_nodes: int | None = None) -> np.ndarray:
    """K[nx, n_kappa] (float64): maps modal velocity m(kappa, t) to v(x, t) on the line.

    ``n_nodes`` overrides the 3D kernel's Gauss-Legendre rule (:func:`gl_nodes`; for convergence checks).
    """
    x = acq.x_array()[:, None]
    k = quad.kappa[None, :]
    s2 = acq.push_sigma**2
    if quad.dims == 2:
        kern = s2 * k * special.j0(k * x) * np.exp(-0.5 * k**2 * s2)
        return kern * quad.dkappa / acq.density
    sz = acq.push_sigma_z
    kz_max = _SPECTRUM_CUTOFF / sz
    nodes, weights = np.polynomial.legendre.leggauss(int(n_nodes) if n_nodes else gl_nodes(acq))
    upper = np.minimum(quad.kappa, kz_max)  # [nk]
    kz = 0.5 * (nodes[:, None] + 1.0) * upper[None, :]  # [ng, nk]
    wz = 0.5 * weights[:, None] * upper[None, :]
    kr = np.sqrt(np.clip(quad.kappa[None, :] ** 2 - kz**2, 0.0, None))
    # the line at depth z off the push centre: the even kz integrand's e^{i kz z} is cos(kz z)
    fz = math.sqrt(2 * math.pi) * sz * np.exp(-0.5 * (kz * sz) ** 2) * np.cos(kz * acq.line_depth)
    f2 = 2 * math.pi * s2 * np.exp(-0.5 * (kr**2) * s2)
    inner = wz * fz * f2  # [ng, nk]
    # rows of x a block at a time: the Bessel table [rows, nodes, nk] stays small
    kern = np.empty((x.shape[0], quad.kappa.size))
    step = max(1, int(4_000_000 // kr.size))
    for lo in range(0, x.shape[0], step):
        kern[lo : lo + step] = np.einsum("gk,jgk->jk", inner, special.j0(x[lo : lo + step, None, :] * kr[None, :, :]))
    kern *= quad.kappa[None, :] / (2 * math.pi**2)
    return kern * quad.dkappa / acq.density


def endpoint_series(acq: Acquisition, quad: Quadrature, n_terms: int = ENDPOINT_TERMS) -> np.ndarray:
    """U [n_terms, n_terms, nx]: the 2D midpoint rule's error, term by term.

    The 2D integrand f(kappa) = sigma^2 kappa J0(kappa x) exp(-kappa^2 sigma^2 / 2) m(kappa, t) / rho
    is odd in kappa, so the midpoint sum differs from the integral by the Euler-Maclaurin series
    sum_k -B_2k(1/2) dkappa^2k / (2k)! f^(2k-1)(0), whose k-th term is the multipole of order k of
    the field at the quadrature's image distance. With m(kappa, t) = sum_c m_2c(t) kappa^2c (the
    modal moments, :func:`kv_moments`), term k is sum_{c < k} U[k - 1, c](x) m_2c(t). The first
    term, dkappa^2 / 24 sigma^2 m_0(t) / rho with m_0 = min(max(t, 0), T), is uniform in x and the
    same for every rheology; the later ones hold the medium through m_2c. Zeros in 3D, where the
    integrand is even in kappa and the midpoint rule has no endpoint error.
    """
    u = np.zeros((n_terms, n_terms, acq.nx))
    if quad.dims != 2:
        return u
    x2 = acq.x_array() ** 2
    s2 = acq.push_sigma**2
    for k in range(1, n_terms + 1):
        coef = -_MIDPOINT_BERNOULLI[k - 1] * quad.dkappa ** (2 * k) / (2 * k) * s2 / acq.density
        for c in range(k):
            j = k - 1 - c  # the order in kappa^2 left to J0(kappa x) exp(-kappa^2 sigma^2 / 2)
            poly = sum(
                (-x2 / 4) ** a / math.factorial(a) ** 2 * (-s2 / 2) ** (j - a) / math.factorial(j - a)
                for a in range(j + 1)
            )
            u[k - 1, c] = coef * poly
    return u


def push_integrals(t: np.ndarray, push_duration: float, n: int) -> np.ndarray:
    """R [n, nt]: R_i(t), the i-fold time integral of m_0(t) = min(max(t, 0), T) (R_0 = m_0).

    R_i = (t+^(i+1) - (t - T)+^(i+1)) / (i + 1)!, written as T sum_l t^(i-l) (t - T)^l / (i + 1)!
    after the push, which has no cancellation when t >> T.
    """
    t = np.asarray(t, dtype=np.float64)
    T = float(push_duration)
    out = np.zeros((n, t.size))
    during = (t > 0) & (t <= T)
    after = t > T
    for i in range(n):
        out[i, during] = t[during] ** (i + 1)
        ta = t[after]
        out[i, after] = T * sum(ta ** (i - l) * (ta - T) ** l for l in range(i + 1))
        out[i] /= math.factorial(i + 1)
    return out


def kv_moments(c2: Tensor, tau: Tensor, integrals: Tensor, n_terms: int = ENDPOINT_TERMS) -> Tensor:
    """The modal moments m_2c(t) [B, n_terms, nt] of a Kelvin-Voigt medium (c2 = G0 / rho, tau; [B]).

    m(kappa, omega) = m_0(omega) / (1 - g kappa^2 / omega^2) with g = c2 (1 + i omega tau), so
    m_2c = (-c2)^c sum_i binom(c, i) tau^i R_(2c - i) with R = :func:`push_integrals` [>= 2 n_terms - 1, nt]:
    one matrix product of the coefficients [B, n_terms, n_R] with R.
    """
    binom, power = (torch.as_tensor(a, device=integrals.device) for a in _kv_moment_table(n_terms, integrals.shape[0]))
    ones = integrals.new_ones(c2.shape[0], 1)
    # powers 0 .. n_terms - 1 by a running product (finite gradients at tau = 0)
    c2_pow = torch.cumprod(torch.cat([ones, (-c2.to(integrals.dtype))[:, None].expand(-1, n_terms - 1)], 1), 1)
    tau_pow = torch.cumprod(torch.cat([ones, tau.to(integrals.dtype)[:, None].expand(-1, n_terms - 1)], 1), 1)
    coef = c2_pow[:, :, None] * binom.to(integrals.dtype) * tau_pow[:, power]  # [B, n_terms, n_R]
    return coef @ integrals


@lru_cache(maxsize=8)
def _kv_moment_table(n_terms: int, n_r: int) -> tuple[np.ndarray, np.ndarray]:
    """binom(c, 2c - j) (0 unless 0 <= 2c - j <= c) and the power 2c - j of tau, [n_terms, n_R]."""
    c = np.arange(n_terms)[:, None]
    i = 2 * c - np.arange(n_r)[None, :]
    return special.comb(c, i), np.clip(i, 0, n_terms - 1)


def endpoint_weights(series: Tensor, gram: Tensor, moments: Tensor) -> Tensor:
    """W [B, n_terms, nx]: the correction is sum_c W[:, c](x) m_2c(t), minus the error terms kept.

    The series is asymptotic for media whose fields spread diffusively (strongly viscous
    Kelvin-Voigt): per sample, terms are kept while each is below 0.8 of the one before (the
    norm over x and t, from ``gram`` [n_terms, n_terms, n_terms], the x inner products of the rows
    of ``series``), which stops at the smallest term.
    """
    with torch.no_grad():
        mm = moments @ moments.transpose(1, 2)  # [B, K, K]
        norms = torch.einsum("kcd,bcd->bk", gram, mm).clamp_min(0.0).sqrt()
        falls = norms[:, 1:] < _ENDPOINT_RATIO * norms[:, :-1]
        first = torch.ones(falls.shape[0], 1, dtype=torch.bool, device=falls.device)
        keep = torch.cat([first, falls], 1).cumprod(1).to(series.dtype)
    return -torch.einsum("bk,kcx->bcx", keep, series)


def endpoint_correction(acq: Acquisition, quad: Quadrature, moments: Tensor) -> Tensor:
    """The 2D quadrature's endpoint correction [B, nx, nt] for modal moments [B, K, nt] (float64;
    :func:`kv_moments`), added to v; zeros in 3D. See :func:`endpoint_series`.

    Without it, v of a 2.5 m/s Kelvin-Voigt medium on a 22 ms window is off by 0.67 % (dkappa
    34.5 rad/m); with its first term alone by 0.11 %; with the series, by 2.1e-7.
    """
    series = torch.as_tensor(endpoint_series(acq, quad, moments.shape[1]), dtype=moments.dtype, device=moments.device)
    gram = torch.einsum("kcx,kdx->kcd", series, series)
    return torch.einsum("bcx,bct->bxt", endpoint_weights(series, gram, moments), moments)


def _check_dims(acq: Acquisition, dims: int) -> None:
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 (line push) or 3 (finite push); got {dims!r}")
    if dims == 3 and acq.push_sigma_z is None:
        raise ValueError("dims=3 needs Acquisition.push_sigma_z (axial Gaussian std of the push, m)")


# ---------------------------------------------------------------------------------------------
# modal responses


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
    regular = decay * torch.where(under[:, None, :], osc_under, osc_over)
    # near critical damping (|b| t^2 < 1) the power series e^{-a t} t sum_n (-b t^2)^n / (2n + 1)!:
    # the same values, and a derivative in b that does not cancel (sqrt(b) -> 0 in the forms above)
    bt2 = b[:, None, :] * (t * t)
    series = torch.exp(torch.clamp(-a[:, None, :] * t, min=-40.0)) * t * _power_series(-bt2, _SINC_COEFS)
    return torch.where(bt2.abs() < _SERIES_LIMIT, series, regular)


def damped_pair(kappa: Tensor, c2: Tensor, tau: Tensor, times: Tensor) -> tuple[Tensor, Tensor]:
    """The two fundamental solutions of u'' + 2 a u' + wn^2 u = 0 on ``times`` (>= 0), per mode.

    With wn^2 = c^2 kappa^2, a = wn^2 tau / 2 and b = wn^2 - a^2, returns
    C(t) = e^{-a t} cos(q t) and S(t) = e^{-a t} sin(q t) / q (q = sqrt(b); cosh and sinh with
    s = sqrt(-b) when overdamped; 1 and t at critical damping), so that S is the impulse response g
    and, for any t1, t2 >= 0, S(t1 + t2) = S(t1) C(t2) + C(t1) S(t2) in every damping regime. The
    overdamped forms use lambda_s = wn^2 / (a + s) and expm1, so no value overflows or cancels.

    Parameters
    ----------
    kappa : Tensor [nk]
    c2, tau : Tensor [B]
    times : Tensor [nT]

    Returns
    -------
    (C, S) : Tensor [B, nT, nk] each (S in s)
    """
    k2 = kappa * kappa
    wn2 = c2[:, None, None] * k2[None, None, :]  # [B, 1, nk]
    a = 0.5 * wn2 * tau[:, None, None]
    b = wn2 - a * a
    under = b > 0
    one = torch.ones_like(b)
    q = torch.sqrt(torch.where(under, b, one))
    s = torch.sqrt(torch.where(under, one, -b))
    s_pos = s > 0
    s_safe = torch.where(s_pos, s, one)
    lam_s = wn2 / (a + s)  # slow overdamped rate, cancellation-free form of a - s
    t = times[None, :, None]
    # exponents below -40 are clamped: the factor is then < 5e-18 (negligible) instead of a
    # subnormal float, whose arithmetic is orders of magnitude slower on CPUs
    decay = torch.exp(torch.clamp(-torch.where(under, a, lam_s) * t, min=-40.0))
    qt = q * t
    e2 = torch.exp(torch.clamp(-2.0 * s * t, min=-40.0))
    sinh_part = torch.where(s_pos, -torch.expm1(-2.0 * s_safe * t) / (2.0 * s_safe), t)
    c_part = torch.where(under, torch.cos(qt), 0.5 * (1.0 + e2))
    s_part = torch.where(under, torch.sin(qt) / q, sinh_part)
    return decay * c_part, decay * s_part


@dataclass(frozen=True)
class TimeBlocks:
    """How the acquisition times split into blocks for the factorised modal response.

    Samples at t <= 0 are zero; the others fall in a *push-on* range (0 < t <= T: only g(t)) and a
    *push-off* range (t > T: g(t) - g(t - T)). Each range is cut into ``counts[r]`` blocks of
    ``length`` consecutive samples from ``range_starts[r]`` (the last one of a range shorter:
    ``sizes`` holds the samples of every block); within a block t = start + beta dt. The blocks,
    flattened, form the *block axis*: the ``n_rows`` = nt - n_zero samples at t > 0, in order.
    ``full_rows`` [n_rows] indexes them among the sum(counts) * length rows of the full blocks.
    """

    length: int
    range_starts: tuple[float, ...]
    counts: tuple[int, ...]
    off: tuple[bool, ...]
    sizes: tuple[int, ...]
    full_rows: np.ndarray
    n_zero: int
    dt: float
    push_duration: float

    @property
    def n_rows(self) -> int:
        return sum(self.sizes)


@lru_cache(maxsize=64)
def time_blocks(t0: float, dt: float, nt: int, push_duration: float) -> TimeBlocks:
    """The :class:`TimeBlocks` of a uniform time grid (block length about sqrt(nt))."""
    t = t0 + dt * np.arange(nt)
    tol = 1e-9 * dt
    n_zero = int(np.sum(t <= tol))
    n_on_end = int(np.sum(t <= push_duration + tol))
    length = max(2, int(math.ceil(math.sqrt(nt))))
    starts, counts, off, sizes, rows = [], [], [], [], []
    for lo, hi, is_off in ((n_zero, n_on_end, False), (n_on_end, nt, True)):
        if hi <= lo:
            continue
        first = sum(counts) * length
        starts.append(float(t[lo]))
        counts.append(int(math.ceil((hi - lo) / length)))
        off.append(is_off)
        sizes.extend(min(length, hi - lo - i * length) for i in range(counts[-1]))
        rows.extend(first + np.arange(hi - lo))
    rows = np.asarray(rows, np.int64)
    return TimeBlocks(length, tuple(starts), tuple(counts), tuple(off), tuple(sizes), rows, n_zero, dt, push_duration)


def _series(c0: Tensor, s0: Tensor, ch: Tensor, sh: Tensor, b: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """(C, S) at t0, t0 + h, ..., t0 + (n - 1) h: two [n, B, nk] tensors, from (C, S)(t0) and
    (C, S)(h) [B, nk] by the addition formula of :func:`damped_pair`,
    C(t + h) = C(t) C(h) - b S(t) S(h) and S(t + h) = S(t) C(h) + C(t) S(h).

    The known points are advanced by the span known so far (doubling), so n points take log2(n)
    batched steps, written into preallocated outputs. Not differentiable by autograd (see
    :func:`kv_modal_factors` for the gradient).
    """
    cs = c0.new_empty(n, *c0.shape)
    ss = c0.new_empty(n, *c0.shape)
    cs[0], ss[0] = c0, s0
    known = 1
    while known < n:
        take = min(known, n - known)
        c, s_ = cs[:take], ss[:take]
        bsh = b * sh
        _flush_(torch.mul(c, ch, out=cs[known : known + take]).addcmul_(s_, bsh, value=-1.0))
        _flush_(torch.mul(s_, ch, out=ss[known : known + take]).addcmul_(c, sh))
        known += take
        if known < n:  # (C, S) of twice the span
            ch, sh = _flush_(ch * ch - bsh * sh), _flush_(2.0 * ch * sh)
    return cs, ss


def _flush_(t: Tensor) -> Tensor:
    """Zero, in place, the values of ``t`` below sqrt(tiny) of its dtype (1.1e-19 in float32).

    Strongly damped modes decay geometrically along the addition-formula series; without this
    they pass through subnormal numbers, whose arithmetic is orders of magnitude slower on CPUs
    (a spring-pot's Kelvin-Voigt reference ran 7-12x slower in its matrix products), and the
    product of two flushed values is never subnormal. C reaches 1 and S about 1e-4 s, so the
    values flushed are far below float32 rounding of the response.
    """
    # hardshrink written into its input: one pass, no temporaries (abs, compare and masked_fill
    # took 10x longer)
    return torch.ops.aten.hardshrink.out(t, _TINY_ROOT[t.dtype], out=t)


def _needs_grad(*tensors: Tensor) -> bool:
    return torch.is_grad_enabled() and any(t.requires_grad for t in tensors)


def kv_modal_factors(
    kappa: Tensor, c2: Tensor, tau: Tensor, blocks: TimeBlocks
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Factors of the Kelvin-Voigt modal velocity on the block time axis.

    m(kappa, start_a + beta dt) = U[a] C(beta dt) + W[a] S(beta dt), with U, W the values of
    g(t) - g(t - T) H(t - T) and of its C-companion at the block starts. The transcendental
    functions are evaluated at five times (dt, the block step, the range starts and those minus T);
    every other value follows from the addition formula, whose step matrix has eigenvalues
    e^{-lambda h} <= 1 in every damping regime (no growth of rounding errors).

    Differentiable in c2 and tau: every factor is C or S of :func:`damped_pair` at a known time, and
    their derivatives follow from the values themselves (:func:`_pair_sensitivities`), so the
    backward pass is a few elementwise passes instead of the adjoint of each recurrence step.

    Returns
    -------
    (U, W, C_in, S_in) : Tensors [NA, B, nk], [NA, B, nk], [L, B, nk], [L, B, nk] (time outermost)
    """
    if torch.is_grad_enabled() and kappa.requires_grad:
        raise ValueError("kv_modal_factors: gradients with respect to kappa are not implemented (c2 and tau only)")
    if _needs_grad(c2, tau):
        return _KVModalFactors.apply(kappa, c2, tau, blocks)
    with torch.no_grad():
        c_in, s_in, cb, sb = _kv_factor_series(kappa, c2, tau, blocks)
        return (*_block_starts(cb, sb, blocks), c_in, s_in)


def _series_starts(blocks: TimeBlocks) -> tuple[list[float], list[int]]:
    """The distinct start times of the block series and, for each range start (and for a push-off
    range, start - T, next), the index of its series among them.

    Starts within 1e-9 dt of each other share one series: when the push lasts a whole number of
    samples, the push-off range's start - T often equals the push-on range's start."""
    distinct, index = [], []
    for start, is_off in zip(blocks.range_starts, blocks.off):
        for time in (start, start - blocks.push_duration) if is_off else (start,):
            hit = next((i for i, d in enumerate(distinct) if abs(d - time) <= 1e-9 * blocks.dt), None)
            if hit is None:
                distinct.append(time)
                hit = len(distinct) - 1
            index.append(hit)
    return distinct, index


def _factor_times(blocks: TimeBlocks) -> list[float]:
    """dt, the block step L dt, then the distinct block series starts (:func:`_series_starts`)."""
    return [blocks.dt, blocks.length * blocks.dt, *_series_starts(blocks)[0]]


def _kv_factor_series(kappa: Tensor, c2: Tensor, tau: Tensor, blocks: TimeBlocks) -> tuple[Tensor, ...]:
    """(C_in, S_in) [L, B, nk] at beta dt and the block series (C, S) [n, R, B, nk] at
    times[2 + r] + n L dt of :func:`_factor_times` (no autograd)."""
    times = _factor_times(blocks)
    cd, sd = damped_pair(kappa, c2, tau, torch.tensor(times, dtype=kappa.dtype, device=kappa.device))
    cd, sd = cd.transpose(0, 1).contiguous(), sd.transpose(0, 1).contiguous()  # [times, B, nk]
    wn2 = c2[:, None] * (kappa * kappa)[None, :]
    half = 0.5 * wn2 * tau[:, None]
    bq = wn2 - half * half  # [B, nk]
    c_in, s_in = _series(torch.ones_like(bq), torch.zeros_like(bq), cd[0], sd[0], bq, blocks.length)
    # every block series shares the step L dt: one call advances all of them together
    cb, sb = _series(cd[2:], sd[2:], cd[1], sd[1], bq, max(blocks.counts))
    return c_in, s_in, cb, sb


def _block_terms(blocks: TimeBlocks) -> list[tuple[int, int, int, float]]:
    """How U and W are made of the block series: (first block, block count, series, sign) per term.

    Each range's blocks take the values of its own series; a push-off range also subtracts those
    of the series a push duration earlier (series as indexed by :func:`_series_starts`)."""
    series = _series_starts(blocks)[1]
    terms, j, row = [], 0, 0
    for count, is_off in zip(blocks.counts, blocks.off):
        terms.append((row, count, series[j], 1.0))
        if is_off:
            terms.append((row, count, series[j + 1], -1.0))
        j += 2 if is_off else 1
        row += count
    return terms


def _block_starts(cb: Tensor, sb: Tensor, blocks: TimeBlocks) -> tuple[Tensor, Tensor]:
    """U and W [NA, B, nk] from the block series: S and C at the block starts, minus their values a
    push duration earlier in the push-off range (:func:`_block_terms`)."""
    n_blocks = sum(blocks.counts)
    u = cb.new_zeros(n_blocks, *cb.shape[2:])
    w = cb.new_zeros(n_blocks, *cb.shape[2:])
    for row, count, j, sign in _block_terms(blocks):
        u[row : row + count].add_(sb[:count, j], alpha=sign)
        w[row : row + count].add_(cb[:count, j], alpha=sign)
    return u, w


#: |b| t^2 below this: S and dS/db from their power series (the closed forms cancel near b t^2 = 0)
_SERIES_LIMIT = 1.0
#: 1 / (2n + 1)! for n = 0..10: S = e^{-a t} t sum_n z^n / (2n + 1)!, z = -b t^2
_SINC_COEFS = tuple(1.0 / math.factorial(2 * n + 1) for n in range(11))
#: n / (2n + 1)! for n = 1..9: dS/db = -e^{-a t} t^3 sum_n n z^(n-1) / (2n + 1)!, z = -b t^2
_DSDB_COEFS = tuple(n / math.factorial(2 * n + 1) for n in range(1, 10))


def _power_series(z: Tensor, coefs: tuple[float, ...]) -> Tensor:
    """sum_n coefs[n] z^n (Horner)."""
    out = torch.full_like(z, coefs[-1])
    for coef in coefs[-2::-1]:
        out = out * z + coef
    return out


#: below this many elements (B nk times) the parts of :func:`_pair_sensitivities` are concatenated
_MERGE_PARTS = 2**16


def _pair_sensitivities(parts: list[tuple[Tensor, ...]], a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """sum over every part and time of gc dC/d(a, b) + gs dS/d(a, b): two [B, nk] tensors.

    C = e^{-a t} cos(q t) and S = e^{-a t} sin(q t) / q with q^2 = b (continued analytically into
    the overdamped regime) give dC/da = -t C, dS/da = -t S, dC/db = -t S / 2 and
    dS/db = (t C - S) / (2 b), the last from its power series where |b| t^2 < 1 (the closed form
    cancels there). Each part is (C, S, t, gc, gs, sign): values and their gradients [T, B, nk] at
    the times t [T], and the sign the part enters with; ``a`` and ``b`` are [B, nk].
    """
    if b.numel() * sum(p[2].numel() for p in parts) <= _MERGE_PARTS:
        # a small batch: one part along a concatenated time axis takes fewer operations
        parts = [
            (
                *(torch.cat([p[i] for p in parts]) for i in range(3)),
                *(torch.cat([p[i] if p[5] == 1.0 else p[i] * p[5] for p in parts]) for i in (3, 4)),
                1.0,
            )
        ]
    sum_a = torch.zeros_like(b)  # sum t (gc C + gs S)
    sum_cs = torch.zeros_like(b)  # sum t gc S
    sum_far = torch.zeros_like(b)  # sum over |b| t^2 >= 1 of gs (t C - S)
    near_part = torch.zeros_like(b)  # sum over |b| t^2 < 1 of gs dS/db
    # |b| t^2 < _SERIES_LIMIT <=> t < sqrt(_SERIES_LIMIT / |b|) (t >= 0; every time is near where b = 0)
    limit = torch.rsqrt(b.abs() / _SERIES_LIMIT)
    for c, s, t, gc, gs, sign in parts:
        # each part on its own (no concatenated copies); the times enter as the weights of a
        # matrix product over the time axis
        tw = (t * sign)[None, :]
        flat = (c.shape[0], -1)
        sum_a.view(1, -1).addmm_(tw, torch.addcmul(gc * c, gs, s).reshape(flat))
        sum_cs.view(1, -1).addmm_(tw, (gc * s).reshape(flat))
        near = t[:, None, None] < limit
        far_term = torch.addcmul(-s, c, t[:, None, None]).mul_(gs).masked_fill_(near, 0.0)
        sum_far.add_(far_term.sum(0), alpha=sign)
        if bool(near.any()):
            it, ib, ik = near.nonzero(as_tuple=True)
            t_n, a_n, b_n = t[it], a[ib, ik], b[ib, ik]
            poly = _power_series(-b_n * t_n * t_n, _DSDB_COEFS)
            dsdb = -torch.exp(torch.clamp(-a_n * t_n, min=-40.0)) * t_n**3 * poly
            near_part.index_put_((ib, ik), sign * gs[it, ib, ik] * dsdb, accumulate=True)
    # where b = 0 every time is near and sum_far is exactly 0
    gb = sum_far / (2.0 * torch.where(b == 0, torch.ones_like(b), b)) + near_part - 0.5 * sum_cs
    return -sum_a, gb


class _KVModalFactors(torch.autograd.Function):
    """:func:`kv_modal_factors` with its derivatives in c2 and tau from the factor values."""

    @staticmethod
    def forward(ctx, kappa: Tensor, c2: Tensor, tau: Tensor, blocks: TimeBlocks):
        c_in, s_in, cb, sb = _kv_factor_series(kappa, c2, tau, blocks)
        ctx.blocks = blocks
        ctx.save_for_backward(kappa, c2, tau, c_in, s_in, cb, sb)
        return (*_block_starts(cb, sb, blocks), c_in, s_in)

    @staticmethod
    @once_differentiable  # second derivatives would need the graph of the values: refuse them
    def backward(ctx, g_u: Tensor, g_w: Tensor, g_cin: Tensor, g_sin: Tensor):
        kappa, c2, tau, c_in, s_in, cb, sb = ctx.saved_tensors
        blocks = ctx.blocks
        k2 = (kappa * kappa)[None, :]
        wn2 = c2[:, None] * k2
        a = 0.5 * wn2 * tau[:, None]
        b = wn2 - a * a
        dt, ln = blocks.dt, blocks.length
        t_in = torch.arange(ln, dtype=c2.dtype, device=c2.device) * dt
        parts = [(c_in, s_in, t_in, g_cin, g_sin, 1.0)]
        # U and W: S and C of the block series at the block starts, minus their values a push
        # duration earlier in the push-off range (series j + 1)
        starts = _factor_times(blocks)[2:]
        steps = torch.arange(cb.shape[0], dtype=c2.dtype, device=c2.device) * (ln * dt)
        for row, count, j, sign in _block_terms(blocks):
            g_s, g_c = g_u[row : row + count], g_w[row : row + count]
            parts.append((cb[:count, j], sb[:count, j], steps[:count] + starts[j], g_c, g_s, sign))
        ga, gb = _pair_sensitivities(parts, a, b)
        # a = wn2 tau / 2, b = wn2 - a^2, wn2 = c2 kappa^2
        grad_c2 = (ga * (0.5 * k2 * tau[:, None]) + gb * (k2 * (1.0 - a * tau[:, None]))).sum(-1)
        grad_tau = (ga * (0.5 * wn2) - gb * (a * wn2)).sum(-1)
        return None, grad_c2, grad_tau, None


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
    def forward(ctx, u: Tensor, w: Tensor, c_in: Tensor, s_in: Tensor, sim: Simulator, ops: tuple):
        ctx.save_for_backward(u, w, c_in, s_in)
        ctx.sim, ctx.ops = sim, ops
        return sim._time_parts((u, w, c_in, s_in), lambda m: sim._lines(m, ops))

    @staticmethod
    @once_differentiable
    def backward(ctx, g_rows: Tensor, g_cols: Tensor):
        grads = ctx.sim._kv_lines_grad(ctx.saved_tensors, ctx.ops, g_rows, g_cols)
        return (*grads, None, None)


def kv_modal_blocks(u: Tensor, w: Tensor, c_in: Tensor, s_in: Tensor, blocks: TimeBlocks) -> Tensor:
    """m on the block axis [B, n_rows, nk] (one contiguous matrix per sample, rows = the samples at
    t > 0), from the factors of :func:`kv_modal_factors`."""
    na, b, nk = u.shape
    ln = c_in.shape[0]
    u, w = u.transpose(0, 1), w.transpose(0, 1)  # [B, NA, nk]
    c_in, s_in = c_in.transpose(0, 1).contiguous(), s_in.transpose(0, 1).contiguous()  # [B, L, nk]
    if b <= _SMALL_BATCH or _needs_grad(u, w, c_in, s_in):
        # one broadcast expression: fewest operations (small batches, autograd); the rows past the
        # end of a range's last block are dropped
        m = torch.addcmul(u[:, :, None] * c_in[:, None], w[:, :, None], s_in[:, None]).reshape(b, na * ln, nk)
        if blocks.n_rows < na * ln:
            m = m.index_select(1, torch.as_tensor(blocks.full_rows, device=m.device))
        return m
    m = u.new_empty(b, blocks.n_rows, nk)
    # one block at a time: each operation broadcasts a single row of factors (a fast path)
    row = 0
    for a, size in enumerate(blocks.sizes):
        torch.mul(c_in[:, :size], u[:, a : a + 1], out=m[:, row : row + size])
        m[:, row : row + size].addcmul_(s_in[:, :size], w[:, a : a + 1])
        row += size
    return m


def _to_sample_times(y: Tensor, blocks: TimeBlocks) -> Tensor:
    """[B, n_rows, ...] on the block axis -> [B, nt, ...] on the samples (zeros for t <= 0)."""
    if blocks.n_zero:
        y = torch.cat([y.new_zeros(y.shape[0], blocks.n_zero, *y.shape[2:]), y], 1)
    return y


def kv_modal_velocity(kappa: Tensor, c2: Tensor, tau: Tensor, blocks: TimeBlocks) -> Tensor:
    """Modal velocity m(kappa, t_n) = g(t_n) - g(t_n - T) H(t_n - T) [B, nt, nk] (Kelvin-Voigt)."""
    return _to_sample_times(kv_modal_blocks(*kv_modal_factors(kappa, c2, tau, blocks), blocks), blocks)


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
                # one complex division: in float64 faster than the real passes below (622 vs 989 us
                # per sample on one thread), in float32 no faster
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
        ops = (*self._cross_operators(plan), 2 * plan.n_k)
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

    def _lines(self, m: ModalParts, ops: tuple) -> tuple[Tensor, Tensor]:
        """The f(k) lines [b, 2 Nk, nt] and the k(f) lines [b, 2 Nf, nx] of :meth:`twin_peaks` from m,
        with ``ops`` the kernels of :meth:`_cross_operators` and 2 Nk."""
        h_rows, k_cols, e_rows, e_samples, w_t, n2k = ops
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

    def _adjoint_operators(self, ops: tuple, n_full: int) -> tuple:
        """The operators of :meth:`_kv_lines_grad` for the kernels ``ops`` (cached with them): the
        block rows of the samples at t > 0, K^T diag(wx) Ax transposed [2 Nk, nk], the temporal DFT
        on the full block axis [n_full, 2 Nf] (zero past a range's last sample), K^T diag(wx)
        transposed [nx, nk], the taper at t > 0 and 2 Nk."""
        h_rows, k_cols, e_rows, _, w_t, n2k = ops

        def build():
            full = torch.as_tensor(self.blocks.full_rows, device=h_rows.device)
            e_t = e_rows.new_zeros(n_full, e_rows.shape[0])
            e_t[full] = e_rows.T
            return (full, h_rows[:, :n2k].T.contiguous(), e_t, k_cols.T.contiguous(), w_t[self.n_zero :], n2k)

        return self._cached(("adjoint", id(h_rows), n_full), h_rows, build)

    def _kv_lines_grad(
        self, factors: tuple[Tensor, ...], ops: tuple, g_rows: Tensor, g_cols: Tensor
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
        full, h_t, e_t, k_t, w_pos, n2k = self._adjoint_operators(ops, na * ln)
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
            # a multiple of 8 columns keeps MKL on its fast kernels (38 -> 40: 55 -> 75 GFLOP/s here)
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
