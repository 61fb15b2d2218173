"""The f-k spectrum of x-t data and its twin peaks f(k) and k(f).

Conventions: the spectrum is V(k, f) = dx dt sum_x sum_t v(x, t) exp(-i 2 pi f t + i k x), so an
outward wave cos(omega t - k x) (x > 0) peaks at f > 0, k > 0: the "outward-wave quadrant". Both axes
are zero-padded to ``Acquisition.fft_shape``; no sqrt(r) modulation is applied.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch
from scipy.signal import windows
from torch import Tensor

from .acquisition import Acquisition

__all__ = [
    "TwinPeaks",
    "fk_spectrum",
    "twin_peaks",
    "check_data",
    "check_range",
    "peak_bins",
    "refined_argmax",
    "outward_fraction",
    "tapered",
]


@dataclass
class TwinPeaks:
    """Twin peaks of one or a batch of acquisitions.

    Attributes
    ----------
    k : Tensor [Nk]
        Wavenumbers (rad/m) at which f(k) is taken (the FFT bins inside ``k_range``).
    f_of_k : Tensor [..., Nk]
        Frequency (Hz) of max |V| over all positive f, for each k.
    f : Tensor [Nf]
        Frequencies (Hz) at which k(f) is taken (the FFT bins inside ``f_range``).
    k_of_f : Tensor [..., Nf]
        Wavenumber (rad/m) of max |V| over all positive k, for each f.
    """

    k: Tensor
    f_of_k: Tensor
    f: Tensor
    k_of_f: Tensor

    def __getitem__(self, idx) -> TwinPeaks:
        return TwinPeaks(self.k, self.f_of_k[idx], self.f, self.k_of_f[idx])

    @property
    def batch_shape(self) -> torch.Size:
        return self.f_of_k.shape[:-1]

    def detach(self) -> TwinPeaks:
        return TwinPeaks(self.k, self.f_of_k.detach(), self.f, self.k_of_f.detach())

    def to(self, *args, **kwargs) -> TwinPeaks:
        return TwinPeaks(*(getattr(self, n).to(*args, **kwargs) for n in ("k", "f_of_k", "f", "k_of_f")))

    def as_dict(self) -> dict[str, list]:
        """JSON-friendly copy (lists, SI units)."""
        return {n: getattr(self, n).detach().cpu().tolist() for n in ("k", "f_of_k", "f", "k_of_f")}


def check_data(v: Tensor, acq: Acquisition, name: str = "v") -> Tensor:
    """Validate x-t data against the acquisition: shape [..., nx, nt], real, finite."""
    if not isinstance(v, Tensor):
        v = torch.as_tensor(np.asarray(v))
    if v.is_complex() or not v.is_floating_point():
        raise ValueError(f"{name} must be a real floating-point tensor; got dtype {v.dtype}")
    if v.ndim < 2 or tuple(v.shape[-2:]) != (acq.nx, acq.nt):
        raise ValueError(
            f"{name} must have shape [..., nx, nt] = [..., {acq.nx}, {acq.nt}] to match the acquisition; "
            f"got {tuple(v.shape)}"
        )
    if not torch.all(torch.isfinite(v.detach())):
        n_bad = int((~torch.isfinite(v.detach())).sum())
        raise ValueError(f"{name} contains {n_bad} NaN or inf values")
    return v


def check_range(rng: Sequence[float], name: str, unit: str, nyquist: float) -> tuple[float, float]:
    """Validate a (min, max) range against the grid's Nyquist limit."""
    try:
        lo, hi = (float(r) for r in rng)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a pair (min, max) in {unit}; got {rng!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} must be finite; got ({lo}, {hi}) {unit}")
    if lo < 0:
        raise ValueError(f"{name} lower limit must be >= 0 {unit}; got {lo:g}")
    if not hi > lo:
        raise ValueError(f"{name} must satisfy min < max; got ({lo:g}, {hi:g}) {unit}")
    if hi > nyquist * (1 + 1e-9):
        raise ValueError(
            f"{name} upper limit {hi:g} {unit} exceeds the grid's Nyquist limit {nyquist:.6g} {unit}; "
            "lower it or sample more finely"
        )
    return lo, hi


@lru_cache(maxsize=64)
def peak_bins(acq: Acquisition, f_range: tuple[float, float], k_range: tuple[float, float]):
    """FFT bin indices inside the ranges: (f_idx [Nf], k_idx [Nk], df Hz, dk rad/m)."""
    nfx, nft = acq.fft_shape
    df = 1.0 / (nft * acq.dt)
    dk = 2 * math.pi / (nfx * acq.dx)
    flo, fhi = check_range(f_range, "f_range", "Hz", acq.f_nyquist)
    klo, khi = check_range(k_range, "k_range", "rad/m", acq.k_nyquist)
    f_idx = np.arange(max(1, math.ceil(flo / df - 1e-9)), math.floor(fhi / df + 1e-9) + 1)
    f_idx = f_idx[f_idx <= nft // 2]
    k_idx = np.arange(max(1, math.ceil(klo / dk - 1e-9)), math.floor(khi / dk + 1e-9) + 1)
    k_idx = k_idx[k_idx <= nfx // 2]
    if f_idx.size == 0:
        raise ValueError(f"f_range {f_range} Hz holds no frequency bin (bin spacing {df:.4g} Hz); widen it")
    if k_idx.size == 0:
        raise ValueError(f"k_range {k_range} rad/m holds no wavenumber bin (bin spacing {dk:.4g} rad/m); widen it")
    return f_idx, k_idx, df, dk


@lru_cache(maxsize=32)
def _taper(acq: Acquisition) -> tuple[np.ndarray, np.ndarray] | None:
    if acq.taper is None:
        return None
    if acq.taper == "hann":
        return windows.hann(acq.nx, sym=True), windows.hann(acq.nt, sym=True)
    return windows.tukey(acq.nx, 0.25), windows.tukey(acq.nt, 0.25)


def tapered(v: Tensor, acq: Acquisition) -> Tensor:
    """v [..., nx, nt] times the acquisition's taper along x and t (unchanged without a taper)."""
    w = _taper(acq)
    if w is None:
        return v
    wx = torch.as_tensor(w[0], dtype=v.dtype, device=v.device)
    wt = torch.as_tensor(w[1], dtype=v.dtype, device=v.device)
    return v * wx[:, None] * wt[None, :]


def fk_spectrum(v: Tensor, acq: Acquisition) -> tuple[Tensor, Tensor, Tensor]:
    """|V(k, f)| on the outward-wave quadrant.

    Parameters
    ----------
    v : Tensor [..., nx, nt]
        Particle velocity, m/s.
    acq : Acquisition

    Returns
    -------
    f : Tensor [nfft_t // 2 + 1], Hz
    k : Tensor [nfft_x // 2 + 1], rad/m
    magnitude : Tensor [..., nk, nf]
        |V| in m^2 (m/s times m times s).
    """
    v = check_data(v, acq)
    nfx, nft = acq.fft_shape
    spec_t = torch.fft.rfft(tapered(v, acq), n=nft, dim=-1)
    spec = torch.fft.ifft(spec_t, n=nfx, dim=-2)[..., : nfx // 2 + 1, :] * (nfx * acq.dx * acq.dt)
    f = torch.arange(nft // 2 + 1, dtype=v.dtype, device=v.device) / (nft * acq.dt)
    k = torch.arange(nfx // 2 + 1, dtype=v.dtype, device=v.device) * (2 * math.pi / (nfx * acq.dx))
    return f, k, spec.abs()


def _smooth(mag: Tensor, width_bins: float) -> Tensor:
    """Gaussian smoothing (std ``width_bins``) along the last axis, edges reflected."""
    if width_bins <= 0:
        return mag
    half = int(math.ceil(3 * width_bins))
    xs = torch.arange(-half, half + 1, dtype=mag.dtype, device=mag.device)
    w = torch.exp(-0.5 * (xs / width_bins) ** 2)
    w = (w / w.sum()).view(1, 1, -1)
    shape = mag.shape
    flat = mag.reshape(-1, 1, shape[-1])
    pad = min(half, shape[-1] - 1)
    flat = torch.nn.functional.pad(flat, (pad, pad), mode="reflect")
    if pad < half:
        w = w[..., half - pad : half + pad + 1]
        w = w / w.sum()
    return torch.nn.functional.conv1d(flat, w).reshape(shape)


def refined_argmax(mag: Tensor, lo: int) -> Tensor:
    """Sub-bin position (in bins) of the maximum along the last axis, searched over indices >= lo.

    A 3-point parabola through the maximum and its neighbours gives an offset in [-0.5, 0.5]
    that moves continuously with the data (no refinement at the array's upper end).
    """
    n = mag.shape[-1]
    idx = torch.argmax(mag[..., lo:], dim=-1) + lo
    prev = torch.gather(mag, -1, (idx - 1).clamp_min(0)[..., None])[..., 0]
    cur = torch.gather(mag, -1, idx[..., None])[..., 0]
    nxt = torch.gather(mag, -1, (idx + 1).clamp_max(n - 1)[..., None])[..., 0]
    denom = prev - 2 * cur + nxt
    ok = (denom < 0) & (idx < n - 1) & (idx > 0)
    safe = torch.where(ok, denom, torch.full_like(denom, -1.0))
    delta = torch.where(ok, 0.5 * (prev - nxt) / safe, torch.zeros_like(denom)).clamp(-0.5, 0.5)
    return idx.to(mag.dtype) + delta


def twin_peaks(
    v: Tensor,
    acquisition: Acquisition,
    f_range: Sequence[float],
    k_range: Sequence[float],
) -> TwinPeaks:
    """Twin peaks of x-t data (measured or simulated alike).

    Parameters
    ----------
    v : Tensor [..., nx, nt]
        Particle velocity (any scale).
    acquisition : Acquisition
        Grid and spectrum settings (padding, taper).
    f_range : (float, float)
        Frequencies (Hz) at which k(f) is taken.
    k_range : (float, float)
        Wavenumbers (rad/m) at which f(k) is taken.

    Returns
    -------
    TwinPeaks
        ``f_of_k`` [..., Nk] is the argmax over all positive f (Hz) for each k bin in ``k_range``;
        ``k_of_f`` [..., Nf] the argmax over all positive k (rad/m) for each f bin in ``f_range``;
        both refined below the bin spacing by a 3-point parabola on |V|. With
        ``acquisition.peak_smoothing`` > 0, |V| is first smoothed along the search axis.
    """
    acq = acquisition
    v = check_data(v, acq)
    f_idx, k_idx, df, dk = peak_bins(acq, tuple(float(r) for r in f_range), tuple(float(r) for r in k_range))
    nfx, nft = acq.fft_shape
    ar, ai, cr, ci = _dft_matrices(acq, tuple(int(i) for i in k_idx), tuple(int(i) for i in f_idx), v.dtype, v.device)
    # peaks do not depend on the scale of v: unit peak magnitude keeps any input away from
    # overflow and subnormals (the scale is a constant for autograd)
    vt = tapered(v / _scale(v), acq)
    # f(k): spatial DFT at the few k bins inside k_range, then a padded FFT over every frequency
    rows = torch.fft.fft(torch.complex(torch.matmul(ar, vt), torch.matmul(ai, vt)), n=nft, dim=-1)
    sm = acq.peak_smoothing
    f_of_k = refined_argmax(_smooth(rows[..., : nft // 2 + 1].abs(), sm * nft / acq.nt), lo=1) * df
    # k(f): temporal DFT at the few f bins inside f_range, then a padded FFT over every wavenumber
    cols = torch.complex(torch.matmul(vt, cr), torch.matmul(vt, ci)).transpose(-1, -2)  # [..., Nf, nx]
    cols = torch.fft.ifft(cols, n=nfx, dim=-1)
    k_of_f = refined_argmax(_smooth(cols[..., : nfx // 2 + 1].abs(), sm * nfx / acq.nx), lo=1) * dk
    k_axis = torch.as_tensor(k_idx * dk, dtype=v.dtype, device=v.device)
    f_axis = torch.as_tensor(f_idx * df, dtype=v.dtype, device=v.device)
    return TwinPeaks(k=k_axis, f_of_k=f_of_k, f=f_axis, k_of_f=k_of_f)


def _scale(v: Tensor) -> Tensor:
    """max |v| per acquisition [..., 1, 1] (1 where v is zero), detached."""
    m = v.detach().abs().amax(dim=(-2, -1), keepdim=True)
    return torch.where(m > 0, m, torch.ones_like(m))


@lru_cache(maxsize=64)
def _dft_matrices(acq: Acquisition, k_idx: tuple[int, ...], f_idx: tuple[int, ...], dtype, device):
    """Real and imaginary parts of exp(+i k x) [Nk, nx] and exp(-i 2 pi f t) [nt, Nf] (bin units)."""
    nfx, nft = acq.fft_shape
    px = 2 * np.pi * np.outer(np.asarray(k_idx), np.arange(acq.nx)) / nfx
    pt = 2 * np.pi * np.outer(np.arange(acq.nt), np.asarray(f_idx)) / nft
    mats = (np.cos(px), np.sin(px), np.cos(pt), -np.sin(pt))
    # cached tensors must stay usable by autograd even when first built under inference_mode
    with torch.inference_mode(False):
        return tuple(torch.as_tensor(m, dtype=dtype, device=device) for m in mats)


def outward_fraction(v: Tensor, acquisition: Acquisition, f_range: Sequence[float]) -> Tensor:
    """Share of the spectral energy at the frequencies of ``f_range`` that travels away from the push.

    sum |V(k, f)|^2 over k > 0 divided by the sum over k != 0, for the FFT frequency bins inside
    ``f_range``. An outward wave gives values near 1, noise about 0.5, and data mirrored the wrong
    way (or x counted towards the push) values near 0.

    Returns
    -------
    Tensor [...]
    """
    acq = acquisition
    v = check_data(v, acq)
    nfx, nft = acq.fft_shape
    lo, hi = check_range(f_range, "f_range", "Hz", acq.f_nyquist)
    df = 1.0 / (nft * acq.dt)
    f_idx = np.arange(max(1, math.ceil(lo / df - 1e-9)), min(nft // 2, math.floor(hi / df + 1e-9)) + 1)
    if f_idx.size == 0:
        f_idx = np.array([max(1, min(nft // 2, round(0.5 * (lo + hi) / df)))])
    spec_t = torch.fft.rfft(tapered(v / _scale(v), acq), n=nft, dim=-1)[..., torch.as_tensor(f_idx, device=v.device)]
    power = torch.fft.ifft(spec_t, n=nfx, dim=-2).abs().square().sum(-1)  # [..., nfx], e^{+ikx}
    half = nfx // 2
    outward = power[..., 1:half].sum(-1)
    inward = power[..., half + 1 :].sum(-1)
    return outward / (outward + inward).clamp_min(torch.finfo(power.dtype).tiny)
