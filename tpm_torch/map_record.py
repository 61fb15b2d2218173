"""Which part of the record each window position of a local map keeps: the record gate (the
record up to a number of window widths over the wave's speed after its peak passes the window's far
edge) and the positions with a change of the medium ahead of them (:func:`tpm_torch.maps.local_map`
gates those with ``MapOptions.change_gate``)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = ["changes_ahead", "record_ends"]


def record_ends(
    v: np.ndarray,
    x: np.ndarray,
    t: np.ndarray,
    starts: Sequence[int],
    n_lines: int,
    window: float,
    gate: float | Sequence[float],
) -> list[int]:
    """Samples of the record each window position keeps (:attr:`MapOptions.gate`) of v [nz, nx, nt]
    on lines x and times t (s from the push start): up to ``gate`` W / c after the wave's peak
    passes the window's far edge, c = x_far / t_peak (``gate``: one value, or one per position).
    The peak time of each line is the maximum of its envelope (analytic signal along t, summed
    over the strips); t_peak is the robust (Theil-Sen) line through the window's peak times, read
    at the far edge, so that a noisy line does not move the gate. The whole record where the gate
    is 0 or the wave peaks at its start."""
    nt = t.size
    gates = [float(gate)] * len(starts) if np.ndim(gate) == 0 else [float(g) for g in gate]
    if len(gates) != len(starts):
        raise ValueError(f"gate gives {len(gates)} values for {len(starts)} window positions")
    if max(gates, default=0.0) <= 0:
        return [nt] * len(starts)
    from scipy.signal import hilbert
    from scipy.stats import theilslopes

    env = np.zeros(v.shape[-2:])
    for strip in v:  # one strip at a time: the analytic signal of a whole volume can be large
        env += np.abs(hilbert(strip, axis=-1))
    peaks = t[np.argmax(env, axis=-1)]  # [nx]
    out = []
    for s, gate in zip(starts, gates):
        if gate <= 0:
            out.append(nt)
            continue
        xs, ts = x[s : s + n_lines], peaks[s : s + n_lines]
        slope, icpt, _, _ = theilslopes(ts, xs)
        x_far = float(xs[-1])
        t_peak = float(icpt + slope * x_far)
        if not (t_peak > t[0] and x_far > 0 and np.isfinite(t_peak)):
            out.append(nt)
            continue
        end = t_peak * (1.0 + gate * window / x_far)
        out.append(int(min(nt, max(2, np.searchsorted(t, end, side="right")))))
    return out


def changes_ahead(prior: dict | None, nz: int, nw: int, level: float) -> np.ndarray:
    """Which window positions [nw] have a change of the medium ahead of them (further from the
    push), read from the learned prior's estimates (:func:`tpm_torch.map_fit.prior_estimates`, one
    per window, depth-major): at each position the median log G0 of its strips whose prior is
    valid, with the std of log G0 (the prior's relative std, over the square root of those
    strips); a position has a change ahead where a later position's value differs from its own by
    more than log(1 + ``level``) and by more than 3 of their combined std. Positions without a
    valid prior have none."""
    out = np.zeros(nw, dtype=bool)
    if prior is None:
        return out
    valid = prior["valid"].reshape(nz, nw)
    g = prior["params"]["G0"].reshape(nz, nw)
    with np.errstate(divide="ignore", invalid="ignore"):  # a NaN or zero estimate is not valid below
        rel = (prior["std"]["G0"] / np.abs(prior["params"]["G0"])).reshape(nz, nw)
    logs, sds = np.full(nw, np.nan), np.full(nw, np.nan)
    for iw in range(nw):
        ok = valid[:, iw] & (g[:, iw] > 0) & np.isfinite(rel[:, iw])
        if ok.any():
            logs[iw] = np.median(np.log(g[ok, iw]))
            sds[iw] = np.median(rel[ok, iw]) / math.sqrt(int(ok.sum()))
    for iw in range(nw):
        if not np.isfinite(logs[iw]):
            continue
        later = np.isfinite(logs[iw + 1 :])
        diff = np.abs(logs[iw + 1 :][later] - logs[iw])
        sd = np.hypot(sds[iw + 1 :][later], sds[iw])
        out[iw] = bool(np.any((diff > math.log1p(level)) & (diff > 3 * sd)))
    return out
