"""The windows of a local map (:func:`tpm_torch.maps.local_map`): which lines each one holds, the
f and k ranges its own spectrum gives, and the check that its wave runs away from the push."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from .acquisition import Acquisition
from .fitting import FitOptions
from .fitting.problem import OUTWARD_MIN
from .io import SWEData
from .peaks import fk_power, outward_fractions

__all__ = ["DEFAULT_WINDOW", "MIN_LINES", "check_outward", "window_ranges", "window_starts"]

#: the window width W of a local map by default, m
DEFAULT_WINDOW = 6e-3
MIN_LINES = 8


def window_starts(nx: int, dx: float, window: float, step: float) -> tuple[int, list[int]]:
    """(lines per window, first line of each window) for nx lines dx apart."""
    n = int(round(window / dx)) + 1
    if n < MIN_LINES:
        raise ValueError(
            f"window {window * 1e3:.3g} mm holds {n} lines at dx {dx * 1e3:.3g} mm; a window needs at least "
            f"{MIN_LINES} (widen it)"
        )
    if n > nx:
        raise ValueError(
            f"window {window * 1e3:.3g} mm ({n} lines) is wider than the data ({nx} lines, "
            f"{(nx - 1) * dx * 1e3:.3g} mm)"
        )
    s = max(1, int(round(step / dx)))
    return n, list(range(0, nx - n + 1, s))


def window_ranges(
    v: torch.Tensor, acq: Acquisition, level: float = 0.5
) -> tuple[tuple[float, float] | None, tuple[float, float] | None, str | None]:
    """(f_range Hz, k_range rad/m, None) of one window's x-t data v [nx, nt] on ``acq`` (its padded
    processing), or (None, None, reason) where the window has no usable band."""
    return batch_ranges(torch.as_tensor(v)[None], acq, level)[0]


def batch_ranges(v: torch.Tensor, acq: Acquisition, level: float, min_k_span: float | None = None) -> list[tuple]:
    """:func:`window_ranges` of windows v [B, nx, nt] on one acquisition (one f-k transform); a
    k(f) line must span ``min_k_span`` rad/m (default: 2 bins of ``acq``)."""
    f, k, power = fk_power(v.to(torch.float64), acq)
    span = 2 * float(k[1] - k[0]) if min_k_span is None else min_k_span
    return [_ranges_of(f, k, m, level, span) for m in power]


def _ranges_of(f: np.ndarray, k: np.ndarray, power: np.ndarray, level: float, min_k_span: float) -> tuple:
    """The ranges of one window from its |V|^2 [nf, nk] (f-major; the thresholds are on |V|)."""
    ridge = power[1:, 1:].max(1)  # the largest |V|^2 over k > 0 at each f > 0
    if not np.any(ridge > 0):
        return None, None, "no signal in the window"
    top = int(np.argmax(ridge))
    above = ridge >= level * level * ridge[top]
    lo = top
    while lo > 0 and above[lo - 1]:
        lo -= 1
    hi = top
    while hi + 1 < above.size and above[hi + 1]:
        hi += 1
    f_lo, f_hi = float(f[1 + lo]), float(f[1 + hi])
    k_line = k[1 + np.argmax(power[1 + lo : 2 + hi, 1:], axis=1)]
    k_lo, k_hi = float(k_line.min()), float(k_line.max())
    # the fit reads peaks between bins, so a band narrower than a native cell still serves;
    # it needs a few bins of the padded transform along each line
    if hi - lo < 2:
        return None, None, f"band {f_lo:.0f}-{f_hi:.0f} Hz holds {hi - lo + 1} frequency bins (< 3)"
    if k_hi - k_lo < min_k_span:
        return None, None, f"k(f) line flat across {f_lo:.0f}-{f_hi:.0f} Hz ({k_lo:.0f}-{k_hi:.0f} rad/m)"
    return (f_lo, f_hi), (k_lo, k_hi), None


def check_outward(
    items: list[SWEData],
    ranges: list,
    reasons: list[list[str]],
    opts: FitOptions,
    nz: int,
    nw: int,
    positions: Sequence[int] | None = None,
) -> None:
    """Windows whose band carries more energy towards the push than away from it (an incoming wave,
    such as a reflection, dominates) are not fitted; where that holds for most windows the data
    are refused as mirrored (the fit's own guard, :data:`OUTWARD_MIN`). The depth strips of one
    window position share one transform. ``positions``: only those window positions (a refit of a
    few; the mirrored-data guard then does not apply)."""
    checked, inward = 0, 0
    for iw in range(nw) if positions is None else positions:
        rows = [iz * nw + iw for iz in range(nz) if ranges[iz * nw + iw] is not None]
        if not rows:
            continue
        v = torch.from_numpy(np.stack([np.asarray(items[i].v, dtype=np.float64) for i in rows]))
        shares = outward_fractions(v, opts.acquisition(items[rows[0]]), [ranges[i][0] for i in rows])
        for i, share in zip(rows, shares.tolist()):
            r = ranges[i]
            checked += 1
            if share < OUTWARD_MIN:
                inward += 1
                ranges[i] = None
                reasons[i].append(
                    f"more energy towards the push than away in {r[0][0]:.0f}-{r[0][1]:.0f} Hz (outward share "
                    f"{share:.2f} < {OUTWARD_MIN}): an incoming wave dominates"
                )
    if positions is None and checked and inward > checked / 2:
        raise ValueError(
            f"{inward} of {checked} windows carry more spectral energy towards the push (-x) than away from it: "
            "data mirrored the wrong way, or x counted towards the push? Reverse v along x"
        )
