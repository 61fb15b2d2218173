"""Which part of the record each window position of a local map keeps: the record gate (the
record up to a number of window widths over the wave's speed after its peak passes the window's far
edge), the positions with a change of the medium ahead of them and where that change lies
(:func:`tpm_torch.maps.local_map` gates those with ``MapOptions.change_gate``: by default up to
the time the change's reflection reaches the window)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

__all__ = [
    "change_positions",
    "changes_ahead",
    "envelope",
    "profile_logs",
    "pulse_leads",
    "record_ends",
    "reflection_gates",
    "uniform_before",
    "uniform_changes",
]


def envelope(v: np.ndarray) -> np.ndarray:
    """The envelope [nx, nt] of v [nz, nx, nt]: |analytic signal| along t, summed over the strips."""
    from scipy.signal import hilbert

    env = np.zeros(v.shape[-2:])
    for strip in v:  # one strip at a time: the analytic signal of a whole volume can be large
        env += np.abs(hilbert(strip, axis=-1))
    return env


def _far_peak(peaks: np.ndarray, x: np.ndarray, t: np.ndarray, s: int, n_lines: int) -> tuple[float, float] | None:
    """(x_far, t_peak) of the window of ``n_lines`` from line ``s``: the robust (Theil-Sen) line through
    its lines' peak times, read at its far edge; None where the wave peaks at the record's start
    (t_peak <= t[0]) or the line is not finite, so no speed x_far / t_peak can be read."""
    from scipy.stats import theilslopes

    xs, ts = x[s : s + n_lines], peaks[s : s + n_lines]
    slope, icpt, _, _ = theilslopes(ts, xs)
    x_far = float(xs[-1])
    t_peak = float(icpt + slope * x_far)
    return (x_far, t_peak) if t_peak > t[0] and x_far > 0 and np.isfinite(t_peak) else None


def record_ends(
    v: np.ndarray,
    x: np.ndarray,
    t: np.ndarray,
    starts: Sequence[int],
    n_lines: int,
    window: float,
    gate: float | Sequence[float],
    env: np.ndarray | None = None,
) -> list[int]:
    """Samples of the record each window position keeps (:attr:`MapOptions.gate`) of v [nz, nx, nt]
    on lines x and times t (s from the push start): up to ``gate`` W / c after the wave's peak
    passes the window's far edge, c = x_far / t_peak (``gate``: one value, or one per position).
    The peak time of each line is the maximum of its envelope (analytic signal along t, summed
    over the strips); t_peak is the robust (Theil-Sen) line through the window's peak times, read
    at the far edge, so that a noisy line does not move the gate. The whole record where the gate
    is 0 or the wave peaks at its start. ``env``: that envelope [nx, nt], where the caller has it
    (:func:`envelope`)."""
    nt = t.size
    gates = [float(gate)] * len(starts) if np.ndim(gate) == 0 else [float(g) for g in gate]
    if len(gates) != len(starts):
        raise ValueError(f"gate gives {len(gates)} values for {len(starts)} window positions")
    if max(gates, default=0.0) <= 0:
        return [nt] * len(starts)
    peaks = t[np.argmax(envelope(v) if env is None else env, axis=-1)]  # [nx]
    out = []
    for s, gate in zip(starts, gates):
        if gate <= 0:
            out.append(nt)
            continue
        far = _far_peak(peaks, x, t, s, n_lines)
        if far is None:
            out.append(nt)
            continue
        x_far, t_peak = far
        end = t_peak * (1.0 + gate * window / x_far)
        out.append(int(min(nt, max(2, np.searchsorted(t, end, side="right")))))
    return out


def pulse_leads(
    v: np.ndarray,
    x: np.ndarray,
    t: np.ndarray,
    starts: Sequence[int],
    n_lines: int,
    window: float,
    env: np.ndarray | None = None,
) -> np.ndarray:
    """How long the wave's envelope rises before its peak at each window position [nw], in W / c
    (c = x_far / t_peak as in :func:`record_ends`): the median over the window's lines of the time
    from the envelope's last half-peak level before its peak to the peak. A reflection's leading
    half arrives that much before its peak. NaN where the wave peaks at the record's start.
    ``env``: the envelope of v (:func:`envelope`), where the caller has it."""
    env = envelope(v) if env is None else env
    top = np.argmax(env, axis=-1)
    peaks = t[top]
    rise = np.full(x.size, np.nan)
    for i, (e, j) in enumerate(zip(env, top)):
        below = np.flatnonzero(e[:j] < 0.5 * e[j])
        if below.size:
            rise[i] = t[j] - t[below[-1]]
    out = np.full(len(starts), np.nan)
    for iw, s in enumerate(starts):
        far = _far_peak(peaks, x, t, s, n_lines)
        r = rise[s : s + n_lines]
        if far is not None and np.isfinite(r).any():
            out[iw] = float(np.nanmedian(r)) * (far[0] / far[1]) / window
    return out


def profile_logs(prior: dict, nz: int, nw: int) -> tuple[np.ndarray, np.ndarray]:
    """(log G0, its std) [nw] of a profile of estimates (:func:`changes_ahead`) at each window
    position: the median log G0 of its strips whose estimate is valid, and the relative std (median
    over those strips) over the square root of their number; NaN where no strip is valid."""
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
    return logs, sds


def changes_ahead(prior: dict | None, nz: int, nw: int, level: float) -> np.ndarray:
    """Which window positions [nw] have a change of the medium ahead of them (further from the
    push), read from a profile of estimates: the learned prior's (:func:`tpm_torch.map_fit.prior_estimates`)
    or a refined map's, one per window, depth-major (``params``, ``std`` and ``valid``): at each
    position the median log G0 of its strips whose estimate is valid, with the std of log G0 (the
    relative std, over the square root of those strips); a position has a change ahead where a
    later position's value differs from its own by more than log(1 + ``level``) and by more than
    3 of their combined std. Positions without a valid estimate have none."""
    out = np.zeros(nw, dtype=bool)
    if prior is None:
        return out
    logs, sds = profile_logs(prior, nz, nw)
    for iw in range(nw):
        if not np.isfinite(logs[iw]):
            continue
        later = np.isfinite(logs[iw + 1 :])
        diff = np.abs(logs[iw + 1 :][later] - logs[iw])
        sd = np.hypot(sds[iw + 1 :][later], sds[iw])
        out[iw] = bool(np.any((diff > math.log1p(level)) & (diff > 3 * sd)))
    return out


def uniform_before(profile: dict | None, nz: int, nw: int, level: float) -> np.ndarray:
    """Which window positions [nw] sit in a medium that the profile (:func:`changes_ahead`) shows
    uniform from the push to them: every earlier position with a valid estimate, and the position
    itself, lies within log(1 + ``level``) of its log G0. Only there does the wave reach the window,
    and a reflection come back to it, at the speed that the wave's arrival times give. False where
    the position has no valid estimate."""
    out = np.zeros(nw, dtype=bool)
    if profile is None:
        return out
    logs, _ = profile_logs(profile, nz, nw)
    for iw in range(nw):
        if np.isfinite(logs[iw]):
            before = logs[: iw + 1][np.isfinite(logs[: iw + 1])]
            out[iw] = bool(np.all(np.abs(before - logs[iw]) <= math.log1p(level)))
    return out


def change_positions(prior: dict | None, nz: int, nw: int, centres: np.ndarray, ahead: np.ndarray) -> np.ndarray:
    """Where the change ahead of each position ``ahead`` [nw] (bool, :func:`changes_ahead`) lies, m
    [nw] (NaN elsewhere): on the profile's log G0 (one value per position, as in
    :func:`changes_ahead`; its window centres ``centres``, m), the first point beyond the position
    where the profile crosses halfway from the position's own value to the later value that
    differs most from it (linear between window centres)."""
    out = np.full(nw, np.nan)
    if prior is None or not np.any(ahead):
        return out
    logs, _ = profile_logs(prior, nz, nw)
    for iw in np.flatnonzero(ahead):
        later = iw + 1 + np.flatnonzero(np.isfinite(logs[iw + 1 :]))
        if not np.isfinite(logs[iw]) or later.size == 0:
            continue
        far = later[np.argmax(np.abs(logs[later] - logs[iw]))]
        mid = 0.5 * (logs[iw] + logs[far])
        prev = iw
        for k in later[later <= far]:
            if (logs[k] - mid) * (logs[prev] - mid) <= 0:  # the profile reaches halfway between prev and k
                w = (mid - logs[prev]) / (logs[k] - logs[prev])
                out[iw] = centres[prev] + w * (centres[k] - centres[prev])
                break
            prev = k
    return out


def uniform_changes(
    profile: dict, nz: int, nw: int, centres: np.ndarray, level: float
) -> tuple[np.ndarray, np.ndarray]:
    """(ahead, change_x) [nw]: the positions that the profile shows in a medium uniform from the
    push with a change ahead of them (:func:`changes_ahead` and :func:`uniform_before`), and where
    that change lies, m (:func:`change_positions`; NaN elsewhere)."""
    ahead = changes_ahead(profile, nz, nw, level) & uniform_before(profile, nz, nw, level)
    return ahead, change_positions(profile, nz, nw, centres, ahead)


def reflection_gates(
    change_x: np.ndarray, far_edges: np.ndarray, window: float, lead: np.ndarray | float = 0.0
) -> np.ndarray:
    """The gate [nw] (in window widths over the wave's speed, as :func:`record_ends` takes it) that
    ends each position's record when the reflection from the change at ``change_x`` (m; NaN: none)
    reaches its far edge ``far_edges`` (m). A reflection from a distance D beyond the far edge
    peaks there 2 D / c after the incident peak, and its leading half arrives ``lead`` (W / c,
    :func:`pulse_leads`: the pulse's rise) before that: a gate of 2 D / W - lead. A position is
    gated only where that leaves, after the incident peak passes the far edge, at least the
    incident pulse's trailing half (about as long as its rise) and at least the wave's own transit
    across the window (1); elsewhere the reflection overlaps the incident wave (the change is too
    close, or inside the window) and the position, like one without a measured rise (NaN), is not
    gated (0)."""
    lead = np.broadcast_to(np.asarray(lead, dtype=float), np.shape(far_edges))
    gate = 2.0 * (np.asarray(change_x, dtype=float) - np.asarray(far_edges, dtype=float)) / window - lead
    keep = np.isfinite(gate) & np.isfinite(lead) & (gate >= np.maximum(lead, 1.0))
    return np.where(keep, gate, 0.0)
