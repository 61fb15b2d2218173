"""The layered path of a map's windows by a change: refits by two half-spaces.

A window beyond a change of the medium sees a wave that crossed the change: its spectrum carries
the near medium's delay and loss, which a uniform model from the push ascribes to the window's own
medium; a window before it holds the change's reflection, and one across it two media.
:func:`layered_refit` refits one depth strip's windows by
:func:`tpm_torch.forward.layered.two_layer_velocity` in three stages:

1. the near medium and the interface, from the windows that lie entirely before the change (their
   incident and reflected waves modelled; the far medium held at the far windows' median first fit);
2. each far window's own medium, the near medium and the interface held;
3. each window centred before the interface, its own near medium, the far medium (the median of
   stage 2's) and the interface held.

The far windows are those in the changed medium (:func:`changed_run`), with the windows across
the interface centred beyond it: a medium that returns beyond the change (an inclusion's far
side) is not a half-space, and its windows keep their fit, as does a window centred within twice
the interface's std of it or within a line pitch, and a window across the interface whose refit
leaves a std above the map's limit.

Each refit's std takes in the path's uncertainty (beyond the interface the near medium's and the
interface's, stage 1's covariance carried through the window's sensitivity to them; before it the
far medium's and the interface's): what a far window reads of tau moves several times as much as
the near medium's tau (``docs/benchmarks/layered.md``). A far window whose G0 departs from the
median of the far windows before it by more than the map's change level lies beyond a second
change, which two half-spaces do not hold: it and the windows after it keep their first fit.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .forward.layered import two_layer_velocity
from .io import SWEData
from .map_record import profile_logs, uniform_changes
from .objective import objective
from .peaks import twin_peaks

__all__ = ["layered_fits", "layered_refit", "changed_run", "near_change", "LBFGS_ITERATIONS"]

#: L-BFGS iterations of each stage
LBFGS_ITERATIONS = 40
#: central-difference step of the std, in the log parameters and in the interface (m)
H_LOG, H_INTERFACE = 1e-3, 1e-5
F64 = torch.float64


class _Window:
    """One window: its data's peaks on its own acquisition and ranges."""

    def __init__(self, item: SWEData, ranges: tuple, opts: Any, n_params: int) -> None:
        fr, kr = ranges
        self.acq = opts.processed(opts.acquisition(item), fr, kr, n_params)
        self.ranges, self.nt = (fr, kr), item.t.size
        self.x = torch.as_tensor(np.asarray(item.x), dtype=F64)
        self.meas = twin_peaks(torch.as_tensor(np.asarray(item.v), dtype=F64), self.acq, fr, kr)
        nfx, nft = self.acq.fft_shape
        self.cells = float(self.meas.f.numel() * (self.acq.nt / nft) + self.meas.k.numel() * (self.acq.nx / nfx))

    def residuals(self, v: Tensor) -> Tensor:
        """Relative peak residuals [N] of the model record ``v``: their sum of squares is eq. 23 squared."""
        sim = twin_peaks(v, self.acq, *self.ranges)
        rk = (sim.k_of_f - self.meas.k_of_f) / self.meas.k_of_f.norm()
        rf = (sim.f_of_k - self.meas.f_of_k) / self.meas.f_of_k.norm()
        return torch.cat([rk, rf])

    def loss(self, v: Tensor) -> Tensor:
        return objective(self.meas, twin_peaks(v, self.acq, *self.ranges), squared=True).reshape(())


class _Problem:
    """The two-half-space records of a set of windows (one batched call on the longest record)."""

    def __init__(self, rheo: Any, wins: list[_Window], acq_full: Any) -> None:
        self.rheo, self.wins, self.acq = rheo, wins, acq_full
        self.lines = torch.stack([w.x for w in wins])

    def fields(self, far: dict, near: dict, d: Tensor) -> list[Tensor]:
        b = len(self.wins)
        far = {n: v.reshape(-1).expand(b) if v.numel() == 1 else v for n, v in far.items()}
        v = two_layer_velocity(self.rheo, far, near, d.reshape(1).expand(b), self.acq, lines=self.lines)
        return [v[j, :, : w.nt] for j, w in enumerate(self.wins)]

    def losses(self, far: dict, near: dict, d: Tensor) -> Tensor:
        return torch.stack([w.loss(f) for w, f in zip(self.wins, self.fields(far, near, d))])

    def residuals(self, far: dict, near: dict, d: Tensor) -> list[Tensor]:
        return [w.residuals(f) for w, f in zip(self.wins, self.fields(far, near, d))]


def _minimise(loss, u0: Tensor) -> tuple[Tensor, float, float]:
    """u at the end of L-BFGS from ``u0`` on ``loss`` (strong Wolfe), the loss there and at the start."""
    u = u0.clone().requires_grad_(True)
    with torch.no_grad():
        start = float(loss(u))
    opt = torch.optim.LBFGS([u], lr=1.0, max_iter=LBFGS_ITERATIONS, line_search_fn="strong_wolfe")

    def closure() -> Tensor:
        opt.zero_grad()
        total = loss(u)
        total.backward()
        return total

    if math.isfinite(start):
        opt.step(closure)
    with torch.no_grad():
        end = float(loss(u))
    return u.detach(), end, start


def _log_step(rheo: Any, p: dict, name: str, h: float) -> dict:
    """``p`` with parameter ``name`` moved by h in its log (or by h where it is not a log parameter)."""
    out = dict(p)
    out[name] = p[name] * math.exp(h) if rheo.parameter(name).log else p[name] + h
    return out


def layered_fits(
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
    """(window, fit) for every window of a map (``items``, ``ranges`` and the first fit's ``est``,
    depth-major over ``shape`` = (strips, positions)) that two half-spaces refit: where the map's G0
    ``profile`` (as :func:`tpm_torch.map_record.changes_ahead` reads it) shows the medium uniform
    from the push up to a change, each strip's windows in the changed medium (:func:`changed_run`)
    refitted by :func:`layered_refit` through the windows entirely before the change. ``fit``:
    ``params`` and ``std`` (dicts of floats), ``objective`` (eq. 23), ``cells`` and ``interface`` (m)."""
    nz, nw = shape
    found = near_change(profile, shape, centres, level)
    if found is None:
        return []
    names, pooled = rheo.names, profile["valid"]
    near_pos, x_c = found
    last = np.array([x[s + n_lines - 1] for s in starts])
    first = np.array([x[s] for s in starts])
    run = changed_run(profile_logs(profile, nz, nw)[0], first, x_c, int(near_pos[-1]), level)
    out = []
    for iz in range(nz):
        row = iz * nw
        before = [iw for iw in near_pos if last[iw] < x_c and pooled[row + iw]]
        beyond = [iw for iw in run if np.isfinite(est[names[0]][row + iw])]
        if not before or not beyond:
            continue
        init = [{n: float(est[n][row + iw]) for n in names} for iw in range(nw)]
        # the positions before the run: each refitted for its own medium on its centre's side of
        # the interface the path finds
        across = list(range(beyond[0]))
        got = layered_refit(
            items[row : row + nw],
            ranges[row : row + nw],
            before,
            beyond,
            init,
            x_c,
            window,
            rheo,
            opts,
            level,
            across=across,
            centres=centres,
            lasts=last,
            held_above=held_above,
        )
        if got is None:
            continue
        for j, iw in enumerate(got["kept"]):
            fit = {k: {n: got[k][n][j] for n in names} for k in ("params", "std")}
            fit.update(objective=got["objective"][j], cells=got["cells"][j], interface=got["interface"])
            out.append((row + iw, fit))
    return out


def near_change(profile: dict, shape: tuple[int, int], centres: np.ndarray, level: float):
    """(the positions the map's G0 ``profile`` shows uniform from the push with a change ahead, the
    change's x, m: :func:`tpm_torch.map_record.uniform_changes` at the last of them), or None
    where there are none."""
    ahead, at = uniform_changes(profile, *shape, centres, level)
    if not ahead.any():
        return None
    near_pos = np.flatnonzero(ahead)
    return near_pos, float(at[near_pos[-1]])


def changed_run(logs: np.ndarray, first_lines: np.ndarray, change: float, near: int, level: float) -> list[int]:
    """The window positions in the changed medium: of the positions whose first line lies beyond
    ``change`` (m), those whose profile value (``logs``, log G0 per position, NaN where none is
    valid) departs from the near position ``near``'s by more than log(1 + ``level``), in the
    direction of the most different value ahead of it; from the first such position (those before
    it, which a uniform model reads short of the change, are not in it) to the last before one back
    within that level of the near value (an inclusion's far side, where the medium returns).
    Positions without a value are passed over."""
    later = near + 1 + np.flatnonzero(np.isfinite(logs[near + 1 :]))
    if not np.isfinite(logs[near]) or later.size == 0:
        return []
    sign = np.sign(logs[later[np.argmax(np.abs(logs[later] - logs[near]))]] - logs[near])
    run: list[int] = []
    for iw in range(near + 1, logs.size):
        if first_lines[iw] < change or not np.isfinite(logs[iw]):
            continue
        if sign * (logs[iw] - logs[near]) > math.log1p(level):
            run.append(iw)
        elif run:
            break
    return run


def layered_refit(
    items: list[SWEData],
    ranges: list[tuple | None],
    near_positions: Sequence[int],
    far_positions: Sequence[int],
    init: list[dict[str, float]],
    interface: float,
    window: float,
    rheo: Any,
    opts: Any,
    level: float,
    across: Sequence[int] = (),
    centres: Sequence[float] | None = None,
    lasts: Sequence[float] | None = None,
    held_above: float | None = None,
) -> dict[str, Any] | None:
    """Refit one strip's windows ``far_positions`` by two half-spaces (module docstring).

    ``across``: further positions (before ``far_positions``), refitted where their centre
    (``centres``, m, by position) lies clear of the fitted interface: for the near medium before
    it, for the far one beyond it where their last line (``lasts``, m) reaches it. Such a window
    whose refit leaves a parameter's std above ``held_above`` times its value keeps its first fit
    (a uniform fit across the change, whose variation term the map adds).

    ``items``, ``ranges`` and ``init`` (the first fit's estimates) are indexed by position;
    ``interface`` (m) is the map's estimate of the change, and the fitted one stays within
    ``window`` / 2 of it and before the first far window's first line.

    Returns None where the refit cannot be done (no windows, a fit that does not lower its
    objective, a non-finite field), else ``params`` and ``std`` (dicts of lists over ``kept``, the
    positions refitted), ``objective`` (eq. 23), ``cells`` and ``interface`` (m).
    """
    names, p = rheo.names, len(rheo.names)
    near_rows = [q for q in near_positions if ranges[q] is not None]
    far_rows = [q for q in far_positions if ranges[q] is not None]
    if not near_rows or not far_rows:
        return None
    bounds = rheo.bounds(opts.bounds)
    across = [q for q in across if ranges[q] is not None] if centres is not None and lasts is not None else []
    longest = max(near_rows + far_rows + across, key=lambda q: items[q].t.size)
    acq_full = opts.acquisition(items[longest])
    nears = _Problem(rheo, [_Window(items[q], ranges[q], opts, p) for q in near_rows], acq_full)
    fars = _Problem(rheo, [_Window(items[q], ranges[q], opts, p) for q in far_rows], acq_full)
    lo = interface - window / 2
    hi = min(interface + window / 2, float(min(w.x[0] for w in fars.wins)))
    if not hi > lo or not lo > 0:
        return None

    def tensor(values: dict[str, float]) -> dict[str, Tensor]:
        return {n: torch.tensor([values[n]], dtype=F64) for n in names}

    far_median = tensor({n: float(np.median([init[q][n] for q in far_rows])) for n in names})
    near_start = tensor({n: float(np.median([init[q][n] for q in near_rows])) for n in names})

    s0 = math.log((interface - lo) / (hi - interface)) if lo < interface < hi else 0.0

    def place(s: Tensor) -> Tensor:
        return lo + (hi - lo) * torch.sigmoid(s)

    # stage 1: the near medium, shared by the windows before the change, and the interface (the
    # reflection's delay in their records)
    def near_loss(u: Tensor) -> Tensor:
        return nears.losses(far_median, rheo.from_unconstrained(u[:p].reshape(1, p), bounds), place(u[p:])).sum()

    u1 = torch.cat([rheo.to_unconstrained(near_start, bounds).reshape(-1), torch.tensor([s0], dtype=F64)])
    u_near, end1, start1 = _minimise(near_loss, u1)
    if not (math.isfinite(end1) and end1 <= start1):
        return None
    near = {n: v.detach() for n, v in rheo.from_unconstrained(u_near[:p].reshape(1, p), bounds).items()}
    d = place(u_near[p:]).detach()

    # stage 2: each far window's medium, the near medium and the interface held; the windows
    # across the interface whose centre lies beyond it join them (their uniform fits read the two
    # media as one); a window centred within twice the interface's std of it, or within a line
    # pitch (the interface lies between two lines), keeps its first fit, its side not known
    with torch.no_grad():
        cov_path = _path_covariance(rheo, nears, near, d, far_median)
    pitch = float(np.median(np.diff(np.asarray(items[longest].x))))
    clear = max(2 * math.sqrt(max(float(cov_path[-1, -1]), 0.0)), pitch)
    across = [q for q in across if abs(centres[q] - float(d)) > clear]
    joined = [q for q in across if centres[q] > float(d) and lasts[q] >= float(d)]
    if joined:
        far_rows = joined + far_rows
        fars = _Problem(rheo, [_Window(items[q], ranges[q], opts, p) for q in joined] + fars.wins, acq_full)
    nf = len(far_rows)

    def far_loss(u: Tensor) -> Tensor:
        return fars.losses(rheo.from_unconstrained(u.reshape(nf, p), bounds), near, d).sum()

    # the joined windows start from the far medium their uniform fits fall short of
    first = {n: float(far_median[n]) for n in names}
    start = [first if q in joined else init[q] for q in far_rows]
    u0 = rheo.to_unconstrained({n: torch.tensor([s[n] for s in start], dtype=F64) for n in names}, bounds)
    u_far, end2, start2 = _minimise(far_loss, u0.reshape(-1))
    if not (math.isfinite(end2) and end2 <= start2):
        return None
    with torch.no_grad():
        far = rheo.from_unconstrained(u_far.reshape(nf, p), bounds)
        final = fars.losses(far, near, d)
        std = _side_std(rheo, fars.residuals, fars.wins, far, near, d, cov_path)
    values = {n: far[n].tolist() for n in names}
    # a second change: a window of the run whose G0 departs from the run's windows before it
    nj = len(joined)
    g = np.asarray(values[names[0]])[nj:]
    kept = nf
    for j in range(1, nf - nj):
        if abs(g[j] / float(np.median(g[:j])) - 1) > level:
            kept = nj + j
            break
    take = [j for j in range(kept) if not (j < nj and _loose(rheo, values, std, j, held_above))]
    values = {n: [v[j] for j in take] for n, v in values.items()}
    std = {n: [v[j] for j in take] for n, v in std.items()}
    objective = np.sqrt(final.numpy())
    out = {
        "params": values,
        "std": std,
        "objective": [float(objective[j]) for j in take],
        "cells": [fars.wins[j].cells for j in take],
        "kept": [far_rows[j] for j in take],
        "interface": float(d),
    }
    # stage 3: the windows centred before the interface (their record holds its reflection, or
    # their lines reach it), each its own near medium, the far one (the median of the kept far
    # fits) and the interface held
    sides = [q for q in across if centres[q] < float(d)]
    if sides:
        wins = [_Window(items[q], ranges[q], opts, p) for q in sides]
        got = _near_side(rheo, wins, acq_full, bounds, near, out, d, cov_path)
        if got is not None:
            take = [j for j in range(len(sides)) if not _loose(rheo, got["params"], got["std"], j, held_above)]
            for k in ("params", "std"):
                out[k] = {n: [got[k][n][j] for j in take] + out[k][n] for n in names}
            out["objective"] = [got["objective"][j] for j in take] + out["objective"]
            out["cells"] = [got["cells"][j] for j in take] + out["cells"]
            out["kept"] = [sides[j] for j in take] + out["kept"]
    return out


def _loose(rheo, params: dict, std: dict, j: int, limit: float | None) -> bool:
    """Whether fit ``j`` leaves a parameter's std above ``limit`` times its value (never without a limit)."""
    return limit is not None and any(
        not (math.isfinite(std[n][j]) and std[n][j] <= limit * abs(params[n][j])) for n in rheo.names
    )


def _near_side(
    rheo, wins: list, acq_full, bounds, near: dict, far_out: dict, d: Tensor, cov_path: Tensor
) -> dict | None:
    """Stage 3 of :func:`layered_refit`: each of ``wins`` (across the interface ``d``, centred
    before it) fitted for its own near medium from stage 1's ``near``, the far medium held at the
    median of the kept far fits ``far_out`` (their ``params`` and ``std``). The std takes in the
    held medium's (the median far window's relative std) and the interface's (stage 1's
    ``cov_path``). None where no far window was kept or the fit does not lower its objective."""
    names, p, m = rheo.names, len(rheo.names), len(wins)
    if not far_out["kept"]:
        return None
    prob = _Problem(rheo, wins, acq_full)
    held = {n: torch.tensor([float(np.median(far_out["params"][n]))], dtype=F64) for n in names}

    def loss(u: Tensor) -> Tensor:
        return prob.losses(held, rheo.from_unconstrained(u.reshape(m, p), bounds), d).sum()

    start = {n: v.reshape(1).expand(m) for n, v in near.items()}
    u, end, begin = _minimise(loss, rheo.to_unconstrained(start, bounds).reshape(-1))
    if not (math.isfinite(end) and end <= begin):
        return None
    rel = [
        float(np.median(np.asarray(far_out["std"][n]) / np.asarray(far_out["params"][n])))
        if rheo.parameter(n).log
        else float(np.median(far_out["std"][n]))
        for n in names
    ]
    cov_held = torch.diag(torch.tensor([r * r for r in rel] + [float(cov_path[-1, -1])], dtype=F64))

    def residuals(own: dict, far: dict, dd: Tensor) -> list[Tensor]:
        return prob.residuals(far, own, dd)

    with torch.no_grad():
        own = rheo.from_unconstrained(u.reshape(m, p), bounds)
        final = prob.losses(held, own, d)
        std = _side_std(rheo, residuals, wins, own, held, d, cov_held)
    return {
        "params": {n: own[n].tolist() for n in names},
        "std": std,
        "objective": np.sqrt(final.numpy()).tolist(),
        "cells": [w.cells for w in wins],
    }


def _side_std(rheo, residuals, wins: list, own: dict, held: dict, d: Tensor, cov_path: Tensor) -> dict:
    """Per window, the std of each of its own parameters ``own`` (dict of [M]): the Gauss-Newton
    covariance of its residuals in its log parameters (its residual variance per independent
    cell, as the fit's curvature std), plus the path's covariance ``cov_path`` (the held medium's
    log parameters and the interface) carried through the window's sensitivity to the path.
    ``residuals(own, held, d)`` gives the windows' residuals."""
    names, p = rheo.names, len(rheo.names)
    base = residuals(own, held, d)
    path = _path_steps(rheo, held, d)
    j_own = [
        _diff(
            residuals(_log_step(rheo, own, n, H_LOG), held, d),
            residuals(_log_step(rheo, own, n, -H_LOG), held, d),
            H_LOG,
        )
        for n in names
    ]
    j_path = [_diff(residuals(own, *plus), residuals(own, *minus), h) for plus, minus, h in path]
    out: dict[str, list] = {n: [] for n in names}
    for j, (w, r) in enumerate(zip(wins, base)):
        a = torch.stack([j_own[i][j] for i in range(p)], -1)  # [N, P]
        b = torch.stack([col[j] for col in j_path], -1)  # [N, P + 1]
        s2 = float((r * r).sum()) / max(w.cells - p, 1.0)
        cov = _inverse(a.T @ a) * s2
        sens = -_inverse(a.T @ a) @ (a.T @ b)  # d theta / d path, [P, P + 1]
        var = torch.diagonal(cov) + torch.diagonal(sens @ cov_path @ sens.T)
        for i, n in enumerate(names):
            v = float(var[i])
            sd = math.sqrt(max(v, 0.0)) if math.isfinite(v) else math.inf
            out[n].append(sd * float(own[n][j]) if rheo.parameter(n).log else sd)
    return out


def _diff(plus: list[Tensor], minus: list[Tensor], h: float) -> list[Tensor]:
    return [(a - b) / (2 * h) for a, b in zip(plus, minus)]


def _path_steps(rheo, near: dict, d: Tensor) -> list[tuple]:
    """((near, d) + step, (near, d) - step, h) for each path parameter: the held medium's
    (``near``) log parameters, then the interface."""
    steps = [((_log_step(rheo, near, n, H_LOG), d), (_log_step(rheo, near, n, -H_LOG), d), H_LOG) for n in rheo.names]
    return steps + [((near, d + H_INTERFACE), (near, d - H_INTERFACE), H_INTERFACE)]


def _path_covariance(rheo, nears: _Problem, near: dict, d: Tensor, far_median: dict) -> Tensor:
    """Covariance [P + 1, P + 1] of the path (the near medium's log parameters, the interface) from
    stage 1: Gauss-Newton over the near windows, their pooled residual variance per independent cell."""
    p = len(rheo.names)
    base = torch.cat(nears.residuals(far_median, near, d))
    cols = [
        torch.cat(_diff(nears.residuals(far_median, *plus), nears.residuals(far_median, *minus), h))
        for plus, minus, h in _path_steps(rheo, near, d)
    ]
    jac = torch.stack(cols, -1)
    dof = max(sum(w.cells for w in nears.wins) - (p + 1), 1.0)
    return _inverse(jac.T @ jac) * float((base * base).sum()) / dof


def _inverse(m: Tensor) -> Tensor:
    """Inverse of a symmetric normal matrix; inf where it is singular (a direction the peaks do not see)."""
    try:
        out = torch.linalg.inv(m)
    except RuntimeError:
        return torch.full_like(m, math.inf)
    return out if bool(torch.isfinite(out).all()) else torch.full_like(m, math.inf)
