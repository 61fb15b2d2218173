"""Uncertainty by resampling: a parametric bootstrap of the TPM fit.

Scheme (redraws from a fitted noise model):

1. the fitted model is simulated on each dataset's grid, and scaled to the data by least squares
   (the push force is unknown): m = a v_fit;
2. the noise of eq. 24 is fitted to the residual e = v - m: e^2 ~ a_m^2 m^2 + (a_a max|m|)^2, by
   Gaussian maximum likelihood (reweighted non-negative least squares, jointly with the scale a);
3. ``n_boot`` replicas m (1 + a_m e1) + a_a e2 max|m| are drawn (seeded) and fitted in one batch,
   started at the fit's own estimate;
4. ``std`` is the standard deviation of the refitted parameters (in the search coordinates: the log
   of log-scaled parameters, mapped back by the delta method), and the 95 % interval is the basic
   bootstrap interval [2 theta - q97.5, 2 theta - q2.5] of the search coordinates, mapped back.

The residual also carries any model error, so the noise model (and the interval) widens where the
model does not fit the data.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import torch

from ..forward import get_simulator
from ..io import SWEData
from ..rheology import RheologyModel
from .options import FitOptions
from .problem import DTYPE, wave_speed_needed
from .result import FitResult

__all__ = ["noise_levels", "bootstrap", "BOOTSTRAP_NOTE"]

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


def bootstrap(
    results: list[FitResult],
    problems: list[list[SWEData]],
    model: RheologyModel,
    options: FitOptions,
    n_boot: int,
    seed: int,
    run,
) -> list[tuple[dict, dict, dict]]:
    """(std, interval95, noise report) of every fit (see the module docstring); the refits of all
    problems run in one batch of the fit driver ``run``."""
    bnd = model.bounds(options.bounds)
    c_max = wave_speed_needed(model, {n: torch.tensor([hi], dtype=DTYPE) for n, (_, hi) in bnd.items()}, options)
    gen = torch.Generator().manual_seed(int(seed))
    replicas: list[list[SWEData]] = []
    reports = []
    for index, (result, problem) in enumerate(zip(results, problems)):
        params = {k: torch.tensor([v], dtype=DTYPE) for k, v in result.params.items()}
        mine: list[list[SWEData]] = [[] for _ in range(n_boot)]
        noise = []
        for d in problem:
            sim = get_simulator(options.acquisition(d, c_max, index), model, options.dims, "auto", DTYPE)
            with torch.no_grad():
                vfit = sim(params)[0].numpy()
            _, m, am, aa = noise_levels(d.v, vfit)
            noise.append({"multiplicative": am, "additive": aa})
            mt = torch.as_tensor(m)
            top = float(mt.abs().max())
            for b in range(n_boot):
                e1 = torch.randn(mt.shape, generator=gen, dtype=DTYPE)
                e2 = torch.randn(mt.shape, generator=gen, dtype=DTYPE)
                mine[b].append(SWEData((mt * (1 + am * e1) + aa * e2 * top).numpy(), d.x, d.t))
        replicas.extend(mine)
        reports.append(noise)
    # every replica starts at its fit's estimate and keeps its fit's ranges: one batch for all
    per_problem = {}
    if isinstance(options.push_sigma_z, list):
        per_problem["push_sigma_z"] = [s for s in options.push_sigma_z for _ in range(n_boot)]
    opts = options.replace(
        **per_problem,
        init=[dict(r.params) for r in results for _ in range(n_boot)],
        f_range=[tuple(r.f_range) for r in results for _ in range(n_boot)],
        k_range=[tuple(r.k_range) for r in results for _ in range(n_boot)],
        uncertainty="none",
    )
    refits: list[FitResult] = []
    with warnings.catch_warnings():
        # refits of noisy replicas can be poor matches; their warnings are not the user's
        warnings.simplefilter("ignore", UserWarning)
        # in chunks (each refit is independent of the others in its batch): memory stays bounded
        for lo in range(0, len(replicas), BOOT_CHUNK):
            part = slice(lo, lo + BOOT_CHUNK)
            lists = {k: getattr(opts, k)[part] for k in ("init", "f_range", "k_range", *per_problem)}
            refits.extend(run(replicas[part], model, opts.replace(**lists)))
    return [
        _summary(model, r, refits[i * n_boot : (i + 1) * n_boot], noise)
        for i, (r, noise) in enumerate(zip(results, reports))
    ]


def _summary(model: RheologyModel, result: FitResult, refits: list[FitResult], noise: list) -> tuple[dict, dict, dict]:
    theta_hat = np.array(_theta(model, result.params))
    theta = np.array([_theta(model, r.params) for r in refits])
    sd_theta = theta.std(axis=0, ddof=1)
    lo_q, hi_q = np.quantile(theta, 0.025, axis=0), np.quantile(theta, 0.975, axis=0)
    lo_t, hi_t = 2 * theta_hat - hi_q, 2 * theta_hat - lo_q
    std, interval = {}, {}
    for j, p in enumerate(model.parameters):
        val = result.params[p.name]
        if p.log:
            std[p.name] = float(sd_theta[j] * val)
            interval[p.name] = [float(math.exp(lo_t[j])), float(math.exp(hi_t[j]))]
        else:
            std[p.name] = float(sd_theta[j])
            interval[p.name] = [float(lo_t[j]), float(hi_t[j])]
    return std, interval, {"datasets": noise, "refits_converged": int(sum(r.success for r in refits))}


def _theta(model: RheologyModel, params: dict) -> list[float]:
    return [math.log(params[p.name]) if p.log else params[p.name] for p in model.parameters]
