"""The wavenumber quadrature of the radial sum and its acquisition-only kernel."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special

from ..acquisition import Acquisition

_SPECTRUM_CUTOFF = math.sqrt(2 * math.log(1e4))  # exp(-(k sigma)^2 / 2) = 1e-4


_IMAGE_SAFETY = 1.2


#: wavenumbers x time samples of one acquisition's modal field: 70x the paper grid's at 20 m/s, so that
#: batches of starts and problems stay within memory (a 0.15 mm push over 35 mm and 30 ms needs 2e6)
MAX_MODAL_ELEMENTS = 1e7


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


def _check_dims(acq: Acquisition, dims: int) -> None:
    if dims not in (2, 3):
        raise ValueError(f"dims must be 2 (line push) or 3 (finite push); got {dims!r}")
    if dims == 3 and acq.push_sigma_z is None:
        raise ValueError("dims=3 needs Acquisition.push_sigma_z (axial Gaussian std of the push, m)")
