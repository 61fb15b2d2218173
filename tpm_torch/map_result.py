"""The result of a local map (:func:`tpm_torch.maps.local_map`): one estimate per window, its std,
validity and quality, and its JSON form."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = ["MapResult"]


@dataclass
class MapResult:
    """A local map: one estimate per window (and per depth strip for a volume).

    Attributes
    ----------
    x : ndarray [nw]
        Window centres, m from the push axis.
    z : ndarray [nz] or None
        Depths of the strips, m (None for one line).
    params, std : dict of ndarray [nw] or [nz, nw]
        Estimates and one-sigma std per window, SI (NaN where no estimate exists). A refined map's
        std is its noise part ``std_noise`` and the map's variation across the window
        (:func:`tpm_torch.map_uncertainty.edge_term`) added in quadrature.
    valid : ndarray of bool, like params
        Whether each window passed every check.
    reason : list (of lists) of str or None
        Why a window is not valid; None where it is.
    window, step : float
        W and the step, m.
    method : str
        ``"prior"`` or ``"refined"``.
    quality : dict of ndarray
        Per window: ``f_lo``, ``f_hi`` (Hz), ``k_lo``, ``k_hi`` (rad/m) of the refinement's ranges and
        ``objective`` (eq. 23 of its fit), ``independent_cells`` (its fit's independent residuals) and
        ``std_floor`` (the factor :func:`tpm_torch.map_uncertainty.noise_floor` applied to its curvature std), all NaN
        prior-only; ``n_lines``; ``t_end`` (s), the last time of the record it keeps, and ``gate``,
        the gate that set it (0: the whole record; :attr:`tpm_torch.maps.MapOptions.gate`, ``change_gate``);
        ``change_reached`` (m), the change of the medium whose x a window's lines reach where its
        estimate is the uniform model's (NaN elsewhere; see :mod:`tpm_torch.maps`).
    prior : dict
        The prior's estimates, std and validity (``params``, ``std``, ``valid``), like ``params``.
    time_s : float
        Wall time, s.
    std_noise : dict of ndarray, like ``std``
        The noise part of ``std``: the curvature std of each window's fit raised to the pooled
        noise level (:func:`tpm_torch.map_uncertainty.noise_floor`); the prior's std for a prior-only map.
    """

    x: np.ndarray
    z: np.ndarray | None
    params: dict[str, np.ndarray]
    std: dict[str, np.ndarray]
    valid: np.ndarray
    reason: list
    window: float
    step: float
    method: str
    model: str
    quality: dict[str, np.ndarray] = field(default_factory=dict)
    prior: dict[str, Any] = field(default_factory=dict)
    time_s: float = 0.0
    std_noise: dict[str, np.ndarray] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: ``x``, ``z`` (volumes), ``params``, ``std``, ``valid``, ``reason``, ``window``,
        ``step``, ``method``, ``model``, ``quality`` (non-finite numbers as null)."""

        def clean(a: np.ndarray) -> Any:
            return [clean(r) for r in a] if np.ndim(a) > 1 else [float(v) if np.isfinite(v) else None for v in a]

        out: dict[str, Any] = {"model": self.model, "method": self.method, "window": self.window, "step": self.step}
        out["x"] = clean(self.x)
        if self.z is not None:
            out["z"] = clean(self.z)
        out["params"] = {n: clean(a) for n, a in self.params.items()}
        out["std"] = {n: clean(a) for n, a in self.std.items()}
        out["std_noise"] = {n: clean(a) for n, a in self.std_noise.items()}
        out["valid"] = self.valid.tolist()
        out["reason"] = self.reason
        out["quality"] = {n: clean(a) for n, a in self.quality.items()}
        out["time_s"] = self.time_s
        return out
