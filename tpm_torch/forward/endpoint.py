"""The 2D midpoint rule's endpoint correction: the Euler-Maclaurin series and the modal moments."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import torch
from scipy import special
from torch import Tensor

from ..acquisition import Acquisition
from .quadrature import Quadrature

#: terms of the 2D endpoint correction's series (:func:`endpoint_series`), and the factor by which
#: each must fall below the one before to be kept
ENDPOINT_TERMS, _ENDPOINT_RATIO = 6, 0.8


#: B_2k(1/2), k = 1..6: the Bernoulli polynomials at 1/2 of the midpoint rule's Euler-Maclaurin series
_MIDPOINT_BERNOULLI = (-1 / 12, 7 / 240, -31 / 1344, 127 / 3840, -2555 / 33792, 1414477 / 5591040)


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
