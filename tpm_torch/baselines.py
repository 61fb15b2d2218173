"""Model-free competitors of TPM, giving storage and loss moduli G'(f), G''(f) in Pa.

All three work on the f-k transform of the same x-t data (same padding settings as TPM):

* ``phase_velocity``: for each f, the k of the 2D-FT peak (sub-bin parabola), c = 2 pi f / k; the
  moduli come from a Kelvin-Voigt (or spring-pot) fit of the dispersion c(f).
* ``amuse`` (Nenadic et al.): after the sqrt(r) diffraction correction, for each f the peak gives the
  phase velocity and the full width at half maximum of the k-profile the attenuation,
  FWHM = 2 sqrt(3) alpha for the Lorentzian magnitude profile of a decaying exponential;
  G* = rho omega^2 / (omega / c - i alpha)^2.
* ``fw2dft`` (Rouze et al.): after the sqrt(r) correction, for each f the magnitude of the windowed
  transform of A e^{-(alpha + i k0) r} over the measured samples is fitted to the measured k-profile
  (nonlinear least squares over k0, alpha, A), which accounts for the finite window.

``post_fit`` fits a rheology model to any G'(f), G''(f) by relative least squares (the paper's
Fig. 7 procedure).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from scipy.optimize import least_squares

from .acquisition import Acquisition
from .peaks import check_data, peak_bins, refined_argmax, tapered
from .rheology import get_model

__all__ = ["Moduli", "phase_velocity", "amuse", "fw2dft", "post_fit", "tpm_moduli", "moduli"]


@dataclass
class Moduli:
    """G'(f) and G''(f) (Pa) at frequencies f (Hz); ``extra`` holds method-specific curves."""

    method: str
    f: np.ndarray
    storage: np.ndarray
    loss: np.ndarray
    extra: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        out = {
            "method": self.method,
            "f": self.f.tolist(),
            "storage": _nan_list(self.storage),
            "loss": _nan_list(self.loss),
        }
        for k, v in self.extra.items():
            out[k] = _nan_list(v) if isinstance(v, np.ndarray) else v
        return out


def _nan_list(a) -> list:
    return [None if not np.isfinite(x) else float(x) for x in np.asarray(a, dtype=float)]


def _k_profiles(v, acq: Acquisition, f_range, sqrt_r: bool):
    """|V(k, f)| for the f bins in f_range: (f [Nf], k [nk], mag [Nf, nk]) as numpy float64.

    The acquisition's padding and taper apply as for the twin peaks; the taper comes after the
    sqrt(r) correction, as it would on any measured line.
    """
    v = check_data(torch.as_tensor(np.asarray(v, dtype=float)), acq).reshape(acq.nx, acq.nt)
    if sqrt_r:
        v = v * torch.as_tensor(np.sqrt(acq.x_array()))[:, None]
    v = tapered(v, acq).numpy()
    nfx, nft = acq.fft_shape
    f_idx, _, df, dk = peak_bins(acq, tuple(map(float, f_range)), (0.0, acq.k_nyquist))
    spec_t = np.fft.rfft(v, n=nft, axis=1)[:, f_idx]  # [nx, Nf]
    spec = np.fft.ifft(spec_t, n=nfx, axis=0)[: nfx // 2 + 1] * nfx  # e^{+ikx}: outward quadrant
    return f_idx * df, np.arange(nfx // 2 + 1) * dk, np.abs(spec).T


def _peak(mag: np.ndarray) -> np.ndarray:
    """Sub-bin argmax over bins >= 1 for each row, in bin units: the twin-peak refinement itself."""
    return refined_argmax(torch.as_tensor(mag), lo=1).numpy()


def _kv_from_speed(f: np.ndarray, c: np.ndarray, rho: float) -> tuple[float, float]:
    """Least-squares Kelvin-Voigt (G0, tau) from a phase-velocity dispersion curve."""
    w = 2 * np.pi * f
    ok = np.isfinite(c) & (c > 0)

    def speed(p):
        g0, eta = np.exp(p[0]), np.exp(p[1]) * np.exp(p[0])
        m = np.sqrt(g0**2 + (w[ok] * eta) ** 2)
        return np.sqrt(2 * m**2 / (rho * (g0 + m)))

    g_start = rho * np.median(c[ok]) ** 2
    res = least_squares(
        lambda p: speed(p) / c[ok] - 1,
        x0=[np.log(g_start), np.log(3e-4)],
        bounds=([np.log(1.0), np.log(1e-7)], [np.log(1e7), np.log(1e-1)]),
    )
    return float(np.exp(res.x[0])), float(np.exp(res.x[1]))


def phase_velocity(v, acq: Acquisition, f_range: Sequence[float]) -> Moduli:
    """Phase velocity from the 2D-FT k(f) peak; moduli from a Kelvin-Voigt fit of the dispersion."""
    f, k, mag = _k_profiles(v, acq, f_range, sqrt_r=False)
    kp = _peak(mag) * (k[1] - k[0])
    c = 2 * np.pi * f / kp
    g0, tau = _kv_from_speed(f, c, acq.density)
    w = 2 * np.pi * f
    return Moduli(
        "phase-velocity",
        f,
        np.full_like(f, g0),
        g0 * w * tau,
        {"phase_velocity": c, "dispersion_fit": {"model": "kv", "G0": g0, "tau": tau}},
    )


def _moduli_from_wave(f, c, alpha, rho):
    w = 2 * np.pi * f
    ks = w / c - 1j * alpha
    g = rho * w**2 / ks**2
    return g.real, g.imag


def _fwhm(mag: np.ndarray, peak_bin: np.ndarray) -> np.ndarray:
    """Full width at half maximum (bins) around each row's peak, by linear interpolation."""
    out = np.full(mag.shape[0], np.nan)
    for r in range(mag.shape[0]):
        row = mag[r]
        i = int(round(peak_bin[r]))
        half = 0.5 * row[i]
        left = np.nonzero(row[:i] < half)[0]
        right = np.nonzero(row[i:] < half)[0]
        if left.size == 0 or right.size == 0:
            continue
        a = left[-1]
        xl = a + (half - row[a]) / (row[a + 1] - row[a])
        b = i + right[0]
        xr = b - 1 + (row[b - 1] - half) / (row[b - 1] - row[b])
        out[r] = xr - xl
    return out


def amuse(v, acq: Acquisition, f_range: Sequence[float]) -> Moduli:
    """AMUSE: phase velocity from the peak, attenuation from the FWHM (sqrt(r)-corrected data)."""
    f, k, mag = _k_profiles(v, acq, f_range, sqrt_r=True)
    dk = k[1] - k[0]
    pb = _peak(mag)
    c = 2 * np.pi * f / (pb * dk)
    alpha = _fwhm(mag, pb) * dk / (2 * math.sqrt(3))
    gs, gl = _moduli_from_wave(f, c, alpha, acq.density)
    return Moduli("amuse", f, gs, gl, {"phase_velocity": c, "attenuation": alpha})


def fw2dft(v, acq: Acquisition, f_range: Sequence[float]) -> Moduli:
    """fw2DFT: fit the finite-window transform of a decaying exponential to each k-profile."""
    f, k, mag = _k_profiles(v, acq, f_range, sqrt_r=True)
    x = acq.x_array()
    dk = k[1] - k[0]
    pb = _peak(mag)
    fwhm = _fwhm(mag, pb)
    c_out, a_out = np.full(f.size, np.nan), np.full(f.size, np.nan)
    phase = np.exp(1j * np.outer(k, x))  # [nk, nx]
    for r in range(f.size):
        prof = mag[r]
        scale = prof.max()
        if not scale > 0:
            continue
        k0_start = pb[r] * dk
        a_start = max(np.nan_to_num(fwhm[r], nan=4.0) * dk / (2 * math.sqrt(3)), 1.0)

        # the profile up to three times the peak wavenumber carries the peak and its skirts
        sel = slice(0, min(k.size, int(3 * pb[r]) + 8))

        def model(p, ph=phase[sel]):
            k0, alpha, amp = p
            return amp * np.abs(ph @ np.exp(-(alpha + 1j * k0) * x))

        def resid(p, prof=prof[sel], scale=scale, model=model):
            return (model(p) - prof) / scale

        amp0 = scale / max(np.abs(phase[int(round(pb[r]))] @ np.exp(-(a_start + 1j * k0_start) * x)), 1e-300)
        try:
            sol = least_squares(
                resid,
                x0=[k0_start, a_start, amp0],
                bounds=([0.2 * k0_start, 0.0, 0.0], [5 * k0_start, 20 * k0_start + 100, np.inf]),
                x_scale=[k0_start, a_start, amp0],
            )
        except ValueError:
            continue
        c_out[r] = 2 * np.pi * f[r] / sol.x[0]
        a_out[r] = sol.x[1]
    gs, gl = _moduli_from_wave(f, c_out, a_out, acq.density)
    return Moduli("fw2dft", f, gs, gl, {"phase_velocity": c_out, "attenuation": a_out})


def post_fit(mod: Moduli, model: str = "kv") -> dict[str, float]:
    """Relative least-squares fit of a rheology model to model-free G'(f), G''(f)."""
    mdl = get_model(model)
    ok = np.isfinite(mod.storage) & np.isfinite(mod.loss) & (mod.storage > 0)
    if ok.sum() < len(mdl.parameters):
        raise ValueError(f"post_fit needs at least {len(mdl.parameters)} finite moduli; got {int(ok.sum())}")
    w = torch.as_tensor(2 * np.pi * mod.f[ok])
    meas = mod.storage[ok] + 1j * mod.loss[ok]
    names = mdl.names
    b = mdl.bounds()

    def to_params(p):
        out = {}
        for val, prm in zip(p, mdl.parameters):
            out[prm.name] = torch.tensor(math.exp(val) if prm.log else val, dtype=torch.float64)
        return out

    def resid(p):
        g = mdl.complex_modulus(w, to_params(p)).numpy()
        r = (g - meas) / np.abs(meas)
        return np.concatenate([r.real, r.imag])

    g_mag = float(np.median(np.abs(meas)))
    x0, lo, hi = [], [], []
    for prm in mdl.parameters:
        lo_b, hi_b = b[prm.name]
        start = {"G0": g_mag, "Ginf": 0.5 * g_mag, "tau": 3e-4, "alpha": 0.3, "beta": 500.0}.get(prm.name, 1.0)
        start = min(max(start, lo_b * 1.01), hi_b * 0.99)
        x0.append(math.log(start) if prm.log else start)
        lo.append(math.log(lo_b) if prm.log else lo_b)
        hi.append(math.log(hi_b) if prm.log else hi_b)
    sol = least_squares(resid, x0=x0, bounds=(lo, hi))
    return {n: float(v) for n, v in zip(names, (to_params(sol.x)[n].item() for n in names))}


def tpm_moduli(result, f: np.ndarray) -> Moduli:
    """G'(f), G''(f) of a TPM fit (a :class:`tpm_torch.FitResult`)."""
    mdl = get_model(result.model)
    g = mdl.complex_modulus(
        torch.as_tensor(2 * np.pi * np.asarray(f, dtype=float)),
        {k: torch.tensor(v, dtype=torch.float64) for k, v in result.params.items()},
    ).numpy()
    return Moduli("tpm", np.asarray(f, dtype=float), g.real, g.imag, {"params": result.params, "model": result.model})


def moduli(
    method: str,
    v,
    acq: Acquisition,
    f_range: Sequence[float],
    k_range: Sequence[float] | None = None,
    model: str = "kv",
    dims: int = 2,
) -> Moduli:
    """Dispatch by name: ``tpm``, ``amuse``, ``fw2dft`` or ``phase-velocity``."""
    method = method.lower()
    if method == "tpm":
        from .fitting import SPECTRUM_FIELDS, fit
        from .io import SWEData

        if k_range is None:
            raise ValueError("method 'tpm' needs k_range")
        data = SWEData(np.asarray(v), acq.x_array(), acq.t_array())
        spectrum = {k: getattr(acq, k) for k in SPECTRUM_FIELDS}
        res = fit(
            data,
            model,
            f_range,
            k_range,
            push_duration=acq.push_duration,
            push_sigma=acq.push_sigma,
            push_sigma_z=acq.push_sigma_z,
            dims=dims,
            density=acq.density,
            uncertainty="none",
            **spectrum,
        )
        f_idx, _, df, _ = peak_bins(acq, tuple(map(float, f_range)), tuple(map(float, k_range)))
        return tpm_moduli(res, f_idx * df)
    table = {"amuse": amuse, "fw2dft": fw2dft, "phase-velocity": phase_velocity, "phase_velocity": phase_velocity}
    if method not in table:
        raise ValueError(f"unknown method {method!r}; use tpm, amuse, fw2dft or phase-velocity")
    return table[method](v, acq, f_range)
