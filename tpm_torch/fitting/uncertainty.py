"""One-sigma parameter uncertainty from the curvature of the objective."""

from __future__ import annotations

import torch
from torch import Tensor

from .coordinates import theta_of_u, u_of_theta
from .problem import Objective

__all__ = ["curvature_std", "independent_cells", "CURVATURE_NOTE"]

CURVATURE_NOTE = (
    "curvature: Gauss-Newton covariance of the peak residuals (central differences in the "
    "log-parameters), scaled by the residual variance per independent residual (one per native "
    "resolution cell, over which the peaks of a padded transform are correlated); it omits the "
    "peaks' correlation beyond one cell, so treat it as a lower bound"
)


def independent_cells(obj: Objective) -> Tensor:
    """Native resolution cells [B] spanned by each problem's matched peak bins (over its datasets)."""
    n = torch.zeros(obj.n, dtype=torch.float64)
    for term in obj.terms:
        acq = term.sim.acquisition
        nfx, nft = acq.fft_shape
        cells = term.f_weight.sum(-1) * (acq.nt / nft) + term.k_weight.sum(-1) * (acq.nx / nfx)
        n.index_add_(0, term.problem, cells.to(torch.float64))
    return n


@torch.no_grad()
def curvature_std(obj: Objective, u: Tensor, h: float = 1e-3, r: Tensor | None = None) -> dict[str, Tensor] | None:
    """Per-parameter std [B] (SI) at u [B, P] (inf for a parameter the peaks do not determine), or
    None when the normal matrix cannot be decomposed; ``r``: the residuals [B, N] at u where known."""
    mdl, bnd = obj.model, obj.bounds
    params = mdl.from_unconstrained(u, bnd)
    theta = theta_of_u(mdl, bnd, u)
    b, p = theta.shape
    if r is None:
        r = obj.residuals(u)
    # the 2P neighbours in one batch (row i * 2P + j: neighbour j of row i)
    step = h * torch.eye(p, dtype=theta.dtype)
    step = torch.cat([step, -step])  # [2P, P]: +h e_j, -h e_j
    pts = u_of_theta(mdl, bnd, (theta[:, None, :] + step[None]).reshape(-1, p))
    res = obj.expanded(2 * p).residuals(pts).view(b, 2 * p, -1)
    jac = ((res[:, :p] - res[:, p:]) / (2 * h)).transpose(1, 2)  # [B, N, P]
    # the peaks of a padded transform repeat each native cell's information over several bins, so
    # the residual variance is the sum of squares per independent residual, not per bin
    s2 = (r * r).sum(-1) / (independent_cells(obj) - p).clamp_min(1.0)
    jtj = jac.transpose(1, 2) @ jac
    try:
        lam, vec = torch.linalg.eigh(jtj)  # [B, P], [B, P, P]
    except RuntimeError:
        return None
    # directions the peaks do not see (a flat objective) have no finite uncertainty: a parameter
    # with a share in one of them gets std = inf, not the 0 a pseudo-inverse would give
    null = lam <= 1e-12 * lam.amax(-1, keepdim=True).clamp_min(torch.finfo(lam.dtype).tiny)
    inv = torch.where(null, torch.zeros_like(lam), 1.0 / torch.where(null, torch.ones_like(lam), lam))
    var = ((vec * vec) * inv[:, None, :]).sum(-1) * s2[:, None]
    unseen = ((vec.abs() > 1e-6) & null[:, None, :]).any(-1)
    sd = torch.where(unseen, torch.full_like(var, torch.inf), torch.sqrt(var.clamp_min(0)))
    return {q.name: sd[:, j] * params[q.name] if q.log else sd[:, j] for j, q in enumerate(mdl.parameters)}
