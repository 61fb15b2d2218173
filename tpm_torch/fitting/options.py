"""Validated settings of a TPM fit (one dataclass for ``fit``, ``fit_batch`` and the driver)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields, replace
from typing import Any

from ..acquisition import DEFAULT_MAX_WAVE_SPEED, Acquisition, positive
from ..io import SWEData

__all__ = ["FitOptions", "SPECTRUM_FIELDS", "UNCERTAINTY_METHODS", "auto_smoothing"]

#: Acquisition fields that set the f-k processing; measured and simulated peaks share them.
SPECTRUM_FIELDS = ("pad_factor", "nfft_x", "nfft_t", "df", "dk", "taper", "peak_smoothing", "peak_smoothing_k")

#: The fit's default processing of measured and simulated data alike: no window, and |V| smoothed
#: along each search line as :func:`auto_smoothing` chooses from the fit's model and ranges
#: (``docs/benchmarks/defaults.md`` compares it with the raw processing on every protocol class).
DEFAULT_PROCESSING = {"taper": None, "peak_smoothing": "auto"}
#: The method paper's raw processing: no window, raw argmax of |V|.
RAW_PROCESSING = {"taper": None, "peak_smoothing": 0.0}
#: The paper's default matching ranges (Hz, rad/m), for ``f_range``/``k_range`` given by hand.
PAPER_RANGES = ((100.0, 500.0), (500.0, 1500.0))
UNCERTAINTY_METHODS = ("curvature", "bootstrap", "none")
_INITS = ("auto", "grid", "learned")


#: the largest smoothing the automatic rule chooses, in native resolution cells (models of two
#: parameters; models of more stop at :data:`MAX_AUTO_SMOOTHING_MANY`)
MAX_AUTO_SMOOTHING = 1.0
MAX_AUTO_SMOOTHING_MANY = 0.5
#: the automatic smoothing is a multiple of this many cells
AUTO_SMOOTHING_STEP = 0.125
#: the automatic smoothing's std as a share of the lower end of the range, in cells
AUTO_SMOOTHING_FRACTION = 0.5


#: upper limits of the sizes a user sets: memory stays bounded (bootstrap refits run in chunks)
MAX_STARTS = 256
MAX_BOOT = 1000
MAX_ITER = 10_000


def auto_smoothing(
    acq: Acquisition, f_range: tuple[float, float], k_range: tuple[float, float], dims: int, n_params: int = 2
) -> tuple[float, float]:
    """The peak smoothing of ``peak_smoothing="auto"``: (along f for f(k), along k for k(f)), in cells.

    * A 2D fit gets none. Its model cannot represent a finite push, so the simulated and measured
      ridges differ in shape near the push; smoothing spreads each peak search over more of that
      mismatch: on most finite-push rows of ``benchmarks/defaults.py`` a window and one cell of
      smoothing lowered tau's scatter but raised G0's bias, so a 2D fit keeps the raw peaks.
    * A 3D fit gets, along each axis, half the lower end of the matching range in native cells
      (1 / (nt dt) Hz, 2 pi / (nx dx) rad/m), at most :data:`MAX_AUTO_SMOOTHING`. The Gaussian
      reaches about two of its std from the peak; the peaks of a line lie at about the lower end of
      its range or above, so the smoothing never folds a peak onto its reflection at zero, where
      the lines of a short window (fewer than a few cells below the range) are set by the window.
    * A model of more than two parameters (``n_params``) stops at :data:`MAX_AUTO_SMOOTHING_MANY`:
      its third parameter (the Zener model's relaxed modulus, the fractional order) rests on the
      band's low end, which more smoothing along both axes blurs (``docs/benchmarks/defaults.md``).

    Both are rounded down to a multiple of :data:`AUTO_SMOOTHING_STEP`, so that problems on one
    grid with nearby ranges share one processing (and one batched simulation).
    """
    if dims != 3:
        return 0.0, 0.0
    f_cell = 1.0 / (acq.nt * acq.dt)
    k_cell = 2 * math.pi / (acq.nx * acq.dx)
    top = MAX_AUTO_SMOOTHING if n_params <= 2 else MAX_AUTO_SMOOTHING_MANY

    def rule(lo_cells: float) -> float:
        s = min(top, AUTO_SMOOTHING_FRACTION * lo_cells)
        return AUTO_SMOOTHING_STEP * math.floor(s / AUTO_SMOOTHING_STEP + 1e-9)

    return rule(f_range[0] / f_cell), rule(k_range[0] / k_cell)


def _pair(value: Any, name: str, unit: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a pair (min, max) in {unit}; got {value!r}") from exc
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{name} must be finite; got ({lo}, {hi}) {unit}")
    if lo < 0:
        raise ValueError(f"{name} lower limit must be >= 0 {unit}; got {lo:g}")
    if not hi > lo:
        raise ValueError(f"{name} must satisfy min < max; got ({lo:g}, {hi:g}) {unit}")
    return lo, hi


@dataclass(frozen=True)
class FitOptions:
    """Settings of a TPM fit; every physical field is in SI units.

    Attributes
    ----------
    f_range : (float, float), "auto", or a list of pairs
        Frequencies (Hz) at which k(f) peaks are matched; ``"auto"`` (default) chooses the band where
        the peaks of the data are reliable (:mod:`tpm_torch.fitting.ranges`); a list gives one pair
        per problem of :func:`tpm_torch.fit_batch`. The paper's choice is :data:`PAPER_RANGES`.
    k_range : (float, float), "auto", or a list of pairs
        Wavenumbers (rad/m) at which f(k) peaks are matched, likewise.
    push_duration : float
        Push duration T, s.
    push_sigma : float
        Lateral Gaussian std of the push, m.
    push_sigma_z : float, None, "line", "unknown", or a list of floats
        Axial Gaussian std of the push, m (``None`` or ``"line"``: an infinitely long push, 2D
        only); ``"unknown"``: estimated with the fit, a 3D fit (:mod:`tpm_torch.fitting.push`); a
        list gives one length per problem of :func:`tpm_torch.fit_batch`.
    dims : {2, 3}
        Forward model: 2D line push or 3D finite push.
    density : float
        Mass density, kg/m^3.
    init : "auto", "grid", "learned", dict, or a list of dicts
        Start: a coarse grid over the bounds, the learned prior, explicit parameters (SI; a list:
        one dict per problem of :func:`tpm_torch.fit_batch`), or ``"auto"`` (the learned prior when
        its checkpoint exists and the data lie in its domain, else the grid).
    bounds : dict or None
        ``{name: (lower, upper)}`` overriding the model's bounds (SI).
    max_iter : int
        L-BFGS iterations per run.
    gtol : float
        L-BFGS stops where the largest component of the squared objective's gradient in the search
        coordinates is at most this (about the distance to the minimum times the curvature).
        Whether a fit converged is decided afterwards, by the compass check of the end point.
    n_starts : int or None
        Starts refined per problem (in parallel); ``None`` = 2 from the grid, 1 from the prior.
    uncertainty : {"curvature", "bootstrap", "none"}
        How ``FitResult.std`` and ``interval95`` are computed (:mod:`tpm_torch.fitting.bootstrap`
        for the resampling; ``True``/``False`` are accepted for curvature/none).
    n_boot : int
        Bootstrap replicas per fit.
    seed : int
        Seed of the bootstrap's noise draws.
    polish : bool
        Compass-search polish after L-BFGS (escapes the shallow minima of noisy peaks).
    check_direction : bool
        Refuse data that carry more spectral energy towards the push than away from it in
        ``f_range`` (outward share below 0.4: mirrored data, or x counted towards the push).
        ``False`` for data known to travel outwards, such as the bootstrap's replicas.
    pad_factor, nfft_x, nfft_t, df, dk, taper, peak_smoothing, peak_smoothing_k
        f-k processing (see :class:`tpm_torch.Acquisition`), the same for measured and simulated peaks.
        Defaults :data:`DEFAULT_PROCESSING` (no window; ``peak_smoothing="auto"``: chosen per
        problem from the model and the ranges by :func:`auto_smoothing`, ``peak_smoothing_k`` then
        ignored); ``**RAW_PROCESSING`` gives the paper's raw peaks.
    max_wave_speed : float or None
        Largest wave speed the simulator represents, m/s; ``None`` = the speed of the upper bound
        on the elastic modulus (so no fitted medium carries wrap-around).
    """

    f_range: Any = "auto"
    k_range: Any = "auto"
    push_duration: float = 400e-6
    push_sigma: float = 0.3e-3
    push_sigma_z: float | str | list | None = None
    dims: int = 2
    density: float = 1000.0
    init: Any = "auto"
    bounds: Mapping[str, tuple[float, float]] | None = None
    max_iter: int = 60
    gtol: float = 1e-7
    n_starts: int | None = None
    uncertainty: Any = "curvature"
    n_boot: int = 50
    seed: int = 0
    polish: bool = True
    check_direction: bool = True
    pad_factor: float = 4.0
    nfft_x: int | None = None
    nfft_t: int | None = None
    df: float | None = None
    dk: float | None = None
    taper: str | None = DEFAULT_PROCESSING["taper"]
    peak_smoothing: float | str = DEFAULT_PROCESSING["peak_smoothing"]
    peak_smoothing_k: float | None = None
    max_wave_speed: float | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        for name, unit in (("f_range", "Hz"), ("k_range", "rad/m")):
            value = getattr(self, name)
            if isinstance(value, str) and value == "auto":
                continue
            if isinstance(value, list) and value and isinstance(value[0], (list, tuple)):
                set_(self, name, [_pair(v, f"{name}[{i}]", unit) for i, v in enumerate(value)])
            else:
                set_(self, name, _pair(value, name, unit))
        positive(self.push_duration, "push_duration", "s", upper=0.1)
        positive(self.push_sigma, "push_sigma", "m", upper=0.05)
        if self.push_sigma_z == "line":
            set_(self, "push_sigma_z", None)
        if self.push_sigma_z == "unknown":
            set_(self, "dims", 3)  # only a 3D model has a push length to estimate
        elif isinstance(self.push_sigma_z, (list, tuple)):
            if not self.push_sigma_z:
                raise ValueError("push_sigma_z: an empty list (one length per problem, m)")
            for i, v in enumerate(self.push_sigma_z):
                positive(v, f"push_sigma_z[{i}]", "m", upper=1.0)
            set_(self, "push_sigma_z", [float(v) for v in self.push_sigma_z])
        elif self.push_sigma_z is not None:
            if isinstance(self.push_sigma_z, str):
                raise ValueError(
                    f"push_sigma_z must be a length in m, None / 'line' or 'unknown'; got {self.push_sigma_z!r}"
                )
            positive(self.push_sigma_z, "push_sigma_z", "m", upper=1.0)
        positive(self.density, "density", "kg/m^3", lower=1.0, upper=1e5)
        for name in ("polish", "check_direction"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be True or False; got {getattr(self, name)!r}")
        if self.dims not in (2, 3):
            raise ValueError(f"dims must be 2 (line push) or 3 (finite push); got {self.dims!r}")
        if self.dims == 3 and self.push_sigma_z is None:
            raise ValueError("dims=3 needs push_sigma_z (axial Gaussian std of the push, m)")
        if isinstance(self.init, Mapping) or (isinstance(self.init, list) and self.init):
            starts = self.init if isinstance(self.init, list) else [self.init]
            try:
                parsed = [{str(k): float(v) for k, v in d.items()} for d in starts]
            except (AttributeError, TypeError, ValueError) as exc:
                raise ValueError(f"init parameters must be numbers (SI); got {self.init!r}") from exc
            set_(self, "init", parsed if isinstance(self.init, list) else parsed[0])
        elif self.init not in _INITS:
            raise ValueError(f"init must be 'auto', 'grid', 'learned' or a dict of parameters; got {self.init!r}")
        if self.bounds is not None:
            if not isinstance(self.bounds, Mapping):
                raise ValueError(f"bounds must be a dict {{name: (lower, upper)}}; got {self.bounds!r}")
            set_(self, "bounds", {str(k): tuple(v) for k, v in self.bounds.items()})
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ValueError(f"max_iter must be an integer >= 1; got {self.max_iter!r}")
        positive(self.gtol, "gtol", "(a gradient of the squared objective)", upper=1.0)
        if self.n_starts is not None and not (isinstance(self.n_starts, int) and 1 <= self.n_starts <= MAX_STARTS):
            raise ValueError(f"n_starts must be None or an integer in 1-{MAX_STARTS}; got {self.n_starts!r}")
        if not (isinstance(self.max_iter, int) and self.max_iter <= MAX_ITER):
            raise ValueError(f"max_iter must be at most {MAX_ITER}; got {self.max_iter!r}")
        unc = {True: "curvature", False: "none", None: "none"}.get(self.uncertainty, self.uncertainty)
        if unc not in UNCERTAINTY_METHODS:
            raise ValueError(f"uncertainty must be one of {UNCERTAINTY_METHODS}; got {self.uncertainty!r}")
        set_(self, "uncertainty", unc)
        if not (isinstance(self.n_boot, int) and 2 <= self.n_boot <= MAX_BOOT):
            raise ValueError(
                f"n_boot must be an integer in 2-{MAX_BOOT} (the std's own error is 1/sqrt(2 n): 2 % at "
                f"{MAX_BOOT}); got {self.n_boot!r}"
            )
        if self.max_wave_speed is not None:
            positive(self.max_wave_speed, "max_wave_speed", "m/s", upper=1e3)
        if isinstance(self.peak_smoothing, str) and self.peak_smoothing != "auto":
            raise ValueError(f"peak_smoothing must be 'auto' or a number of cells; got {self.peak_smoothing!r}")
        # the spectrum settings are validated by Acquisition itself (same messages everywhere)
        Acquisition.paper(**self.spectrum())

    # ------------------------------------------------------------------ construction
    @classmethod
    def build(cls, options: FitOptions | None = None, **overrides: Any) -> FitOptions:
        """``options`` (or the defaults) with keyword overrides; unknown names raise ``TypeError``."""
        names = {f.name for f in fields(cls)}
        unknown = sorted(k for k in overrides if k not in names)
        if unknown:
            raise TypeError(f"unknown fit option(s) {unknown}; the options are {sorted(names)}")
        if options is not None and not isinstance(options, FitOptions):
            raise TypeError(f"options must be a FitOptions; got {type(options).__name__}")
        base = options or cls()
        return replace(base, **overrides) if overrides else base

    def replace(self, **overrides: Any) -> FitOptions:
        return FitOptions.build(self, **overrides)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    # ------------------------------------------------------------------ derived
    def spectrum(self) -> dict[str, Any]:
        """The f-k processing settings as :class:`Acquisition` keyword arguments (an automatic
        smoothing as none: :meth:`processed` resolves it once the ranges are known)."""
        out = {k: getattr(self, k) for k in SPECTRUM_FIELDS}
        if out["peak_smoothing"] == "auto":
            out["peak_smoothing"], out["peak_smoothing_k"] = 0.0, None
        return out

    def processed(
        self, acq: Acquisition, f_range: tuple[float, float], k_range: tuple[float, float], n_params: int = 2
    ) -> Acquisition:
        """``acq`` with the peak smoothing of these ranges for a model of ``n_params`` parameters
        (see :func:`auto_smoothing`)."""
        if self.peak_smoothing != "auto":
            return acq
        s_f, s_k = auto_smoothing(acq, f_range, k_range, self.dims, n_params)
        return acq.replace(peak_smoothing=s_f, peak_smoothing_k=s_k)

    def push_length(self, index: int = 0) -> float | None:
        """The axial push std of problem ``index``, m (None: a line push, or a length still unknown)."""
        if isinstance(self.push_sigma_z, list):
            return self.push_sigma_z[index]
        return None if self.push_sigma_z == "unknown" else self.push_sigma_z

    def range_taper(self) -> str | None:
        """The window under which automatic ranges judge the data's lines: Tukey for the default
        processing of a 3D fit (its lower side lobes leave the ridge's reliable band clearer; the
        fit itself runs unwindowed), else the fit's own taper (a 2D fit's default, the raw
        processing, judges the raw spectrum)."""
        if self.peak_smoothing == "auto" and self.dims == 3:
            return "tukey"
        return self.taper

    def acquisition(self, data: SWEData, max_wave_speed: float = DEFAULT_MAX_WAVE_SPEED, index: int = 0) -> Acquisition:
        """The acquisition of ``data`` (of problem ``index``) with this push, density and processing
        (an automatic smoothing not yet resolved; see :meth:`processed`)."""
        acq = data.acquisition(
            push_duration=self.push_duration,
            push_sigma=self.push_sigma,
            push_sigma_z=self.push_length(index),
            density=self.density,
            max_wave_speed=max_wave_speed,
            **self.spectrum(),
        )
        if self.push_duration >= acq.t_max:
            raise ValueError(
                f"push_duration {self.push_duration * 1e3:.4g} ms lasts past the record's end "
                f"({acq.t_max * 1e3:.4g} ms): no wave is free of the push (pushes last 0.05-1 ms; in s)"
            )
        return acq
