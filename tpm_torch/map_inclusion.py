"""The inclusion path of a map: refits of the windows inside a disc by the inclusion's exact field.

A window inside an inclusion sees a wave that crossed the background and the disc's near edge, and
that the disc's sides diffract: a uniform model from the push ascribes all of it to the window's
own medium (it reads the maps benchmark's soft inclusion stiffer than it is, and both inclusions'
tau contrast on the wrong side of 1: ``docs/benchmarks/inclusion.md``). Where a depth strip's
refined profile shows a change of the medium that returns within the line (a departure from the
near medium by more than the map's change level, then a window back within it),
:func:`inclusion_refit` fits that strip by :func:`tpm_torch.forward.inclusion.inclusion_velocity`
in two stages:

1. the disc (its centre, radius and medium) and the background jointly, from the windows around
   the disc and those entirely before the change (least squares in the log parameters and mm from
   the background's median over the windows before the change): the series holds the wave the disc
   reflects back towards the push, which biases those windows' uniform fits towards stiffness, and
   a disc fitted through a background held at them comes out wrong; a disc that ends against the
   push's clearance or at the smallest radius is no disc found;
2. each window centred inside the fitted disc: its own medium as the disc's, the geometry and the
   background held (where a parameter's std of that refit exceeds the map's ``max_rel_std``, the
   window sees too little of the disc to tell its own medium and takes stage 1's); each other
   window of the strip (centred outside the disc: the lines that reach into it, the wave the disc
   reflects towards the push, the disc's shadow beyond it): its own background, the disc (medium
   and geometry) held, so that it reads the medium at its centre. A window centred within twice the
   std of the fitted edge (stage 1's covariance; at least one line spacing) may lie on either side
   and keeps its uniform fit.

A window's std is its Gauss-Newton std (the residual variance pooled over the strip's refitted
windows: a window of a few independent cells cannot estimate its own) plus the path's covariance
carried through the window's sensitivity to it (stage 1's Gauss-Newton, its windows' overlap
counted: a line in k windows enters their sum k times): inside, the background's and the
geometry's jointly; outside, the disc's medium and geometry jointly. A refit is kept where its
eq. 23 is no larger than the uniform fit's.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from scipy.optimize import least_squares

from .forward.inclusion import inclusion_velocity
from .forward.layered import PUSH_CLEARANCE
from .io import SWEData
from .map_path import _inverse, _Window, layered_fits, near_change
from .map_path import _log_step as _step

__all__ = ["check_path", "inclusion_fits", "inclusion_refit", "keep_path_fits", "path_fits", "returning_run"]

#: the least squares of both stages: the relative step of their finite differences, their
#: tolerances on the step and on the sum of squares, and the most evaluations of the residuals
#: (the Jacobians' apart)
DIFF_STEP, XTOL, FTOL, MAX_EVALS = 1e-3, 1e-6, 1e-10, 60
#: the largest radius the fit takes, in window widths, and the smallest, m
MAX_RADIUS, MIN_RADIUS = 1.5, 0.25e-3
#: central-difference steps of the std: the log parameters and mm
H_LOG, H_MM = 1e-3, 1e-2
F64 = torch.float64


def returning_run(logs: np.ndarray, near: int, level: float) -> tuple[list[int], int] | None:
    """(the positions that depart from the near position ``near``'s log G0 by more than
    log(1 + ``level``), the first position after them back within that level), or None where the
    departure does not return (a change that lasts, the layered path's) or there is none.
    Positions without a value (NaN) are passed over."""
    if not np.isfinite(logs[near]):
        return None
    run: list[int] = []
    for iw in range(near + 1, logs.size):
        if not np.isfinite(logs[iw]):
            continue
        if abs(logs[iw] - logs[near]) > math.log1p(level):
            if run and np.sign(logs[iw] - logs[near]) != np.sign(logs[run[0]] - logs[near]):
                return None  # a departure to the other side: not one disc
            run.append(iw)
        elif run:
            return run, iw
    return None


class _Strip:
    """The inclusion records of a set of windows of one strip (one call on their lines' union)."""

    def __init__(self, rheo: Any, wins: list[_Window], acq_full: Any, background: dict[str, float]) -> None:
        self.rheo, self.wins, self.acq, self.background = rheo, wins, acq_full, background
        xs = np.unique(np.concatenate([w.x.numpy() for w in wins]))
        self.lines = xs
        self.rows = [np.searchsorted(xs, w.x.numpy()) for w in wins]

    def fields(self, inside: dict[str, float], centre: float, radius: float, background: dict | None = None):
        bg = self.background if background is None else background
        v = inclusion_velocity(self.rheo, inside, bg, centre, radius, self.acq, lines=self.lines)[0]
        return [v[r][:, : w.nt] for w, r in zip(self.wins, self.rows)]

    def losses(self, *args, **kw) -> np.ndarray:
        return np.array([float(w.loss(f)) for w, f in zip(self.wins, self.fields(*args, **kw))])

    def residuals(self, *args, **kw) -> list[torch.Tensor]:
        return [w.residuals(f) for w, f in zip(self.wins, self.fields(*args, **kw))]


def _medium(rheo: Any, u: np.ndarray) -> dict[str, float]:
    """The parameters of a medium from its log parameters (raw where a parameter is not a log one)."""
    return {n: float(math.exp(u[i]) if rheo.parameter(n).log else u[i]) for i, n in enumerate(rheo.names)}


def _decode(rheo: Any, u: np.ndarray) -> tuple[dict[str, float], float, float]:
    """(inside parameters, centre m, radius m) of the search vector: the log parameters (raw where
    a parameter is not a log one), then centre and radius in mm (and, in stage 1's, the
    background's log parameters after them)."""
    p = len(rheo.names)
    return _medium(rheo, u[:p]), float(u[p]) * 1e-3, float(u[p + 1]) * 1e-3


def _least_squares(fun, w0: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The minimiser of the sum of squares of ``fun`` within the box [lower, upper] from ``w0``
    (scipy's trust-region reflective least squares, finite-difference Jacobian)."""
    span = upper - lower
    w0 = np.clip(w0, lower + 1e-6 * span, upper - 1e-6 * span)
    out = least_squares(fun, w0, bounds=(lower, upper), diff_step=DIFF_STEP, xtol=XTOL, ftol=FTOL, max_nfev=MAX_EVALS)
    return out.x


def _log_bounds(rheo: Any, bounds: dict, name: str) -> tuple[float, float]:
    """A parameter's bounds in the search's coordinate (its log where it is a log parameter)."""
    lo, hi = bounds[name]
    return (math.log(lo), math.log(hi)) if rheo.parameter(name).log else (float(lo), float(hi))


def _encode(rheo: Any, inside: dict[str, float]) -> list[float]:
    return [math.log(inside[n]) if rheo.parameter(n).log else inside[n] for n in rheo.names]


def inclusion_refit(
    items: list[SWEData],
    ranges: list[tuple | None],
    background_positions: Sequence[int],
    disc_positions: Sequence[int],
    init: list[dict[str, float]],
    centres: np.ndarray,
    guess: tuple[float, float],
    window: float,
    rheo: Any,
    opts: Any,
    outside: bool = False,
    held_above: float | None = None,
) -> dict[str, Any] | None:
    """Refit one strip around a disc (module docstring).

    ``items``, ``ranges``, ``init`` (the first fit's estimates) and ``centres`` (m) are indexed by
    position; ``background_positions`` are the windows entirely before the change (stage 1 fits
    them for the background), ``disc_positions`` those around the disc it fits; ``guess`` =
    (centre, radius), m.
    ``outside``: stage 2 also refits every other window of the strip (centred outside the disc:
    its own background, the disc held; the disc reflects the wave back towards the push and
    shadows the lines beyond it), and any window centred inside it that stage 1 did not take.
    ``held_above``: a window centred inside the disc whose own std of a parameter exceeds this share
    of its estimate takes stage 1's medium of the disc instead (its std the disc's, ``held`` true).

    Returns None where the refit cannot be done, else ``kept`` (the positions refitted),
    ``params`` and ``std`` (dicts of lists over ``kept``), ``objective`` (eq. 23), ``cells``,
    ``held`` (bools over ``kept``), ``centre`` and ``radius`` (m), ``disc``
    (stage 1's medium of the disc) and ``disc_std``.
    """
    names, p = rheo.names, len(rheo.names)
    rows = [q for q in disc_positions if ranges[q] is not None]
    before = [q for q in background_positions if ranges[q] is not None]
    if not rows or not before:
        return None
    bounds = rheo.bounds(opts.bounds)
    background = {n: float(np.median([init[q][n] for q in before])) for n in names}
    others = [q for q in range(len(items)) if q not in rows and ranges[q] is not None] if outside else []
    # one record long enough for every window the strip refits
    longest = max(rows + before + others, key=lambda q: items[q].t.size)
    acq_full = opts.acquisition(items[longest])
    # each window's measured peaks, once for both stages
    win = {q: _Window(items[q], ranges[q], opts, p) for q in dict.fromkeys(rows + before + others)}
    # stage 1 reads the background from the windows before the change through the disc's field
    strip = _Strip(rheo, [win[q] for q in rows + before], acq_full, background)
    clear = PUSH_CLEARANCE * acq_full.push_sigma

    def in_bounds(medium: dict) -> bool:
        return all(bounds[n][0] <= medium[n] <= bounds[n][1] for n in names)

    def admissible(inside: dict, c: float, a: float) -> bool:
        return in_bounds(inside) and MIN_RADIUS <= a <= MAX_RADIUS * window and c - a >= clear

    def loss1(u: np.ndarray) -> float:
        inside, c, a = _decode(rheo, u)
        bg = _medium(rheo, u[p + 2 :])
        if not (admissible(inside, c, a) and in_bounds(bg)):
            return math.inf
        return float(strip.losses(inside, c, a, bg).sum())

    c0, a0 = guess
    inner = [q for q in rows if abs(centres[q] - c0) < a0] or rows
    start_inside = {n: float(np.median([init[q][n] for q in inner])) for n in names}
    u0 = np.array(_encode(rheo, start_inside) + [c0 * 1e3, a0 * 1e3] + _encode(rheo, background))
    first = loss1(u0)
    if not math.isfinite(first):
        return None
    # trust-region least squares on the strip's peak residuals (their sum of squares is the sum of
    # the windows' eq. 23 squared) in the disc's near edge c - a, so that the push's clearance is a
    # bound
    lo, hi = (np.array(v) for v in zip(*(_log_bounds(rheo, bounds, n) for n in names)))
    edge_lo, edge_hi = clear * 1e3, float(strip.lines[-1]) * 1e3
    lower = np.concatenate([lo, [edge_lo, MIN_RADIUS * 1e3], lo])
    upper = np.concatenate([hi, [edge_hi, MAX_RADIUS * window * 1e3], hi])

    def to_edge(u: np.ndarray) -> np.ndarray:
        return np.concatenate([u[:p], [u[p] - u[p + 1]], u[p + 1 :]])

    def from_edge(w: np.ndarray) -> np.ndarray:
        return np.concatenate([w[:p], [w[p] + w[p + 1]], w[p + 1 :]])

    def residuals1(w: np.ndarray) -> np.ndarray:
        inside, c, a = _decode(rheo, from_edge(w))
        return torch.cat(strip.residuals(inside, c, a, _medium(rheo, w[p + 2 :]))).numpy()

    u = from_edge(_least_squares(residuals1, to_edge(u0), lower, upper))
    if not loss1(u) <= first:
        return None
    disc, c, a = _decode(rheo, u)
    background = strip.background = _medium(rheo, u[p + 2 :])
    if c - a - H_MM * 1e-3 < clear or a - H_MM * 1e-3 < MIN_RADIUS:
        # a disc at the edge of what the fit admits (against the push, or vanishing) is no
        # inclusion the field resolves, and its std's steps would leave the admitted discs
        return None
    # stage 2: the windows centred inside the disc, each its own medium as the disc's; with
    # ``outside``, also every other window, each its own background
    positions = rows + others
    wins = [win[q] for q in positions]
    inside_of = {j: abs(centres[q] - c) < a for j, q in enumerate(positions)}
    cov1 = _disc_covariance(rheo, strip, disc, c, a)

    def clear_of_edge(q: int) -> bool:
        # a window centred within 2 std of the fitted edge (or one line spacing) may lie on either
        # side of it: its medium is not the one side's, and it keeps its uniform fit
        s = 1.0 if centres[q] >= c else -1.0
        g = torch.tensor([-s, -1.0], dtype=F64)  # d (|x - c| - a) / d (c, a)
        var = float(g @ cov1[p : p + 2, p : p + 2] @ g)
        sd = math.sqrt(var) if math.isfinite(var) and var >= 0 else math.inf
        return abs(abs(centres[q] - c) - a) > max(2.0 * sd, spacing)

    spacing = float(np.min(np.diff(strip.lines))) if strip.lines.size > 1 else 0.0
    chosen = [j for j, q in enumerate(positions) if (inside_of[j] or outside) and clear_of_edge(q)]
    if not any(inside_of[j] for j in chosen):
        return None
    fits = []
    ones = {j: _Strip(rheo, [wins[j]], acq_full, background) for j in chosen}
    for j in chosen:
        one = ones[j]
        if inside_of[j]:

            def res2(w: np.ndarray, one=one) -> np.ndarray:
                return one.residuals(_medium(rheo, w), c, a)[0].numpy()

        else:

            def res2(w: np.ndarray, one=one) -> np.ndarray:
                return one.residuals(disc, c, a, _medium(rheo, w))[0].numpy()

        start = disc if inside_of[j] else background
        own = _medium(rheo, _least_squares(res2, np.array(_encode(rheo, start)), lo, hi))
        loss = one.losses(own, c, a) if inside_of[j] else one.losses(disc, c, a, own)
        fits.append((j, own, float(loss[0])))
    std, disc_std = _std(rheo, ones, wins, fits, disc, c, a, background, inside_of, cov1)
    held = [False] * len(fits)
    if held_above is not None:
        # a window inside a disc narrower than it sees too little of the disc to tell its own
        # medium (a parameter's std beyond ``held_above``): the disc's, from all its lines, stands
        for k, (j, own, _) in enumerate(fits):
            if inside_of[j] and not all(std[n][k] <= held_above * abs(own[n]) for n in names):
                fits[k] = (j, dict(disc), float(ones[j].losses(disc, c, a)[0]))
                for n in names:
                    std[n][k] = disc_std[n]
                held[k] = True
    kept = [positions[j] for j, _, _ in fits]
    return {
        "kept": kept,
        "params": {n: [own[n] for _, own, _ in fits] for n in names},
        "std": std,
        "objective": [math.sqrt(max(f, 0.0)) for _, _, f in fits],
        "cells": [wins[j].cells for j, _, _ in fits],
        "held": held,
        "centre": c,
        "radius": a,
        "disc": disc,
        "disc_std": disc_std,
    }


def _disc_covariance(rheo, strip, disc: dict, c: float, a: float) -> torch.Tensor:
    """Stage 1's Gauss-Newton covariance [2 P + 2, 2 P + 2] of the disc's (log) medium, centre and
    radius (m), then the background's (log) medium (``strip.background``)."""
    names, p = rheo.names, len(rheo.names)
    hm = H_MM * 1e-3
    bg = strip.background
    base1 = torch.cat(strip.residuals(disc, c, a))

    def col1(plus, minus, h):
        return (torch.cat(strip.residuals(*plus)) - torch.cat(strip.residuals(*minus))) / (2 * h)

    cols = [col1((_step(rheo, disc, n, H_LOG), c, a), (_step(rheo, disc, n, -H_LOG), c, a), H_LOG) for n in names]
    cols += [col1((disc, c + hm, a), (disc, c - hm, a), hm), col1((disc, c, a + hm), (disc, c, a - hm), hm)]
    cols += [
        col1((disc, c, a, _step(rheo, bg, n, H_LOG)), (disc, c, a, _step(rheo, bg, n, -H_LOG)), H_LOG) for n in names
    ]
    jac = torch.stack(cols, -1)
    dof = max(sum(w.cells for w in strip.wins) - (2 * p + 2), 1.0)
    # the windows overlap: each line enters as many of them as cover it, its data counted once
    overlap = sum(w.x.numel() for w in strip.wins) / strip.lines.size
    return _inverse(jac.T @ jac) * float((base1 * base1).sum()) / dof * overlap


def _std(rheo, ones, wins, fits, disc, c, a, background, inside_of, cov1) -> tuple[dict, dict]:
    """Each refitted window's std (module docstring; ``ones``: stage 2's record of each window
    alone), and the std of stage 1's disc (its medium's, its centre's and its radius's, m:
    ``cov1``, :func:`_disc_covariance`). A window centred
    outside the disc (``inside_of[j]`` false) has its own background for parameters and the disc
    (its medium and geometry, stage 1's covariance) for its path."""
    names, p = rheo.names, len(rheo.names)
    hm = H_MM * 1e-3
    # the path inside: the background's (log) parameters, then the geometry (c, a), stage 1's jointly
    order = [*range(p + 2, 2 * p + 2), p, p + 1]
    cov_path = cov1[order][:, order]
    cov_disc = cov1[: p + 2, : p + 2]
    own_res = []
    for j, own, _ in fits:
        one = ones[j]
        inner = inside_of[j]
        # (the window's medium, its path's medium): the disc's and the background's inside, swapped outside
        pair = (own, background) if inner else (disc, own)
        own_res.append((one, own, inner, one.residuals(pair[0], c, a, pair[1])[0]))
    s2 = sum(float((r * r).sum()) for *_, r in own_res) / sum(max(wins[j].cells - p, 1.0) for j, _, _ in fits)
    out: dict[str, list] = {n: [] for n in names}
    for one, own, inner, _ in own_res:
        path_medium = background if inner else disc

        def res(mine=own, cc=c, aa=a, other=path_medium, one=one, inner=inner):
            return one.residuals(mine, cc, aa, other)[0] if inner else one.residuals(other, cc, aa, mine)[0]

        a_cols = [(res(_step(rheo, own, n, H_LOG)) - res(_step(rheo, own, n, -H_LOG))) / (2 * H_LOG) for n in names]
        b_cols = [
            (res(other=_step(rheo, path_medium, n, H_LOG)) - res(other=_step(rheo, path_medium, n, -H_LOG)))
            / (2 * H_LOG)
            for n in names
        ]
        b_cols += [(res(cc=c + hm) - res(cc=c - hm)) / (2 * hm), (res(aa=a + hm) - res(aa=a - hm)) / (2 * hm)]
        am, bm = torch.stack(a_cols, -1), torch.stack(b_cols, -1)
        inv = _inverse(am.T @ am)
        sens = -inv @ (am.T @ bm)  # d own / d path: the path medium's (log) parameters, then c, a in m
        # inside, the path is the background and the geometry; outside, the disc: its medium and geometry jointly
        var = torch.diagonal(inv) * s2 + torch.diagonal(sens @ (cov_path if inner else cov_disc) @ sens.T)
        for i, n in enumerate(names):
            v = float(var[i])
            sd = math.sqrt(max(v, 0.0)) if math.isfinite(v) else math.inf
            out[n].append(sd * own[n] if rheo.parameter(n).log else sd)
    disc_std = {}
    for i, n in enumerate(names):
        v = float(cov1[i, i])
        sd = math.sqrt(max(v, 0.0)) if math.isfinite(v) else math.inf
        disc_std[n] = sd * disc[n] if rheo.parameter(n).log else sd
    disc_std["centre"], disc_std["radius"] = (math.sqrt(max(float(cov1[p + i, p + i]), 0.0)) for i in range(2))
    return out, disc_std


def inclusion_fits(
    items: list[SWEData],
    ranges: list[tuple | None],
    est: dict[str, np.ndarray],
    profile: dict,
    *,
    x: np.ndarray,
    starts: Sequence[int],
    n_lines: int,
    centres: np.ndarray,
    shape: tuple[int, int],
    rheo: Any,
    opts: Any,
    window: float,
    level: float,
    held_above: float | None = None,
) -> list[tuple[int, dict[str, Any]]]:
    """(window, fit) for every window of a map that the inclusion path refits (module docstring);
    ``fit``: ``params`` and ``std`` (dicts of floats), ``objective`` (eq. 23), ``cells``,
    ``held`` (:func:`inclusion_refit`, ``held_above``), ``centre`` and ``radius``
    (m), ``disc`` (stage 1's medium of the disc, a dict of floats) and ``disc_std`` (its std, and
    the centre's and radius's, m)."""
    nz, nw = shape
    found = near_change(profile, shape, centres, level)
    if found is None:
        return []
    names, pooled = rheo.names, profile["valid"]
    near_pos, x_c = found
    last = np.array([x[s + n_lines - 1] for s in starts])
    step = float(centres[1] - centres[0]) if nw > 1 else window
    out = []
    for iz in range(nz):
        row = iz * nw
        g = est["G0"][row : row + nw]
        ok = pooled[row : row + nw] & np.isfinite(g) & (g > 0)
        logs = np.where(ok, np.log(np.where(ok, g, 1.0)), np.nan)
        before = [iw for iw in near_pos if last[iw] < x_c and ok[iw]]
        if not before:
            continue
        found = returning_run(logs, int(near_pos[-1]), level)
        if found is None:
            continue
        run, back = found
        excess = np.abs(logs[run] - logs[near_pos[-1]])
        c0 = float(np.sum(centres[run] * excess) / np.sum(excess))
        a0 = max(0.5 * (centres[run[-1]] - centres[run[0]] + step), MIN_RADIUS * 4)
        disc = list(range(int(near_pos[-1]) + 1, min(back + 2, nw)))
        init = [{n: float(est[n][row + iw]) for n in names} for iw in range(nw)]
        got = inclusion_refit(
            items[row : row + nw],
            ranges[row : row + nw],
            before,
            disc,
            init,
            centres,
            (c0, a0),
            window,
            rheo,
            opts,
            outside=True,
            held_above=held_above,
        )
        if got is None:
            continue
        for j, iw in enumerate(got["kept"]):
            fit = {k: {n: got[k][n][j] for n in names} for k in ("params", "std")}
            fit.update(objective=got["objective"][j], cells=got["cells"][j], centre=got["centre"], radius=got["radius"])
            fit.update(held=got["held"][j])
            fit.update(disc=got["disc"], disc_std=got["disc_std"])
            out.append((row + iw, fit))
    return out


def path_fits(
    path: str, items, ranges, est, profile, *, held_above: float | None = None, **where
) -> list[tuple[int, dict[str, Any]]]:
    """(window, fit) of a map's path (``MapOptions.path``: "layered", "inclusion" or "auto"):
    :func:`tpm_torch.map_path.layered_fits`, :func:`inclusion_fits` (``held_above`` theirs), or per
    depth strip the inclusion path's fits where it finds a disc and the layered path's elsewhere.
    Both read the first fits, each computed before either is applied; a layered fit has an
    ``interface``."""
    discs = inclusion_fits(items, ranges, est, profile, held_above=held_above, **where) if path != "layered" else []
    halves = layered_fits(items, ranges, est, profile, held_above=held_above, **where) if path != "inclusion" else []
    nw = where["shape"][1]
    with_disc = {i // nw for i, _ in discs}
    return discs + [(i, f) for i, f in halves if i // nw not in with_disc]


def keep_path_fits(fits, est, std, objective, cells, names, size: int) -> dict[str, np.ndarray]:
    """Apply the fits of :func:`path_fits` to a map of ``size`` windows: each one that matches its
    window's peaks no worse than the uniform fit (eq. 23, ``objective``) replaces that window's
    ``est``, ``std``, ``objective`` and ``cells`` in place. Returns the map's quality arrays of its
    path: ``interface`` (m), ``disc_<parameter>``, ``disc_centre``, ``disc_radius`` (m), each
    with its ``_std``, NaN where no such refit is kept, and ``disc_held`` (1 where a window took the
    disc's medium, 0 at the other disc refits, NaN elsewhere). No fits: the arrays all NaN."""
    marks = {"interface": np.full(size, np.nan)}
    disc_keys = [f"disc_{n}" for n in (*names, "centre", "radius")]
    marks.update({k: np.full(size, np.nan) for k in disc_keys + [f"{k}_std" for k in disc_keys]})
    marks["disc_held"] = np.full(size, np.nan)
    for i, fit in fits:
        if not fit["objective"] <= objective[i]:
            continue  # the path's model matches this window's peaks no better than a uniform medium
        for n in names:
            est[n][i], std[n][i] = fit["params"][n], fit["std"][n]
        objective[i], cells[i] = fit["objective"], fit["cells"]
        if "interface" in fit:
            marks["interface"][i] = fit["interface"]
            continue
        marks["disc_held"][i] = float(fit["held"])
        for n in (*names, "centre", "radius"):
            value = fit["disc"][n] if n in names else fit[n]
            marks[f"disc_{n}"][i], marks[f"disc_{n}_std"][i] = value, fit["disc_std"][n]
    return marks


def check_path(path: str, opts: Any, rheo: Any, prior_only: bool) -> None:
    """Refuse a path (``MapOptions.path`` other than "uniform") whose model is not the map's: the
    paths' models (two half-spaces, the disc's exact field) are 2D line pushes read in G0's
    profile; warn that a prior-only map, which refits nothing, ignores it."""
    if path == "uniform":
        return
    if opts.dims != 2 or opts.push_sigma_z is not None:
        raise ValueError(f"path {path!r} models a 2D line push; got a finite push (push_sigma_z {opts.push_sigma_z!r})")
    if "G0" not in rheo.names:
        raise ValueError(f"path {path!r} follows the map's G0 profile; model {rheo.name!r} has {list(rheo.names)}")
    if prior_only:
        warnings.warn(
            f"local map: path {path!r} has no effect on a prior-only map (the paths refit refined windows)",
            stacklevel=3,
        )
