"""Automatic matching ranges: the band where the twin peaks of the data are reliable.

The method paper leaves this to future work ("using the repeatability of peaks"). Each search line
(a frequency for k(f), a wavenumber for f(k)) is judged on |V| smoothed along the line by one
resolution cell (:data:`ASSESS_SMOOTHING`, for the judgement only; the fit uses its own
processing). A bin is *reliable* when

* it lies inside the limits the acquisition sets: at least one period of the window above 0
  (:data:`F_LO_PERIODS` / T for frequencies, :data:`K_LO_PERIODS` 2 pi / L for wavenumbers; two
  periods cost short windows most of their band: on the paper's ex vivo window, 208 Hz and
  2000 rad/m, above the whole band the paper matched), below 0.45 of the Nyquist frequency (and
  below 0.8 / push duration, the first null of the push spectrum is at 1 / duration), below 0.6 of
  the Nyquist wavenumber;
* the wave is strong there: |V| at the peak is at least :data:`MIN_RELATIVE_LEVEL` of the largest
  peak |V| of the admissible band (the -6 dB band of the peak curve: beyond it the ridge is broad
  and low, and noise moves its maximum), and at least :data:`MIN_PEAK_TO_BACKGROUND` times the
  median |V| of its own line;
* preferably, the line has a peak: its maximum (searched from bin 1) is above the bin before it
  and is not the last bin. Where the wavelength or the period exceeds the aperture or the
  window, |V| falls from zero along the line and its "peak" sits on bin 1 over a wide range of
  media, where only the noise moves it (a 6 ms window and a 0.94 m/s wave: the f(k) lines below
  about 1000 rad/m; four noisy grid-start fits with them in the range erred by 4.0 % in G0 and
  20.6 % in tau on average, 1.3 % and 11.2 % without them). Such lines still bound the medium
  (its simulated lines must fall from zero too), so a run without them wins only where one exists;
* the peak curve is continuous there: the peak is within :data:`MAX_KINK` (relative) of the
  straight line through its neighbours (the nearer of the pairs (i-1, i+1) and (i-2, i+2); at the
  ends, the line through the next two);
* with several acquisitions on one grid (replicates), the peaks repeat: their relative spread across
  the replicates is at most :data:`MAX_SPREAD`.

Runs of reliable bins (single unreliable bins inside a run bridged) of at least :data:`MIN_BINS`
bins are candidates: runs of lines with a peak, and only where there is none, runs that pass the
other tests (the reason then says how many of their lines have no peak). The range is the
candidate carrying the most peak energy (sum of |V| at its peaks), so a short chance run out in
the noise does not win over the band where the wave is. Without a candidate the range is the
contiguous band around the strongest peak down to :data:`MIN_RELATIVE_LEVEL` of its |V| (at least
:data:`MIN_BINS` bins), and the reason says so.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from ..acquisition import Acquisition
from ..peaks import fk_transform, refined_argmax
from ..smoothing import smooth_lines

__all__ = [
    "RangeChoice",
    "auto_ranges",
    "native_cells",
    "narrow_range_note",
    "MIN_GIVEN_CELLS",
    "MIN_PEAK_TO_BACKGROUND",
    "MIN_RELATIVE_LEVEL",
    "MAX_KINK",
    "MAX_SPREAD",
    "MIN_BINS",
    "F_LO_PERIODS",
    "K_LO_PERIODS",
]

MIN_PEAK_TO_BACKGROUND = 3.0
MIN_RELATIVE_LEVEL = 0.5
ASSESS_SMOOTHING = 1.0
MAX_KINK = 0.08
MAX_SPREAD = 0.06
MIN_BINS = 5
F_LO_PERIODS = 1.0
K_LO_PERIODS = 1.0
#: a range given by hand narrower than this many native cells gets a warning
MIN_GIVEN_CELLS = 3.0


@dataclass
class RangeChoice:
    """Chosen ranges (Hz, rad/m) and how they were chosen."""

    f_range: tuple[float, float]
    k_range: tuple[float, float]
    how: str

    def as_dict(self) -> dict:
        return {"f": list(self.f_range), "k": list(self.k_range), "how": self.how}


def native_cells(acq: Acquisition) -> tuple[float, float]:
    """The native resolution cells of the window: 1 / (nt dt) Hz and 2 pi / (nx dx) rad/m."""
    return 1.0 / (acq.nt * acq.dt), 2 * math.pi / (acq.nx * acq.dx)


def narrow_range_note(rng: tuple[float, float], cell: float, name: str, unit: str) -> str | None:
    """Why a range given by hand cannot carry the peaks of this window, or None where it can.

    Below one native cell the wavelength (or the period) exceeds the aperture (or the window) and
    the lines fall from zero; a range of fewer than :data:`MIN_GIVEN_CELLS` cells holds so few
    independent peaks that the processing and the noise, not the medium, decide the fit.
    """
    lo, hi = rng
    width = (hi - lo) / cell
    why = []
    if lo < cell * (1 - 1e-9):
        why.append(f"starts below one native cell ({lo:g} < {cell:.4g} {unit})")
    if width < MIN_GIVEN_CELLS * (1 - 1e-9):
        why.append(f"spans {width:.2g} native cells of {cell:.4g} {unit}, fewer than {MIN_GIVEN_CELLS:g}")
    if not why:
        return None
    start = max(lo, cell)
    return (
        f"{name} ({lo:g}, {hi:g}) {unit} " + " and ".join(why) + ": its peaks there depend on the window more "
        f"than on the medium; widen it (e.g. ({start:.4g}, {start + MIN_GIVEN_CELLS * cell:.4g}) {unit}) or "
        f"use {name}='auto'"
    )


def _line_quality(mag: np.ndarray, axis: np.ndarray) -> tuple[np.ndarray, ...]:
    """Refined peak position (axis units), |V| at the peak, peak-to-background ratio and whether
    the line has a peak (its maximum over bins >= 1 is above the bin before it and is not the
    last bin) of each line [..., L, n]."""
    pos = refined_argmax(torch.as_tensor(mag), lo=1).numpy()
    top = np.argmax(mag[..., 1:], axis=-1) + 1
    peak = np.take_along_axis(mag, top[..., None], -1)[..., 0]
    background = np.median(mag[..., 1:], axis=-1)
    before = np.take_along_axis(mag, top[..., None] - 1, -1)[..., 0]
    has_peak = (peak > before) & (top < mag.shape[-1] - 1)
    return np.interp(pos, np.arange(axis.size), axis), peak, peak / np.maximum(background, 1e-300), has_peak


def _kinks(peaks: np.ndarray) -> np.ndarray:
    """Relative distance of each peak from its neighbours' straight line: the smaller of the
    distances to the midpoints of (i-1, i+1) and (i-2, i+2), so one bad neighbour does not condemn
    a good bin; at the ends, from the line through the two next bins."""
    n = peaks.size
    out = np.zeros_like(peaks)
    if n < 3:
        return out
    p = peaks
    near = np.full(n, np.inf)
    near[1:-1] = np.abs(p[1:-1] - 0.5 * (p[:-2] + p[2:]))
    far = np.full(n, np.inf)
    if n >= 5:
        far[2:-2] = np.abs(p[2:-2] - 0.5 * (p[:-4] + p[4:]))
    dist = np.minimum(near, far)
    dist[0] = abs(p[0] - (2 * p[1] - p[2]))
    dist[-1] = abs(p[-1] - (2 * p[-2] - p[-3]))
    return dist / np.maximum(np.abs(p), 1e-300)


def _runs(good: np.ndarray) -> list[tuple[int, int]]:
    """Runs of True of at least MIN_BINS (single False entries inside a run bridged), each trimmed
    to start and end on a True entry: [(first, last), ...]."""
    g = good.copy()
    inner = np.nonzero(~g[1:-1] & g[:-2] & g[2:])[0] + 1
    g[inner] = True
    runs, start = [], None
    for i, ok in enumerate(np.append(g, False)):
        if ok and start is None:
            start = i
        elif not ok and start is not None:
            if i - start >= MIN_BINS:
                runs.append((start, i - 1))
            start = None
    return runs


def _decide(peaks: np.ndarray, level: np.ndarray, pbr: np.ndarray, has_peak: np.ndarray, ax: np.ndarray, name: str):
    """Range along ``ax`` (the admissible bins) from the line quality of one problem's
    acquisitions (peaks, levels, peak-to-background ratios and whether each line has a peak, [n_sets, L] each)."""
    n_sets = peaks.shape[0]
    level = np.median(level, axis=0)
    pbr = np.median(pbr, axis=0)
    has_peak = has_peak.all(axis=0)
    kinks = np.max(np.stack([_kinks(p) for p in peaks]), axis=0)
    good = (level >= MIN_RELATIVE_LEVEL * level.max()) & (pbr >= MIN_PEAK_TO_BACKGROUND) & (kinks <= MAX_KINK)
    tests = (
        f"peak >= {MIN_RELATIVE_LEVEL:g} x the band's strongest and >= {MIN_PEAK_TO_BACKGROUND:g} x its line's "
        f"median, continuous peaks (kink <= {MAX_KINK:g})"
    )
    if n_sets > 1:
        spread = peaks.std(axis=0) / np.maximum(np.abs(peaks.mean(axis=0)), 1e-300)
        good &= spread <= MAX_SPREAD
        tests += f", repeatable over {n_sets} acquisitions (spread <= {MAX_SPREAD:g})"
    # runs of lines with a peak first; without one, the runs of the other tests (where the
    # simulated lines fall from zero alike, the fit can still use them)
    peaked = _runs(good & has_peak)
    if peaked:
        good &= has_peak
        tests += ", a peak above the bin before it"
    runs = peaked or _runs(good)
    if not runs:
        # fall back on the strong part alone: the bins around the strongest peak down to half its |V|
        top = int(np.argmax(level))
        strong = level >= MIN_RELATIVE_LEVEL * level[top]
        a = b = top
        while a > 0 and strong[a - 1]:
            a -= 1
        while b < ax.size - 1 and strong[b + 1]:
            b += 1
        while b - a + 1 < min(MIN_BINS, ax.size):
            a, b = (a - 1, b) if a > 0 and (b == ax.size - 1 or level[a - 1] >= level[b + 1]) else (a, b + 1)
        where = "" if has_peak.any() else " (no line of the band has a peak: each falls from zero)"
        return (float(ax[a]), float(ax[b])), (
            f"{name}: no run of {MIN_BINS} reliable bins ({tests}); the {b - a + 1} bins around the strongest "
            f"peak down to {MIN_RELATIVE_LEVEL:g} of its |V|{where}"
        )
    a, b = max(runs, key=lambda r: level[r[0] : r[1] + 1][good[r[0] : r[1] + 1]].sum())
    why = "" if peaked else f"; no run of lines with a peak, {int((~has_peak[a : b + 1]).sum())} of these without"
    return (float(ax[a]), float(ax[b])), f"{name}: {b - a + 1} of {ax.size} bins reliable in a row ({tests}){why}"


def auto_ranges(
    vs: list[np.ndarray], acquisition: Acquisition, need_f: bool = True, need_k: bool = True
) -> RangeChoice:
    """Ranges for the x-t data ``vs`` (one array [nx, nt] per acquisition, all on ``acquisition``).

    Only the ranges asked for are chosen (``need_f``, ``need_k``); the others come back as the
    admissible band and are not used by the caller.
    """
    acq = acquisition
    nfx, nft = acq.fft_shape
    f = np.arange(nft // 2 + 1) / (nft * acq.dt)
    k = np.arange(nfx // 2 + 1) * (2 * math.pi / (nfx * acq.dx))
    f_lo = F_LO_PERIODS / (acq.nt * acq.dt)
    f_hi = min(0.45 * acq.f_nyquist, 0.8 / acq.push_duration)
    k_lo = K_LO_PERIODS * 2 * math.pi / (acq.nx * acq.dx)
    k_hi = 0.6 * acq.k_nyquist
    f_sel = np.nonzero((f >= f_lo) & (f <= f_hi))[0]
    k_sel = np.nonzero((k >= k_lo) & (k <= k_hi))[0]
    judge_f, judge_k = need_f and f_sel.size >= MIN_BINS, need_k and k_sel.size >= MIN_BINS
    qual_f, qual_k = [], []
    # one acquisition at a time (its spectrum stays in cache: a batch of 8 took 2.8x longer per
    # acquisition); only the lines of the admissible band are judged (smoothing runs along a
    # line, so the others do not enter)
    for x in vs if (judge_f or judge_k) else ():
        spec = fk_transform(torch.as_tensor(np.asarray(x), dtype=torch.float64), acq, f_major=True)[2]  # [nf, nk]
        if judge_f:  # k(f): for each frequency a line over every wavenumber
            lines = spec[f_sel[0] : f_sel[-1] + 1].abs()
            qual_f.append(_line_quality(smooth_lines(lines, ASSESS_SMOOTHING * nfx / acq.nx).numpy(), k))
        if judge_k:  # f(k): for each wavenumber a line over every frequency
            lines = spec[:, k_sel[0] : k_sel[-1] + 1].abs().T
            qual_k.append(_line_quality(smooth_lines(lines, ASSESS_SMOOTHING * nft / acq.nt).numpy(), f))
    narrow = "{}: fewer than " + str(MIN_BINS) + " bins in the admissible band; the whole band"
    parts = []
    f_range, k_range = (f_lo, f_hi), (k_lo, k_hi)
    if need_f:
        if judge_f:
            f_range, how = _decide(*(np.stack(q) for q in zip(*qual_f)), f[f_sel], "f")
        else:
            how = narrow.format("f")
        parts.append(how)
    if need_k:
        if judge_k:
            k_range, how = _decide(*(np.stack(q) for q in zip(*qual_k)), k[k_sel], "k")
        else:
            how = narrow.format("k")
        parts.append(how)
    how = ("replicates" if len(vs) > 1 else "one acquisition") + "; " + "; ".join(parts)
    return RangeChoice(f_range, k_range, how)
