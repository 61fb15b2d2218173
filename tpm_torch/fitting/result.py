"""The result of a TPM fit, shaped like ``scipy.optimize.OptimizeResult``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from ..peaks import TwinPeaks

__all__ = ["FitResult", "SUCCESS_DEFINITION", "json_safe", "normal_interval"]

SUCCESS_DEFINITION = """\
``success`` is True only for a verified local minimum inside the bounds: after the refinement, the
objective at each of the 2P compass neighbours of the end point (one parameter at a time moved by -h
or +h in its search coordinate: the logarithm for positive parameters, h = 0.01, i.e. +-1 %; the
value itself for bounded ones such as alpha, h = 0.01) is finite and no lower than at the end point.
(The 2P coordinate directions span every direction positively: where the objective is smooth and
not stationary, one of them descends for a small enough step.)
Anything else is ``success=False`` with a message that says which: a neighbour still lower after the
last allowed move, the objective flat around the end point (the peaks do not determine the
parameters), the L-BFGS iteration limit, a non-finite objective, or an end point on a bound."""


def json_safe(values: dict) -> dict:
    """``{name: float or [float, ...]}`` with every non-finite float as None (strict JSON has no
    inf: an unbounded std or interval end is written as null)."""

    def one(v):
        if isinstance(v, (list, tuple)):
            return [one(x) for x in v]
        return float(v) if math.isfinite(float(v)) else None

    return {k: one(v) for k, v in values.items()}


@dataclass(frozen=True)
class FitResult:
    """Outcome of a TPM fit, shaped like ``scipy.optimize.OptimizeResult``.

    Attributes
    ----------
    model : str
        Rheology model name.
    params : dict
        Fitted parameters, SI units (Pa, s, ...).
    fun : float
        Objective (paper eq. 23) at ``params``; for a joint fit, the root mean square over datasets.
    success : bool
        Whether the end point is a verified local minimum inside the bounds (see
        :data:`SUCCESS_DEFINITION`; ``converged`` in JSON).
    message : str
        How the fit stopped, and why it is or is not a success.
    status : str
        One word for the outcome: ``"converged"``, ``"not_verified"``, ``"flat"``, ``"max_iter"``,
        ``"non_finite"`` or ``"on_bound"``.
    nit, nfev : int
        Iterations (L-BFGS iterations and compass moves) and objective evaluations (line searches
        and compass neighbours included, the polish's float32 ranking of its neighbours counted like
        float64 evaluations; the grid of starts and the 2P evaluations of the Gauss-Newton matrix
        that starts L-BFGS excluded).
    init : dict
        ``{"method": "grid" | "learned" | "explicit", "params": {...}, "n_starts": S}``: the start that
        led to the result, and how many starts were refined.
    measured, fitted : TwinPeaks or list of TwinPeaks
        Peaks of the data and of the fitted model (a list for joint fits).
    time_s : float
        Wall time of the fit, s (for a batch: the batch's time divided by its size).
    std : dict
        One-sigma uncertainty per parameter (SI), see ``uncertainty``.
    uncertainty : str
        How ``std`` was obtained.
    quality : dict
        How well the model explains the data: ``objective``, ``outward_fraction`` (share of the
        spectral energy travelling away from the push), ``jumps`` (share of steps of each measured
        peak curve far larger than the fitted curve's), ``from_zero`` (share of each curve's
        measured peaks from lines that fall from zero: no peak), ``poor`` and ``notes`` (why it is poor),
        and ``independent_cells`` (the native resolution cells the matched peaks span: the
        independent residuals over which the curvature std takes the residual variance).
    verification : dict
        The compass check of the end point: ``step`` (h), ``neighbours``, ``lowest_neighbour``
        (objective, eq. 23), ``passed`` and ``max_wave_speed`` (m/s, the simulator's limit; give it to
        :func:`tpm_torch.landscape` to repeat the check).
    ranges : dict
        ``{"f": [lo, hi], "k": [lo, hi], "how": ...}``: the matching ranges (Hz, rad/m) and how
        they were chosen ("given", or the tests of the automatic choice).
    processing : dict
        The f-k processing of measured and simulated data (padding, taper, peak smoothing).
    interval95 : dict
        A 95 % interval per parameter (SI): from the bootstrap, or estimate * exp(+-1.96 sigma) of
        the curvature for log-scaled parameters (+-1.96 sigma otherwise).
    std_curvature : dict
        The curvature std beside a bootstrap std (empty otherwise).
    bootstrap : dict
        The fitted noise levels and how many refits converged (bootstrap only).
    candidates : list of dict
        With several models: each one's ``model``, ``params``, ``objective`` and ``criterion``
        (BIC, :mod:`tpm_torch.fitting.select`); this result is the selected one.
    push : dict
        With ``push_sigma_z="unknown"``: the estimated axial push std ``sigma_z`` (m), its spread
        (``sigma_z_log_std``, ``sigma_z_interval68`` in m), ``how``, and the profile over the
        ``grid`` of lengths (:mod:`tpm_torch.fitting.push`); empty otherwise.
    """

    model: str
    params: dict[str, float]
    fun: float
    success: bool
    message: str
    nit: int
    nfev: int
    init: dict[str, Any]
    measured: TwinPeaks | list[TwinPeaks]
    fitted: TwinPeaks | list[TwinPeaks]
    time_s: float
    std: dict[str, float] = field(default_factory=dict)
    uncertainty: str = ""
    status: str = ""
    x: list[float] = field(default_factory=list)
    dims: int = 2
    f_range: tuple[float, float] = (0.0, 0.0)
    k_range: tuple[float, float] = (0.0, 0.0)
    on_bound: list[str] = field(default_factory=list)
    quality: dict[str, Any] = field(default_factory=dict)
    verification: dict[str, Any] = field(default_factory=dict)
    ranges: dict[str, Any] = field(default_factory=dict)
    processing: dict[str, Any] = field(default_factory=dict)
    interval95: dict[str, list[float]] = field(default_factory=dict)
    std_curvature: dict[str, float] = field(default_factory=dict)
    bootstrap: dict[str, Any] = field(default_factory=dict)
    candidates: list[dict[str, Any]] = field(default_factory=list)
    push: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, key: str) -> Any:
        return getattr(self, key)

    def keys(self) -> list[str]:
        return list(self.__dataclass_fields__)

    def to_dict(self, peaks: bool = False) -> dict[str, Any]:
        """JSON-friendly summary (``peaks=True`` adds measured and fitted peaks)."""
        out = {
            "model": self.model,
            "params": dict(self.params),
            "objective": self.fun,
            "converged": bool(self.success),
            "status": self.status,
            "message": self.message,
            "n_iter": int(self.nit),
            "n_eval": int(self.nfev),
            "time_s": self.time_s,
            "init": self.init,
            "std": json_safe(self.std),
            "uncertainty": self.uncertainty,
            "dims": self.dims,
            "f_range": list(self.f_range),
            "k_range": list(self.k_range),
            "on_bound": list(self.on_bound),
            "quality": self.quality,
            "verification": self.verification,
            "ranges": self.ranges,
            "processing": self.processing,
            "interval95": json_safe(self.interval95),
        }
        if self.std_curvature:
            out["std_curvature"] = json_safe(self.std_curvature)
        if self.bootstrap:
            out["bootstrap"] = self.bootstrap
        if self.candidates:
            out["candidates"] = self.candidates
        if self.push:
            out["push"] = self.push
        if peaks:

            def conv(p):
                return [q.as_dict() for q in p] if isinstance(p, list) else p.as_dict()

            out["measured_peaks"] = conv(self.measured)
            out["fitted_peaks"] = conv(self.fitted)
        return out


def normal_interval(model, params: dict, std: dict) -> dict:
    """estimate * exp(+-1.96 sigma / estimate) for log-scaled parameters, estimate +- 1.96 sigma otherwise."""
    out = {}
    for q in model.parameters:
        if q.name not in std:
            continue
        v, s = params[q.name], std[q.name]
        out[q.name] = [v * _exp(-1.96 * s / v), v * _exp(1.96 * s / v)] if q.log else [v - 1.96 * s, v + 1.96 * s]
    return out


def _exp(z: float) -> float:
    """exp(z), inf beyond the float range (a std many times its estimate gives an unbounded interval)."""
    return math.inf if z > 709.0 else math.exp(z)
