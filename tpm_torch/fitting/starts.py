"""Starting points: a coarse grid over the bounds, the learned prior, or explicit parameters."""

from __future__ import annotations

import warnings

import torch
from torch import Tensor

from .._batching import in_chunks
from ..io import SWEData
from ..objective import objective
from ..peaks import TwinPeaks
from ..rheology import RheologyModel
from .coordinates import u_of_theta
from .options import FitOptions
from .problem import DTYPE, Objective

__all__ = [
    "grid_u",
    "grid_losses",
    "distinct_starts",
    "starts",
    "resolve_init",
    "per_problem_estimate",
]

_GRID_POINTS = {1: 24, 2: 12, 3: 6, 4: 4}


def grid_u(model: RheologyModel, n_per: int | None = None) -> tuple[Tensor, int]:
    """A regular grid in the unconstrained space, 4 % to 96 % of each bound interval: ([G, P], n per axis)."""
    p = len(model.parameters)
    n = n_per or _GRID_POINTS.get(p, 3)
    s = torch.linspace(0.04, 0.96, n, dtype=DTYPE)
    axis = torch.log(s) - torch.log1p(-s)
    mesh = torch.meshgrid(*([axis] * p), indexing="ij")
    return torch.stack([m.reshape(-1) for m in mesh], -1), n


@torch.no_grad()
def grid_losses(obj: Objective, grid: Tensor) -> Tensor:
    """Loss of every problem at every grid point [B, G]; each term is simulated once per point.

    The grid only ranks starting points, so it is simulated in float32 (half the cost; its peaks
    move by < 1e-3 bin); the refinement from the chosen starts runs in float64.
    """
    out = grid.new_zeros(obj.n, grid.shape[0])
    for term in obj.terms:
        meas = term.measured
        measured = TwinPeaks(meas.k, meas.f_of_k[:, None], meas.f, meas.k_of_f[:, None])

        def losses(points: Tensor, term=term, measured=measured) -> Tensor:
            sim = obj.simulated_peaks(term, points, coarse=True)  # batch [g]
            f2 = objective(measured, sim, True, term.f_weight[:, None], term.k_weight[:, None])  # [n, g]
            return f2.T

        f2 = in_chunks(losses, grid.shape[0], 64, grid).T  # [n, G]
        out.index_add_(0, term.problem, term.weight * f2)
    return out


def distinct_starts(losses: Tensor, n_axis: int, p: int, n_starts: int) -> Tensor:
    """Per problem, the best grid point and the best ones farther than one cell from those chosen."""
    b, g = losses.shape
    order = torch.argsort(losses, dim=1)
    coords = torch.stack(torch.unravel_index(torch.arange(g), (n_axis,) * p), -1)  # [G, P]
    out = torch.zeros(b, n_starts, dtype=torch.long)
    for i in range(b):
        chosen: list[int] = []
        for j in order[i].tolist():
            if all((coords[j] - coords[c]).abs().max() > 1 for c in chosen):
                chosen.append(j)
            if len(chosen) == n_starts:
                break
        while len(chosen) < n_starts:
            chosen.append(chosen[-1])
        out[i] = torch.tensor(chosen)
    return out


def resolve_init(init, model: RheologyModel) -> str | dict:
    """``"grid"``, ``"learned"`` or a parameter dict; ``"auto"`` warns once when no checkpoint exists."""
    if isinstance(init, (dict, list)) or init in ("grid", "learned"):
        if init == "learned":
            from ..prior import LearnedPrior

            if not LearnedPrior.available(model.name):
                raise ValueError(f"no learned prior checkpoint for model {model.name!r}; use init='grid'")
        return init
    from ..prior import LearnedPrior

    try:
        LearnedPrior.load(model.name)  # cached: the learned start loads it again at no cost
    except ValueError as exc:
        _warn_no_checkpoint(model.name, str(exc))
        return "grid"
    return "learned"


_WARNED: set[tuple[str, str]] = set()


def _warn_no_checkpoint(name: str, why: str = "") -> None:
    if (name, why) in _WARNED:
        return
    _WARNED.add((name, why))
    reason = f" ({why})" if why and not why.startswith("no learned prior checkpoint") else ""
    warnings.warn(
        f"init='auto': no usable learned prior checkpoint for model {name!r}{reason}; starting from the grid",
        stacklevel=4,
    )


def _grid_starts(obj: Objective, n_starts: int) -> Tensor:
    grid, n_axis = grid_u(obj.model)
    losses = grid_losses(obj, grid)
    return grid[distinct_starts(losses, n_axis, len(obj.model.parameters), n_starts)]  # [B, S, P]


def starts(obj: Objective, problems: list[list[SWEData]], options: FitOptions) -> tuple[Tensor, list[str], Tensor]:
    """Starting points u0 [B, S, P], the method that produced each problem's starts, and which of
    the S slots of each problem hold a start [B, S] (the others repeat one and need no fit)."""
    mdl, bnd = obj.model, obj.bounds
    how = resolve_init(options.init, mdl)
    b = obj.n
    if isinstance(how, (dict, list)):
        given = how if isinstance(how, list) else [how] * b
        if len(given) != b:
            raise ValueError(f"init gives {len(given)} starts for {b} problems")
        start = torch.cat([mdl.to_unconstrained(mdl.check_params(g, dtype=DTYPE), bnd) for g in given])
        return start[:, None, :].clone(), ["explicit"] * b, torch.ones(b, 1, dtype=torch.bool)
    if how == "grid":
        n_g = options.n_starts or 2
        return _grid_starts(obj, n_g), ["grid"] * b, torch.ones(b, n_g, dtype=torch.bool)
    return _learned_starts(obj, problems, options)


def _learned_starts(
    obj: Objective, problems: list[list[SWEData]], options: FitOptions
) -> tuple[Tensor, list[str], Tensor]:
    """The prior's estimate (joint fits: inverse-variance mean over their datasets) and, for
    ``n_starts`` > 1, points one predicted sigma away along the diagonals of the search space.
    Problems outside the prior's domain get the starts of ``init="grid"``."""
    from ..prior import LearnedPrior

    mdl, bnd = obj.model, obj.bounds
    prior = LearnedPrior.load(mdl.name)
    flat = [d for ds in problems for d in ds]
    owner = torch.tensor([i for i, ds in enumerate(problems) for _ in ds])
    push = [
        {
            "push_duration": options.push_duration,
            "push_sigma": options.push_sigma,
            "push_sigma_z": options.push_length(i),
            "density": options.density,
        }
        for i, ds in enumerate(problems)
        for _ in ds
    ]
    # the fit's own push model is told to the prior (a 2D fit: a line push), so the start aims at the
    # minimum of the objective being solved, also where a 2D model is fitted to finite-push data
    out = prior.predict_data(flat, push, push_sigma_z_known=True)
    b, p = obj.n, len(mdl.parameters)
    theta_b, sd_b, ok = per_problem_estimate(out, mdl, owner, b)
    n_s = options.n_starts or 1
    offsets = _offsets(p, n_s)  # [S, P]
    u0 = torch.stack([u_of_theta(mdl, bnd, theta_b + o * sd_b) for o in offsets], 1)  # [B, S, P]
    used = torch.ones(b, n_s, dtype=torch.bool)
    if not bool(ok.all()):
        # outside the prior's domain: the grid's starts for those problems, as many as init="grid"
        # takes (one grid start alone lands in a wrong basin where the coarse grid is rough); the
        # slots a problem does not use repeat its last start and are not fitted
        n_g = options.n_starts or 2
        size = max(n_s, n_g)
        grid_u0 = _grid_starts(obj, n_g)
        u0 = torch.where(ok[:, None, None], _pad(u0, size), _pad(grid_u0, size))
        slot = torch.arange(size)[None, :]
        used = torch.where(ok[:, None], slot < n_s, slot < n_g)
    return u0, ["learned" if bool(v) else "grid" for v in ok], used


def per_problem_estimate(out, mdl: RheologyModel, owner: Tensor, n_problems: int) -> tuple[Tensor, Tensor, Tensor]:
    """A prior's estimates of datasets (a :class:`tpm_torch.prior.PriorEstimate`) as each problem's
    search coordinates theta [B, P] and their sigmas [B, P] (delta method for log parameters;
    inverse-variance means over the problem's datasets, ``owner`` [n] the problem of each), and
    whether every dataset of the problem was valid [B]."""
    est, spread = out.params, out.std
    theta = torch.stack([torch.log(est[q.name]) if q.log else est[q.name] for q in mdl.parameters], -1)
    sd = torch.stack([spread[q.name] / est[q.name] if q.log else spread[q.name] for q in mdl.parameters], -1)
    w = 1.0 / sd.clamp_min(1e-6) ** 2
    p = len(mdl.parameters)
    num = torch.zeros(n_problems, p, dtype=DTYPE).index_add_(0, owner, w * theta.to(DTYPE))
    den = torch.zeros(n_problems, p, dtype=DTYPE).index_add_(0, owner, w.to(DTYPE))
    ok = torch.ones(n_problems, dtype=torch.bool).index_put_((owner[~out.valid],), torch.tensor(False))
    return num / den, den.rsqrt(), ok


def _pad(u0: Tensor, size: int) -> Tensor:
    """u0 [B, S, P] with its last start repeated to ``size`` slots."""
    return torch.cat([u0, u0[:, -1:].expand(-1, size - u0.shape[1], -1)], 1) if size > u0.shape[1] else u0


def _offsets(p: int, n: int) -> list[Tensor]:
    """0, then +-1 along the diagonal, then +-1 along each axis (in predicted sigmas)."""
    cand = [torch.zeros(p, dtype=DTYPE), torch.ones(p, dtype=DTYPE), -torch.ones(p, dtype=DTYPE)]
    for j in range(p):
        e = torch.zeros(p, dtype=DTYPE)
        e[j] = 1.0
        cand += [e, -e]
    while len(cand) < n:
        cand += [c * 2 for c in cand[1 : 1 + n - len(cand)]]
    return cand[:n]
