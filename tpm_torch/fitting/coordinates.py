"""The fit's coordinates: unconstrained u (a logit of the parameter's place in its bounds, on the
log scale for log-scaled parameters) and the search coordinates theta (the log of log-scaled
parameters, else the value), which the polish, the verification and the curvature step in."""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..rheology import RheologyModel

__all__ = ["theta_of_u", "u_of_theta", "theta_of_params"]


def theta_of_u(model: RheologyModel, bounds: dict, u: Tensor) -> Tensor:
    """Unconstrained u [B, P] -> search coordinates theta (log of log-scaled parameters, else the value)."""
    vals = model.from_unconstrained(u, bounds)
    return torch.stack([torch.log(vals[p.name]) if p.log else vals[p.name] for p in model.parameters], -1)


def u_of_theta(model: RheologyModel, bounds: dict, theta: Tensor) -> Tensor:
    """Inverse of :func:`theta_of_u` (clamped inside the bounds)."""
    vals = {p.name: (torch.exp(theta[:, j]) if p.log else theta[:, j]) for j, p in enumerate(model.parameters)}
    return model.to_unconstrained(vals, bounds)


def theta_of_params(model: RheologyModel, params: dict) -> list[float]:
    """A parameter dict (SI floats) -> its search coordinates theta (log of log-scaled parameters)."""
    return [math.log(params[p.name]) if p.log else params[p.name] for p in model.parameters]
