"""How well a fitted model explains the data: objective, coherence of the peaks, wave direction."""

from __future__ import annotations

from typing import Any

import numpy as np
from torch import Tensor

from ..peaks import TwinPeaks

__all__ = [
    "peak_jump_fraction",
    "from_zero_fraction",
    "assess_quality",
    "POOR_OBJECTIVE",
    "POOR_JUMPS",
    "POOR_FROM_ZERO",
    "POOR_OUTWARD",
    "POOR_RIDGE",
    "ridge_mismatch",
]

#: eq. 23 above this: the model does not reproduce the measured peaks.
POOR_OBJECTIVE = 0.3
#: more than this share of peak-curve steps are jumps: the measured peaks are not one coherent wave.
POOR_JUMPS = 0.2
#: more than this share of the measured peaks of *both* curves from lines that fall from zero (no
#: peak: a wavelength or period longer than the aperture or the window). One such curve alone
#: leaves the other to determine the fit.
POOR_FROM_ZERO = 0.5
#: less than this share of the spectral energy travels away from the push: no dominant outward wave.
POOR_OUTWARD = 0.6
#: the two curves' bands miss each other by more than this factor: they do not trace one ridge.
POOR_RIDGE = 3.0


def _np(values: Tensor | np.ndarray) -> np.ndarray:
    """A float64 NumPy copy of a peak curve (these checks run on a few dozen values per problem,
    where NumPy's per-call cost is a small share of torch's)."""
    if isinstance(values, Tensor):
        values = values.detach().cpu().numpy()
    return np.asarray(values, dtype=np.float64)


def peak_jump_fraction(measured: Tensor, fitted: Tensor, bin_width: float) -> float:
    """Share of steps of a measured peak curve larger than 3x the fitted curve's largest step plus 2 bins.

    A coherent wave gives a smooth measured curve (no such jumps); noise gives peaks that jump
    between unrelated maxima.
    """
    m, s = _np(measured), _np(fitted)
    if m.size < 2:
        return 0.0
    dm = np.abs(np.diff(m))
    limit = 3 * np.abs(np.diff(s)).max() + 2 * bin_width
    return float((dm > limit).mean())


def from_zero_fraction(measured: Tensor, bin_width: float) -> float:
    """Share of measured peaks of lines that fall from zero: the maximum (searched from bin 1) is
    on bin 1 and not above bin 0.

    The 3-point refinement puts such a maximum at exactly 0.5 bins (a concave triple, offset
    clipped) or 1 bin (a convex one, no offset), while a true peak on bin 1 lies strictly between
    them. Such "peaks" sit there over a wide range of media, so matching them determines little.
    """
    m = _np(measured)
    if m.size == 0 or not bin_width > 0:
        return 0.0
    pos = m / bin_width
    hit = (np.abs(pos - 0.5) < 1e-6) | (np.abs(pos - 1.0) < 1e-6)
    return float(hit.mean())


def ridge_mismatch(measured: TwinPeaks) -> float:
    """Factor by which the two curves of one wave's ridge miss each other (1 where they overlap).

    The k(f) peaks of the f range lie at the wavenumbers where the ridge crosses those frequencies,
    and the f(k) peaks of the k range at its frequencies: on one ridge the k range overlaps the
    k(f) peaks' span and the f range the f(k) peaks'. Ranges chosen in noise (a band of lines far
    from the wave) miss them by a large factor.
    """

    def gap(axis: Tensor, peaks: Tensor) -> float:
        a, q = _np(axis), _np(peaks)
        if a.size == 0 or q.size == 0:
            return 1.0
        lo, hi = float(a.min()), float(a.max())
        p_lo, p_hi = (float(v) for v in np.quantile(q, (0.1, 0.9)))
        if min(lo, hi, p_lo, p_hi) <= 0:
            return 1.0
        return max(1.0, lo / p_hi, p_lo / hi)

    return max(gap(measured.k, measured.k_of_f), gap(measured.f, measured.f_of_k))


def assess_quality(
    measured: list[TwinPeaks], fitted: list[TwinPeaks], fun: float, outward: list[float]
) -> dict[str, Any]:
    """Quality summary of one problem (one or several datasets)."""
    jf = max(peak_jump_fraction(m.f_of_k, s.f_of_k, _step(m.f)) for m, s in zip(measured, fitted))
    jk = max(peak_jump_fraction(m.k_of_f, s.k_of_f, _step(m.k)) for m, s in zip(measured, fitted))
    ef = max(from_zero_fraction(m.f_of_k, _step(m.f)) for m in measured)
    ek = max(from_zero_fraction(m.k_of_f, _step(m.k)) for m in measured)
    out_min = min(outward)
    ridge = max(ridge_mismatch(m) for m in measured)
    notes = []
    if fun > POOR_OBJECTIVE:
        notes.append(f"eq. 23 objective {fun:.3g} > {POOR_OBJECTIVE}: the model does not reproduce the peaks")
    if max(jf, jk) > POOR_JUMPS:
        notes.append(
            f"measured peaks jump in {100 * jf:.0f} % (f(k)) / {100 * jk:.0f} % (k(f)) of their steps: "
            "no coherent wave in the ranges"
        )
    if min(ef, ek) > POOR_FROM_ZERO:
        notes.append(
            f"{100 * ef:.0f} % (f(k)) / {100 * ek:.0f} % (k(f)) of the measured peak lines fall from zero "
            "and have no peak (waves longer than the aperture or the window): most of each curve says nothing"
        )
    if ridge > POOR_RIDGE:
        notes.append(
            f"the two peak curves miss each other by a factor {ridge:.3g} (the k range against the k(f) peaks, or "
            "the f range against the f(k) peaks): they do not trace one wave's ridge (noise?)"
        )
    if out_min < POOR_OUTWARD:
        notes.append(
            f"only {100 * out_min:.0f} % of the spectral energy travels away from the push: no dominant outward wave"
        )
    return {
        "objective": fun,
        "outward_fraction": out_min,
        "jumps": {"f_of_k": jf, "k_of_f": jk},
        "from_zero": {"f_of_k": ef, "k_of_f": ek},
        "ridge_mismatch": ridge,
        "poor": bool(notes),
        "notes": notes,
    }


def _step(axis: Tensor) -> float:
    """FFT bin spacing along an axis of the peaks (``f`` for frequencies, ``k`` for wavenumbers)."""
    a = _np(axis)
    return float(a[1] - a[0]) if a.size > 1 else 0.0
