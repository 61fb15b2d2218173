"""A fit whose axial push length is not known: ``push_sigma_z="unknown"``.

The axial Gaussian std sigma_z of the push is a nuisance parameter. The 3D fit is run on a
log-spaced grid of lengths (:data:`SIGMA_Z_GRID`, the training range of the learned prior and a
little beyond), in one batch of the fit driver per length, with the same ranges and processing for
every length, so their objectives compare. Each length s is scored by

    J(s) = n ln F(s)^2 + sum_j ((theta_j(s) - mu_j) / sigma_j)^2,

the Gaussian likelihood of the relative peak residuals with their variance profiled out (n
independent residuals: native cells, as the model selection counts them) plus a Gaussian penalty
that ties the parameters fitted at that length, theta(s) (log G0, log tau, ...), to the learned
prior's estimate for an unknown length (mu, sigma: its calibrated mean and one-sigma, the length
marginalised over its training range). A flat prior on log s is implied by the grid. The penalty
weighs the prior's estimate as one more observation of the parameters, with the spread the prior
reports; without a checkpoint, or outside the prior's domain, J is the likelihood alone.

The estimate of s is the vertex of a parabola through the lowest J and its two neighbours (in log
s), refitted there from the neighbouring fit (the grid point itself where that scores lower). The
grid's fits only score the lengths (no polish, at most :data:`GRID_MAX_ITER` iterations); the
final fit is a full one. exp(-J / 2) is the length's posterior: the parabola's curvature gives the
std of log s, and the parameters' share of it is their slope along log s (between the
neighbouring grid fits) times that std, added in quadrature to the final fit's own std; at an end
of the grid, the weighted spreads over the grid instead. The reported std and interval95 thus
include the unknown length.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import replace

import numpy as np
import torch

from ..io import SWEData
from ..rheology import RheologyModel, get_model
from .coordinates import theta_of_params
from .options import FitOptions
from .refine import run
from .result import FitResult, normal_interval
from .starts import per_problem_estimate

__all__ = ["SIGMA_Z_GRID", "fit_unknown_push"]

#: axial push stds tried, m (log-spaced, 1.5 to 30 mm)
SIGMA_Z_GRID = tuple(float(s) for s in np.geomspace(1.5e-3, 30e-3, 9))
#: L-BFGS iterations of each grid fit (the learned start converges in about 8)
GRID_MAX_ITER = 20


def _prior_penalty(problems: list[list[SWEData]], mdl: RheologyModel, options: FitOptions):
    """(mu [B, P], sigma [B, P]) of the prior's length-marginal estimate in the search coordinates
    (log of log-scaled parameters), inverse-variance means over a problem's datasets; None where the
    prior is missing, and sigma inf for problems outside its domain."""
    from ..prior import LearnedPrior

    try:
        prior = LearnedPrior.load(mdl.name)
    except (FileNotFoundError, OSError, ValueError, KeyError):
        return None
    push = {
        "push_duration": options.push_duration,
        "push_sigma": options.push_sigma,
        "push_sigma_z": None,
        "density": options.density,
    }
    flat = [d for ds in problems for d in ds]
    owner = torch.tensor([i for i, ds in enumerate(problems) for _ in ds])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # an invalid estimate only drops the penalty
        out = prior.predict_data(flat, push, push_sigma_z_known=False)
    mu, sigma, ok = per_problem_estimate(out, mdl, owner, len(problems))
    # outside the prior's domain: no penalty (a zero mean with an infinite sigma)
    mu = torch.where(ok[:, None], mu, torch.zeros_like(mu))
    sigma = torch.where(ok[:, None], sigma, torch.full_like(sigma, math.inf))
    return mu.numpy(), sigma.numpy()


def _theta(mdl: RheologyModel, params: dict) -> np.ndarray:
    return np.array(theta_of_params(mdl, params))


def _cells(result: FitResult, options: FitOptions, problem: list[SWEData]) -> float:
    """Independent residuals of a fit: the native cells its matched bins span."""
    from .select import independent_residuals

    acqs = [options.acquisition(d) for d in problem]
    return independent_residuals(result.measured, [(*a.fft_shape, a.nx, a.nt) for a in acqs])


def _vertex(logs: np.ndarray, score: np.ndarray, j: int) -> float:
    """log s at the vertex of the parabola through grid points j - 1, j, j + 1 (j itself at an end)."""
    if j == 0 or j == len(logs) - 1:
        return float(logs[j])
    x, y = logs[j - 1 : j + 2], score[j - 1 : j + 2]
    a, b, _ = np.polyfit(x, y, 2)
    if not a > 0:
        return float(logs[j])
    return float(np.clip(-b / (2 * a), x[0], x[2]))


def _length_spread(logs, score, theta, *, j, w, log_s, th_s) -> tuple[float, np.ndarray]:
    """(std of log sigma_z, the parameters' std from it in search coordinates [P]).

    exp(-J / 2) is the length's posterior on the grid. Where the lowest J is inside the grid, its
    parabola (J'' = 2a) gives the std 1 / sqrt(a) of log s, and the parameters move with log s at
    the slope of their neighbouring fits; this holds however narrow the posterior is against the
    grid's step. At an end of the grid, or for a flat parabola, the weighted spreads over the grid.
    """
    if 0 < j < len(logs) - 1:
        a = np.polyfit(logs[j - 1 : j + 2], score[j - 1 : j + 2], 2)[0]
        if a > 0:
            sd = 1.0 / math.sqrt(a)
            slope = (theta[j + 1] - theta[j - 1]) / (logs[j + 1] - logs[j - 1])
            return sd, np.abs(slope) * sd
    sd = math.sqrt(float((w * (logs - log_s) ** 2).sum()))
    return sd, np.sqrt((w[:, None] * (theta - th_s) ** 2).sum(0))


def fit_unknown_push(problems: list[list[SWEData]], model: str | RheologyModel, options: FitOptions) -> list[FitResult]:
    """Fit every problem with the axial push length estimated (see the module docstring), by the fit
    driver :func:`~tpm_torch.fitting.refine.run` at known lengths."""
    t_start = time.perf_counter()
    mdl = get_model(model)
    n_s, n_p = len(SIGMA_Z_GRID), len(problems)
    known = options.replace(push_sigma_z=SIGMA_Z_GRID[0], dims=3)
    # the ranges once, from the data: the same for every length, so their objectives compare
    if options.f_range == "auto" or options.k_range == "auto":
        from .problem import problem_ranges

        choices = [problem_ranges(ds, [known.acquisition(d) for d in ds], known, i) for i, ds in enumerate(problems)]
        known = known.replace(f_range=[c.f_range for c in choices], k_range=[c.k_range for c in choices])
    per_problem = {
        k: [v for _ in SIGMA_Z_GRID for v in getattr(known, k)]
        for k in ("f_range", "k_range", "init")
        if isinstance(getattr(known, k), list)
    }
    # the grid only scores the lengths: no polish, no std (the final fit at the estimate has both)
    grid_opts = known.replace(
        push_sigma_z=[s for s in SIGMA_Z_GRID for _ in problems],
        uncertainty="none",
        polish=False,
        max_iter=min(options.max_iter, GRID_MAX_ITER),
        **per_problem,
    )
    with warnings.catch_warnings():
        # fits at wrong lengths are poor matches by design; only the final fit speaks to the user
        warnings.simplefilter("ignore", UserWarning)
        flat = run([p for _ in SIGMA_Z_GRID for p in problems], mdl, grid_opts)  # one batch for every length
    grid = [flat[j * n_p : (j + 1) * n_p] for j in range(n_s)]
    penalty = _prior_penalty(problems, mdl, options)
    logs = np.log(np.array(SIGMA_Z_GRID))
    starts, plans = [], []
    for i, ds in enumerate(problems):
        fits = [g[i] for g in grid]
        n = _cells(fits[0], known, ds)
        f2 = np.array([max(r.fun, 1e-300) ** 2 for r in fits])
        theta = np.stack([_theta(mdl, r.params) for r in fits])
        pen = np.zeros(len(fits))
        if penalty is not None:
            mu, sd = penalty[0][i], penalty[1][i]
            pen = (((theta - mu) / sd) ** 2).sum(-1)
        score = n * np.log(f2) + pen
        j = int(np.argmin(score))
        plans.append((fits, score, theta, j, n, penalty is not None and np.isfinite(penalty[1][i]).all()))
        starts.append(math.exp(_vertex(logs, score, j)))

    def score_of(i: int, r: FitResult) -> float:
        fits, score, theta, j, n, with_prior = plans[i]
        out = n * math.log(max(r.fun, 1e-300) ** 2)
        if with_prior:
            out += float((((_theta(mdl, r.params) - penalty[0][i]) / penalty[1][i]) ** 2).sum())
        return out

    # the refit at each problem's estimated length, from its nearest grid fit, with the options' own
    # ranges ("auto" chooses the same bins again; given ones are checked again): one batch
    def refit(lengths: list[float], rows: list[int]) -> list[FitResult]:
        init = [dict(plans[i][0][plans[i][3]].params) for i in rows]
        return run([problems[i] for i in rows], mdl, options.replace(push_sigma_z=lengths, dims=3, init=init))

    final = refit(starts, list(range(n_p)))
    # where the vertex scores worse than its grid point (a rough profile), the grid point's length
    worse = [i for i, r in enumerate(final) if score_of(i, r) > plans[i][1][plans[i][3]]]
    if worse:
        for i in worse:
            starts[i] = SIGMA_Z_GRID[plans[i][3]]
        for i, r in zip(worse, refit([starts[i] for i in worse], worse)):
            final[i] = r
    out = []
    for i, r in enumerate(final):
        fits, score, theta, j, n, with_prior = plans[i]
        th_s = _theta(mdl, r.params)
        w = np.exp(-(score - score.min()) / 2)
        w /= w.sum()
        log_s = math.log(starts[i])
        log_sd, spread = _length_spread(logs, score, theta, j=j, w=w, log_s=log_s, th_s=th_s)
        std = {}
        for k, q in enumerate(mdl.parameters):
            if q.name not in r.std:  # uncertainty="none"
                continue
            s_curv = r.std[q.name]
            s_len = spread[k] * (r.params[q.name] if q.log else 1.0)
            std[q.name] = math.sqrt(s_curv**2 + s_len**2) if math.isfinite(s_curv) else math.inf
        spread_of_length = {}
        if std:
            spread_of_length = {
                "std": std,
                "interval95": normal_interval(mdl, r.params, std),
                "uncertainty": r.uncertainty
                + "; plus the unknown push length's share (the parameters' change along log sigma_z)",
            }
        push = {
            "sigma_z": starts[i],
            "sigma_z_log_std": log_sd,
            "sigma_z_interval68": [math.exp(log_s - log_sd), math.exp(log_s + log_sd)],
            "how": "estimated: profile over sigma_z, likelihood of the peak residuals"
            + (" with the learned prior's length-marginal estimate as a Gaussian penalty" if with_prior else ""),
            "grid": {
                "sigma_z": list(SIGMA_Z_GRID),
                "objective": [g.fun for g in fits],
                "criterion": score.tolist(),
                "weight": w.tolist(),
            },
        }
        out.append(
            replace(
                r,
                **spread_of_length,
                push=push,
                message=r.message + f"; push_sigma_z estimated: {starts[i] * 1e3:.3g} mm (x/ {math.exp(log_sd):.2g})",
                time_s=(time.perf_counter() - t_start) / len(problems),
            )
        )
    return out
