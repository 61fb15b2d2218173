"""Gaussian smoothing of peak lines along their search axis (edges reflected), as one autograd node
whose adjoint is written out (not one node per tap)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

__all__ = ["smooth_lines", "smooth_taps"]


def smooth_taps(width_bins: float, n: int) -> tuple[tuple[float, ...], int]:
    """Weights and half-width of the Gaussian smoothing (std ``width_bins``) of a line of n bins."""
    half = int(math.ceil(3 * width_bins))
    pad = min(half, n - 1)
    xs = np.arange(-half, half + 1, dtype=float)
    w = np.exp(-0.5 * (xs / width_bins) ** 2)
    if pad < half:
        w = w[half - pad : half + pad + 1]
    return tuple((w / w.sum()).tolist()), pad


def smooth_lines(mag: Tensor, width_bins: float) -> Tensor:
    """Gaussian smoothing (std ``width_bins``) along the last axis, edges reflected."""
    if width_bins <= 0:
        return mag
    weights, pad = smooth_taps(width_bins, mag.shape[-1])
    return _Smooth.apply(mag, weights, pad)


def _shifted_sum(flat: Tensor, weights: Sequence[float], n: int) -> Tensor:
    """sum_j weights[j] * flat[:, j : j + n] for flat [M, n + len(weights) - 1].

    A one-channel conv1d for a few rows (one call); for more rows a weighted sum of shifted
    views (one pass per tap), which on CPU is faster than the conv1d there.
    """
    if flat.shape[0] <= len(weights):
        w = torch.tensor(weights, dtype=flat.dtype, device=flat.device).view(1, 1, -1)
        return torch.nn.functional.conv1d(flat[:, None, :], w)[:, 0]
    out = flat[..., :n] * weights[0]
    for j in range(1, len(weights)):
        out.add_(flat[..., j : j + n], alpha=weights[j])
    return out


class _Smooth(torch.autograd.Function):
    """Reflect-padded smoothing with its adjoint written out (one autograd node, not one per tap)."""

    @staticmethod
    def forward(ctx, mag: Tensor, weights: tuple[float, ...], pad: int) -> Tensor:
        ctx.weights, ctx.pad = weights, pad
        n = mag.shape[-1]
        shape = mag.shape
        flat = torch.nn.functional.pad(mag.reshape(-1, 1, n), (pad, pad), mode="reflect").reshape(-1, n + 2 * pad)
        return _shifted_sum(flat, weights, n).reshape(shape)

    @staticmethod
    def backward(ctx, grad: Tensor):
        weights, pad = ctx.weights, ctx.pad
        shape = grad.shape
        n = shape[-1]
        g = grad.reshape(-1, n)
        # adjoint of the shifted sum: d flat[i + j] += w_j g[i], a correlation over the padded axis
        gpad = torch.nn.functional.pad(g, (len(weights) - 1, len(weights) - 1))
        gflat = _shifted_sum(gpad, weights[::-1], n + 2 * pad)
        # adjoint of the reflection: padded entries fold back onto the samples they copied
        gx = gflat[:, pad : pad + n].clone()
        if pad:
            gx[:, 1 : pad + 1] += gflat[:, :pad].flip(-1)
            gx[:, n - 1 - pad : n - 1] += gflat[:, n + pad :].flip(-1)
        return gx.reshape(shape), None, None
