"""The TPM objective (paper eq. 23)."""

from __future__ import annotations

import torch
from torch import Tensor

from .peaks import TwinPeaks

__all__ = ["objective"]


def objective(
    measured: TwinPeaks,
    simulated: TwinPeaks,
    squared: bool = False,
    f_weight: Tensor | None = None,
    k_weight: Tensor | None = None,
) -> Tensor:
    r"""Relative least-squares mismatch of twin peaks (paper eq. 23).

    .. math:: F = \sqrt{\frac{\sum (k_s - k_m)^2}{\sum k_m^2} + \frac{\sum (f_s - f_m)^2}{\sum f_m^2}}

    Parameters
    ----------
    measured, simulated : TwinPeaks
        Peaks on the same k and f bins; batch shapes broadcast (e.g. one measurement against a
        batch of simulations).
    squared : bool
        Return F^2 (smooth at F = 0, which the optimiser prefers; same minimiser).
    f_weight, k_weight : Tensor, optional
        0/1 masks [..., Nf] on the k(f) bins and [..., Nk] on the f(k) bins (broadcast like the
        peaks): the sums run over the bins where they are 1, so rows with different ranges can share
        one set of bins.

    Returns
    -------
    Tensor [...]
        F per batch element (dimensionless).
    """
    if measured.k.shape != simulated.k.shape or measured.f.shape != simulated.f.shape:
        raise ValueError(
            "measured and simulated peaks must be taken on the same bins: "
            f"k {tuple(measured.k.shape)} vs {tuple(simulated.k.shape)}, "
            f"f {tuple(measured.f.shape)} vs {tuple(simulated.f.shape)}"
        )
    if not (
        torch.allclose(measured.k, simulated.k.to(measured.k.dtype))
        and torch.allclose(measured.f, simulated.f.to(measured.f.dtype))
    ):
        raise ValueError("measured and simulated peaks were taken on different f or k bins")
    km, ks = measured.k_of_f, simulated.k_of_f
    fm, fs = measured.f_of_k, simulated.f_of_k
    if f_weight is None:
        term_k = ((ks - km) ** 2).sum(-1) / (km**2).sum(-1)
    else:
        term_k = (f_weight * (ks - km) ** 2).sum(-1) / (f_weight * km**2).sum(-1)
    if k_weight is None:
        term_f = ((fs - fm) ** 2).sum(-1) / (fm**2).sum(-1)
    else:
        term_f = (k_weight * (fs - fm) ** 2).sum(-1) / (k_weight * fm**2).sum(-1)
    total = term_k + term_f
    return total if squared else torch.sqrt(total)
