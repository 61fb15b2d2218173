r"""A cylindrical inclusion: the 2D line push's field with a circular scatterer, in closed form per order.

The medium is a uniform ``background`` with a disc of another uniform medium (``inside``) of
radius a centred c from the push axis on the imaging line (the cylinder's axis parallel to the
push, as :meth:`tpm_torch.heterogeneous.Medium.inclusion`). Without the disc the field is that of
:func:`tpm_torch.simulate` (dims=2), A H0(2)(k1 r) at each frequency. About the disc's centre,
Graf's addition theorem writes it as a sum of orders,
A sum_n eps_n (-1)^n H_n(k1 c) J_n(k1 rho) cos(n phi) (rho < c, phi from the +x axis, eps_0 = 1, eps_n = 2),
and each order meets the boundary alone: continuity of u and of the traction G* du/drho at rho = a
give the scattered field outside and the field inside,

.. math::

    s_n = -a_n \frac{G_1 k_1 J_n'(k_1 a) J_n(k_2 a) - G_2 k_2 J_n(k_1 a) J_n'(k_2 a)}{D_n}, \quad
    q_n = -\frac{2 i}{\pi a} \frac{a_n G_1}{D_n}, \quad
    D_n = G_1 k_1 H_n'(k_1 a) J_n(k_2 a) - G_2 k_2 H_n(k_1 a) J_n'(k_2 a),

u = A H0(2)(k1 x) + sum_n s_n H_n(2)(k1 rho) cos(n phi) outside, sum_n q_n J_n(k2 rho) cos(n phi) inside
(H: Hankel functions of the second kind, outgoing for e^{+i omega t}; k_j^2 = rho omega^2 / G_j^*).
Exact for any complex modulus on lines beyond the push (x >= 4 sigma) with the push clear of the
disc (c - a >= 4 sigma). The orders run to |k| a + 30 over the band: past |k| a the terms fall as
(a / c)^n. The time record comes from the same complex frequency grid as
:func:`tpm_torch.forward.layered.two_layer_velocity` (the record's truncation is the data's).

The Bessel functions of complex argument are scipy's (AMOS) at two orders, the others by their
recurrences (H upwards, J downwards: each stable that way); the model is a reference field for
validation and fitting by differences, not differentiable by autograd.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import scipy.special as sp
import torch
from torch import Tensor

from ..acquisition import Acquisition
from ..rheology import RheologyModel, get_model
from .layered import PUSH_CLEARANCE, _as_batch, _band, frequency_grid, record_from_spectrum

__all__ = ["inclusion_velocity", "EXTRA_ORDERS"]

#: orders beyond max |k| a over the band
EXTRA_ORDERS = 30


def _orders(n_max: int, k1: np.ndarray, k2: np.ndarray, a: float, c: float, g1: np.ndarray, g2: np.ndarray):
    """(s_n, q_n) [N + 1, nf] over a_n / A, for the orders 0..N on each frequency."""
    n = np.arange(n_max + 1)[:, None]
    eps = np.where(n == 0, 1.0, 2.0)
    z1, z2 = k1 * a, k2 * a
    an = eps * (-1.0) ** n * _hankel_orders(k1 * c, n_max)
    j1, dj1 = _with_derivative(_bessel_j_orders(z1, n_max + 1), z1)
    j2, dj2 = _with_derivative(_bessel_j_orders(z2, n_max + 1), z2)
    h1, dh1 = _with_derivative(_hankel_orders(z1, n_max + 1), z1)
    t1, t2 = (g1 * k1)[None], (g2 * k2)[None]
    with np.errstate(all="ignore"):
        den = t1 * dh1 * j2 - t2 * h1 * dj2
        s = -an * (t1 * dj1 * j2 - t2 * j1 * dj2) / den
        q = -2j / (math.pi * a) * an * g1[None] / den
    # an order far beyond |k| a over- or underflows where its part is below double precision
    return np.where(np.isfinite(s), s, 0), np.where(np.isfinite(q), q, 0)


def _with_derivative(f: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(f_n, f_n') for n = 0..N from a cylinder function's orders 0..N + 1 at z:
    f_n' = (n / z) f_n - f_{n+1}."""
    n = np.arange(f.shape[0] - 1)[:, None]
    with np.errstate(all="ignore"):
        return f[:-1], (n / z) * f[:-1] - f[1:]


def _hankel_orders(z: np.ndarray, n_max: int) -> np.ndarray:
    """H_n(2)(z) [N + 1, ...] for n = 0..N by the forward recurrence H_{n+1} = (2n / z) H_n - H_{n-1}
    (stable for the Hankel functions: the Neumann part grows with n)."""
    out = np.empty((n_max + 1,) + z.shape, dtype=complex)
    out[0] = sp.hankel2(0, z)
    if n_max >= 1:
        out[1] = sp.hankel2(1, z)
    for n in range(1, n_max):
        out[n + 1] = (2 * n / z) * out[n] - out[n - 1]
    return out


def _bessel_j_orders(z: np.ndarray, top: int) -> np.ndarray:
    """J_n(z) [N + 1, ...] for n = 0..N (N = ``top``) by the backward recurrence
    J_{n-1} = (2n / z) J_n - J_{n+1} from scipy's J_N and J_{N-1} (stable downwards: J is the
    minimal solution as n grows); where those underflow (z near 0), scipy's J_n directly."""
    out = np.empty((top + 1,) + z.shape, dtype=complex)
    out[top] = sp.jv(top, z)
    if top >= 1:
        out[top - 1] = sp.jv(top - 1, z)
    direct = (np.abs(out[top]) < 1e-280) | (np.abs(out[max(top - 1, 0)]) < 1e-280)
    zs = np.where(direct, 1.0, z)
    for n in range(top - 1, 0, -1):
        out[n - 1] = (2 * n / zs) * out[n] - out[n + 1]
    if direct.any():
        out[:, direct] = sp.jv(np.arange(top + 1)[:, None], z[direct][None])
    return out


def _series(coef: np.ndarray, funcs: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """sum_n coef_n [N + 1, nf] funcs_n [N + 1, nl, nf] sign^n [nl, 1], with the terms that
    over- or underflow (coefficients of 0 against a huge function) left out."""
    terms = coef[:, None] * funcs * sign[None] ** np.arange(coef.shape[0])[:, None, None]
    return np.where(np.isfinite(terms), terms, 0).sum(0)


def _hankel_series(coef: np.ndarray, z: np.ndarray, sign: np.ndarray) -> np.ndarray:
    """sum_n coef_n [N + 1, nf] H_n(2)(z [nl, nf]) sign^n [nl, 1] (as :func:`_series`), the orders
    taken one at a time by :func:`_hankel_orders`' recurrence rather than held together."""
    h_prev, h = sp.hankel2(0, z), sp.hankel2(1, z)
    total = _finite(coef[0] * h_prev)
    power = np.ones_like(sign)
    for n in range(1, coef.shape[0]):
        if n > 1:
            h_prev, h = h, (2 * (n - 1) / z) * h - h_prev
        power = power * sign
        total += _finite(coef[n] * h * power)
    return total


def _finite(a: np.ndarray) -> np.ndarray:
    """``a`` with its non-finite entries (a term that over- or underflows) set to 0, in place."""
    if not np.isfinite(a).all():
        a[~np.isfinite(a)] = 0
    return a


def inclusion_velocity(
    model: str | RheologyModel,
    inside: Mapping[str, Tensor | float],
    background: Mapping[str, Tensor | float],
    centre: float,
    radius: float,
    acquisition: Acquisition,
    lines: np.ndarray | None = None,
) -> Tensor:
    """Particle velocity v [B, nx, nt] of the 2D line push with a cylindrical inclusion.

    Parameters
    ----------
    model : str or RheologyModel
        Rheology of both media (any complex modulus).
    inside, background : mapping of str to Tensor [B] or float
        The parameters of the disc and of the medium around it.
    centre, radius : float
        c and a, m: the disc's centre on the imaging line (distance from the push axis) and its
        radius; the push must clear the disc (c - a >= 4 push_sigma).
    acquisition : Acquisition
        Lines (on the imaging line, y = 0), times, density and the push; a 2D push only.
    lines : array [nx], optional
        Line positions, m, in place of ``acquisition.x``.

    Returns
    -------
    Tensor [B, nx, nt], float64
        m/s for a unit peak push force density (N/m^3), as :func:`tpm_torch.simulate` (dims=2).
    """
    rheo = get_model(model) if isinstance(model, str) else model
    acq = acquisition
    if acq.push_sigma_z is not None:
        raise ValueError(
            f"inclusion_velocity models the 2D line push; got push_sigma_z = {acq.push_sigma_z:g} m (a finite push)"
        )
    c, a = float(centre), float(radius)
    if not (math.isfinite(c) and math.isfinite(a) and a > 0):
        raise ValueError(f"centre and radius must be finite, radius > 0 (m); got centre {c:g}, radius {a:g}")
    clear = PUSH_CLEARANCE * acq.push_sigma
    if c - a < clear:
        raise ValueError(
            f"inclusion_velocity needs the push clear of the disc (centre - radius >= {PUSH_CLEARANCE:g} push_sigma = "
            f"{clear * 1e3:g} mm); got {(c - a) * 1e3:g} mm"
        )
    x = np.asarray(acq.x if lines is None else lines, dtype=float).reshape(-1)
    if float(x.min()) < clear:
        raise ValueError(
            f"inclusion_velocity needs lines beyond the push (x >= {clear * 1e3:g} mm); got x from {x.min() * 1e3:g} mm"
        )
    dtype = torch.float64
    p_in, p_bg = _as_batch(inside, rheo.names, dtype), _as_batch(background, rheo.names, dtype)
    b = max(v.numel() for v in (*p_in.values(), *p_bg.values()))
    t = np.asarray(acq.t)
    n, gamma, omega_all = frequency_grid(t)
    with torch.no_grad():
        g_bg = rheo.complex_modulus(omega_all, {k: v.reshape(-1, 1) for k, v in p_bg.items()}).expand(b, -1)
        g_in = rheo.complex_modulus(omega_all, {k: v.reshape(-1, 1) for k, v in p_in.items()}).expand(b, -1)
        nf = _band(g_bg, g_in, omega_all, torch.as_tensor(x), torch.tensor([c - a], dtype=dtype), acq)
    omega = omega_all[:nf].numpy()
    rho_m, sigma = acq.density, acq.push_sigma
    inner = np.abs(x - c) < a
    ahead = x >= c
    r_c = np.abs(x - c)
    spectra = np.zeros((b, x.size, nf), dtype=complex)
    for i in range(b):
        g1, g2 = g_bg[i, :nf].numpy(), g_in[i, :nf].numpy()
        k1, k2 = omega * np.sqrt(rho_m / g1), omega * np.sqrt(rho_m / g2)
        k1, k2 = np.where(k1.imag > 0, -k1, k1), np.where(k2.imag > 0, -k2, k2)
        source = (1 - np.exp(-1j * omega * acq.push_duration)) / g1 * sigma**2 * np.exp(-(sigma**2) * k1**2 / 2)
        amp = -1j * (math.pi / 2) * source  # A: the field without the disc is A H0(2)(k1 x)
        n_max = int(math.ceil(max(np.abs(k1).max(), np.abs(k2).max()) * a)) + EXTRA_ORDERS
        s, q = _orders(n_max, k1, k2, a, c, g1, g2)
        sign = np.where(ahead, 1.0, -1.0)[:, None]  # cos(n phi) on the line: phi = 0 (ahead) or pi
        out = ~inner
        field = np.zeros((x.size, nf), dtype=complex)
        with np.errstate(all="ignore"):
            if out.any():
                z = k1[None] * r_c[out, None]
                field[out] = sp.hankel2(0, k1[None] * x[out, None]) + _hankel_series(s, z, sign[out])
            if inner.any():
                # past |k2| rho the interior terms fall as (rho / c)^n: lines near the centre need few
                top = min(n_max, int(math.ceil(np.abs(k2).max() * r_c[inner].max())) + EXTRA_ORDERS)
                j_in = _bessel_j_orders(k2[None] * r_c[inner, None], top)
                field[inner] = _series(q[: top + 1], j_in, sign[inner])
        spectra[i] = amp[None] * field
    spectrum = torch.as_tensor(spectra) * torch.exp(1j * omega_all[:nf] * float(t[0]))
    return record_from_spectrum(spectrum, n, gamma, t)
