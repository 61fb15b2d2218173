"""Measurement noise: the paper's eq. 24 and the noise of a speckle tracker."""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["add_noise", "add_tracking_noise", "lowpass"]


def _levels(v: Tensor, what: str, **values: float | Tensor) -> list[Tensor]:
    """The named levels as tensors on v's dtype and device, after checking v's layout and that
    every level is >= 0."""
    if v.ndim < 2:
        raise ValueError(f"v must have shape [..., nx, nt]; got {tuple(v.shape)}")
    out = [torch.as_tensor(val, dtype=v.dtype, device=v.device) for val in values.values()]
    if any(torch.any(t < 0) for t in out):
        given = ", ".join(f"{k}={val}" for k, val in values.items())
        raise ValueError(f"{what} must be >= 0; got {given}")
    return out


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
    am, aa = _levels(v, "noise levels", multiplicative=multiplicative, additive=additive)
    am = am.reshape(am.shape + (1, 1))
    aa = aa.reshape(aa.shape + (1, 1))
    e1 = torch.randn(v.shape, generator=generator, dtype=v.dtype, device=v.device)
    e2 = torch.randn(v.shape, generator=generator, dtype=v.dtype, device=v.device)
    vmax = v.abs().amax(dim=(-2, -1), keepdim=True)
    if torch.is_grad_enabled() and v.requires_grad:
        return v * (1 + am * e1) + aa * e2 * vmax
    # the same operations in the same order, written into the draws (no temporaries of v's size)
    return e1.mul_(am).add_(1).mul_(v).add_(e2.mul_(aa).mul_(vmax))


def lowpass(v: Tensor, dt: float, cutoff: float, order: int = 4) -> Tensor:
    """Zero-phase low-pass along the last axis: |H|^2 of a Butterworth filter of ``order`` and
    ``cutoff`` (Hz) in the frequency domain (the response of ``filtfilt``), the line first extended
    by its even reflection so that its ends meet without a step."""
    n = v.shape[-1]
    ext = torch.cat([v, v.flip(-1)], -1)
    spec = torch.fft.rfft(ext, dim=-1)
    f = torch.fft.rfftfreq(2 * n, d=dt).to(v.real.dtype)
    gain = 1.0 / (1.0 + (f / cutoff) ** (2 * order))
    return torch.fft.irfft(spec * gain.to(v.device), n=2 * n, dim=-1)[..., :n]


def add_tracking_noise(
    v: Tensor,
    level: float | Tensor,
    dt: float,
    cutoff: float | Tensor = 0.0,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The noise a phase-shift speckle tracker leaves, then its low-pass.

    A tracker measures displacement with white noise per frame (the Cramer-Rao floor of its kernel
    and strip); velocity is the frame difference over dt, so its noise is the first difference of
    white noise (lag-one correlation -1/2, a spectrum rising as sin^2(pi f dt)), the same on every
    line. ``v + level max|v| (e[t+1] - e[t]) / sqrt(2)`` with e standard normal per line and frame,
    max|v| per acquisition; where ``cutoff`` > 0 the result passes :func:`lowpass` at that cutoff
    (the tracker's own zero-phase filter), signal included.

    Parameters
    ----------
    v : Tensor [..., nx, nt]
        Velocity (after any eq. 24 noise).
    level : float or Tensor broadcastable to v.shape[:-2]
        Standard deviation of the unfiltered velocity noise relative to max|v| (>= 0).
    dt : float
        Time step (s).
    cutoff : float or Tensor broadcastable to v.shape[:-2]
        Low-pass cutoff per acquisition (Hz); 0 for none.
    """
    lv, fc = _levels(v, "tracking noise level and cutoff", level=level, cutoff=cutoff)
    lv = lv.reshape(lv.shape + (1, 1))
    e = torch.randn((*v.shape[:-1], v.shape[-1] + 1), generator=generator, dtype=v.dtype, device=v.device)
    w = (e[..., 1:] - e[..., :-1]) * (1 / math.sqrt(2))
    out = v + lv * v.abs().amax(dim=(-2, -1), keepdim=True) * w
    fc = torch.broadcast_to(fc, out.shape[:-2])
    if torch.any(fc > 0):
        for c in torch.unique(fc[fc > 0]).tolist():
            sel = (fc == c)[..., None, None]
            out = torch.where(sel, lowpass(out, dt, c), out)
    return out
