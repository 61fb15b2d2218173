"""Acquisition geometry, push description and spectrum settings.

Everything is in SI units: positions in m, times in s, density in kg/m^3.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from typing import Any

import numpy as np

__all__ = ["Acquisition", "uniform_grid", "next_fast_len", "positive", "check_units"]

_TAPERS = (None, "hann", "tukey")


def next_fast_len(n: int) -> int:
    """Smallest even 5-smooth integer (2^a 3^b 5^c, a >= 1) >= n: a fast FFT length."""
    m = max(2, int(n))
    while True:
        r = m
        for p in (2, 3, 5):
            while r % p == 0:
                r //= p
        if r == 1 and m % 2 == 0:
            return m
        m += 1


def uniform_grid(values: Any, name: str, unit: str, min_points: int = 2) -> tuple[float, float, int]:
    """Check that ``values`` is a 1-D, finite, strictly increasing, uniform grid.

    Returns
    -------
    (start, step, count)
    """
    try:
        arr = np.asarray(values.detach().cpu() if hasattr(values, "detach") else values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 1-D array of numbers in {unit}; got {type(values)!r}") from exc
    if arr.ndim != 1:
        raise ValueError(f"{name} must be 1-D (in {unit}); got an array of shape {arr.shape}")
    if arr.size < min_points:
        raise ValueError(f"{name} needs at least {min_points} samples; got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    d = np.diff(arr)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        raise ValueError(
            f"{name} must be strictly increasing; {name}[{i}]={arr[i]:.6g} {unit} is followed by "
            f"{arr[i + 1]:.6g} {unit}"
        )
    step = (arr[-1] - arr[0]) / (arr.size - 1)
    dev = np.max(np.abs(d - step))
    if dev > 1e-3 * step:
        raise ValueError(
            f"{name} must be uniformly spaced: mean step {step:.6g} {unit}, but a step deviates by "
            f"{dev:.3g} {unit} (resample onto a uniform grid first)"
        )
    return float(arr[0]), float(step), int(arr.size)


#: bins of one acquisition's f-k transform (2^24: 270 MB as complex128; the paper grid takes 1e5)
MAX_FFT_ELEMENTS = 2**24


#: the fastest shear wave (m/s) a simulator resolves unless told otherwise: 36 kPa at 1000 kg/m^3
DEFAULT_MAX_WAVE_SPEED = 6.0


@dataclass(frozen=True)
class Acquisition:
    """Sampling grid of a shear wave elastography acquisition and the push that produced it.

    Parameters
    ----------
    x : array-like, shape (nx,)
        Lateral positions of the tracking line, m, measured from the push axis. Uniform and > 0.
    t : array-like, shape (nt,)
        Sample times, s, with t = 0 at the push start. Uniform and increasing.
    push_duration : float
        Duration T of the rectangular push, s (paper eq. 3).
    push_sigma : float
        Lateral Gaussian standard deviation of the push, m.
    push_sigma_z : float or None
        Axial Gaussian standard deviation of the push, m; ``None`` is an infinitely long push
        (only the 2D model is possible then).
    line_depth : float
        Axial offset of the tracking line from the push's centre (its focus), m (3D model only;
        the 2D model's field does not depend on depth). 0 (default): the line through the focus.
    density : float
        Mass density rho, kg/m^3.
    pad_factor : float
        Zero padding of the 2D FFT: each axis is padded to the smallest even 5-smooth length
        (2^a 3^b 5^c) that is at least ``pad_factor`` times its length, unless ``nfft_x`` / ``nfft_t``
        or ``df`` / ``dk`` say otherwise.
    nfft_x, nfft_t : int or None
        Explicit FFT lengths along x and t (>= nx and nt).
    df : float or None
        Target frequency resolution, Hz (sets ``nfft_t`` to the next fast length that reaches it).
    dk : float or None
        Target wavenumber resolution, rad/m (sets ``nfft_x`` likewise).
    taper : {None, "hann", "tukey"}
        Optional window applied along x and t before the FFT.
    peak_smoothing : float
        Standard deviation of a Gaussian smoothing of |V| along the search axis before the argmax,
        in native resolution cells (1 / (nt dt) Hz for f(k), 2 pi / (nx dx) rad/m for k(f)).
        0 (default) gives the paper's raw peaks.
    peak_smoothing_k : float or None
        The smoothing of the k(f) lines (along k) in native cells when it differs from that of the
        f(k) lines; ``None`` (default): ``peak_smoothing`` along both axes.
    max_wave_speed : float
        Largest shear wave speed the simulator must represent without wrap-around, m/s. Sets the
        wavenumber quadrature step (see :mod:`tpm_torch.forward`). The default 6 m/s covers
        G0 up to 36 kPa at 1000 kg/m^3; the fit raises it to match its upper bound on G0.
    """

    x: tuple[float, ...]
    t: tuple[float, ...]
    push_duration: float = 400e-6
    push_sigma: float = 0.3e-3
    push_sigma_z: float | None = None
    line_depth: float = 0.0
    density: float = 1000.0
    pad_factor: float = 4.0
    nfft_x: int | None = None
    nfft_t: int | None = None
    df: float | None = None
    dk: float | None = None
    taper: str | None = None
    peak_smoothing: float = 0.0
    peak_smoothing_k: float | None = None
    max_wave_speed: float = DEFAULT_MAX_WAVE_SPEED
    # derived grid descriptors, filled in __post_init__
    x0: float = field(init=False, repr=False, compare=False)
    dx: float = field(init=False, repr=False, compare=False)
    nx: int = field(init=False, repr=False, compare=False)
    t0: float = field(init=False, repr=False, compare=False)
    dt: float = field(init=False, repr=False, compare=False)
    nt: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        x0, dx, nx = uniform_grid(self.x, "x", "m", min_points=4)
        t0, dt, nt = uniform_grid(self.t, "t", "s", min_points=4)
        if x0 <= 0:
            raise ValueError(
                f"x must be > 0 (lateral distance from the push axis, m); got x[0]={x0:.6g} m. "
                "Mirror data from the other side of the push (tpm_torch.io.mirror) first."
            )
        check_units(x0, dx, nx, t0, dt, nt)
        if t0 + (nt - 1) * dt <= 0:
            raise ValueError("t must reach past the push start (t = 0)")
        object.__setattr__(self, "x", tuple(float(x0 + i * dx) for i in range(nx)))
        object.__setattr__(self, "t", tuple(float(t0 + i * dt) for i in range(nt)))
        for name, val in (("x0", x0), ("dx", dx), ("nx", nx), ("t0", t0), ("dt", dt), ("nt", nt)):
            object.__setattr__(self, name, val)
        positive(self.push_duration, "push_duration", "s", upper=0.1)
        positive(self.push_sigma, "push_sigma", "m", upper=0.05)
        if self.push_sigma_z is not None:
            positive(self.push_sigma_z, "push_sigma_z", "m", upper=1.0)
        if not (isinstance(self.line_depth, (int, float)) and math.isfinite(self.line_depth)):
            raise ValueError(f"line_depth must be a finite offset in m; got {self.line_depth!r}")
        if abs(self.line_depth) > 0.2:
            raise ValueError(f"line_depth = {self.line_depth:.6g} m is implausibly large (> 0.2 m); check units")
        positive(self.density, "density", "kg/m^3", lower=1.0, upper=1e5)
        positive(self.max_wave_speed, "max_wave_speed", "m/s", upper=1e3)
        if not (self.pad_factor >= 1.0):
            raise ValueError(f"pad_factor must be >= 1; got {self.pad_factor}")
        for name in ("peak_smoothing", "peak_smoothing_k"):
            val = getattr(self, name)
            if val is None and name == "peak_smoothing_k":
                continue
            if not (isinstance(val, (int, float)) and math.isfinite(val) and 0 <= val <= 10):
                raise ValueError(f"{name} must be a number in [0, 10] resolution cells; got {val!r}")
        if self.taper not in _TAPERS:
            raise ValueError(f"taper must be one of {_TAPERS}; got {self.taper!r}")
        for name, n in (("nfft_x", nx), ("nfft_t", nt)):
            val = getattr(self, name)
            if val is not None and (int(val) != val or val < n):
                raise ValueError(f"{name} must be an integer >= the number of samples ({n}); got {val}")
        for name in ("df", "dk"):
            val = getattr(self, name)
            if val is not None:
                positive(val, name, "Hz" if name == "df" else "rad/m")
        _ = self.fft_shape  # an f-k transform too large for memory is refused here, in one line

    # ------------------------------------------------------------------ grids
    @classmethod
    def from_grid(cls, x0: float, dx: float, nx: int, t0: float, dt: float, nt: int, **kw: Any) -> Acquisition:
        """Build an acquisition from grid descriptors (start, step, count), in m and s."""
        return cls(
            x=tuple(x0 + i * dx for i in range(int(nx))),
            t=tuple(t0 + i * dt for i in range(int(nt))),
            **kw,
        )

    @classmethod
    def paper(cls, **kw: Any) -> Acquisition:
        """The paper's in silico grid: dx 0.25 mm, 120 points from 0.25 mm; dt 0.1 ms, 150 samples."""
        return cls.from_grid(0.25e-3, 0.25e-3, 120, 0.0, 0.1e-3, 150, **kw)

    @property
    def smoothing(self) -> tuple[float, float]:
        """(along f for the f(k) lines, along k for the k(f) lines), in native resolution cells."""
        sk = self.peak_smoothing if self.peak_smoothing_k is None else self.peak_smoothing_k
        return float(self.peak_smoothing), float(sk)

    def replace(self, **kw: Any) -> Acquisition:
        """A copy with some fields changed (``x`` and ``t`` may be given as arrays)."""
        return replace(self, **kw)

    @property
    def x_max(self) -> float:
        """Largest lateral position, m."""
        return self.x0 + (self.nx - 1) * self.dx

    @property
    def t_max(self) -> float:
        """Last sample time, s."""
        return self.t0 + (self.nt - 1) * self.dt

    @property
    def fft_shape(self) -> tuple[int, int]:
        """(nfft_x, nfft_t) used by the f-k transform."""
        if self.nfft_x is not None:
            nfx = int(self.nfft_x)
        elif self.dk is not None:
            nfx = next_fast_len(max(self.nx, math.ceil(2 * math.pi / (self.dk * self.dx))))
        else:
            nfx = next_fast_len(math.ceil(self.pad_factor * self.nx))
        if self.nfft_t is not None:
            nft = int(self.nfft_t)
        elif self.df is not None:
            nft = next_fast_len(max(self.nt, math.ceil(1.0 / (self.df * self.dt))))
        else:
            nft = next_fast_len(math.ceil(self.pad_factor * self.nt))
        if nfx * nft > MAX_FFT_ELEMENTS:
            raise ValueError(
                f"the f-k transform of this acquisition ({self.nx} x {self.nt} samples) takes {nfx} x {nft} bins, "
                f"above {MAX_FFT_ELEMENTS} (memory): window x or t, or lower the zero-padding"
            )
        return nfx, nft

    @property
    def f_nyquist(self) -> float:
        """Nyquist frequency, Hz."""
        return 0.5 / self.dt

    @property
    def k_nyquist(self) -> float:
        """Nyquist wavenumber, rad/m."""
        return math.pi / self.dx

    def x_array(self) -> np.ndarray:
        """x as a float64 numpy array, m."""
        return self.x0 + self.dx * np.arange(self.nx)

    def t_array(self) -> np.ndarray:
        """t as a float64 numpy array, s."""
        return self.t0 + self.dt * np.arange(self.nt)

    def key(self) -> tuple:
        """Hashable description, floats rounded to 12 significant digits.

        Equality and the hash both use this key, so equal acquisitions hash alike (grids rebuilt
        from start/step/count, or read back from a file, differ only in the last bits).
        """
        cached = self.__dict__.get("_key")
        if cached is not None:  # frozen: the key never changes (hashing is on every cache lookup)
            return cached
        out = []
        for f in fields(self):
            if f.name in ("x", "t") or not f.init:
                continue
            out.append(getattr(self, f.name))
        key = tuple(_canonical(v) for v in (self.x0, self.dx, self.nx, self.t0, self.dt, self.nt, *out))
        object.__setattr__(self, "_key", key)
        return key

    def __hash__(self) -> int:
        return hash(self.key())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Acquisition) and self.key() == other.key()

    def describe(self) -> dict[str, Any]:
        """JSON-friendly description (grid as start/step/count)."""
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.init and f.name not in ("x", "t")}
        d.update(x0=self.x0, dx=self.dx, nx=self.nx, t0=self.t0, dt=self.dt, nt=self.nt)
        return d

    @classmethod
    def from_description(cls, d: dict[str, Any]) -> Acquisition:
        """Inverse of :meth:`describe`."""
        d = dict(d)
        grid = {k: d.pop(k) for k in ("x0", "dx", "nx", "t0", "dt", "nt")}
        return cls.from_grid(**grid, **d)


def check_units(x0: float, dx: float, nx: int, t0: float, dt: float, nt: int) -> None:
    """Refuse grids that cannot be in metres and seconds (lateral lines of mm to cm, windows of ms)."""
    x_far = max(abs(x0), abs(x0 + (nx - 1) * dx))
    if x_far > 1.0:
        raise ValueError(f"x reaches {x_far:.3g} m; positions must be in metres (did you pass mm?)")
    if dx < 1e-6:
        raise ValueError(f"x step {dx:.3g} m is below 1 um; positions must be in metres")
    if t0 + (nt - 1) * dt > 1.0 or dt > 0.01 or t0 < -1.0:
        raise ValueError(
            f"t spans {t0:.3g} to {t0 + (nt - 1) * dt:.3g} s with step {dt:.3g} s; times must be in "
            "seconds (did you pass ms?)"
        )
    if dt < 1e-8:
        raise ValueError(f"t step {dt:.3g} s is below 10 ns; times must be in seconds")


def _canonical(v: Any) -> Any:
    if isinstance(v, float):
        return 0.0 if v == 0 else float(f"{v:.12g}")
    return v


def positive(value: Any, name: str, unit: str, lower: float = 0.0, upper: float | None = None) -> None:
    """Raise ``ValueError`` unless ``lower < value <= upper`` (finite), naming the unit."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a number in {unit}; got {value!r}") from exc
    if not math.isfinite(v) or v <= lower:
        raise ValueError(f"{name} must be finite and > {lower:g} {unit}; got {value!r}")
    if upper is not None and v > upper:
        raise ValueError(f"{name} = {v:.6g} {unit} is implausibly large (> {upper:g} {unit}); check units")
