"""The std of a local map's windows: a noise level pooled over neighbouring fits, and the map's
own variation across a window (:func:`tpm_torch.maps.local_map` applies both)."""

from __future__ import annotations

import numpy as np

__all__ = ["edge_term", "noise_floor", "path_edge_terms"]


def noise_floor(
    objective: np.ndarray,
    cells: np.ndarray,
    n_params: int,
    pooled: np.ndarray,
    *,
    x: np.ndarray,
    z: np.ndarray,
    radius: float,
) -> np.ndarray:
    """Factor [B] (>= 1) that lifts each window's curvature std to the noise level of its neighbourhood.

    The curvature std of a fit scales with its residual variance s^2 = F^2 / (cells - P): the
    squared objective per independent residual (``cells``, one per native resolution cell the
    matched peaks span) less the P parameters. A short window spans few cells (a 6 mm window of the
    benchmark about 4, so 2 degrees of freedom), so its own s^2 scatters widely, and a window whose
    residuals happen to be small reports a std far below its error. The pooled variance of the
    windows ``pooled`` [B] (bool) within ``radius`` (m) in x and in z, sum F^2 / sum (cells - P),
    is steadier; each window's std is raised to it where its own is lower (factor
    sqrt(pooled / own)) and kept where higher. NaN where the window is not fitted; 1 where its own
    variance is 0 (a noise-free match) or it has no pooled neighbour.
    """
    dof = np.maximum(cells - n_params, 1.0)
    own = objective**2 / dof
    use = pooled & np.isfinite(own)
    near = (np.abs(x[:, None] - x[None, :]) <= radius) & (np.abs(z[:, None] - z[None, :]) <= radius) & use[None, :]
    total = np.where(near, objective[None, :] ** 2, 0.0).sum(1)
    count = np.where(near, dof[None, :], 0.0).sum(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where((own > 0) & (count > 0), total / np.where(count > 0, count, 1.0) / own, 1.0)
    return np.where(np.isfinite(own), np.sqrt(np.maximum(ratio, 1.0)), np.nan)


def edge_term(
    values: np.ndarray,
    std: np.ndarray,
    usable: np.ndarray,
    *,
    x: np.ndarray,
    z: np.ndarray,
    span: float,
) -> np.ndarray:
    """The part [B] of each window's std that the map's variation across the window gives.

    A window's estimate stands for the medium across its width, and where the medium changes
    within it (an interface, an inclusion's boundary) the value at its centre can lie anywhere
    between the values on either side. So each window takes half the range of the ``usable``
    windows' ``values`` whose centres lie within ``span`` / 2 (m) of its own (along x, at its own
    z), less what its noise explains (2 ``std``): 0.5 max(0, range - 2 std). The term is 0 where
    fewer than two windows are usable or the variation is noise; it is added to the noise std in
    quadrature.
    """
    ok = usable & np.isfinite(values)
    near = (np.abs(x[:, None] - x[None, :]) <= 0.5 * span * (1 + 1e-9)) & (z[:, None] == z[None, :]) & ok[None, :]
    hi = np.where(near, values[None, :], -np.inf).max(1)
    lo = np.where(near, values[None, :], np.inf).min(1)
    enough = near.sum(1) >= 2
    spread = np.where(enough, hi - lo, 0.0)
    return 0.5 * np.maximum(0.0, spread - 2.0 * np.where(np.isfinite(std), std, 0.0))


def path_edge_terms(
    values: np.ndarray,
    std: np.ndarray,
    usable: np.ndarray,
    centre: np.ndarray,
    radius: np.ndarray,
    interface: np.ndarray,
    *,
    x: np.ndarray,
    z: np.ndarray,
    span: float,
) -> np.ndarray:
    """:func:`edge_term` for a map whose windows a path refitted: ``centre`` and ``radius`` [B] (m)
    the disc of the windows a disc's field refitted, ``interface`` [B] (m) that of the windows two
    half-spaces refitted, NaN at the other windows. Such a window stands for the medium at its
    centre, the change modelled: its variation is that of the windows on its side, not across the
    change (a disc's inside: its fellow refits; outside: those and the windows clear of the disc;
    beyond an interface: its fellow refits there; before it: those and the windows no path
    refitted). The other windows keep :func:`edge_term` over all ``usable``."""
    disc = np.isfinite(centre)
    inside = disc & (np.abs(x - np.where(disc, centre, 0.0)) < np.where(disc, radius, 0.0))
    layered = np.isfinite(interface)
    beyond = layered & (x > np.where(layered, interface, 0.0))
    side = np.where(inside, 1.0, np.where(disc, -1.0, np.where(beyond, 2.0, np.where(layered, 3.0, 0.0))))
    e = edge_term(values, std, usable, x=x, z=z, span=span)
    cases = ((1.0, side == 1.0), (-1.0, side <= 0.0), (2.0, side == 2.0), (3.0, (side == 3.0) | (side == 0.0)))
    for s, same in cases:
        mine = side == s
        if mine.any():
            e = np.where(mine, edge_term(values, std, usable & same, x=x, z=z, span=span), e)
    return e
