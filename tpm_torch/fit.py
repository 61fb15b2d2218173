"""TPM inversion: fit rheology parameters so that simulated twin peaks match measured ones.

The objective is paper eq. 23 (its square is minimised, which has the same minimiser and is smooth
at zero). Measured peaks are computed once; simulated peaks use the same acquisition grid, padding
and taper. The optimiser is a batched L-BFGS with a strong Wolfe line search in float64, in the
unconstrained space of :meth:`RheologyModel.to_unconstrained`, with autograd gradients through the
simulator and the peak extraction.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .acquisition import Acquisition
from .forward import Simulator, get_simulator
from .io import SWEData
from .objective import objective
from .optim import batched_lbfgs
from .peaks import TwinPeaks, twin_peaks
from .rheology import RheologyModel, get_model

__all__ = ["FitResult", "fit", "fit_batch", "landscape", "make_acquisition"]

_DTYPE = torch.float64
_GRID_POINTS = {1: 24, 2: 12, 3: 6, 4: 4}
_BOUND_TOL = 1e-4  # sigmoid within this of 0 or 1 counts as "on a bound"


@dataclass
class FitResult:
    """Outcome of a TPM fit, shaped like ``scipy.optimize.OptimizeResult``.

    Attributes
    ----------
    model : str
        Rheology model name.
    params : dict
        Fitted parameters, SI units (Pa, s, ...).
    fun : float
        Objective (paper eq. 23) at ``params``; for a joint fit, the root mean square over datasets.
    success : bool
        Whether the optimiser converged inside the bounds.
    message : str
        How it stopped.
    nit, nfev : int
        Iterations and objective evaluations (line search included; grid evaluations excluded).
    init : dict
        ``{"method": "grid" | "learned" | "explicit", "params": {...}}``: the start that led to the result.
    measured, fitted : TwinPeaks or list of TwinPeaks
        Peaks of the data and of the fitted model (a list for joint fits).
    time_s : float
        Wall time of the fit, s.
    std : dict
        One-sigma uncertainty per parameter (SI), from the objective's curvature (see ``uncertainty``).
    uncertainty : str
        How ``std`` was obtained.
    """

    model: str
    params: dict[str, float]
    fun: float
    success: bool
    message: str
    nit: int
    nfev: int
    init: dict[str, Any]
    measured: TwinPeaks | list[TwinPeaks]
    fitted: TwinPeaks | list[TwinPeaks]
    time_s: float
    std: dict[str, float] = field(default_factory=dict)
    uncertainty: str = ""
    x: list[float] = field(default_factory=list)
    dims: int = 2
    f_range: tuple[float, float] = (0.0, 0.0)
    k_range: tuple[float, float] = (0.0, 0.0)
    on_bound: list[str] = field(default_factory=list)

    def __getitem__(self, key: str) -> Any:
        return getattr(self, key)

    def keys(self) -> list[str]:
        return list(self.__dataclass_fields__)

    def to_dict(self, peaks: bool = False) -> dict[str, Any]:
        """JSON-friendly summary (``peaks=True`` adds measured and fitted peaks)."""
        out = {
            "model": self.model,
            "params": dict(self.params),
            "objective": self.fun,
            "converged": bool(self.success),
            "message": self.message,
            "n_iter": int(self.nit),
            "n_eval": int(self.nfev),
            "time_s": self.time_s,
            "init": self.init,
            "std": dict(self.std),
            "uncertainty": self.uncertainty,
            "dims": self.dims,
            "f_range": list(self.f_range),
            "k_range": list(self.k_range),
        }
        if peaks:

            def conv(p):
                return [q.as_dict() for q in p] if isinstance(p, list) else p.as_dict()

            out["measured_peaks"] = conv(self.measured)
            out["fitted_peaks"] = conv(self.fitted)
        return out


def make_acquisition(
    data: SWEData,
    push_duration: float = 400e-6,
    push_sigma: float = 0.3e-3,
    push_sigma_z: float | None = None,
    density: float = 1000.0,
    **spectrum: Any,
) -> Acquisition:
    """The acquisition of ``data`` with push and spectrum settings (SI units)."""
    return data.acquisition(
        push_duration=push_duration,
        push_sigma=push_sigma,
        push_sigma_z=push_sigma_z,
        density=density,
        **spectrum,
    )


# --------------------------------------------------------------------------------------------
# the objective over a set of terms


@dataclass
class _Term:
    sim: Simulator
    f_range: tuple[float, float]
    k_range: tuple[float, float]
    measured: TwinPeaks  # batch [n]
    problem: Tensor  # [n] problem index of each measured entry
    weight: float


class _Objective:
    """Sum over terms of weight * F^2 for each problem row (B problems)."""

    def __init__(self, model: RheologyModel, bounds: dict, terms: list[_Term], n_problems: int) -> None:
        self.model, self.bounds, self.terms, self.n = model, bounds, terms, n_problems

    def params(self, u: Tensor) -> dict[str, Tensor]:
        return self.model.from_unconstrained(u, self.bounds)

    def simulated_peaks(self, term: _Term, u: Tensor) -> TwinPeaks:
        v = term.sim(self.params(u))
        return twin_peaks(v, term.sim.acquisition, term.f_range, term.k_range)

    def loss(self, u: Tensor, rows: Tensor) -> Tensor:
        pos = torch.full((self.n,), -1, dtype=torch.long)
        pos[rows] = torch.arange(rows.numel())
        total = u.new_zeros(rows.numel())
        for term in self.terms:
            where = pos[term.problem]
            sel = where >= 0
            if not sel.any():
                continue
            tgt = where[sel]
            sim = self.simulated_peaks(term, u[tgt])
            f2 = objective(term.measured[sel], sim, squared=True)
            total = total.index_add(0, tgt, term.weight * f2)
        return total

    def closure(self, u: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
        u = u.detach().requires_grad_(True)
        with torch.enable_grad():
            f = self.loss(u, rows)
            (g,) = torch.autograd.grad(f.sum(), u)
        return f.detach(), g.detach()

    def residuals(self, u: Tensor) -> Tensor:
        """Residual vector r [B, N] with sum(r^2) = loss (for the curvature uncertainty)."""
        parts = []
        for term in self.terms:
            sim = self.simulated_peaks(term, u[term.problem])
            m = term.measured
            rk = (sim.k_of_f - m.k_of_f) / m.k_of_f.norm(dim=-1, keepdim=True)
            rf = (sim.f_of_k - m.f_of_k) / m.f_of_k.norm(dim=-1, keepdim=True)
            r = torch.cat([rk, rf], -1) * math.sqrt(term.weight)
            full = u.new_zeros(self.n, r.shape[-1])
            full[term.problem] = r
            parts.append(full)
        return torch.cat(parts, -1)


# --------------------------------------------------------------------------------------------
# starts


def _grid_u(model: RheologyModel, n_per: int | None = None) -> Tensor:
    p = len(model.parameters)
    n = n_per or _GRID_POINTS.get(p, 3)
    s = torch.linspace(0.04, 0.96, n, dtype=_DTYPE)
    axis = torch.log(s) - torch.log1p(-s)
    mesh = torch.meshgrid(*([axis] * p), indexing="ij")
    return torch.stack([m.reshape(-1) for m in mesh], -1), n


@torch.no_grad()
def _grid_losses(obj: _Objective, grid: Tensor) -> Tensor:
    """Loss of every problem at every grid point [B, G]; each term is simulated once per point."""
    out = grid.new_zeros(obj.n, grid.shape[0])
    chunk = 64
    for term in obj.terms:
        for i in range(0, grid.shape[0], chunk):
            sim = obj.simulated_peaks(term, grid[i : i + chunk])  # batch [g]
            meas = term.measured
            f2 = objective(
                TwinPeaks(meas.k, meas.f_of_k[:, None], meas.f, meas.k_of_f[:, None]),
                sim,
                squared=True,
            )  # [n, g]
            out[:, i : i + chunk].index_add_(0, term.problem, term.weight * f2)
    return out


def _distinct_starts(losses: Tensor, n_axis: int, p: int, n_starts: int) -> Tensor:
    """Per problem, the best grid point and the best ones farther than one cell from those chosen."""
    b, g = losses.shape
    order = torch.argsort(losses, dim=1)
    coords = torch.stack(torch.unravel_index(torch.arange(g), (n_axis,) * p), -1)  # [G, P]
    starts = torch.zeros(b, n_starts, dtype=torch.long)
    for i in range(b):
        chosen: list[int] = []
        for j in order[i].tolist():
            if all((coords[j] - coords[c]).abs().max() > 1 for c in chosen):
                chosen.append(j)
            if len(chosen) == n_starts:
                break
        while len(chosen) < n_starts:
            chosen.append(chosen[-1])
        starts[i] = torch.tensor(chosen)
    return starts


# --------------------------------------------------------------------------------------------
# driver


def _as_list(data: SWEData | Sequence[SWEData]) -> list[SWEData]:
    if isinstance(data, SWEData):
        items = [data]
    else:
        items = list(data) if isinstance(data, (list, tuple)) else []
    if not items or not all(isinstance(d, SWEData) for d in items):
        raise TypeError("data must be an SWEData or a non-empty list of SWEData (see tpm_torch.load)")
    for d in items:
        peak = np.abs(d.v).reshape(-1, d.x.size * d.t.size).max(axis=1)
        if np.any(peak == 0):
            raise ValueError("v is identically zero (no shear wave to fit)")
    return items


def _split_batch(data: SWEData) -> list[SWEData]:
    v = data.v.reshape(-1, data.x.size, data.t.size)
    return [SWEData(v[i], data.x, data.t, dict(data.meta)) for i in range(v.shape[0])]


def _resolve_init(init: Any, model: RheologyModel) -> str | dict:
    if isinstance(init, Mapping):
        return {k: float(v) for k, v in init.items()}
    if init not in ("auto", "grid", "learned"):
        raise ValueError(f"init must be 'auto', 'grid', 'learned' or a dict of parameters; got {init!r}")
    if init == "grid":
        return "grid"
    from .prior import LearnedPrior

    if LearnedPrior.available(model.name):
        return "learned"
    if init == "learned":
        raise ValueError(f"no learned prior checkpoint for model {model.name!r}; use init='grid'")
    return "grid"


def _run(
    problems: list[list[SWEData]],
    model: str | RheologyModel,
    f_range: Sequence[float],
    k_range: Sequence[float],
    push_duration: float,
    push_sigma: float,
    push_sigma_z: float | None,
    dims: int,
    init: Any,
    bounds: Mapping[str, tuple[float, float]] | None,
    density: float,
    max_iter: int,
    n_starts: int,
    uncertainty: bool,
    spectrum: Mapping[str, Any],
    polish: bool = True,
) -> list[FitResult]:
    t_start = time.perf_counter()
    mdl = get_model(model)
    bnd = mdl.bounds(bounds)
    f_range = tuple(float(v) for v in f_range)
    k_range = tuple(float(v) for v in k_range)
    c_needed = math.sqrt(bnd["G0"][1] / density) if "G0" in bnd else 0.0
    spectrum = dict(spectrum)
    spectrum["max_wave_speed"] = max(float(spectrum.get("max_wave_speed", 6.0)), 1.02 * c_needed)
    n_prob = len(problems)
    # group datasets by acquisition: one simulator and one batched term per group and dataset slot
    groups: dict[tuple, dict] = {}
    for pi, datasets in enumerate(problems):
        for slot, d in enumerate(datasets):
            acq = make_acquisition(d, push_duration, push_sigma, push_sigma_z, density, **spectrum)
            key = (acq.key(), slot)
            grp = groups.setdefault(key, {"acq": acq, "v": [], "prob": [], "n_sets": len(datasets)})
            grp["v"].append(torch.as_tensor(d.v, dtype=_DTYPE))
            grp["prob"].append(pi)
    terms = []
    for grp in groups.values():
        acq = grp["acq"]
        sim = get_simulator(acq, mdl, dims, "auto", _DTYPE)
        meas = twin_peaks(torch.stack(grp["v"]), acq, f_range, k_range)
        _check_measured(meas, f_range, k_range)
        terms.append(_Term(sim, f_range, k_range, meas, torch.tensor(grp["prob"]), 1.0 / grp["n_sets"]))
    obj = _Objective(mdl, bnd, terms, n_prob)

    how = _resolve_init(init, mdl)
    p = len(mdl.parameters)
    if isinstance(how, dict):
        start_params = mdl.check_params(how, dtype=_DTYPE)
        u0 = mdl.to_unconstrained(start_params, bnd).expand(n_prob, p)[:, None, :]
        methods = ["explicit"]
    elif how == "learned":
        from .prior import LearnedPrior

        prior = LearnedPrior.load(mdl.name)
        est, valid, spread = prior.predict_data(
            [ds[0] for ds in problems], f_range, k_range, push_duration, push_sigma, density
        )
        del spread
        u_learned = mdl.to_unconstrained(est, bnd)
        if not bool(valid.all()):
            # outside the prior's domain: grid starts for those problems
            grid, n_axis = _grid_u(mdl)
            losses = _grid_losses(obj, grid)
            gs = grid[_distinct_starts(losses, n_axis, p, 1)[:, 0]]
            u_learned = torch.where(valid[:, None], u_learned, gs)
        u0 = u_learned[:, None, :]
        methods = ["learned" if bool(v) else "grid" for v in valid]
    else:
        grid, n_axis = _grid_u(mdl)
        losses = _grid_losses(obj, grid)
        u0 = grid[_distinct_starts(losses, n_axis, p, n_starts)]  # [B, S, P]
        methods = ["grid"]
    n_s = u0.shape[1]
    # every (problem, start) pair is an independent row of the batched optimiser
    expanded = _expanded(obj, n_s)
    res = batched_lbfgs(expanded.closure, u0.reshape(-1, p).clone(), max_iter=max_iter)
    fun = res.fun.view(n_prob, n_s)
    best = torch.argmin(torch.where(torch.isfinite(fun), fun, torch.full_like(fun, math.inf)), dim=1)
    pick = torch.arange(n_prob) * n_s + best
    u_best = res.x[pick]
    nit_all, nfev_all = res.nit[pick].clone(), res.nfev[pick].clone()
    if polish:
        u_best, extra_it, extra_ev = _polish(obj, mdl, bnd, u_best, res.fun[pick], max_iter)
        nit_all += extra_it
        nfev_all += extra_ev
    std = _curvature_std(obj, mdl, bnd, u_best) if uncertainty else None
    with torch.no_grad():
        fitted_all = [obj.simulated_peaks(t, u_best[t.problem]) for t in terms]
        final_loss = obj.loss(u_best, torch.arange(n_prob))
    params_all = mdl.from_unconstrained(u_best, bnd)
    init_params = mdl.from_unconstrained(u0.reshape(-1, p)[pick], bnd)
    elapsed = time.perf_counter() - t_start
    out = []
    for i in range(n_prob):
        sig = torch.sigmoid(u_best[i])
        on_bound = [mdl.names[j] for j in range(p) if sig[j] < _BOUND_TOL or sig[j] > 1 - _BOUND_TOL]
        status = int(res.status[pick[i]])
        msg = res.messages[pick[i]]
        success = status in (0, 1, 3) and not on_bound and bool(torch.isfinite(final_loss[i]))
        if on_bound:
            msg += f"; ended on the bound of {', '.join(on_bound)} (widen bounds or check the ranges)"
        meas_i = [t.measured[int(j)] for t in terms for j in torch.nonzero(t.problem == i).flatten()]
        fit_i = [f[int(j)] for t, f in zip(terms, fitted_all) for j in torch.nonzero(t.problem == i).flatten()]
        n_sets = len(problems[i])
        method_i = methods[i] if len(methods) == n_prob else methods[0]
        out.append(
            FitResult(
                model=mdl.name,
                params={k: float(v[i]) for k, v in params_all.items()},
                fun=float(torch.sqrt(final_loss[i])),
                success=success,
                message=msg,
                nit=int(nit_all[i]),
                nfev=int(nfev_all[i]),
                init={
                    "method": method_i,
                    "params": {k: float(v[i]) for k, v in init_params.items()},
                },
                measured=meas_i if n_sets > 1 else meas_i[0],
                fitted=fit_i if n_sets > 1 else fit_i[0],
                time_s=elapsed / n_prob,
                std={k: float(v[i]) for k, v in std.items()} if std else {},
                uncertainty=(
                    "curvature: Gauss-Newton covariance of the peak residuals (central differences in the "
                    "log-parameters), scaled by the residual variance; peak residuals are correlated, so "
                    "treat it as a lower bound"
                )
                if std
                else "not computed",
                x=u_best[i].tolist(),
                dims=dims,
                f_range=f_range,
                k_range=k_range,
                on_bound=on_bound,
            )
        )
    return out


def _polish(
    obj: _Objective,
    mdl: RheologyModel,
    bnd: dict,
    u: Tensor,
    f: Tensor,
    max_iter: int,
    steps: Sequence[float] = (0.3, 0.12, 0.05, 0.02),
    moves: int = 3,
) -> tuple[Tensor, Tensor, Tensor]:
    """Escape the shallow local minima that peak-bin jumps leave in noisy objectives.

    A compass search in the log-parameters: at each step h, the 3^P - 1 neighbours at +-h are
    evaluated in one batch and the point moves to the lowest while that lowers the objective (at most
    ``moves`` times per step). Problems that moved are refined by L-BFGS again, whose end point is kept
    where it is lower still.
    """
    n, p = u.shape
    offs = torch.stack(torch.meshgrid(*([torch.tensor([-1.0, 0.0, 1.0], dtype=_DTYPE)] * p), indexing="ij"), -1)
    offs = offs.reshape(-1, p)
    offs = offs[offs.abs().sum(-1) > 0]
    m = offs.shape[0]
    expanded = _expanded(obj, m)
    extra_it = torch.zeros(n, dtype=torch.long)
    extra_ev = torch.zeros(n, dtype=torch.long)
    u, f = u.clone(), f.clone()
    moved = torch.zeros(n, dtype=torch.bool)
    # eq. 23 below 1e-3 (peaks matched to 0.1 %) is a noise-free match: no rough minima to escape
    rough = f > 1e-6
    for h in steps:
        active = rough.clone()
        for _ in range(moves):
            if not active.any():
                break
            theta = _u_to_theta(mdl, bnd, u)
            cand = _theta_to_u(mdl, bnd, (theta[:, None, :] + h * offs[None]).reshape(-1, p))
            with torch.no_grad():
                fc = expanded.loss(cand, torch.arange(n * m)).view(n, m)
            extra_ev[active] += m
            j = torch.argmin(fc, 1)
            fbest = fc[torch.arange(n), j]
            better = active & (fbest < f * (1 - 1e-6))
            u[better] = cand.view(n, m, p)[better, j[better]]
            f[better] = fbest[better]
            moved |= better
            active = better
    idx = torch.nonzero(moved).flatten()
    if idx.numel():
        res = batched_lbfgs(lambda x, r: obj.closure(x, idx[r]), u[idx].clone(), max_iter=max_iter)
        extra_it[idx] += res.nit
        extra_ev[idx] += res.nfev
        keep = res.fun < f[idx]
        u[idx[keep]] = res.x[keep]
    return u, extra_it, extra_ev


def _u_to_theta(mdl: RheologyModel, bnd: dict, u: Tensor) -> Tensor:
    vals = mdl.from_unconstrained(u, bnd)
    return torch.stack([torch.log(vals[p.name]) if p.log else vals[p.name] for p in mdl.parameters], -1)


def _expanded(obj: _Objective, copies: int) -> _Objective:
    """The objective with ``copies`` independent rows per problem (row i * copies + j is copy j of i)."""
    terms = [_Term(t.sim, t.f_range, t.k_range, *_expand_term(t, obj.n, copies), t.weight) for t in obj.terms]
    return _Objective(obj.model, obj.bounds, terms, obj.n * copies)


def _expand_term(t: _Term, n_prob: int, n_s: int) -> tuple[TwinPeaks, Tensor]:
    rep = torch.arange(n_s)
    prob = (t.problem[:, None] * n_s + rep[None, :]).reshape(-1)
    m = t.measured
    idx = torch.arange(m.f_of_k.shape[0]).repeat_interleave(n_s)
    return TwinPeaks(m.k, m.f_of_k[idx], m.f, m.k_of_f[idx]), prob


def _check_measured(meas: TwinPeaks, f_range, k_range) -> None:
    if not (torch.all(meas.f_of_k > 0) and torch.all(meas.k_of_f > 0)):
        raise ValueError(
            f"the data show no positive peak in the outward quadrant for f_range {f_range} Hz / k_range "
            f"{k_range} rad/m (is the wave travelling towards +x? mirror data from the other side)"
        )


@torch.no_grad()
def _curvature_std(obj: _Objective, mdl: RheologyModel, bnd: dict, u: Tensor) -> dict[str, Tensor] | None:
    params = mdl.from_unconstrained(u, bnd)
    theta = _u_to_theta(mdl, bnd, u)
    h = 1e-3
    p = theta.shape[1]
    cols = []
    for j in range(p):
        tp, tm = theta.clone(), theta.clone()
        tp[:, j] += h
        tm[:, j] -= h
        rp = obj.residuals(_theta_to_u(mdl, bnd, tp))
        rm = obj.residuals(_theta_to_u(mdl, bnd, tm))
        cols.append((rp - rm) / (2 * h))
    jac = torch.stack(cols, -1)  # [B, N, P]
    r = obj.residuals(u)
    n_res = r.shape[-1]
    s2 = (r * r).sum(-1) / max(1, n_res - p)
    jtj = jac.transpose(1, 2) @ jac
    try:
        cov = torch.linalg.pinv(jtj) * s2[:, None, None]
    except RuntimeError:
        return None
    sd = torch.sqrt(torch.diagonal(cov, dim1=1, dim2=2).clamp_min(0))
    out = {}
    for j, prm in enumerate(mdl.parameters):
        out[prm.name] = sd[:, j] * params[prm.name] if prm.log else sd[:, j]
    return out


def _theta_to_u(mdl: RheologyModel, bnd: dict, theta: Tensor) -> Tensor:
    vals = {p.name: (torch.exp(theta[:, j]) if p.log else theta[:, j]) for j, p in enumerate(mdl.parameters)}
    return mdl.to_unconstrained(vals, bnd)


_COMMON_DOC = """
    model : str or RheologyModel
        ``"kv"`` (G0 Pa, tau s), ``"springpot"`` (G0 Pa, alpha), ``"fkv"``, ``"zener"``, ``"maxwell"``.
    f_range : (float, float)
        Frequencies (Hz) at which k(f) peaks are matched.
    k_range : (float, float)
        Wavenumbers (rad/m) at which f(k) peaks are matched.
    push_duration, push_sigma, push_sigma_z : float
        Push duration (s), lateral and axial Gaussian std (m); ``push_sigma_z=None`` = infinitely long.
    dims : {2, 3}
        Forward model: 2D line push or 3D finite push (needs ``push_sigma_z``).
    init : "auto", "grid", "learned" or dict
        Start: a coarse grid over the bounds (the best point and the best one away from it are both
        refined, in parallel), the learned prior, explicit parameters, or learned-if-available.
    bounds : dict, optional
        ``{name: (lower, upper)}`` overriding the model's bounds (SI).
    density : float
        kg/m^3.
    max_iter : int
        L-BFGS iterations.
    n_starts : int
        Grid starts refined per problem.
    uncertainty : bool
        Compute ``std`` from the curvature of the objective.
    **spectrum
        Acquisition spectrum settings (``pad_factor``, ``nfft_x``, ``nfft_t``, ``df``, ``dk``, ``taper``,
        ``max_wave_speed``).
"""


def fit(
    data: SWEData | Sequence[SWEData],
    model: str | RheologyModel = "kv",
    f_range: Sequence[float] = (100.0, 500.0),
    k_range: Sequence[float] = (500.0, 1500.0),
    push_duration: float = 400e-6,
    push_sigma: float = 0.3e-3,
    push_sigma_z: float | None = None,
    dims: int = 2,
    init: Any = "auto",
    bounds: Mapping[str, tuple[float, float]] | None = None,
    density: float = 1000.0,
    max_iter: int = 60,
    n_starts: int = 2,
    uncertainty: bool = True,
    **spectrum: Any,
) -> FitResult:
    """Fit one acquisition, or several jointly (shared parameters; a list of SWEData).

    Parameters
    ----------
    data : SWEData or list of SWEData
        Measured x-t data. A list is one joint fit: the objective is the mean of the per-dataset
        squared objectives.
    """
    items = _as_list(data)
    if any(d.v.ndim > 2 for d in items):
        raise ValueError("data carries a batch of acquisitions; use fit_batch for independent fits")
    return _run(
        [items],
        model,
        f_range,
        k_range,
        push_duration,
        push_sigma,
        push_sigma_z,
        dims,
        init,
        bounds,
        density,
        max_iter,
        n_starts,
        uncertainty,
        spectrum,
    )[0]


def fit_batch(
    data: SWEData | Sequence[SWEData],
    model: str | RheologyModel = "kv",
    f_range: Sequence[float] = (100.0, 500.0),
    k_range: Sequence[float] = (500.0, 1500.0),
    push_duration: float = 400e-6,
    push_sigma: float = 0.3e-3,
    push_sigma_z: float | None = None,
    dims: int = 2,
    init: Any = "auto",
    bounds: Mapping[str, tuple[float, float]] | None = None,
    density: float = 1000.0,
    max_iter: int = 60,
    n_starts: int = 2,
    uncertainty: bool = True,
    **spectrum: Any,
) -> list[FitResult]:
    """Fit many acquisitions independently in one batched run (one result each).

    Every acquisition converges on its own: line searches and curvature memories are per problem.
    Acquisitions on a common grid share one simulator and are simulated together.

    Parameters
    ----------
    data : list of SWEData, or SWEData whose v is [B, nx, nt]
    """
    items = []
    for d in _as_list(data):
        items.extend(_split_batch(d) if d.v.ndim > 2 else [d])
    return _run(
        [[d] for d in items],
        model,
        f_range,
        k_range,
        push_duration,
        push_sigma,
        push_sigma_z,
        dims,
        init,
        bounds,
        density,
        max_iter,
        n_starts,
        uncertainty,
        spectrum,
    )


fit.__doc__ += _COMMON_DOC  # type: ignore[operator]
fit_batch.__doc__ += _COMMON_DOC  # type: ignore[operator]


@torch.no_grad()
def landscape(
    data: SWEData | Sequence[SWEData],
    model: str | RheologyModel = "kv",
    grid: Mapping[str, Sequence[float]] | None = None,
    f_range: Sequence[float] = (100.0, 500.0),
    k_range: Sequence[float] = (500.0, 1500.0),
    push_duration: float = 400e-6,
    push_sigma: float = 0.3e-3,
    push_sigma_z: float | None = None,
    dims: int = 2,
    density: float = 1000.0,
    fixed: Mapping[str, float] | None = None,
    **spectrum: Any,
) -> dict[str, Any]:
    """Objective (paper eq. 23) on a 2D parameter grid: the paper's bowl figures.

    Parameters
    ----------
    grid : dict
        Two parameter names mapped to 1-D value arrays (SI), e.g.
        ``{"G0": np.linspace(1500, 2500, 41), "tau": np.linspace(2e-4, 8e-4, 41)}``. Other parameters of
        a model with more than two come from ``fixed``.

    Returns
    -------
    dict
        ``{"names": (a, b), "a": values_a, "b": values_b, "objective": array [len(a), len(b)]}``.
    """
    mdl = get_model(model)
    if grid is None or len(grid) != 2:
        raise ValueError(f"grid must map exactly two of {mdl.names} to value arrays")
    (na, va), (nb, vb) = list(grid.items())
    fixed = dict(fixed or {})
    for n in (na, nb):
        if n not in mdl.names:
            raise ValueError(f"unknown parameter {n!r} for model {mdl.name!r} ({mdl.names})")
    missing = [n for n in mdl.names if n not in (na, nb) and n not in fixed]
    if missing:
        raise ValueError(f"landscape needs fixed values for {missing}")
    va = torch.as_tensor(np.asarray(va, dtype=float), dtype=_DTYPE)
    vb = torch.as_tensor(np.asarray(vb, dtype=float), dtype=_DTYPE)
    if va.ndim != 1 or vb.ndim != 1 or va.numel() < 2 or vb.numel() < 2:
        raise ValueError("each grid axis must be a 1-D array of at least 2 values")
    ga, gb = torch.meshgrid(va, vb, indexing="ij")
    items = _as_list(data)
    total = torch.zeros(ga.numel(), dtype=_DTYPE)
    for d in items:
        acq = make_acquisition(d, push_duration, push_sigma, push_sigma_z, density, **spectrum)
        meas = twin_peaks(torch.as_tensor(d.v, dtype=_DTYPE), acq, f_range, k_range)
        sim = get_simulator(acq, mdl, dims, "auto", _DTYPE)
        for i in range(0, ga.numel(), 64):
            p = {na: ga.reshape(-1)[i : i + 64], nb: gb.reshape(-1)[i : i + 64]}
            n = p[na].numel()
            p.update({k: torch.full((n,), float(v), dtype=_DTYPE) for k, v in fixed.items()})
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                peaks = twin_peaks(sim(p), acq, f_range, k_range)
            total[i : i + n] += objective(meas, peaks, squared=True)
    obj = torch.sqrt(total / len(items)).reshape(ga.shape)
    return {"names": (na, nb), "a": va.numpy(), "b": vb.numpy(), "objective": obj.numpy()}
