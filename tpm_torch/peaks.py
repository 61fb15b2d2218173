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

from ._batching import in_chunks
from .acquisition import Acquisition
from .smoothing import smooth_lines, smooth_taps

__all__ = [
    "TwinPeaks",
    "fk_spectrum",
    "twin_peaks",
    "check_data",
    "check_range",
    "peak_bins",
    "refined_argmax",
    "outward_fraction",
    "outward_fractions",
    "tapered",
    "CrossPlan",
    "cross_plan",
    "cross_plan_bins",
    "measured_lines",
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

    def reshape(self, batch_shape) -> TwinPeaks:
        """The same peaks with the batch dimensions ``batch_shape``."""
        return TwinPeaks(self.k, self.f_of_k.reshape(*batch_shape, -1), self.f, self.k_of_f.reshape(*batch_shape, -1))

    def to(self, *args, **kwargs) -> TwinPeaks:
        return TwinPeaks(*(getattr(self, n).to(*args, **kwargs) for n in ("k", "f_of_k", "f", "k_of_f")))

    def as_dict(self) -> dict[str, list]:
        """JSON-friendly copy (lists, SI units)."""
        return {n: getattr(self, n).detach().cpu().tolist() for n in ("k", "f_of_k", "f", "k_of_f")}


def check_data(v: Tensor, acq: Acquisition, name: str = "v", finite: bool = True) -> Tensor:
    """Validate x-t data against the acquisition: shape [..., nx, nt], real and (unless ``finite``
    is False, for callers that check it on the way, as :func:`measured_lines` does) finite."""
    if not isinstance(v, Tensor):
        v = torch.as_tensor(np.asarray(v))
    if v.is_complex() or not v.is_floating_point():
        raise ValueError(f"{name} must be a real floating-point tensor; got dtype {v.dtype}")
    if v.ndim < 2 or tuple(v.shape[-2:]) != (acq.nx, acq.nt):
        raise ValueError(
            f"{name} must have shape [..., nx, nt] = [..., {acq.nx}, {acq.nt}] to match the acquisition; "
            f"got {tuple(v.shape)}"
        )
    # a sum is NaN or inf when any value is (one cheap pass); only then count them
    if finite and not bool(torch.isfinite(v.detach().sum())):
        _raise_if_not_finite(v, name)
    return v


def _raise_if_not_finite(v: Tensor, name: str) -> None:
    n_bad = int((~torch.isfinite(v.detach())).sum())
    if n_bad:
        raise ValueError(f"{name} contains {n_bad} NaN or inf values")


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
    f, k, spec = fk_transform(v, acq)
    return f, k, spec.abs()


def fk_transform(v: Tensor, acq: Acquisition, f_major: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """V(k, f) (complex, m^2) on the outward-wave quadrant: :func:`fk_spectrum` before the magnitude,
    [..., nk, nf], or with ``f_major`` its transpose [..., nf, nk] (contiguous; the spatial transform
    then runs along the last axis, which spares the copy a transform along x makes)."""
    v = check_data(v, acq)
    nfx, nft = acq.fft_shape
    spec_t = torch.fft.rfft(tapered(v, acq), n=nft, dim=-1)
    if f_major:
        spec = torch.fft.ifft(spec_t.transpose(-1, -2), n=nfx, dim=-1)[..., : nfx // 2 + 1]
    else:
        spec = torch.fft.ifft(spec_t, n=nfx, dim=-2)[..., : nfx // 2 + 1, :]
    spec = spec * (nfx * acq.dx * acq.dt)
    f = torch.arange(nft // 2 + 1, dtype=v.dtype, device=v.device) / (nft * acq.dt)
    k = torch.arange(nfx // 2 + 1, dtype=v.dtype, device=v.device) * (2 * math.pi / (nfx * acq.dx))
    return f, k, spec


def fk_power(v: Tensor, acq: Acquisition) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """|V(k, f)|^2 of :func:`fk_transform` with ``f_major`` ([..., nf, nk], m^4) as NumPy arrays,
    with f (Hz) and k (rad/m), for searches over the whole quadrant on the CPU: the temporal
    transform by ``scipy.fft`` (on as many workers as torch has threads), the spatial one at the
    k >= 0 bins alone as a product with the DFT matrix of the nx lines (the padded transform's other
    bins are not formed). Its values equal :func:`fk_transform`'s to rounding (~1e-15 relative)."""
    import scipy.fft

    v = check_data(v, acq)
    nfx, nft = acq.fft_shape
    x = tapered(v, acq).detach().cpu().numpy()
    spec_t = scipy.fft.rfft(x, n=nft, axis=-1, workers=max(1, torch.get_num_threads()))  # [..., nx, nf]
    lines = np.arange(acq.nx)
    dft = np.exp(2j * math.pi * np.outer(lines, np.arange(nfx // 2 + 1)) / nfx)  # e^{+i k x}, [nx, nk]
    rows = np.ascontiguousarray(np.swapaxes(spec_t, -1, -2))  # [..., nf, nx]
    spec = (rows.reshape(-1, acq.nx) @ dft).reshape(*rows.shape[:-1], dft.shape[1])  # one GEMM: [..., nf, nk]
    power = spec.real * spec.real
    power += spec.imag * spec.imag
    power *= (acq.dx * acq.dt) ** 2
    f = np.arange(nft // 2 + 1) / (nft * acq.dt)
    k = np.arange(nfx // 2 + 1) * (2 * math.pi / (nfx * acq.dx))
    return f, k, power


def refined_argmax(mag: Tensor, lo: int) -> Tensor:
    """Sub-bin position (in bins) of the maximum along the last axis, searched over indices >= lo.

    A 3-point parabola through the maximum and its neighbours gives an offset in [-0.5, 0.5]
    that moves continuously with the data (no refinement at the array's upper end).
    """
    return _refined(mag, lo, sqrt=False)[0]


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

    Only the cross-shaped part of the f-k plane that the two searches read is computed: the
    spatial DFT at the k bins of ``k_range`` followed by a padded FFT over time, and the temporal
    DFT at the f bins of ``f_range`` followed by a padded FFT over x. :meth:`tpm_torch.Simulator.twin_peaks`
    reaches the same two lines from the modal response without forming v.
    """
    acq = acquisition
    v = check_data(v, acq, finite=False)  # measured_lines checks finiteness on its scan of v
    plan = cross_plan(acq, f_range, k_range)
    return plan.peaks(*measured_lines(v, plan)).reshape(v.shape[:-2])


def measured_lines(v: Tensor, plan: CrossPlan) -> tuple[Tensor, Tensor]:
    """The two lines of partial transforms of x-t data v [..., nx, nt] for :meth:`CrossPlan.peaks`.

    Peaks do not depend on the scale of v; magnitudes whose squared transforms could overflow or
    reach subnormals are brought to a unit peak first (the scale is a constant for autograd).
    Raises ValueError when v holds NaN or inf (the scale, a max and a min, is then not finite).
    """
    acq = plan.acquisition
    ax, et, _, _ = plan.tensors(v.dtype, v.device)
    peak = _peak_abs(v)
    if not bool(torch.isfinite(peak).all()):  # a max or min is NaN or inf when any value is
        _raise_if_not_finite(v, "v")
    scale = _unit(peak)
    lo, hi = _SAFE_SCALE[v.dtype]
    if not bool(((scale >= lo) & (scale <= hi)).all()):
        v = v / scale
    vt = tapered(v, acq).reshape(-1, acq.nx, acq.nt)
    b = vt.shape[0]
    # f(k) lines: spatial DFT at the k bins, [2 Nk, nx] x [nx, nt] per sample (no transposed copy)
    rows = torch.matmul(plan.tensors_t(v.dtype, v.device), vt)  # [b, 2 Nk, nt]
    # k(f) lines: temporal DFT at the f bins, one GEMM over every (sample, position)
    cols = torch.mm(vt.reshape(b * acq.nx, acq.nt), et).view(b, acq.nx, -1).transpose(1, 2)
    return rows, cols


@dataclass(frozen=True, eq=False)
class CrossPlan:
    """The two lines of FFT bins the peak searches read, for one acquisition and pair of ranges.

    ``ax`` [nx, 2 Nk] holds exp(+i k x) at the k bins of ``k_range`` (real parts, then imaginary
    parts), ``et`` [nt, 2 Nf] exp(-i 2 pi f t) at the f bins of ``f_range``; ``wx`` [nx] and ``wt``
    [nt] are the taper (ones without one).
    """

    acquisition: Acquisition
    f_bins: np.ndarray
    k_bins: np.ndarray
    df: float
    dk: float
    ax: np.ndarray
    et: np.ndarray
    wx: np.ndarray
    wt: np.ndarray

    @property
    def n_k(self) -> int:
        return int(self.k_bins.size)

    @property
    def n_f(self) -> int:
        return int(self.f_bins.size)

    def tensors(self, dtype: torch.dtype, device) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """(ax, et, wx, wt) as tensors (cached per dtype and device)."""
        return _plan_tensors(self, dtype, torch.device(device) if device is not None else torch.device("cpu"))

    def tensors_t(self, dtype: torch.dtype, device) -> Tensor:
        """ax transposed, [2 Nk, nx], contiguous (cached)."""
        return _plan_tensor_t(self, dtype, torch.device(device) if device is not None else torch.device("cpu"))

    def peaks(self, rows: Tensor, cols: Tensor, levels: bool = False):
        """Twin peaks from the two lines of partial transforms.

        Parameters
        ----------
        rows : Tensor [B, 2 Nk, nt]
            sum_x exp(+i k x) v(x, t) (tapered v) at each k bin: real parts, then imaginary parts.
        cols : Tensor [B, 2 Nf, nx]
            sum_t exp(-i 2 pi f t) v(x, t) (tapered v) at each f bin, likewise.
        levels : bool
            Also return |V| at each peak: (peaks, level_f_of_k [B, Nk], level_k_of_f [B, Nf]).
        """
        acq = self.acquisition
        nfx, nft = acq.fft_shape
        nk, nf = self.n_k, self.n_f
        sm_f, sm_k = acq.smoothing

        def f_of_k(r: Tensor) -> tuple[Tensor, Tensor]:
            # FFT of the complex line re + i im at f >= 0 from one real FFT of both parts, which
            # are the contiguous rows of r: FFT(re) + i FFT(im), no complex copy of the line
            def search(r_: Tensor) -> tuple[Tensor, bool]:
                h = torch.fft.rfft(r_, n=nft, dim=-1)  # [b, 2 Nk, nft // 2 + 1]
                a, b = h[:, :nk], h[:, nk:]
                return _line_values(a.real - b.imag, a.imag + b.real, sm_f * nft / acq.nt)

            pos, top = _line_peak(search, r, nk, nft, -1, sm_f * nft / acq.nt)
            return pos * self.df, top

        def k_of_f(c: Tensor) -> tuple[Tensor, Tensor]:
            # inverse FFT (e^{+ikx}: the outward quadrant) of re + i im at k >= 0, without its 1/n
            # (levels on the scale of the f(k) lines): conj(FFT(re)) + i conj(FFT(im))
            def search(c_: Tensor) -> tuple[Tensor, bool]:
                h = torch.fft.rfft(c_, n=nfx, dim=-1)  # [b, 2 Nf, nfx // 2 + 1]
                a, b = h[:, :nf], h[:, nf:]
                return _line_values(a.real + b.imag, b.real - a.imag, sm_k * nfx / acq.nx)

            pos, top = _line_peak(search, c, nf, nfx, +1, sm_k * nfx / acq.nx)
            return pos * self.dk, top

        # a few samples at a time: the padded spectra stay in cache and their memory is reused
        out_f, lev_f = in_chunks(f_of_k, rows.shape[0], _PEAK_CHUNK // max(1, nk * nft), rows)
        out_k, lev_k = in_chunks(k_of_f, cols.shape[0], _PEAK_CHUNK // max(1, nf * nfx), cols)
        dtype, dev = rows.dtype, rows.device
        k_axis = torch.as_tensor(self.k_bins * self.dk, dtype=dtype, device=dev)
        f_axis = torch.as_tensor(self.f_bins * self.df, dtype=dtype, device=dev)
        peaks = TwinPeaks(k=k_axis, f_of_k=out_f, f=f_axis, k_of_f=out_k)
        return (peaks, lev_f, lev_k) if levels else peaks


_PEAK_CHUNK = 2**20  # complex spectrum elements per chunk


def _line_values(re: Tensor, im: Tensor, smoothing_bins: float) -> tuple[Tensor, bool]:
    """What the peak search of |re + i im| runs on along the last axis, and whether those values
    are squares: the smoothed magnitude, or without smoothing the squared magnitude (same maximum;
    only the three values the parabola needs are square-rooted)."""
    if smoothing_bins > 0:
        return smooth_lines(_magnitude(re, im), smoothing_bins), False
    return torch.addcmul(re * re, im, im), True


def _line_peak(search, r: Tensor, n_lines: int, n_fft: int, sign: int, smoothing_bins: float) -> tuple[Tensor, Tensor]:
    """Refined peak (bins >= 1) and its value of the lines ``r`` [b, 2 L, n] (real parts, then
    imaginary parts), whose spectra sum_t z(t) e^{sign i 2 pi m t / n_fft} ``search`` maps to the
    values of the search.

    The position depends on the data only through the values at the maximum and its two
    neighbours, and those (smoothed) values only through a few bins around it. With autograd the
    maximum is found without a graph and only those bins are evaluated again, by a direct DFT, so
    the backward pass is a few small products instead of the adjoint of every padded transform.
    """
    if not (torch.is_grad_enabled() and r.requires_grad):
        values, squared = search(r)
        return _refined(values, lo=1, sqrt=squared)
    with torch.no_grad():
        values, _ = search(r)
        idx = _argmax_from(values, 1)
    del values
    return _local_peak(r[:, :n_lines], r[:, n_lines:], idx, n_fft, sign, smoothing_bins)


def _local_peak(
    re: Tensor, im: Tensor, idx: Tensor, n_fft: int, sign: int, smoothing_bins: float
) -> tuple[Tensor, Tensor]:
    """The parabola of :func:`_refined` at the given maxima ``idx`` [b, L] of the lines
    re + i im [b, L, n], from their spectra at the bins it needs alone (see :func:`_line_peak`)."""
    n, nb = re.shape[-1], n_fft // 2 + 1
    weights, pad = smooth_taps(smoothing_bins, nb) if smoothing_bins > 0 else ((1.0,), 0)
    width = min(nb, 3 + 2 * pad)
    # a block of bins holding every bin the three (smoothed) values read, reflections included
    start = (idx - 1 - pad).clamp(0, nb - width)
    c_t, s_t = _block_dft(n, n_fft, sign, width, re.dtype, re.device)  # [n, width]
    t = torch.arange(n, device=re.device)
    # demodulate each line by its block's first bin: z e^{sign i 2 pi start t / n_fft}
    phase = ((start[..., None] * t) % n_fft).to(torch.float64) * (2 * math.pi / n_fft)  # exact below 2 pi
    cp, sp = torch.cos(phase).to(re.dtype), (sign * torch.sin(phase)).to(re.dtype)
    dr, di = re * cp - im * sp, re * sp + im * cp
    zr, zi = dr @ c_t - di @ s_t, dr @ s_t + di @ c_t  # [b, L, width]
    mag = _magnitude(zr, zi)
    taps = _around(idx, nb)[..., None] + torch.arange(-pad, pad + 1, device=re.device)  # [b, L, 3, taps]
    taps = torch.where(taps < 0, -taps, taps)
    taps = torch.where(taps > nb - 1, 2 * (nb - 1) - taps, taps)  # the reflection of smooth_lines
    rel = (taps - start[..., None, None]).flatten(-2)
    w = torch.tensor(weights, dtype=re.dtype, device=re.device)
    vals = (torch.gather(mag, -1, rel).unflatten(-1, (3, -1)) * w).sum(-1)
    prev, cur, nxt = vals.unbind(-1)
    return _parabola(idx, prev, cur, nxt, nb, re.dtype), cur


@lru_cache(maxsize=64)
def _block_dft(n: int, n_fft: int, sign: int, width: int, dtype, device) -> tuple[Tensor, Tensor]:
    """cos and sign * sin of 2 pi w t / n_fft for t < n, w < width: [n, width] each (cached)."""
    wt = np.outer(np.arange(n), np.arange(width)) % n_fft * (2 * np.pi / n_fft)
    with torch.inference_mode(False):
        return (
            torch.as_tensor(np.cos(wt), dtype=dtype, device=device),
            torch.as_tensor(sign * np.sin(wt), dtype=dtype, device=device),
        )


def _magnitude(re: Tensor, im: Tensor) -> Tensor:
    """sqrt(re^2 + im^2): several times faster than a complex abs on CPU. The squares are those
    the unsmoothed search uses (measured lines are brought to a safe scale first, see
    :func:`measured_lines`); the floor keeps the gradient finite at an exact zero."""
    return torch.addcmul(re * re, im, im).clamp_min(torch.finfo(re.dtype).tiny).sqrt()


def _refined(values: Tensor, lo: int, sqrt: bool) -> tuple[Tensor, Tensor]:
    """(refined argmax, value at the maximum) of ``values`` (or of their square roots) along the
    last axis, searched over indices >= lo; square roots are taken at three points only."""
    n = values.shape[-1]
    idx = _argmax_from(values, lo)
    pts = torch.gather(values, -1, _around(idx, n))
    prev, cur, nxt = (pts.clamp_min(0).sqrt() if sqrt else pts).unbind(-1)
    return _parabola(idx, prev, cur, nxt, n, values.dtype), cur


def _argmax_from(values: Tensor, lo: int) -> Tensor:
    """Index of the maximum along the last axis among indices >= lo."""
    return torch.argmax(values[..., lo:], dim=-1) + lo


def _around(idx: Tensor, n: int) -> Tensor:
    """The maximum and its two neighbours, clamped to [0, n - 1]: [..., 3]."""
    return torch.stack([(idx - 1).clamp_min(0), idx, (idx + 1).clamp_max(n - 1)], -1)


def _parabola(idx: Tensor, prev: Tensor, cur: Tensor, nxt: Tensor, n: int, dtype) -> Tensor:
    denom = prev - 2 * cur + nxt
    ok = (denom < 0) & (idx < n - 1) & (idx > 0)
    safe = torch.where(ok, denom, torch.full_like(denom, -1.0))
    delta = torch.where(ok, 0.5 * (prev - nxt) / safe, torch.zeros_like(denom)).clamp(-0.5, 0.5)
    return idx.to(dtype) + delta


@lru_cache(maxsize=64)
def _cross_plan(acq: Acquisition, f_range: tuple[float, float], k_range: tuple[float, float]) -> CrossPlan:
    f_idx, k_idx, _, _ = peak_bins(acq, f_range, k_range)
    return cross_plan_bins(acq, tuple(int(i) for i in f_idx), tuple(int(i) for i in k_idx))


@lru_cache(maxsize=256)
def cross_plan_bins(acq: Acquisition, f_bins: tuple[int, ...], k_bins: tuple[int, ...]) -> CrossPlan:
    """The :class:`CrossPlan` for explicit FFT bin indices (>= 1) of the padded f and k axes."""
    f_idx, k_idx = np.asarray(f_bins, dtype=np.int64), np.asarray(k_bins, dtype=np.int64)
    nfx, nft = acq.fft_shape
    df, dk = 1.0 / (nft * acq.dt), 2 * math.pi / (nfx * acq.dx)
    px = 2 * np.pi * np.outer(np.arange(acq.nx), k_idx) / nfx  # [nx, Nk]
    pt = 2 * np.pi * np.outer(np.arange(acq.nt), f_idx) / nft  # [nt, Nf]
    ax = np.concatenate([np.cos(px), np.sin(px)], 1)
    et = np.concatenate([np.cos(pt), -np.sin(pt)], 1)
    w = _taper(acq)
    wx, wt = (np.ones(acq.nx), np.ones(acq.nt)) if w is None else w
    return CrossPlan(acq, f_idx, k_idx, df, dk, ax, et, np.asarray(wx, float), np.asarray(wt, float))


def cross_plan(acq: Acquisition, f_range: Sequence[float], k_range: Sequence[float]) -> CrossPlan:
    """The :class:`CrossPlan` of ``acq`` for the two ranges (validated, cached)."""
    return _cross_plan(acq, tuple(float(r) for r in f_range), tuple(float(r) for r in k_range))


@lru_cache(maxsize=128)
def _plan_tensor_t(plan: CrossPlan, dtype, device):
    with torch.inference_mode(False):
        return torch.as_tensor(plan.ax.T.copy(), dtype=dtype, device=device)


@lru_cache(maxsize=128)
def _plan_tensors(plan: CrossPlan, dtype, device):
    # cached tensors must stay usable by autograd even when first built under inference_mode
    with torch.inference_mode(False):
        return tuple(torch.as_tensor(a, dtype=dtype, device=device) for a in (plan.ax, plan.et, plan.wx, plan.wt))


#: per dtype, the range of max|v| for which |V|^2 of the padded transforms stays normal and finite
_SAFE_SCALE = {torch.float32: (1e-12, 1e12), torch.float64: (1e-100, 1e100), torch.float16: (1e-2, 1e2)}


def _peak_abs(v: Tensor) -> Tensor:
    """max |v| per acquisition [..., 1, 1], detached (NaN or inf where v holds either)."""
    # min and max instead of abs().amax(): no temporary as large as v
    d = v.detach()
    return torch.maximum(d.amax(dim=(-2, -1), keepdim=True), -d.amin(dim=(-2, -1), keepdim=True))


def _unit(peak: Tensor) -> Tensor:
    """The scale that brings a peak to 1 (1 where v is zero)."""
    return torch.where(peak > 0, peak, torch.ones_like(peak))


def _scale(v: Tensor) -> Tensor:
    """max |v| per acquisition [..., 1, 1] (1 where v is zero), detached."""
    return _unit(_peak_abs(v))


def outward_fraction(v: Tensor, acquisition: Acquisition, f_range: Sequence[float]) -> Tensor:
    """Share of the spectral energy at the frequencies of ``f_range`` that travels away from the push.

    sum |V(k, f)|^2 over k > 0 divided by the sum over k != 0, for the FFT frequency bins inside
    ``f_range``. An outward wave gives values near 1, noise about 0.5, and data mirrored the wrong
    way (or x counted towards the push) values near 0.

    Returns
    -------
    Tensor [...]
    """
    v = check_data(v, acquisition)
    flat = v.reshape(-1, acquisition.nx, acquisition.nt)
    return _outward_fractions(flat, acquisition, [f_range] * flat.shape[0]).reshape(v.shape[:-2])


def outward_fractions(v: Tensor, acquisition: Acquisition, f_ranges: Sequence[Sequence[float]]) -> Tensor:
    """:func:`outward_fraction` of each acquisition of v [B, nx, nt] on its own ``f_ranges[b]``
    (one transform of the union of their frequency bins), [B]."""
    v = check_data(v, acquisition)
    if v.ndim != 3 or len(f_ranges) != v.shape[0]:
        raise ValueError(f"outward_fractions needs v [B, nx, nt] and B f ranges; got {tuple(v.shape)}, {len(f_ranges)}")
    return _outward_fractions(v, acquisition, f_ranges)


def _outward_fractions(v: Tensor, acq: Acquisition, f_ranges: Sequence[Sequence[float]]) -> Tensor:
    """:func:`outward_fractions` of checked data."""
    nfx, nft = acq.fft_shape
    df = 1.0 / (nft * acq.dt)
    own = []
    for rng in f_ranges:
        lo, hi = check_range(rng, "f_range", "Hz", acq.f_nyquist)
        f_idx = np.arange(max(1, math.ceil(lo / df - 1e-9)), min(nft // 2, math.floor(hi / df + 1e-9)) + 1)
        if f_idx.size == 0:
            f_idx = np.array([max(1, min(nft // 2, round(0.5 * (lo + hi) / df)))])
        own.append(f_idx)
    union = np.unique(np.concatenate(own))
    mask = torch.zeros(len(own), union.size, dtype=v.dtype, device=v.device)
    for b, f_idx in enumerate(own):
        mask[b, torch.as_tensor(np.searchsorted(union, f_idx), device=v.device)] = 1.0
    spec_t = torch.fft.rfft(tapered(v / _scale(v), acq), n=nft, dim=-1)[..., torch.as_tensor(union, device=v.device)]
    power = torch.fft.ifft(spec_t, n=nfx, dim=-2).abs().square()  # [B, nfx, U], e^{+ikx}
    half = nfx // 2
    outward = (power[:, 1:half].sum(1) * mask).sum(-1)
    inward = (power[:, half + 1 :].sum(1) * mask).sum(-1)
    return outward / (outward + inward).clamp_min(torch.finfo(power.dtype).tiny)
