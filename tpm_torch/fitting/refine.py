"""The fit driver: starts, batched L-BFGS, compass polish, verification of the end point, results.

Every (problem, start) pair is an independent row of the batched optimiser; rows never share a
line search, a curvature memory or a stopping decision, so a fit gives the same result alone and
inside a batch.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from ..io import SWEData
from ..optim import STATUS, batched_lbfgs
from ..rheology import RheologyModel, get_model
from .coordinates import theta_of_u, u_of_theta
from .options import SPECTRUM_FIELDS, FitOptions
from .problem import DTYPE, Objective, build_objective
from .quality import assess_quality
from .result import FitResult, normal_interval
from .starts import starts
from .uncertainty import CURVATURE_NOTE, curvature_std, independent_cells

__all__ = ["run", "solve", "Solution", "compass", "verify", "assess", "VERIFY_STEP", "POLISH_STEPS"]

_BOUND_TOL = 1e-4  # sigmoid within this of 0 or 1 counts as "on a bound"
#: compass steps of the polish, in search coordinates (log-parameters: 0.3 = 30 %)
POLISH_STEPS = (0.05,)
#: step of the final verification (1 % in log-parameters)
VERIFY_STEP = 0.01
#: eq. 23 squared below this is a noise-free match: no rough minima for the polish to escape
_SMOOTH_LOSS = 1e-6
#: relative decrease a compass neighbour needs to count as lower (rounding of a float64 objective)
_LOWER = 1e-9
#: L-BFGS iterations before the polish; trials per line search
_FIRST_STAGE = 12
_MAX_LS = 10
#: the line search's step floor in the box coordinates: a parameter change of about 1e-6 relative
_XTOL_BOX = 1e-6


@dataclass
class Verification:
    """Compass check of end points u [B, P]: whether each passed, and what it saw."""

    u: Tensor
    f: Tensor
    passed: Tensor  # [B] no neighbour lower, all finite
    flat: Tensor  # [B] every neighbour equal to the end point
    finite: Tensor  # [B] every neighbour finite
    lowest: Tensor  # [B] lowest neighbour loss
    moves: Tensor  # [B] moves made (each to a lower neighbour)
    nfev: Tensor  # [B]
    n_neighbours: int


def _offsets(p: int, stencil: str = "full") -> Tensor:
    """Neighbour directions: every corner, edge and face of the unit cube (3^P - 1, ``"full"``)
    or the 2P coordinate directions (``"axes"``, a positive spanning set: where the objective is
    smooth and not stationary, one of them descends for a small enough step)."""
    if stencil == "axes":
        eye = torch.eye(p, dtype=DTYPE)
        return torch.cat([eye, -eye])
    offs = torch.stack(torch.meshgrid(*([torch.tensor([-1.0, 0.0, 1.0], dtype=DTYPE)] * p), indexing="ij"), -1)
    offs = offs.reshape(-1, p)
    return offs[offs.abs().sum(-1) > 0]


@torch.no_grad()
def _own_bins(peaks, term, j: int):
    """The peaks of entry ``j`` of a term on that entry's own bins (its ranges are contiguous)."""
    f_sel = term.f_weight[j] > 0
    k_sel = term.k_weight[j] > 0
    return type(peaks)(peaks.k[k_sel], peaks.f_of_k[..., k_sel], peaks.f[f_sel], peaks.k_of_f[..., f_sel])


class Neighbours(NamedTuple):
    """The compass neighbours of n rows: their ``losses`` [n, M] and ``points`` [n, M, P]."""

    losses: Tensor
    points: Tensor


class CompassRun(NamedTuple):
    """Where a compass search (or the polish) left its rows: ``u`` [B, P], ``f`` [B], ``moves`` and
    ``nfev`` [B], and the neighbour losses of each row's last pass ``last`` [B, M]."""

    u: Tensor
    f: Tensor
    moves: Tensor
    nfev: Tensor
    last: Tensor


class Resumed(NamedTuple):
    """L-BFGS continued for some rows: ``u``, ``f``, iterations ``nit`` and ``nfev`` [B], and the
    L-BFGS ``status`` of the continued rows (-1 elsewhere) [B]."""

    u: Tensor
    f: Tensor
    nit: Tensor
    nfev: Tensor
    status: Tensor


@torch.no_grad()
def _neighbour_losses(
    obj: Objective, u: Tensor, rows: Tensor, *, h: float, stencil: str, coarse: bool = False
) -> Neighbours:
    """Losses [n, M] and points [n, M, P] of the M compass neighbours (search-coordinate step h,
    directions of ``stencil``) of the problem rows ``rows`` [n] at u [n, P] (``coarse``: by the
    float32 simulator)."""
    mdl, bnd = obj.model, obj.bounds
    n, p = u.shape
    offs = _offsets(p, stencil)
    m = offs.shape[0]
    theta = theta_of_u(mdl, bnd, u)
    cand = u_of_theta(mdl, bnd, (theta[:, None, :] + h * offs[None]).reshape(-1, p))
    exp_rows = (rows[:, None] * m + torch.arange(m)[None, :]).reshape(-1)
    many = obj.expanded(m)
    losses = many.loss(cand, exp_rows, coarse=True) if coarse else many.loss(cand, exp_rows)
    return Neighbours(losses.view(n, m), cand.view(n, m, p))


def compass(
    obj: Objective,
    u: Tensor,
    f: Tensor,
    *,
    rows: Tensor,
    h: float,
    passes: int,
    final_check: bool,
    stencil: str = "full",
    screen: bool = False,
) -> CompassRun:
    """Compass search at step h (directions of ``stencil``, see :func:`_offsets`) for the rows
    selected by the mask ``rows`` [B].

    Each pass evaluates the neighbours of the active rows and moves each to its lowest neighbour
    where that is lower; rows that did not move drop out. With ``final_check`` the last pass only
    evaluates. With ``screen`` the neighbours are ranked by the float32 simulator and only the
    lowest is evaluated in float64, which decides the move (every move lowers the float64
    objective; nfev counts both).
    """
    n = u.shape[0]
    u, f = u.clone(), f.clone()
    moved = torch.zeros(n, dtype=torch.long)
    nfev = torch.zeros(n, dtype=torch.long)
    m = _offsets(u.shape[1], stencil).shape[0]
    last = torch.full((n, m), math.nan, dtype=DTYPE)
    active = rows.clone()
    for k in range(passes):
        idx = torch.nonzero(active).flatten()
        if idx.numel() == 0:
            break
        fc, cand = _neighbour_losses(obj, u[idx], idx, h=h, stencil=stencil, coarse=screen)
        nfev[idx] += m
        last[idx] = fc
        if final_check and k == passes - 1:
            break
        fc_ok = torch.where(torch.isfinite(fc), fc, torch.full_like(fc, math.inf))
        j = torch.argmin(fc_ok, 1)
        fbest = fc_ok[torch.arange(idx.numel()), j]
        if screen:
            pick = cand[torch.arange(idx.numel()), j]
            fbest = obj.value(pick, idx)
            fbest = torch.where(torch.isfinite(fbest), fbest, torch.full_like(fbest, math.inf))
            nfev[idx] += 1
        better = fbest < f[idx] * (1 - _LOWER)
        go = idx[better]
        u[go] = cand[better, j[better]]
        f[go] = fbest[better]
        moved[go] += 1
        active = torch.zeros(n, dtype=torch.bool)
        active[go] = True
    return CompassRun(u, f, moved, nfev, last)


def verify(obj: Objective, u: Tensor, f: Tensor, *, h: float = VERIFY_STEP, moves: int = 4) -> Verification:
    """Compass check at step h along the 2P coordinate directions: move to a lower neighbour (at
    most ``moves`` times), then check. (The polish before it searches all 3^P - 1 directions.)"""
    n = u.shape[0]
    every_row = torch.ones(n, dtype=torch.bool)
    u2, f2, moved, nfev, last = compass(
        obj, u, f, rows=every_row, h=h, passes=moves + 1, final_check=True, stencil="axes"
    )
    finite = torch.isfinite(last).all(1)
    lowest = torch.where(torch.isfinite(last), last, torch.full_like(last, math.inf)).min(1).values
    passed = finite & (lowest >= f2 * (1 - _LOWER)) & torch.isfinite(f2)
    scale = f2.abs().clamp_min(1e-300)
    flat = finite & ((last - f2[:, None]).abs() <= 1e-12 * scale[:, None]).all(1)
    return Verification(u2, f2, passed & ~flat, flat, finite, lowest, moved, nfev, last.shape[1])


@torch.no_grad()
def gauss_newton_inverse(obj: Objective, u: Tensor, h: float = 0.01) -> Tensor:
    """Inverse of the Gauss-Newton matrix 2 J^T J of the loss at u [B, P], per row: [B, P, P].

    J is the Jacobian of the peak residuals (sum r^2 = loss) by central differences of step h in
    the unconstrained coordinates, evaluated for all rows and directions in one batch by the
    float32 simulator (on 16 noisy paper-grid fits its Jacobian rows equal the float64 ones to
    2e-4: the differences are > 4000 times the float32 peaks' error). Given to
    L-BFGS as its initial inverse Hessian, it makes the first step a Gauss-Newton step.
    """
    b, p = u.shape
    e = torch.eye(p, dtype=u.dtype) * h
    pts = torch.cat([u[:, None, :] + e[None], u[:, None, :] - e[None]], 1).reshape(-1, p)
    r = obj.expanded(2 * p).residuals(pts, coarse=True).view(b, 2 * p, -1)
    jac = (r[:, :p] - r[:, p:]) / (2 * h)  # [B, P, N]
    gn = 2.0 * jac @ jac.transpose(1, 2)
    # a floor for directions the peaks do not see (flat objective), relative to the curvature
    floor = 1e-6 * torch.diagonal(gn, dim1=1, dim2=2).mean(-1).clamp_min(1e-12)
    gn = gn + floor[:, None, None] * torch.eye(p, dtype=u.dtype)
    return torch.linalg.inv(gn)


def polish(obj: Objective, u: Tensor, f: Tensor, *, steps: Sequence[float] = POLISH_STEPS) -> CompassRun:
    """Escape the shallow local minima that peak-bin jumps leave in noisy objectives.

    A compass search in the search coordinates at the given steps (at most 3 moves each), for the
    rows whose objective is not a noise-free match (``last``: the last step's neighbours).
    """
    n = u.shape[0]
    rough = f > _SMOOTH_LOSS
    moves = torch.zeros(n, dtype=torch.long)
    nfev = torch.zeros(n, dtype=torch.long)
    last = torch.full((n, 0), math.nan, dtype=DTYPE)
    for h in steps:
        # ranked in float32, each move confirmed in float64: the same moves at about half the cost
        u, f, mv, ev, last = compass(obj, u, f, rows=rough, h=h, passes=3, final_check=False, screen=True)
        moves += mv
        nfev += ev
    return CompassRun(u, f, moves, nfev, last)


def resume_lbfgs(obj: Objective, u: Tensor, f: Tensor, *, rows: Tensor, max_iter: int, gtol: float) -> Resumed:
    """L-BFGS again from u for the rows ``rows`` (a mask): its end point is kept where no higher."""
    n = u.shape[0]
    nit = torch.zeros(n, dtype=torch.long)
    nfev = torch.zeros(n, dtype=torch.long)
    status = torch.full((n,), -1, dtype=torch.long)
    idx = torch.nonzero(rows).flatten()
    if idx.numel() == 0 or max_iter < 1:
        return Resumed(u, f, nit, nfev, status)
    sub_u = u[idx].clone()
    res = batched_lbfgs(
        lambda x, r: obj.closure(x, idx[r]),
        sub_u,
        max_iter=max_iter,
        gtol=gtol,
        value=lambda x, r: obj.value(x, idx[r]),
        max_ls=_MAX_LS,
        xtol_abs=_XTOL_BOX,
        h0=gauss_newton_inverse(_RowView(obj, idx), sub_u),
    )
    u, f = u.clone(), f.clone()
    nit[idx], nfev[idx] = res.nit, res.nfev
    keep = res.fun <= f[idx]
    u[idx[keep]] = res.x[keep]
    f[idx[keep]] = res.fun[keep]
    status[idx] = torch.where(keep, res.status, status[idx])
    return Resumed(u, f, nit, nfev, status)


class _RowView:
    """The residuals of some problem rows of an objective, as if they were an objective of their own."""

    def __init__(self, obj: Objective, idx: Tensor) -> None:
        self.obj, self.idx = obj, idx

    def expanded(self, copies: int) -> _RowView:
        rows = (self.idx[:, None] * copies + torch.arange(copies)[None, :]).reshape(-1)
        return _RowView(self.obj.expanded(copies), rows)

    def residuals(self, u: Tensor, coarse: bool = False) -> Tensor:
        full = u.new_zeros(self.obj.n, u.shape[1])
        full[self.idx] = u
        return self.obj.residuals(full, rows=self.idx, coarse=coarse)


class Assessment(NamedTuple):
    """The verdict on one end point: ``success``, the status word and the message."""

    success: bool
    status: str
    message: str


def assess(
    *,
    lbfgs_status: int,
    max_iter: int,
    passed: bool,
    flat: bool,
    finite: bool,
    fun: float,
    on_bound: Sequence[str],
    moves: int,
    step: float,
) -> Assessment:
    """The verdict from the checks of one end point (see SUCCESS_DEFINITION): the L-BFGS status,
    the compass check (``passed``, ``flat``, ``finite``, ``moves``, at a relative ``step``), the
    objective ``fun`` there and the parameters ``on_bound``."""
    h = f"+-{100 * step:.3g} %"
    if not math.isfinite(fun):
        return Assessment(False, "non_finite", "failed: the objective is not finite at the end point")
    if lbfgs_status == 4:
        return Assessment(False, "non_finite", "failed: objective or gradient not finite along the search direction")
    if on_bound:
        # before max_iter: near a bound the unconstrained coordinate runs off to infinity, so the
        # iteration limit there is a symptom and the bound is the diagnosis
        extra = f"; L-BFGS reached max_iter={max_iter} approaching it" if lbfgs_status == 2 else ""
        names = ", ".join(on_bound)
        why = f"not converged: ended on the bound of {names} (widen bounds or check the ranges){extra}"
        return Assessment(False, "on_bound", why)
    if lbfgs_status == 2:
        extra = " (the end point passed the compass check)" if passed else ""
        return Assessment(False, "max_iter", f"not converged: L-BFGS reached max_iter={max_iter}{extra}")
    if not finite:
        why = f"not converged: the objective is not finite at a compass neighbour ({h})"
        return Assessment(False, "non_finite", why)
    if flat:
        why = (
            "not converged: the objective is flat around the end point (equal at every compass "
            f"neighbour, {h}): the peaks do not determine the parameters"
        )
        return Assessment(False, "flat", why)
    if not passed:
        why = f"not converged: a compass neighbour ({h}) is still lower after {moves} moves"
        return Assessment(False, "not_verified", why)
    return Assessment(True, "converged", f"converged: verified local minimum (no compass neighbour at {h} is lower)")


@dataclass(frozen=True)
class Solution:
    """The end points of one batched solve, one row per problem: the L-BFGS ``status``, ``nit`` and
    ``nfev`` [B], the verification (whose ``u`` [B, P] and squared objective ``f`` [B] are the end
    points), and where each problem started (``x0`` [B, P], ``methods``, ``n_starts``)."""

    objective: Objective
    choices: list
    status: Tensor
    nit: Tensor
    nfev: Tensor
    verification: Verification
    x0: Tensor
    methods: list[str]
    n_starts: list[int]

    @property
    def u(self) -> Tensor:
        return self.verification.u

    @property
    def f(self) -> Tensor:
        return self.verification.f


def solve(problems: list[list[SWEData]], mdl: RheologyModel, options: FitOptions) -> Solution:
    """Starts, a first L-BFGS stage, the polish, L-BFGS again where needed and the verification,
    for every problem in one batch."""
    obj, choices = build_objective(problems, mdl, options)
    n_prob, p = obj.n, len(mdl.parameters)
    u0, methods, used = starts(obj, problems, options)
    n_s = u0.shape[1]
    expanded = obj.expanded(n_s)
    x0 = u0.reshape(-1, p).clone()
    live = torch.nonzero(used.reshape(-1)).flatten()  # the rows that hold a start of their own
    # a first stage of at most _FIRST_STAGE iterations: the few rows that need more continue
    # after the polish, together with the rows it moved (one batch instead of a long tail)
    first = min(options.max_iter, _FIRST_STAGE)
    res = batched_lbfgs(
        lambda x, r: expanded.closure(x, live[r]),
        x0[live],
        max_iter=first,
        gtol=options.gtol,
        value=lambda x, r: expanded.value(x, live[r]),
        max_ls=_MAX_LS,
        xtol_abs=_XTOL_BOX,
        h0=gauss_newton_inverse(_RowView(expanded, live), x0[live]),
    )
    fun = torch.full((n_prob * n_s,), math.inf, dtype=res.fun.dtype)
    fun[live] = torch.where(torch.isfinite(res.fun), res.fun, torch.full_like(res.fun, math.inf))
    best = torch.argmin(fun.view(n_prob, n_s), dim=1)
    pick = torch.arange(n_prob) * n_s + best
    row = torch.full((n_prob * n_s,), -1, dtype=torch.long)
    row[live] = torch.arange(live.numel())
    # argmin never picks an empty slot: those are inf, and slot 0 always holds a start
    pick_r = row[pick]
    u, f = res.x[pick_r].clone(), res.fun[pick_r].clone()
    status = res.status[pick_r].clone()
    nit, nfev = res.nit[pick_r].clone(), res.nfev[pick_r].clone()
    unfinished = status == 2
    moved = torch.zeros_like(unfinished)
    if options.polish:
        u, f, mv, ev, _ = polish(obj, u, f)
        moved = mv > 0
        nit += mv
        nfev += ev
    budget = options.max_iter - first if bool(unfinished.any()) else options.max_iter
    again = moved | (unfinished & (options.max_iter > first))
    u, f, it_r, ev_r, st_r = resume_lbfgs(obj, u, f, rows=again, max_iter=budget, gtol=options.gtol)
    nit += it_r
    nfev += ev_r
    status = torch.where(st_r >= 0, st_r, status)
    ver = verify(obj, u, f)
    return Solution(
        obj,
        choices,
        status,
        nit + ver.moves,
        nfev + ver.nfev,
        ver,
        x0[pick],
        methods,
        [int(n) for n in used.sum(1)],
    )


class Uncertainty(NamedTuple):
    """One problem's uncertainty: ``std`` and ``interval95`` (SI), how they were obtained, and with
    a bootstrap the curvature std beside it and the bootstrap's report."""

    std: dict
    interval95: dict
    note: str
    std_curvature: dict
    bootstrap: dict


def uncertainties(
    sol: Solution,
    params: list[dict],
    *,
    problems: list[list[SWEData]],
    mdl: RheologyModel,
    options: FitOptions,
    residuals: Tensor | None = None,
) -> list[Uncertainty]:
    """The curvature std of every end point (``residuals``: those at the end points, where known)
    and, with ``uncertainty="bootstrap"``, the refits of the bootstrap's replicas (one batch of
    :func:`run` in chunks) summarised."""
    if options.uncertainty not in ("curvature", "bootstrap"):
        return [Uncertainty({}, {}, "not computed", {}, {}) for _ in params]
    std = curvature_std(sol.objective, sol.u, r=residuals)
    curv = [{k: float(v[i]) for k, v in std.items()} if std else {} for i in range(len(params))]
    note = CURVATURE_NOTE if std else "not computed"
    if options.uncertainty != "bootstrap":
        return [Uncertainty(c, normal_interval(mdl, p, c), note, {}, {}) for p, c in zip(params, curv)]
    from . import bootstrap

    ranges = [(c.f_range, c.k_range) for c in sol.choices]
    reps = bootstrap.replicas(params, ranges, problems=problems, model=mdl, options=options)
    refits: list[FitResult] = []
    with warnings.catch_warnings():
        # refits of noisy replicas can be poor matches; their warnings are not the user's
        warnings.simplefilter("ignore", UserWarning)
        # in chunks (each refit is independent of the others in its batch): memory stays bounded
        for lo in range(0, len(reps.problems), bootstrap.BOOT_CHUNK):
            part = slice(lo, lo + bootstrap.BOOT_CHUNK)
            refits.extend(run(reps.problems[part], mdl, reps.options_for(part)))
    note = bootstrap.BOOTSTRAP_NOTE.format(n=options.n_boot)
    return [
        Uncertainty(b.std, b.interval95, note, c, b.report)
        for b, c in zip(bootstrap.summaries(mdl, params, refits=refits, reps=reps), curv)
    ]


def run(problems: list[list[SWEData]], model: str | RheologyModel, options: FitOptions) -> list[FitResult]:
    """Fit every problem (a list of datasets sharing parameters) independently, in one batch."""
    t_start = time.perf_counter()
    mdl = get_model(model)
    sol = solve(problems, mdl, options)
    obj, ver, p = sol.objective, sol.verification, len(mdl.parameters)
    with torch.no_grad():
        fitted = {id(t): obj.simulated_peaks(t, sol.u[t.problem]) for t in obj.terms}
    as_dicts = lambda tensors: [{k: float(v[i]) for k, v in tensors.items()} for i in range(obj.n)]  # noqa: E731
    params = as_dicts(mdl.from_unconstrained(sol.u, obj.bounds))
    init_params = as_dicts(mdl.from_unconstrained(sol.x0, obj.bounds))
    with torch.no_grad():
        residuals = obj.residuals(sol.u, sims=fitted)
    unc = uncertainties(sol, params, problems=problems, mdl=mdl, options=options, residuals=residuals)
    time_s = (time.perf_counter() - t_start) / obj.n
    cells = independent_cells(obj)
    out = []
    for i in range(obj.n):
        sig = torch.sigmoid(sol.u[i])
        on_bound = [mdl.names[j] for j in range(p) if sig[j] < _BOUND_TOL or sig[j] > 1 - _BOUND_TOL]
        fun_i = float(torch.sqrt(sol.f[i]))
        success, word, msg = assess(
            lbfgs_status=int(sol.status[i]),
            max_iter=options.max_iter,
            passed=bool(ver.passed[i]),
            flat=bool(ver.flat[i]),
            finite=bool(ver.finite[i]),
            fun=fun_i,
            on_bound=on_bound,
            moves=int(ver.moves[i]),
            step=VERIFY_STEP,
        )
        msg += f"; L-BFGS: {STATUS[int(sol.status[i])]}"
        entries = obj.entries(i)
        # each problem's own bins of the term's union of ranges
        meas_i = [_own_bins(t.measured[j], t, j) for t, j in entries]
        fit_i = [_own_bins(fitted[id(t)][j], t, j) for t, j in entries]
        quality = assess_quality(meas_i, fit_i, fun_i, [float(t.outward[j]) for t, j in entries])
        quality["independent_cells"] = float(cells[i])
        if quality["poor"]:
            msg += "; poor match: " + "; ".join(quality["notes"])
        single = len(problems[i]) == 1
        acq = entries[0][0].sim.acquisition
        lowest = float(ver.lowest[i])
        out.append(
            FitResult(
                model=mdl.name,
                params=params[i],
                fun=fun_i,
                success=success,
                message=msg,
                status=word,
                nit=int(sol.nit[i]),
                nfev=int(sol.nfev[i]),
                init={"method": sol.methods[i], "params": init_params[i], "n_starts": sol.n_starts[i]},
                measured=meas_i[0] if single else meas_i,
                fitted=fit_i[0] if single else fit_i,
                time_s=time_s,
                std=unc[i].std,
                uncertainty=unc[i].note,
                x=sol.u[i].tolist(),
                dims=options.dims,
                f_range=sol.choices[i].f_range,
                k_range=sol.choices[i].k_range,
                ranges=sol.choices[i].as_dict(),
                processing=_processing(acq),
                on_bound=on_bound,
                quality=quality,
                verification={
                    "step": VERIFY_STEP,
                    "neighbours": ver.n_neighbours,
                    "lowest_neighbour": math.sqrt(lowest) if math.isfinite(lowest) else None,
                    "passed": bool(ver.passed[i]),
                    # the simulator's wave-speed limit: what tpm.landscape needs to repeat the check
                    "max_wave_speed": acq.max_wave_speed,
                },
                interval95=unc[i].interval95,
                std_curvature=unc[i].std_curvature,
                bootstrap=unc[i].bootstrap,
            )
        )
    for r in out:
        if r.quality["poor"]:
            warnings.warn(f"poor fit (objective {r.fun:.3g}): " + "; ".join(r.quality["notes"]), stacklevel=3)
    return out


def _processing(acq) -> dict:
    """The f-k processing a fit used (its automatic smoothing resolved), as Acquisition settings."""
    out = {k: getattr(acq, k) for k in SPECTRUM_FIELDS}
    out["peak_smoothing_k"] = acq.smoothing[1]
    return out
