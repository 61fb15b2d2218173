"""TPM inversion: fit rheology parameters so that simulated twin peaks match measured ones.

The objective is paper eq. 23 (its square is minimised: same minimiser, smooth at zero). Measured
peaks are computed once; simulated peaks use the same acquisition grid, padding and taper. The
optimiser is a batched L-BFGS with a strong Wolfe line search in float64, in the unconstrained
space of :meth:`RheologyModel.to_unconstrained`, with autograd gradients through the simulator and
the peak extraction, followed by a compass-search polish and a verification of the end point.

Modules: :mod:`.options` (the validated :class:`FitOptions`), :mod:`.problem` (the objective over
datasets), :mod:`.starts` (grid, learned and explicit starts), :mod:`.refine` (driver, polish,
verification), :mod:`.uncertainty` (curvature std), :mod:`.quality`, :mod:`.landscape`,
:mod:`.result` (:class:`FitResult`).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from ..io import SWEData
from ..rheology import RheologyModel
from .landscape import _ranges, landscape
from .options import SPECTRUM_FIELDS, FitOptions
from .problem import as_datasets, split_batch
from .refine import run
from .result import SUCCESS_DEFINITION, FitResult

__all__ = ["FitOptions", "FitResult", "SUCCESS_DEFINITION", "SPECTRUM_FIELDS", "fit", "fit_batch", "landscape"]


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
    model : str or RheologyModel
        ``"kv"`` (G0 Pa, tau s), ``"springpot"`` (G0 Pa, alpha), ``"fkv"``, ``"zener"``, ``"maxwell"``.
    f_range : (float, float)
        Frequencies (Hz) at which k(f) peaks are matched (default 100-500 Hz).
    k_range : (float, float)
        Wavenumbers (rad/m) at which f(k) peaks are matched (default 500-1500 rad/m).
    options : FitOptions, optional
        All other settings; keyword arguments override single fields (``dims=3``,
        ``push_sigma_z=5e-3``, ``init="grid"``, ``peak_smoothing=0.5``, ...).

    Returns
    -------
    FitResult
        ``success`` means a verified local minimum inside the bounds (:data:`SUCCESS_DEFINITION`).
    """
    opts = FitOptions.build(options, **settings, **_ranges(f_range, k_range))
    items = as_datasets(data)
    if any(d.v.ndim > 2 for d in items):
        raise ValueError("data carries a batch of acquisitions; use fit_batch for independent fits")
    return run([items], model, opts)[0]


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
    return run([[d] for d in items], model, opts)
