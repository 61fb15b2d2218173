"""How a local map estimates its windows: the learned prior for every window, each window's start,
and the batched TPM refinement under the map's wave-speed limit (:func:`tpm_torch.maps.local_map`)."""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from .fitting import FitOptions, fit_batch
from .fitting.problem import wave_speed_needed
from .io import SWEData

__all__ = ["SPEED_HEADROOM", "prior_estimates", "prior_starts", "refine_windows", "speed_limit"]

#: a window's fitted speed times this must stay within the map's wave-speed limit, else it is refitted
SPEED_HEADROOM = 1.5


def prior_estimates(model: str, items: list[SWEData], opts: FitOptions) -> dict | None:
    """The learned prior's estimates for every window (None where the model has no checkpoint)."""
    from .prior import LearnedPrior

    if not LearnedPrior.available(model):
        return None
    prior = LearnedPrior.load(model)
    push = {
        "push_duration": opts.push_duration,
        "push_sigma": opts.push_sigma,
        "push_sigma_z": opts.push_length(0),
        "density": opts.density,
    }
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # per-window validity goes into reason
        out = prior.predict_data(items, push, push_sigma_z_known=opts.push_sigma_z != "unknown")
    return {
        "params": {n: out.params[n].double().numpy() for n in prior.names},
        "std": {n: out.std[n].double().numpy() for n in prior.names},
        "valid": out.valid.numpy().astype(bool),
        "reasons": out.reasons,
    }


def prior_starts(prior: dict | None, names: Sequence[str], nz: int, nw: int) -> list[dict] | None:
    """Each window's start: its prior estimate where valid, else that of the nearest window along
    x (same depth strip, then any strip) whose prior is valid; None where no prior is valid."""
    if prior is None or not prior["valid"].any():
        return None
    valid = prior["valid"].reshape(nz, nw)
    any_z, any_w = np.nonzero(valid)
    out = []
    for iz in range(nz):
        cols = np.flatnonzero(valid[iz])
        for iw in range(nw):
            if cols.size:
                src = iz * nw + int(cols[np.argmin(np.abs(cols - iw))])
            else:
                j = int(np.argmin(np.abs(any_w - iw) + 1e-3 * np.abs(any_z - iz)))
                src = int(any_z[j]) * nw + int(any_w[j])
            out.append({n: float(prior["params"][n][src]) for n in names})
    return out


def _speeds(rheo: Any, params: Mapping[str, Any], density: float) -> np.ndarray:
    """sqrt(elastic modulus / density), m/s, of parameter sets given as arrays (one entry a set)."""
    p = {n: torch.as_tensor(np.asarray(params[n], dtype=np.float64)) for n in rheo.names}
    return np.sqrt(np.clip(rheo.elastic_modulus(p).numpy(), 0.0, None) / density)


def speed_limit(rheo: Any, prior: dict | None, opts: FitOptions, margin: float) -> float | None:
    """The simulator's wave-speed limit for a map's fits: ``margin`` times the fastest valid prior
    estimate (the limit sets the number of wavenumbers each simulation sums, so the fits' cost);
    None (the limit of the bounds) where the options fix it, the margin is 0 or no prior is valid."""
    if opts.max_wave_speed is not None or margin <= 0 or prior is None or not prior["valid"].any():
        return None
    valid = {n: prior["params"][n][prior["valid"]] for n in rheo.names}
    fastest = float(_speeds(rheo, valid, opts.density).max())
    return margin * fastest if math.isfinite(fastest) and fastest > 0 else None


def refine_windows(
    items: list[SWEData],
    ranges: list[tuple],
    init: list[dict] | str,
    rheo: Any,
    opts: FitOptions,
    *,
    prior: dict | None,
    margin: float,
) -> list:
    """One batched TPM fit of the windows ``items`` on their own ``ranges`` ((f_range, k_range)
    each) from ``init`` (one start each, or ``"grid"``), under :func:`speed_limit`; a window whose
    fit comes out faster than the limit over :data:`SPEED_HEADROOM` is fitted again with the
    bounds' limit, or with ``margin`` times its own speed where that is higher (a stiff medium).
    Per-window verdicts go into each result (warnings are not raised)."""

    def fit(rows: list[int], max_wave_speed: float | None) -> list:
        options = opts.replace(
            # each window's direction was checked on its own band before
            check_direction=False,
            f_range=[ranges[j][0] for j in rows],
            k_range=[ranges[j][1] for j in rows],
            init=[init[j] for j in rows] if isinstance(init, list) else init,
            max_wave_speed=max_wave_speed,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # per-window verdicts go into reason
            return fit_batch([items[j] for j in rows], rheo.name, options=options)

    limit = speed_limit(rheo, prior, opts, margin)
    results = fit(list(range(len(items))), limit if limit is not None else opts.max_wave_speed)
    if limit is None:
        return results
    fitted = _speeds(rheo, {n: [r.params[n] for r in results] for n in rheo.names}, opts.density)
    fast = [j for j, c in enumerate(fitted) if c * SPEED_HEADROOM > limit]
    if fast:
        needed = margin * float(fitted[fast].max())
        upper = {n: torch.tensor([hi], dtype=torch.float64) for n, (_, hi) in rheo.bounds(opts.bounds).items()}
        for j, r in zip(fast, fit(fast, needed if needed > wave_speed_needed(rheo, upper, opts) else None)):
            results[j] = r
    return results
