"""Choosing between rheology models: fit each, compare an information criterion on the peak residuals.

The criterion is the Bayesian information criterion of a Gaussian fit of the relative peak
residuals with unknown variance,

    BIC = n ln(F^2 / N) + p ln(n),

with F the eq. 23 objective (F^2 the sum of the N squared relative residuals), p the number of
model parameters and n the number of *independent* residuals. Peaks on the bins of a zero-padded
transform are correlated over about one native resolution cell (1 / (nt dt) in f, 2 pi / (nx dx)
in k): n counts the native cells the matching ranges span, not the padded bins. For a joint fit,
the cells of every dataset add up. The lowest BIC is selected.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ..peaks import TwinPeaks
from .result import FitResult

__all__ = ["independent_residuals", "criterion", "select"]


def independent_residuals(peaks: TwinPeaks | list[TwinPeaks], nfft: list[tuple[int, int, int, int]]) -> float:
    """Native resolution cells spanned by the peaks' bins; ``nfft`` per dataset (nfx, nft, nx, nt)."""
    items = peaks if isinstance(peaks, list) else [peaks]
    n = 0.0
    for pk, (nfx, nft, nx, nt) in zip(items, nfft):
        n += pk.f.numel() * nt / nft + pk.k.numel() * nx / nfx
    return max(n, 1.0)


def criterion(result: FitResult, n_independent: float) -> float:
    """BIC of a fit (see the module docstring)."""
    items = result.measured if isinstance(result.measured, list) else [result.measured]
    n_res = sum(m.f.numel() + m.k.numel() for m in items)
    f2 = max(result.fun, 1e-300) ** 2
    return n_independent * math.log(f2 / n_res) + len(result.params) * math.log(n_independent)


def select(candidates: Sequence[FitResult], n_independent: float) -> tuple[int, list[dict]]:
    """Index of the selected fit and the JSON-friendly candidate list (model, params, objective, criterion)."""
    rows = [
        {"model": r.model, "params": dict(r.params), "objective": r.fun, "criterion": criterion(r, n_independent)}
        for r in candidates
    ]
    best = min(range(len(rows)), key=lambda i: rows[i]["criterion"])
    return best, rows
