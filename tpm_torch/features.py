"""Fixed-grid twin-peak features shared by the dataset generator and the learned prior.

Twin peaks live on acquisition-dependent FFT bins inside acquisition-dependent ranges. The network
sees them on fixed physical grids instead: ``k(f)`` on a geometric frequency grid and ``f(k)`` on a
geometric wavenumber grid, each with a validity mask (1 where the grid point lies inside the
matching range and between measured bins). Values are phase-speed-like and dimensionless:
ln(2 pi f / k(f) / 1 m/s) and ln(2 pi f(k) / k / 1 m/s), so every feature is O(1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from .acquisition import Acquisition

__all__ = ["FeatureGrid", "DEFAULT_GRID", "peak_features", "acquisition_descriptors", "DESCRIPTOR_NAMES"]

DESCRIPTOR_NAMES = ("dx", "x0", "x_length", "dt", "t0", "t_length", "push_sigma", "push_duration")


@dataclass(frozen=True)
class FeatureGrid:
    """Geometric grids (Hz and rad/m) on which peaks are resampled."""

    f_min: float = 20.0
    f_max: float = 2500.0
    n_f: int = 48
    k_min: float = 60.0
    k_max: float = 30000.0
    n_k: int = 48

    @property
    def f(self) -> np.ndarray:
        return np.geomspace(self.f_min, self.f_max, self.n_f)

    @property
    def k(self) -> np.ndarray:
        return np.geomspace(self.k_min, self.k_max, self.n_k)

    @property
    def n_features(self) -> int:
        return 2 * (self.n_f + self.n_k)

    def as_dict(self) -> dict:
        return {
            "f_min": self.f_min,
            "f_max": self.f_max,
            "n_f": self.n_f,
            "k_min": self.k_min,
            "k_max": self.k_max,
            "n_k": self.n_k,
        }


DEFAULT_GRID = FeatureGrid()


def _resample(x_bins: Tensor, y: Tensor, lo: Tensor, hi: Tensor, grid: Tensor) -> tuple[Tensor, Tensor]:
    """Linear interpolation in ln(x) of y [B, L] (bins x_bins [L]) onto grid [G] within [lo, hi] [B]."""
    lx = torch.log(x_bins)
    lg = torch.log(grid)
    idx = torch.searchsorted(lx, lg).clamp(1, lx.numel() - 1)  # [G]
    x0, x1 = lx[idx - 1], lx[idx]
    w = ((lg - x0) / (x1 - x0)).clamp(0, 1)
    val = y[:, idx - 1] * (1 - w) + y[:, idx] * w  # [B, G]
    inside = (grid[None, :] >= torch.maximum(lo[:, None], x_bins[0])) & (
        grid[None, :] <= torch.minimum(hi[:, None], x_bins[-1])
    )
    return torch.where(inside, val, torch.zeros_like(val)), inside.to(val.dtype)


def peak_features(
    peaks_k: Tensor,
    f_of_k: Tensor,
    peaks_f: Tensor,
    k_of_f: Tensor,
    f_range: Tensor,
    k_range: Tensor,
    grid: FeatureGrid = DEFAULT_GRID,
) -> Tensor:
    """Network input from twin peaks: [B, 2 (n_f + n_k)].

    Parameters
    ----------
    peaks_k : Tensor [Lk]
        k bins of ``f_of_k`` (rad/m).
    f_of_k : Tensor [B, Lk]
        f(k) peaks (Hz).
    peaks_f : Tensor [Lf]
        f bins of ``k_of_f`` (Hz).
    k_of_f : Tensor [B, Lf]
        k(f) peaks (rad/m).
    f_range, k_range : Tensor [B, 2]
        Per-sample matching ranges (Hz, rad/m); grid points outside are masked.
    """
    dt = torch.float64
    peaks_k, peaks_f = peaks_k.to(dt), peaks_f.to(dt)
    f_of_k, k_of_f = f_of_k.to(dt), k_of_f.to(dt)
    # phase-speed-like values, m/s, on the bins
    c_kf = torch.log((2 * math.pi * peaks_f[None, :] / k_of_f.clamp_min(1e-6)).clamp_min(1e-6))
    c_fk = torch.log((2 * math.pi * f_of_k.clamp_min(1e-6) / peaks_k[None, :]).clamp_min(1e-6))
    gf = torch.as_tensor(grid.f, dtype=dt, device=f_of_k.device)
    gk = torch.as_tensor(grid.k, dtype=dt, device=f_of_k.device)
    vf, mf = _resample(peaks_f, c_kf, f_range[:, 0].to(dt), f_range[:, 1].to(dt), gf)
    vk, mk = _resample(peaks_k, c_fk, k_range[:, 0].to(dt), k_range[:, 1].to(dt), gk)
    return torch.cat([vf, mf, vk, mk], dim=-1)


def acquisition_descriptors(acq: Acquisition) -> np.ndarray:
    """The acquisition as 8 numbers (SI): dx, x0, x_length, dt, t0, t_length, push_sigma, push_duration."""
    return np.array(
        [acq.dx, acq.x0, acq.x_max - acq.x0, acq.dt, acq.t0, acq.t_max - acq.t0, acq.push_sigma, acq.push_duration]
    )
