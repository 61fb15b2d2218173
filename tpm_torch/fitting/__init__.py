"""TPM inversion: fit rheology parameters so that simulated twin peaks match measured ones.

The objective is paper eq. 23 (its square is minimised: same minimiser, smooth at zero). Measured
peaks are computed once; simulated peaks use the same acquisition grid, padding and taper. The
optimiser is a batched L-BFGS with a strong Wolfe line search in float64, in the unconstrained
space of :meth:`RheologyModel.to_unconstrained`, with autograd gradients through the simulator and
the peak extraction, followed by a compass-search polish and a verification of the end point.

Modules: :mod:`.options` (the validated :class:`FitOptions`), :mod:`.problem` (the objective over
datasets), :mod:`.starts` (grid, learned and explicit starts), :mod:`.refine` (the driver: ``solve``
for the end points, polish and verification, ``uncertainties``, then each :class:`FitResult` built
once), :mod:`.coordinates` (unconstrained and search coordinates), :mod:`.uncertainty` (curvature
std), :mod:`.bootstrap` (the replicas the driver refits, and their summary), :mod:`.push` (an
unknown push length), :mod:`.select` (model selection), :mod:`.quality`, :mod:`.ranges`,
:mod:`.landscape`, :mod:`.result`.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

from ..io import SWEData
from ..rheology import RheologyModel
from .landscape import _ranges, landscape
from .options import DEFAULT_PROCESSING, PAPER_RANGES, RAW_PROCESSING, SPECTRUM_FIELDS, FitOptions
from .problem import as_datasets, split_batch
from .push import fit_unknown_push
from .refine import run
from .result import SUCCESS_DEFINITION, FitResult
from .select import independent_residuals, select

__all__ = [
    "FitOptions",
    "FitResult",
    "SUCCESS_DEFINITION",
    "SPECTRUM_FIELDS",
    "DEFAULT_PROCESSING",
    "RAW_PROCESSING",
    "PAPER_RANGES",
    "fit",
    "fit_batch",
    "landscape",
]


def fit(
    data: SWEData | Sequence[SWEData],
    model: str | RheologyModel = "kv",
    f_range: Sequence[float] | None = None,
    k_range: Sequence[float] | None = None,
    *,
    options: FitOptions | None = None,
    **settings: Any,
) -> FitResult:
    """Fit one acquisition, or several jointly (shared parameters; a list of SWEData).

    Parameters
    ----------
    data : SWEData or list of SWEData
        Measured x-t data. A list is one joint fit: the objective is the mean of the per-dataset
        squared objectives.
    model : str, RheologyModel, or a list of them
        ``"kv"`` (G0 Pa, tau s), ``"springpot"`` (G0 Pa, alpha), ``"fkv"``, ``"zener"``, ``"maxwell"``.
        Several (a list, or ``"kv,springpot,zener"``) are each fitted and the one of lowest BIC on
        the peak residuals is returned, with every candidate in ``candidates``
        (:mod:`tpm_torch.fitting.select`).
    f_range : (float, float) or "auto"
        Frequencies (Hz) at which k(f) peaks are matched; default ``"auto"``: the band where the
        data's peaks are reliable (:mod:`tpm_torch.fitting.ranges`).
    k_range : (float, float) or "auto"
        Wavenumbers (rad/m) at which f(k) peaks are matched; default ``"auto"``.
    options : FitOptions, optional
        All other settings; keyword arguments override single fields (``dims=3``,
        ``push_sigma_z=5e-3``, ``init="grid"``, ``peak_smoothing=0``, ``taper=None``, ...).

    Returns
    -------
    FitResult
        ``success`` means a verified local minimum inside the bounds (:data:`SUCCESS_DEFINITION`).
    """
    opts = FitOptions.build(options, **settings, **_ranges(f_range, k_range))
    items = as_datasets(data)
    if any(d.v.ndim > 2 for d in items):
        raise ValueError("data carries a batch of acquisitions; use fit_batch for independent fits")
    return _fit_models([items], model, opts)[0]


def fit_batch(
    data: SWEData | Sequence[SWEData],
    model: str | RheologyModel = "kv",
    f_range: Sequence[float] | None = None,
    k_range: Sequence[float] | None = None,
    *,
    options: FitOptions | None = None,
    **settings: Any,
) -> list[FitResult]:
    """Fit many acquisitions independently in one batched run (one result each).

    Every acquisition converges on its own: line searches, curvature memories and compass moves are
    per problem, so each result equals the single fit of its acquisition. Acquisitions on a common
    grid share one simulator and are simulated together.

    Parameters
    ----------
    data : list of SWEData, or SWEData whose v is [B, nx, nt]
    model, f_range, k_range, options, **settings
        As for :func:`fit`.
    """
    opts = FitOptions.build(options, **settings, **_ranges(f_range, k_range))
    items = []
    for d in as_datasets(data):
        items.extend(split_batch(d) if d.v.ndim > 2 else [d])
    return _fit_models([[d] for d in items], model, opts)


def _model_list(model) -> list:
    if isinstance(model, str) and "," in model:
        return [m.strip() for m in model.split(",") if m.strip()]
    if isinstance(model, (list, tuple)):
        if not model:
            raise ValueError("model: an empty list of candidate models")
        return list(model)
    return [model]


def _run(problems: list[list[SWEData]], model, opts: FitOptions) -> list[FitResult]:
    """The fit driver, with the push length estimated where it is unknown."""
    if opts.push_sigma_z == "unknown":
        return fit_unknown_push(problems, model, opts)
    return run(problems, model, opts)


def _fit_models(problems: list[list[SWEData]], model, opts: FitOptions) -> list[FitResult]:
    """One model: its fits. Several: each one's fits, and per problem the one of lowest BIC."""
    models = _model_list(model)
    if len(models) == 1:
        return _run(problems, models[0], opts)
    per_model, heard = [], []
    for m in models:
        # a candidate that does not fit is expected; only the selected fits' warnings reach the user
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            per_model.append(_run(problems, m, opts))
        heard.append(caught)
    out = []
    for i, datasets in enumerate(problems):
        cands = [fits[i] for fits in per_model]
        acqs = [opts.acquisition(d) for d in datasets]
        n_ind = independent_residuals(cands[0].measured, [(*a.fft_shape, a.nx, a.nt) for a in acqs])
        best, rows = select(cands, n_ind)
        names = ", ".join(r["model"] for r in rows)
        why = f"; selected by BIC on {n_ind:.0f} independent peak residuals among {names}"
        out.append(replace(cands[best], candidates=rows, message=cands[best].message + why))
    chosen_models = {r.model for r in out}
    for fits, caught in zip(per_model, heard):
        if fits and fits[0].model in chosen_models:
            for w in caught:
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    return out
