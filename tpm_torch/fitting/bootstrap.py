"""Uncertainty by resampling: a parametric bootstrap of the TPM fit.

Scheme (redraws from a fitted noise model):

1. the fitted model is simulated on each dataset's grid, and scaled to the data by least squares
   (the push force is unknown): m = a v_fit;
2. the noise of eq. 24 is fitted to the residual e = v - m: e^2 ~ a_m^2 m^2 + (a_a max|m|)^2, by
   Gaussian maximum likelihood (reweighted non-negative least squares, jointly with the scale a);
3. ``n_boot`` replicas m (1 + a_m e1) + a_a e2 max|m| are drawn (seeded, :func:`replicas`); the fit
   driver refits them in one batch, each started at its fit's own estimate;
4. ``std`` is the standard deviation of the refitted parameters (in the search coordinates: the log
   of log-scaled parameters, mapped back by the delta method), and the 95 % interval is the basic
   bootstrap interval [2 theta - q97.5, 2 theta - q2.5] of the search coordinates, mapped back.

The residual also carries any model error, so the noise model (and the interval) widens where the
model does not fit the data.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import torch

from ..forward import get_simulator
from ..io import SWEData
from ..rheology import RheologyModel
from .coordinates import theta_of_params
from .options import FitOptions
from .problem import DTYPE, wave_speed_needed
from .result import FitResult

__all__ = ["noise_levels", "replicas", "summaries", "Replicas", "Summary", "BOOTSTRAP_NOTE", "BOOT_CHUNK"]

BOOTSTRAP_NOTE = (
    "bootstrap: {n} redraws of eq. 24 noise fitted to the residual of the fitted simulation, refitted in "
    "one batch; std of the refits, 95 % basic bootstrap interval"
)


def noise_levels(v: np.ndarray, model_v: np.ndarray) -> tuple[float, np.ndarray, float, float]:
    """(scale a, the scaled model a v_fit, multiplicative level, additive level) of eq. 24 noise.

    Gaussian maximum likelihood of v ~ N(a v_fit, a_m^2 m^2 + (a_a max|m|)^2), by alternating a
    weighted least-squares scale with an iteratively reweighted NNLS fit of the variance.
    """
    from scipy.optimize import nnls

    vf = model_v.ravel()
    y = v.ravel()
    a = float((y * vf).sum() / max((vf * vf).sum(), 1e-300))
    coef = None
    for _ in range(12):
        m = a * vf
        top = float(np.abs(m).max())
        design = np.stack([m * m, np.full(m.size, top * top)], -1)
        e2 = (y - m) ** 2
        if coef is None:
            coef, _ = nnls(design, e2)
        # squared residuals scatter as variance^2: weights 1/variance^2 give the likelihood's equation
        var = np.maximum(design @ coef, 1e-24 * top * top)
        coef, _ = nnls(design / var[:, None], e2 / var)
        var = np.maximum(design @ coef, 1e-24 * top * top)
        # the scale by least squares weighted with the fitted variance: the largest samples, which
        # carry the largest (multiplicative) noise, stop ruling it
        a = float((y * vf / var).sum() / max((vf * vf / var).sum(), 1e-300))
    m = a * model_v
    return a, m, math.sqrt(coef[0]), math.sqrt(coef[1])


BOOT_CHUNK = 256  # replicas refitted in one batch

#: the options of a replica's refit that hold one entry per problem
_PER_PROBLEM = ("init", "f_range", "k_range", "push_sigma_z")


class Replicas(NamedTuple):
    """The bootstrap's redrawn datasets, ``n_boot`` per fitted problem (problem-major), the options
    that refit them (each replica starts at its fit's estimate and keeps its fit's ranges), and the
    noise levels fitted per problem and dataset."""

    problems: list[list[SWEData]]
    options: FitOptions
    noise: list[list[dict]]

    @property
    def n_boot(self) -> int:
        return self.options.n_boot

    def options_for(self, part: slice) -> FitOptions:
        """The options of the replicas ``part`` (their per-problem entries sliced)."""
        lists = {k: getattr(self.options, k)[part] for k in _PER_PROBLEM if isinstance(getattr(self.options, k), list)}
        return self.options.replace(**lists)


class Summary(NamedTuple):
    """One fit's bootstrap: ``std`` and ``interval95`` (SI) and the ``report`` (noise levels per
    dataset, refits converged)."""

    std: dict
    interval95: dict
    report: dict


def replicas(
    params: list[dict],
    ranges: list[tuple],
    *,
    problems: list[list[SWEData]],
    model: RheologyModel,
    options: FitOptions,
) -> Replicas:
    """Steps 1-3 of the module docstring for fits ``params`` of ``problems`` made with ``ranges``
    ((f_range, k_range) per problem): ``options.n_boot`` redraws per problem, seeded by ``options.seed``."""
    n_boot = options.n_boot
    bnd = model.bounds(options.bounds)
    c_max = wave_speed_needed(model, {n: torch.tensor([hi], dtype=DTYPE) for n, (_, hi) in bnd.items()}, options)
    gen = torch.Generator().manual_seed(int(options.seed))
    redrawn: list[list[SWEData]] = []
    reports = []
    for index, (fitted, problem) in enumerate(zip(params, problems)):
        p_fit = {k: torch.tensor([v], dtype=DTYPE) for k, v in fitted.items()}
        mine: list[list[SWEData]] = [[] for _ in range(n_boot)]
        noise = []
        for d in problem:
            sim = get_simulator(options.acquisition(d, c_max, index), model, options.dims, "auto", DTYPE)
            with torch.no_grad():
                vfit = sim(p_fit)[0].numpy()
            _, m, am, aa = noise_levels(d.v, vfit)
            noise.append({"multiplicative": am, "additive": aa})
            mt = torch.as_tensor(m)
            top = float(mt.abs().max())
            for b in range(n_boot):
                e1 = torch.randn(mt.shape, generator=gen, dtype=DTYPE)
                e2 = torch.randn(mt.shape, generator=gen, dtype=DTYPE)
                mine[b].append(SWEData((mt * (1 + am * e1) + aa * e2 * top).numpy(), d.x, d.t))
        redrawn.extend(mine)
        reports.append(noise)
    per_problem = {}
    if isinstance(options.push_sigma_z, list):
        per_problem["push_sigma_z"] = [s for s in options.push_sigma_z for _ in range(n_boot)]
    opts = options.replace(
        **per_problem,
        init=[dict(p) for p in params for _ in range(n_boot)],
        f_range=[tuple(f) for f, _ in ranges for _ in range(n_boot)],
        k_range=[tuple(k) for _, k in ranges for _ in range(n_boot)],
        uncertainty="none",
        # a noisy replica of a weak window may carry as much energy inwards as outwards; it is
        # outward by construction, so the guard against mirrored input does not apply
        check_direction=False,
    )
    return Replicas(redrawn, opts, reports)


def summaries(model: RheologyModel, params: list[dict], *, refits: list[FitResult], reps: Replicas) -> list[Summary]:
    """Step 4 of the module docstring: each fit's std and interval from the refits of its replicas."""
    n = reps.n_boot
    return [
        _summary(model, p, refits[i * n : (i + 1) * n], noise) for i, (p, noise) in enumerate(zip(params, reps.noise))
    ]


def _summary(model: RheologyModel, params: dict, refits: list[FitResult], noise: list) -> Summary:
    theta_hat = np.array(theta_of_params(model, params))
    theta = np.array([theta_of_params(model, r.params) for r in refits])
    sd_theta = theta.std(axis=0, ddof=1)
    lo_q, hi_q = np.quantile(theta, 0.025, axis=0), np.quantile(theta, 0.975, axis=0)
    lo_t, hi_t = 2 * theta_hat - hi_q, 2 * theta_hat - lo_q
    std, interval = {}, {}
    for j, p in enumerate(model.parameters):
        val = params[p.name]
        if p.log:
            std[p.name] = float(sd_theta[j] * val)
            interval[p.name] = [float(math.exp(lo_t[j])), float(math.exp(hi_t[j]))]
        else:
            std[p.name] = float(sd_theta[j])
            interval[p.name] = [float(lo_t[j]), float(hi_t[j])]
    return Summary(std, interval, {"datasets": noise, "refits_converged": int(sum(r.success for r in refits))})
