"""The fit's objective: measured peaks of every dataset against simulated peaks, batched over problems.

A *problem* is one independent fit (one dataset, or several datasets sharing their parameters in a
joint fit). Datasets on a common grid share one simulator and one batched term, so a batch of
problems costs one simulation per acquisition group and evaluation.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from .._warn import warn_caller
from ..acquisition import Acquisition
from ..forward import Simulator, get_simulator
from ..io import SWEData
from ..objective import objective
from ..peaks import TwinPeaks, outward_fraction, twin_peaks
from ..rheology import RheologyModel
from .options import FitOptions
from .ranges import RangeChoice, auto_ranges, narrow_range_note, native_cells

__all__ = [
    "Term",
    "Objective",
    "build_objective",
    "as_datasets",
    "split_batch",
    "wave_speed_needed",
    "DTYPE",
    "OUTWARD_MIN",
]

DTYPE = torch.float64
DEFAULT_WAVE_SPEED = Acquisition.__dataclass_fields__["max_wave_speed"].default
#: Below this share of outward spectral energy the data are refused (the wave runs towards -x).
OUTWARD_MIN = 0.4


@dataclass
class Term:
    """Datasets on one grid: one simulator, their measured peaks [n] and the problem of each.

    The peaks are taken on the bins of the union of the entries' ranges; ``f_weight`` [n, Nf] and
    ``k_weight`` [n, Nk] select each entry's own bins (ones where the ranges are shared).
    """

    sim: Simulator
    f_range: tuple[float, float]
    k_range: tuple[float, float]
    measured: TwinPeaks  # batch [n]
    problem: Tensor  # [n] problem index of each measured entry
    weight: float
    outward: Tensor  # [n] outward energy fraction of each dataset
    f_weight: Tensor  # [n, Nf]
    k_weight: Tensor  # [n, Nk]


class Objective:
    """Sum over terms of weight * F^2 (paper eq. 23 squared) for each problem row (B problems)."""

    def __init__(self, model: RheologyModel, bounds: dict, terms: list[Term], n_problems: int) -> None:
        self.model, self.bounds, self.terms, self.n = model, bounds, terms, n_problems
        self._copies: dict[int, Objective] = {}
        self._entries: list[list[tuple[Term, int]]] | None = None

    def params(self, u: Tensor) -> dict[str, Tensor]:
        return self.model.from_unconstrained(u, self.bounds)

    def simulated_peaks(self, term: Term, u: Tensor, coarse: bool = False) -> TwinPeaks:
        """Simulated peaks of ``term`` at u; ``coarse``: by the float32 simulator (no gradient; half the
        cost, peaks within ~1e-3 bin), for decisions that the float64 objective then confirms."""
        if not coarse:
            return term.sim.twin_peaks(self.params(u), term.f_range, term.k_range)
        s = term.sim
        sim32 = get_simulator(s.acquisition, s.model, s.dims, s.method, torch.float32, s.kappa.device)
        with torch.no_grad():
            pk = sim32.twin_peaks(self.params(u), term.f_range, term.k_range)
        return TwinPeaks(term.measured.k, pk.f_of_k.to(DTYPE), term.measured.f, pk.k_of_f.to(DTYPE))

    def loss(self, u: Tensor, rows: Tensor, coarse: bool = False) -> Tensor:
        """Squared objective [n] at points u [n, P] of the problem rows ``rows`` [n] (``coarse``: see
        :meth:`simulated_peaks`)."""
        pos = torch.full((self.n,), -1, dtype=torch.long)
        pos[rows] = torch.arange(rows.numel())
        total = u.new_zeros(rows.numel())
        for term in self.terms:
            where = pos[term.problem]
            sel = where >= 0
            if not sel.any():
                continue
            tgt = where[sel]
            sim = self.simulated_peaks(term, u[tgt], coarse)
            f2 = objective(term.measured[sel], sim, True, term.f_weight[sel], term.k_weight[sel])
            total = total.index_add(0, tgt, term.weight * f2)
        return total

    @torch.no_grad()
    def value(self, u: Tensor, rows: Tensor) -> Tensor:
        """The loss without its gradient (line-search trials, compass neighbours)."""
        return self.loss(u, rows)

    def closure(self, u: Tensor, rows: Tensor) -> tuple[Tensor, Tensor]:
        """Loss and its gradient (autograd through the simulator and the peak refinement)."""
        u = u.detach().requires_grad_(True)
        with torch.enable_grad():
            f = self.loss(u, rows)
            (g,) = torch.autograd.grad(f.sum(), u)
        return f.detach(), g.detach()

    def residuals(
        self, u: Tensor, rows: Tensor | None = None, coarse: bool = False, sims: dict | None = None
    ) -> Tensor:
        """Residual vector r [B, N] with sum(r^2) = loss, at u [B, P] (B = every problem row).

        With ``rows``, only those problems are simulated (the others' residuals are zero);
        ``coarse``: see :meth:`simulated_peaks`; ``sims``: the simulated peaks of every term at u
        already (``{id(term): TwinPeaks}``, all of its entries), which are then not simulated again
        (``coarse`` does not apply to them).
        """
        parts = []
        for term in self.terms:
            sel = torch.ones_like(term.problem, dtype=torch.bool) if rows is None else torch.isin(term.problem, rows)
            m = term.measured
            n_res = m.k_of_f.shape[-1] + m.f_of_k.shape[-1]
            full = u.new_zeros(self.n, n_res)
            if bool(sel.any()):
                prob = term.problem[sel]
                if sims is not None:
                    sim = sims[id(term)][sel]
                else:
                    sim = self.simulated_peaks(term, u[prob], coarse)
                wf, wk = term.f_weight[sel], term.k_weight[sel]
                rk = wf * (sim.k_of_f - m.k_of_f[sel]) / (wf * m.k_of_f[sel]).norm(dim=-1, keepdim=True)
                rf = wk * (sim.f_of_k - m.f_of_k[sel]) / (wk * m.f_of_k[sel]).norm(dim=-1, keepdim=True)
                full[prob] = torch.cat([rk, rf], -1) * math.sqrt(term.weight)
            parts.append(full)
        out = torch.cat(parts, -1)
        return out if rows is None else out[rows]

    def expanded(self, copies: int) -> Objective:
        """The objective with ``copies`` independent rows per problem (row i * copies + j is copy j of i)."""
        if copies in self._copies:
            return self._copies[copies]
        terms = []
        for t in self.terms:
            prob = (t.problem[:, None] * copies + torch.arange(copies)[None, :]).reshape(-1)
            idx = torch.arange(t.problem.numel()).repeat_interleave(copies)
            m = t.measured
            meas = TwinPeaks(m.k, m.f_of_k[idx], m.f, m.k_of_f[idx])
            terms.append(
                Term(
                    t.sim, t.f_range, t.k_range, meas, prob, t.weight, t.outward[idx], t.f_weight[idx], t.k_weight[idx]
                )
            )
        self._copies[copies] = Objective(self.model, self.bounds, terms, self.n * copies)
        return self._copies[copies]

    def entries(self, i: int) -> list[tuple[Term, int]]:
        """(term, entry index) of every dataset of problem ``i``, in dataset order."""
        if self._entries is None:
            # one pass over the terms for every problem (a scan per problem is quadratic in B)
            self._entries = [[] for _ in range(self.n)]
            for t in self.terms:
                for j, pi in enumerate(t.problem.tolist()):
                    self._entries[pi].append((t, j))
        return self._entries[i]


def as_datasets(data: SWEData | Sequence[SWEData]) -> list[SWEData]:
    """A non-empty list of SWEData, each holding a wave (constant data are refused)."""
    if isinstance(data, SWEData):
        items = [data]
    else:
        items = list(data) if isinstance(data, (list, tuple)) else []
    if not items or not all(isinstance(d, SWEData) for d in items):
        raise TypeError("data must be an SWEData or a non-empty list of SWEData (see tpm_torch.load)")
    for d in items:
        d.check_signal()
    return items


def split_batch(data: SWEData) -> list[SWEData]:
    """One SWEData per acquisition of a batched v [..., nx, nt]."""
    v = data.v.reshape(-1, data.x.size, data.t.size)
    return [SWEData(v[i], data.x, data.t, dict(data.meta)) for i in range(v.shape[0])]


def wave_speed_needed(model: RheologyModel, params: dict[str, Tensor], options: FitOptions) -> float:
    """The simulator's ``max_wave_speed`` for media ``params`` (dict of [n]): the option if given, else
    the acquisition default, raised to 2 % above the fastest of those media (never lowered, since the
    speed also sets the quadrature's margin)."""
    if options.max_wave_speed is not None:
        return float(options.max_wave_speed)
    c = math.sqrt(float(model.elastic_modulus(params).max()) / options.density)
    return max(DEFAULT_WAVE_SPEED, 1.02 * c)


def build_objective(
    problems: list[list[SWEData]], model: RheologyModel, options: FitOptions
) -> tuple[Objective, list[RangeChoice]]:
    """Measure the peaks of every dataset once, group datasets by acquisition, and return the
    objective with the ranges of every problem (chosen automatically where the options say so)."""
    for name in ("push_sigma_z", "f_range", "k_range"):
        value = getattr(options, name)
        if isinstance(value, list) and len(value) != len(problems):
            raise ValueError(f"{name} gives {len(value)} values for {len(problems)} problems (one per problem)")
    bnd = model.bounds(options.bounds)
    c_max = wave_speed_needed(model, {n: torch.tensor([hi], dtype=DTYPE) for n, (_, hi) in bnd.items()}, options)
    acqs = [[options.acquisition(d, c_max, i) for d in datasets] for i, datasets in enumerate(problems)]
    choices = [problem_ranges(datasets, a, options, i) for i, (datasets, a) in enumerate(zip(problems, acqs))]
    n_p = len(model.parameters)
    acqs = [[options.processed(a, c.f_range, c.k_range, n_p) for a in row] for row, c in zip(acqs, choices)]
    groups: dict[tuple, dict] = {}
    for pi, datasets in enumerate(problems):
        for slot, d in enumerate(datasets):
            acq = acqs[pi][slot]
            grp = groups.setdefault((acq.key(), slot), {"acq": acq, "v": [], "prob": [], "n_sets": len(datasets)})
            grp["v"].append(torch.as_tensor(d.v, dtype=DTYPE))
            grp["prob"].append(pi)
    terms = []
    for grp in groups.values():
        acq = grp["acq"]
        own = [choices[pi] for pi in grp["prob"]]
        f_union = (min(c.f_range[0] for c in own), max(c.f_range[1] for c in own))
        k_union = (min(c.k_range[0] for c in own), max(c.k_range[1] for c in own))
        sim = get_simulator(acq, model, options.dims, "auto", DTYPE)
        v = torch.stack(grp["v"])
        meas = twin_peaks(v, acq, f_union, k_union)
        outward = outward_fraction(v, acq, f_union)
        if options.check_direction:
            _check_direction(outward, f_union)
        f_w = torch.stack([_inside(meas.f, c.f_range) for c in own])
        k_w = torch.stack([_inside(meas.k, c.k_range) for c in own])
        weight = 1.0 / grp["n_sets"]
        prob = torch.tensor(grp["prob"])
        terms.append(Term(sim, f_union, k_union, meas, prob, weight, outward, f_w, k_w))
    return Objective(model, bnd, terms, len(problems)), choices


def _inside(axis: Tensor, rng: tuple[float, float]) -> Tensor:
    tol = 1e-9 * max(abs(rng[1]), 1.0)
    return ((axis >= rng[0] - tol) & (axis <= rng[1] + tol)).to(DTYPE)


def problem_ranges(datasets: list[SWEData], acqs: list, options: FitOptions, index: int = 0) -> RangeChoice:
    """The problem's (f_range, k_range): the options' own (its ``index``-th pair of a list), or
    chosen from the data where "auto".

    Datasets on one grid are replicates (their peaks must repeat); with several grids, each grid's
    choice is made on its own and the ranges are intersected (their union when they do not meet).
    """
    f_given = options.f_range[index] if isinstance(options.f_range, list) else options.f_range
    k_given = options.k_range[index] if isinstance(options.k_range, list) else options.k_range
    need_f, need_k = f_given == "auto", k_given == "auto"
    _warn_narrow(acqs, None if need_f else f_given, None if need_k else k_given)
    if not (need_f or need_k):
        return RangeChoice(f_given, k_given, "given")
    by_grid: dict[tuple, list[int]] = {}
    for i, a in enumerate(acqs):
        by_grid.setdefault(a.key(), []).append(i)
    taper = options.range_taper()
    picks = [
        auto_ranges([datasets[i].v for i in idx], acqs[idx[0]].replace(taper=taper), need_f, need_k)
        for idx in by_grid.values()
    ]

    def merge(rngs):
        lo, hi = max(r[0] for r in rngs), min(r[1] for r in rngs)
        return (lo, hi) if hi > lo else (min(r[0] for r in rngs), max(r[1] for r in rngs))

    f_range = merge([p.f_range for p in picks]) if need_f else f_given
    k_range = merge([p.k_range for p in picks]) if need_k else k_given
    how = " | ".join(p.how for p in picks)
    if not need_f:
        how += " (f_range given)"
    if not need_k:
        how += " (k_range given)"
    return RangeChoice(tuple(map(float, f_range)), tuple(map(float, k_range)), how)


def _warn_narrow(acqs: list, f_given, k_given) -> None:
    """One warning per range given by hand that the window cannot carry (see :func:`narrow_range_note`)."""
    notes = []
    for a in {a.key(): a for a in acqs}.values():
        f_cell, k_cell = native_cells(a)
        if f_given is not None:
            notes.append(narrow_range_note(f_given, f_cell, "f_range", "Hz"))
        if k_given is not None:
            notes.append(narrow_range_note(k_given, k_cell, "k_range", "rad/m"))
    for note in dict.fromkeys(n for n in notes if n):
        warn_caller(note)


def _check_direction(outward: Tensor, f_range: tuple[float, float]) -> None:
    bad = outward < OUTWARD_MIN
    if bool(bad.any()):
        frac = float(outward[bad][0])
        raise ValueError(
            f"the data carry more spectral energy towards the push (-x) than away from it in f_range "
            f"{f_range} Hz (outward share {frac:.2f}, below {OUTWARD_MIN}): data mirrored the wrong way, "
            "or x counted towards the push? Reverse v along x (or use mirror for x < 0 data)"
        )
