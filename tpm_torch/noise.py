"""Measurement noise model (paper eq. 24)."""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["add_noise"]


def add_noise(
    v: Tensor,
    multiplicative: float | Tensor = 0.30,
    additive: float | Tensor = 0.007,
    generator: torch.Generator | None = None,
) -> Tensor:
    """v_noisy = v (1 + a_m e1) + a_a e2 max|v| (paper eq. 24).

    e1 and e2 are independent standard normal draws per sample point; max|v| is taken per
    acquisition (over its x-t plane).

    Parameters
    ----------
    v : Tensor [..., nx, nt]
        Clean particle velocity.
    multiplicative, additive : float or Tensor broadcastable to v.shape[:-2]
        Noise levels a_m and a_a (>= 0); the paper uses 0.30 and 0.007.
    generator : torch.Generator, optional
        Seeded generator for reproducible draws.
    """
    if v.ndim < 2:
        raise ValueError(f"v must have shape [..., nx, nt]; got {tuple(v.shape)}")
    am = torch.as_tensor(multiplicative, dtype=v.dtype, device=v.device)
    aa = torch.as_tensor(additive, dtype=v.dtype, device=v.device)
    if torch.any(am < 0) or torch.any(aa < 0):
        raise ValueError(f"noise levels must be >= 0; got multiplicative={multiplicative}, additive={additive}")
    am = am.reshape(am.shape + (1, 1))
    aa = aa.reshape(aa.shape + (1, 1))
    e1 = torch.randn(v.shape, generator=generator, dtype=v.dtype, device=v.device)
    e2 = torch.randn(v.shape, generator=generator, dtype=v.dtype, device=v.device)
    vmax = v.abs().amax(dim=(-2, -1), keepdim=True)
    if torch.is_grad_enabled() and v.requires_grad:
        return v * (1 + am * e1) + aa * e2 * vmax
    # the same operations in the same order, written into the draws (no temporaries of v's size)
    return e1.mul_(am).add_(1).mul_(v).add_(e2.mul_(aa).mul_(vmax))
