"""The local phase-velocity map beside a TPM map (:func:`tpm_torch.maps.local_map`): the same
windows read at one frequency as an elastic phase speed and its storage modulus."""

from __future__ import annotations

import math

import numpy as np
import torch

from .acquisition import Acquisition, positive
from .io import SWEData
from .map_windows import DEFAULT_WINDOW, window_starts
from .peaks import fk_spectrum, refined_argmax

__all__ = ["phase_velocity_map"]


def phase_velocity_map(
    data: SWEData,
    frequency: float,
    *,
    window: float = DEFAULT_WINDOW,
    step: float | None = None,
    dk: float = 50.0,
    density: float = 1000.0,
) -> dict[str, np.ndarray]:
    """The local phase-velocity map of the same windows: for each window, the k of the 2D-FT peak
    (outward quadrant, zero-padded to ``dk`` rad/m, 3-point parabola) at the bin nearest
    ``frequency`` (Hz), c = 2 pi f / k, and the storage modulus of an elastic reading, rho c^2 (Pa).

    Returns ``{"x": centres (m), "c": m/s, "G": Pa}`` for a line v [nx, nt] (rows per strip for
    [nz, nx, nt]).
    """
    positive(frequency, "frequency", "Hz", upper=1e5)
    v_all = np.asarray(data.v)
    v_all = v_all[None] if v_all.ndim == 2 else v_all.reshape(-1, *v_all.shape[-2:])
    dx = float(data.x[1] - data.x[0])
    n, starts = window_starts(data.x.size, dx, window, step if step is not None else window / 4)
    acq = Acquisition(x=tuple(data.x[:n]), t=tuple(data.t), dk=dk, density=density)
    wins = np.stack([v_all[:, s : s + n] for s in starts], 1)  # [nz, nw, n, nt]
    f, k, mag = fk_spectrum(torch.from_numpy(np.ascontiguousarray(wins)), acq)
    j = int(np.argmin(np.abs(f.numpy() - frequency)))
    k_peak = refined_argmax(mag[..., j], lo=1).numpy() * float(k[1] - k[0])  # over k > 0
    speed = 2 * math.pi * float(f[j]) / k_peak
    out = {"x": np.array([data.x[s : s + n].mean() for s in starts]), "c": speed, "G": density * speed**2}
    if np.asarray(data.v).ndim == 2:
        out["c"], out["G"] = out["c"][0], out["G"][0]
    return out
