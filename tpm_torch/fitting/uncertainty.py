"""One-sigma parameter uncertainty from the curvature of the objective."""

from __future__ import annotations

import torch
from torch import Tensor

from .problem import Objective
from .starts import theta_of_u, u_of_theta

__all__ = ["curvature_std", "CURVATURE_NOTE"]

CURVATURE_NOTE = (
    "curvature: Gauss-Newton covariance of the peak residuals (central differences in the "
    "log-parameters), scaled by the residual variance; peak residuals are correlated, so treat it "
    "as a lower bound"
)


@torch.no_grad()
def curvature_std(obj: Objective, u: Tensor, h: float = 1e-3) -> dict[str, Tensor] | None:
    """Per-parameter std [B] (SI) at u [B, P], or None when the normal matrix cannot be inverted."""
    mdl, bnd = obj.model, obj.bounds
    params = mdl.from_unconstrained(u, bnd)
    theta = theta_of_u(mdl, bnd, u)
    p = theta.shape[1]
    cols = []
    for j in range(p):
        tp, tm = theta.clone(), theta.clone()
        tp[:, j] += h
        tm[:, j] -= h
        rp = obj.residuals(u_of_theta(mdl, bnd, tp))
        rm = obj.residuals(u_of_theta(mdl, bnd, tm))
        cols.append((rp - rm) / (2 * h))
    jac = torch.stack(cols, -1)  # [B, N, P]
    r = obj.residuals(u)
    n_res = r.shape[-1]
    s2 = (r * r).sum(-1) / max(1, n_res - p)
    jtj = jac.transpose(1, 2) @ jac
    try:
        cov = torch.linalg.pinv(jtj) * s2[:, None, None]
    except RuntimeError:
        return None
    sd = torch.sqrt(torch.diagonal(cov, dim1=1, dim2=2).clamp_min(0))
    return {q.name: sd[:, j] * params[q.name] if q.log else sd[:, j] for j, q in enumerate(mdl.parameters)}
