r"""Two half-spaces: the 2D line push's field across a flat interface, in closed form per plane wave.

The medium is one uniform half-space (``near``, the push's side) for x < d and another (``far``)
for x > d; the push is the analytic models' 2D line push at x = 0 (:mod:`tpm_torch.forward`). Each
frequency's field is a sum of plane waves over the wavenumber k_y along the interface (the
Sommerfeld integral of the 2D Green's function, H0(2)(k r) = (1/pi) int exp(-i k_x |x| - i k_y y)
/ k_x dk_y), and each plane wave crosses the interface with the SH coefficients of its own angle:

.. math::

    V(x, \omega) = \frac{1 - e^{-i\omega T}}{G_1^*}\,\sigma^2 e^{-\sigma^2 k_1^2/2}\,(-i)
        \int_0^\infty \frac{dk_y}{k_{x1}}\,
        \begin{cases}
            e^{-i k_{x1} x} + R\, e^{-i k_{x1} (2d - x)} & x < d \\
            T\, e^{-i k_{x1} d - i k_{x2} (x - d)} & x > d
        \end{cases}

with k_j^2 = rho omega^2 / G_j^*, k_xj = sqrt(k_j^2 - k_y^2) (Im <= 0), T = 2 G1 k_x1 / (G1 k_x1 +
G2 k_x2) and R = T - 1: exact for two half-spaces (every angle, evanescent waves and head waves
included; nothing is paraxial) on lines that lie beyond the push (x >= 4 sigma). On the line
y = 0 the integrand is even in k_y. The k_y integral
runs on Gauss-Legendre nodes in ky = |k1| sin(theta) (propagating) and ky = |k1| cosh(eta)
(evanescent, to exp(-40) at the interface), which take out the 1 / k_x1 singularity; the time
record is the inverse FFT on a complex frequency grid omega - i gamma (the wrap-around damped by
``1e4`` over the period), so the record's truncation is that of the data. Where the two media are
the same, the model is the homogeneous 2D model of :func:`tpm_torch.simulate` (4e-5
relative L2 on the paper grid's lines from 2 mm, 5e-6 from 3 mm: the band limit at Nyquist); any complex modulus works.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np
import torch
from torch import Tensor

from ..acquisition import Acquisition, next_fast_len
from ..rheology import RheologyModel, get_model

__all__ = ["two_layer_velocity", "LAYERED_NODES"]

#: Gauss-Legendre nodes of the propagating and the evanescent parts of the k_y integral
LAYERED_NODES = (24, 16)
#: decay exp(-EVANESCENT_DECAY) at the interface where the evanescent nodes end
EVANESCENT_DECAY = 40.0
#: lines from this many push_sigma on: there each plane wave has left the whole Gaussian push
PUSH_CLEARANCE = 4.0
#: the spectrum's bins above the last where its bound is this share of its peak are zero
BAND_FLOOR = 1e-10
#: wrap-around damping of the complex frequency grid over one period, and the period / record
WRAP_DAMPING, PERIOD_FACTOR = 1e4, 2.0


def _as_batch(params: Mapping[str, Tensor | float], names: tuple[str, ...], dtype) -> dict[str, Tensor]:
    missing = [n for n in names if n not in params]
    if missing:
        raise KeyError(f"parameters {missing} missing; the model needs {list(names)}")
    return {n: torch.as_tensor(params[n], dtype=dtype).reshape(-1) for n in names}


def _band(near_m: Tensor, far_m: Tensor, omega: Tensor, x: Tensor, d: Tensor, acq: Acquisition) -> int:
    """The frequency bins that carry the field: up to the last one where a bound on every line's
    spectrum (the push's spectrum, attenuated along the least damping path to the nearest line) is
    above :data:`BAND_FLOOR` of its peak. ``near_m``, ``far_m``: the two moduli [B, nf] on ``omega``."""
    with torch.no_grad():
        rho = acq.density
        near_m, far_m = near_m.detach(), far_m.detach()
        im1 = (omega * torch.sqrt(rho / near_m)).imag  # <= 0: the decay per metre
        im2 = (omega * torch.sqrt(rho / far_m)).imag
        x0, dd = float(x.min()), float(d.min())
        loss = im1 * min(x0, dd) + torch.maximum(im1, im2) * max(0.0, x0 - dd)
        push = (1 - torch.exp(-1j * omega * acq.push_duration)).abs() / near_m.abs()
        push = push * torch.exp(-(acq.push_sigma**2) * (rho * omega**2 / near_m).real / 2)
        bound = (push * torch.exp(loss)).amax(0)
        keep = torch.nonzero(bound >= BAND_FLOOR * bound.max()).flatten()
    return int(keep.max()) + 1 if keep.numel() else omega.numel()


def _kx(k2: Tensor, ky: Tensor) -> Tensor:
    """sqrt(k^2 - ky^2) on the branch Im <= 0 (outgoing or decaying for e^{+i omega t})."""
    q = torch.sqrt(k2 - ky * ky)
    return torch.where(q.imag > 0, -q, q)


def two_layer_velocity(
    model: str | RheologyModel,
    far: Mapping[str, Tensor | float],
    near: Mapping[str, Tensor | float],
    interface: Tensor | float,
    acquisition: Acquisition,
    nodes: tuple[int, int] = LAYERED_NODES,
    lines: Tensor | None = None,
) -> Tensor:
    """Particle velocity v [B, nx, nt] of the 2D line push in two half-spaces.

    Parameters
    ----------
    model : str or RheologyModel
        Rheology of both half-spaces (any complex modulus).
    far, near : mapping of str to Tensor [B] or float
        The parameters of the half-space beyond the interface (x > d) and of the push's side.
    interface : Tensor [B] or float
        d, m: the interface's distance from the push axis (> 0).
    acquisition : Acquisition
        Lines, times, density and the push (``push_duration``, ``push_sigma``); a 2D push only.
    nodes : (int, int)
        Gauss-Legendre nodes of the propagating and the evanescent parts of the k_y integral.
    lines : Tensor [B, nx], optional
        Each row's own line positions, m, in place of ``acquisition.x`` (windows along one line).

    Returns
    -------
    Tensor [B, nx, nt], float64
        m/s for a unit peak push force density (N/m^3), as :func:`tpm_torch.simulate` (dims=2);
        differentiable in ``far``, ``near`` and ``interface``.
    """
    rheo = get_model(model) if isinstance(model, str) else model
    acq = acquisition
    if acq.push_sigma_z is not None:
        raise ValueError(
            f"two_layer_velocity models the 2D line push; got push_sigma_z = {acq.push_sigma_z:g} m (a finite push)"
        )
    dtype = torch.float64
    p_far, p_near = _as_batch(far, rheo.names, dtype), _as_batch(near, rheo.names, dtype)
    d = torch.as_tensor(interface, dtype=dtype).reshape(-1)
    if not bool(torch.isfinite(d).all()) or bool((d <= 0).any()):
        raise ValueError(f"interface must be a finite distance > 0 (m); got {d.tolist()}")
    x = torch.as_tensor(np.asarray(acq.x), dtype=dtype)[None] if lines is None else lines.to(dtype)
    if float(x.min()) < PUSH_CLEARANCE * acq.push_sigma:
        raise ValueError(
            f"two_layer_velocity needs lines beyond the push (x >= {PUSH_CLEARANCE:g} push_sigma = "
            f"{PUSH_CLEARANCE * acq.push_sigma * 1e3:g} mm, where each plane wave leaves the whole push); got x from "
            f"{float(x.min()) * 1e3:g} mm"
        )
    b = max([d.numel(), x.shape[0]] + [v.numel() for v in (*p_far.values(), *p_near.values())])
    x = x.expand(b, -1)
    t = np.asarray(acq.t)
    n, gamma, omega_all = frequency_grid(t)
    rho = acq.density

    def column(p: dict[str, Tensor]) -> dict[str, Tensor]:
        return {k: v.reshape(-1, 1) for k, v in p.items()}

    g1_all = rheo.complex_modulus(omega_all, column(p_near))
    g2_all = rheo.complex_modulus(omega_all, column(p_far))
    nf = _band(g1_all, g2_all, omega_all, x, d, acq)
    omega = omega_all[:nf]
    g1 = g1_all[:, :nf].expand(b, -1)  # [B, nf]
    g2 = g2_all[:, :nf].expand(b, -1)
    k1sq, k2sq = rho * omega**2 / g1, rho * omega**2 / g2
    # nodes: ky = |k1| sin(theta) on [0, pi/2], |k1| cosh(eta) on [0, eta_max]
    scale = torch.sqrt(k1sq.abs()).detach()  # [B, nf]
    d_col = d.reshape(-1, 1).expand(b, 1)
    th, wth = np.polynomial.legendre.leggauss(nodes[0])
    et, wet = np.polynomial.legendre.leggauss(nodes[1])
    th = torch.as_tensor((th + 1) * math.pi / 4, dtype=dtype)
    wth = torch.as_tensor(wth * math.pi / 4, dtype=dtype)
    et = torch.as_tensor((et + 1) / 2, dtype=dtype)
    wet = torch.as_tensor(wet / 2, dtype=dtype)
    eta_max = torch.asinh(EVANESCENT_DECAY / (scale * d_col.detach()))  # [B, nf]
    eta = et * eta_max[..., None]  # [B, nf, ne]
    ky = torch.cat([scale[..., None] * torch.sin(th), scale[..., None] * torch.cosh(eta)], -1)
    jac = torch.cat(
        [scale[..., None] * torch.cos(th) * wth, scale[..., None] * torch.sinh(eta) * wet * eta_max[..., None]], -1
    )  # [B, nf, nq]
    kx1, kx2 = _kx(k1sq[..., None], ky), _kx(k2sq[..., None], ky)
    z1, z2 = g1[..., None] * kx1, g2[..., None] * kx2
    trans = 2 * z1 / (z1 + z2)
    w = jac / kx1  # [B, nf, nq]
    dd = d_col[..., None].to(kx1.dtype)  # [B, 1, 1]
    beyond = x >= d_col  # [B, nx]
    xs = x.to(kx1.dtype)[:, :, None, None]  # [B, nx, 1, 1]
    # far lines: T exp(-i kx1 d - i kx2 (x - d)); near lines: exp(-i kx1 x) + R exp(-i kx1 (2d - x))
    parts = []
    if bool(beyond.any()):
        far_w = w * trans * torch.exp(-1j * kx1 * dd)
        parts.append(torch.einsum("bfq,bxfq->bxf", far_w, torch.exp(-1j * kx2[:, None] * (xs - dd[:, None]))))
    if not bool(beyond.all()):
        back = torch.exp(-1j * kx1[:, None] * (2 * dd[:, None] - xs))  # the reflected wave
        direct = torch.exp(-1j * kx1[:, None] * xs) + (trans - 1)[:, None] * back
        parts.append(torch.einsum("bfq,bxfq->bxf", w, direct))
    integral = parts[0] if len(parts) == 1 else torch.where(beyond[..., None], parts[0], parts[1])  # [B, nx, nf]
    sigma, duration = acq.push_sigma, acq.push_duration
    source = (1 - torch.exp(-1j * omega * duration)) / g1 * sigma**2 * torch.exp(-(sigma**2) * k1sq / 2)
    spectrum = -1j * source[:, None, :] * integral * torch.exp(1j * omega * float(t[0]))
    return record_from_spectrum(spectrum, n, gamma, t)


def frequency_grid(t: np.ndarray) -> tuple[int, float, Tensor]:
    """(n, gamma, omega - i gamma [n // 2 + 1]) for the times ``t``: a period of
    :data:`PERIOD_FACTOR` records (n samples) whose wrap-around the damping gamma (1/s) takes down
    by :data:`WRAP_DAMPING`."""
    nt, dt = t.size, float(t[1] - t[0])
    n = next_fast_len(int(math.ceil(PERIOD_FACTOR * nt)))
    gamma = math.log(WRAP_DAMPING) / (n * dt)
    return n, gamma, 2 * math.pi * torch.fft.rfftfreq(n, dt, dtype=torch.float64) - 1j * gamma


def record_from_spectrum(spectrum: Tensor, n: int, gamma: float, t: np.ndarray) -> Tensor:
    """The record [..., nt] at ``t`` of a spectrum [..., nf] on :func:`frequency_grid`'s first nf
    bins (those above are zero), the damping undone."""
    dt = float(t[1] - t[0])
    v = torch.fft.irfft(spectrum, n=n, dim=-1)[..., : t.size]
    undamp = torch.exp(gamma * torch.as_tensor(t - t[0], dtype=torch.float64))
    return v * undamp / dt
