"""The objective on a 2D parameter grid: the paper's bowl figures."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from .._batching import in_chunks
from ..forward import get_simulator
from ..io import SWEData
from ..objective import objective
from ..peaks import twin_peaks
from ..rheology import RheologyModel, get_model
from .options import FitOptions
from .problem import DTYPE, as_datasets, problem_ranges, wave_speed_needed

__all__ = ["landscape"]


@torch.no_grad()
def landscape(
    data: SWEData | Sequence[SWEData],
    model: str | RheologyModel = "kv",
    grid: Mapping[str, Sequence[float]] | None = None,
    f_range: Sequence[float] | None = None,
    k_range: Sequence[float] | None = None,
    fixed: Mapping[str, float] | None = None,
    *,
    options: FitOptions | None = None,
    **settings: Any,
) -> dict[str, Any]:
    """Objective (paper eq. 23) on a 2D parameter grid.

    Parameters
    ----------
    data : SWEData or list of SWEData
        One acquisition, or several (the root mean square of their objectives, as in a joint fit).
    grid : dict
        Two parameter names mapped to 1-D value arrays (SI), e.g.
        ``{"G0": np.linspace(1500, 2500, 41), "tau": np.linspace(2e-4, 8e-4, 41)}``. Other parameters of
        a model with more than two come from ``fixed``.
    f_range, k_range, options, **settings
        As for :func:`tpm_torch.fit` (push, dims, density and f-k processing). The simulator
        represents waves up to the fastest medium of the grid, so stiff grids carry no wrap-around.

    Returns
    -------
    dict
        ``{"names": (a, b), "a": values_a, "b": values_b, "objective": array [len(a), len(b)]}``.
    """
    mdl = get_model(model)
    opts = FitOptions.build(options, **settings, **_ranges(f_range, k_range))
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
    va = torch.as_tensor(np.asarray(va, dtype=float), dtype=DTYPE)
    vb = torch.as_tensor(np.asarray(vb, dtype=float), dtype=DTYPE)
    if va.ndim != 1 or vb.ndim != 1 or va.numel() < 2 or vb.numel() < 2:
        raise ValueError("each grid axis must be a 1-D array of at least 2 values")
    ga, gb = torch.meshgrid(va, vb, indexing="ij")
    points = {na: ga.reshape(-1), nb: gb.reshape(-1)}
    points.update({k: torch.full((ga.numel(),), float(v), dtype=DTYPE) for k, v in fixed.items()})
    points = mdl.check_params(points, dtype=DTYPE)
    c_max = wave_speed_needed(mdl, points, opts)
    items = as_datasets(data)
    acqs = [opts.acquisition(d, c_max) for d in items]
    choice = problem_ranges(items, acqs, opts)
    acqs = [opts.processed(a, choice.f_range, choice.k_range, len(mdl.parameters)) for a in acqs]
    names = list(points)
    total = torch.zeros(ga.numel(), dtype=DTYPE)
    for d, acq in zip(items, acqs):
        meas = twin_peaks(torch.as_tensor(d.v, dtype=DTYPE), acq, choice.f_range, choice.k_range)
        sim = get_simulator(acq, mdl, opts.dims, "auto", DTYPE)

        def losses(*cols: torch.Tensor, meas=meas, sim=sim) -> torch.Tensor:
            peaks = sim.twin_peaks(dict(zip(names, cols)), choice.f_range, choice.k_range)
            return objective(meas, peaks, squared=True)

        total += in_chunks(losses, ga.numel(), 64, *points.values())
    obj = torch.sqrt(total / len(items)).reshape(ga.shape)
    return {
        "names": (na, nb),
        "a": va.numpy(),
        "b": vb.numpy(),
        "objective": obj.numpy(),
        "ranges": choice.as_dict(),
    }


def _ranges(f_range, k_range) -> dict[str, Any]:
    out = {}
    if f_range is not None:
        out["f_range"] = f_range
    if k_range is not None:
        out["k_range"] = k_range
    return out
