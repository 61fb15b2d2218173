"""Particle velocity from beamformed IQ: phase-shift tracking, as a TPM pipeline starts from the scanner.

Conventions (every reader of :mod:`tpm_torch.iqio` and the synthetic data of :mod:`tpm_torch.iqsim`
keep them):

* ``iq`` [..., frames, depth, lines] is the analytic RF demodulated by exp(-2 pi i f0 t_fast) (MUST's
  ``rf2iq``), so the echo of a scatterer at depth z carries the phase -4 pi f0 z / c;
* ``z`` is depth in m per sample, ``x`` the lateral position in m per line (the push axis at
  ``push_x``), ``t`` the time in s of each frame with 0 at the start of the push; frames before the
  push (t < 0) are the references;
* displacement and velocity are positive away from the transducer (along the push).

Estimators, on an axial gate of ``kernel_wavelengths`` wavelengths (a boxcar over depth):

* **Kasai**: the phase of the lag autocorrelation R = sum conj(IQ_a) IQ_b over the gate, at the
  nominal frequency f0: u = -c angle(R) / (4 pi f0). ``reference="fixed"``: IQ_a is the last frame
  before the push, and the phase is unwrapped along time (the displacement of every frame);
  ``"progressive"``: IQ_a and IQ_b are ``lag`` frames apart, the displacement over lag frame
  intervals, cumulated (lag > 1 averages the lag estimates that end at each frame).
* **Loupas**: the 2D autocorrelator with the depth strip as its axial kernel: the phase of the lag
  autocorrelation summed over the strip, divided by the line's centre frequency of the echoes,
  f0 + angle(R_axial) c / (4 pi dz), with R_axial the lag-one autocorrelation along depth summed
  over the strip and the frames used. It removes the bias that the attenuation's downshift of
  the centre frequency gives Kasai (a factor f_c / f0), and the several % per line that the
  speckle's local frequency gives a gate (:func:`displacement`).

``ensemble`` averages a progressive estimate's autocorrelation over that many consecutive frame
pairs (a moving mean in slow time; 1: none).

Then: the mean over a depth strip (given, or ``strip_width`` centred on the push focus); frames inside
the push and the ``reverberation_frames`` after it dropped; velocity as the displacement's change
between consecutive frames divided by the frame interval, at the midpoints; a drift (a velocity
constant in time and linear across the lines) removed, estimated by least squares where no wave is
present: the reference frames before the push and the frames before the fastest wave
(``max_wave_speed``) can reach each line, pooled over the lines; an optional zero-phase
low-pass (the squared magnitude of a Butterworth filter applied in the frequency domain).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .acquisition import uniform_grid
from .io import SWEData
from .noise import lowpass as _lowpass

__all__ = [
    "IQData",
    "TrackOptions",
    "track",
    "displacement",
    "frames_used",
    "strip_of",
    "ESTIMATORS",
    "REFERENCES",
]

ESTIMATORS = ("loupas", "kasai")
REFERENCES = ("fixed", "progressive")


def _axis(values: Any, name: str, unit: str, lo: float, hi: float, min_points: int = 2) -> np.ndarray:
    arr = np.asarray(values, dtype=float).reshape(-1)
    if arr.size < min_points:
        raise ValueError(f"{name} needs at least {min_points} values ({unit}); got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite ({unit})")
    uniform_grid(arr, name, unit, min_points=min_points)
    if arr.min() < lo or arr.max() > hi:
        raise ValueError(
            f"{name} spans {arr.min():.4g} to {arr.max():.4g} {unit}, outside the plausible {lo:g} to {hi:g} "
            f"{unit}: are the values in SI ({unit})?"
        )
    return arr


def _frame_times(values: Any) -> np.ndarray:
    """Frame times (s): increasing, uniform before the push and after it with one frame interval;
    the push may leave one longer gap between the two (the frames it takes are not recorded)."""
    t = np.asarray(values, dtype=float).reshape(-1)
    if t.size < 3 or not np.all(np.isfinite(t)):
        raise ValueError(f"t needs at least 3 finite frame times (s); got {t.size}")
    if t.min() < -1.0 or t.max() > 1.0:
        raise ValueError(f"t spans {t.min():.4g} to {t.max():.4g} s: frame times must be in s (did you pass ms?)")
    steps = np.diff(t)
    if np.any(steps <= 0):
        raise ValueError("t must be increasing (frame times in s)")
    dt = float(np.median(steps))
    irregular = np.nonzero(np.abs(steps - dt) > 1e-3 * dt)[0]
    gap_ok = irregular.size == 1 and steps[irregular[0]] > dt and t[irregular[0]] < 0 <= t[irregular[0] + 1] + 1e-12
    if irregular.size and not gap_ok:
        raise ValueError(
            f"t must be uniform (frame interval {dt:.6g} s), but for one gap across the push start (t = 0); "
            f"{irregular.size} steps differ"
        )
    return t


@dataclass
class IQData:
    """Beamformed IQ of one acquisition (or a batch on one grid), SI units throughout.

    Attributes
    ----------
    iq : array or Tensor [..., frames, depth, lines], complex
        Baseband echoes, demodulated by exp(-2 pi i f0 t_fast).
    z : array [depth]
        Depth of each sample, m (uniform, increasing).
    x : array [lines]
        Lateral position of each line, m (uniform, increasing).
    t : array [frames]
        Time of each frame, s, 0 at the start of the push (uniform, but for one gap across t = 0
        where the push's frames are not recorded; the frames before the push are the references).
    f0 : float
        Demodulation (nominal tracking) frequency, Hz.
    c : float
        Speed of sound, m/s.
    focus : float or None
        Depth of the push focus, m (centres the default depth strip).
    push_x : float
        Lateral position of the push axis, m.
    push_duration : float or None
        Push duration, s (frames inside it are dropped; None: every frame with t >= 0 is after it).
    meta : dict
        What the reader knew about the file.
    """

    iq: Any
    z: Any
    x: Any
    t: Any
    f0: float
    c: float = 1540.0
    focus: float | None = None
    push_x: float = 0.0
    push_duration: float | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        iq = self.iq if isinstance(self.iq, Tensor) else torch.as_tensor(np.ascontiguousarray(self.iq))
        if not iq.is_complex():
            raise ValueError(f"iq must be complex (I + jQ); got dtype {iq.dtype} (give i and q, or iq = i + 1j q)")
        if iq.ndim < 3:
            raise ValueError(f"iq must have shape [..., frames, depth, lines]; got {tuple(iq.shape)}")
        self.z = _axis(self.z, "z", "m", 0.0, 0.5, 4)
        self.x = _axis(self.x, "x", "m", -0.2, 0.2, 2)
        self.t = _frame_times(self.t)
        want = (self.t.size, self.z.size, self.x.size)
        if tuple(iq.shape[-3:]) != want:
            raise ValueError(
                f"iq has shape {tuple(iq.shape)}; expected [..., frames, depth, lines] = [..., {want[0]}, "
                f"{want[1]}, {want[2]}] for t, z and x"
            )
        if not (0.1e6 <= float(self.f0) <= 100e6):
            raise ValueError(f"f0 = {self.f0:.6g} Hz is not an ultrasound frequency (0.1-100 MHz): give it in Hz")
        if not (300.0 <= float(self.c) <= 5000.0):
            raise ValueError(f"c = {self.c:.6g} m/s is not a speed of sound in tissue (300-5000 m/s)")
        if self.focus is not None and not (0.0 < float(self.focus) < 0.5):
            raise ValueError(f"focus = {self.focus:.6g} m is not a depth in m (0-0.5 m)")
        if self.push_duration is not None and not (0.0 < float(self.push_duration) < 0.1):
            raise ValueError(f"push_duration = {self.push_duration:.6g} s is not a push duration in s")
        if not bool(torch.isfinite(torch.view_as_real(iq)).all()):
            raise ValueError("iq contains NaN or inf values")
        self.iq = iq

    @property
    def dz(self) -> float:
        return float(self.z[1] - self.z[0])

    @property
    def dt(self) -> float:
        """The frame interval, s."""
        return float(np.median(np.diff(self.t)))

    @property
    def wavelength(self) -> float:
        return float(self.c) / float(self.f0)

    def bmode(self, frame: int = 0, dynamic_range_db: float = 50.0) -> np.ndarray:
        """Log-compressed envelope [depth, lines] of one frame (of the first acquisition), dB below its peak."""
        a = self.iq.reshape(-1, *self.iq.shape[-3:])[0, frame].abs().double().numpy()
        db = 20 * np.log10(np.maximum(a, 1e-300) / max(a.max(), 1e-300))
        return np.maximum(db, -dynamic_range_db)


@dataclass(frozen=True)
class TrackOptions:
    """Tracking settings; lengths in m, times in s, frequencies in Hz.

    Attributes
    ----------
    estimator : {"loupas", "kasai"}
    reference : {"fixed", "progressive"}
        Fixed: against the last frame before the push; progressive: between frames ``lag`` apart.
    lag : int
        Frames between the two of each progressive estimate (the displacement over lag intervals
        is divided by lag frame intervals).
    kernel_wavelengths : float
        Kasai's axial gate in wavelengths (c / f0); about 3 is the good practice (Loupas' kernel is
        the strip).
    ensemble : int
        Frame pairs averaged in a progressive estimate's autocorrelation (1: none).
    depth : (float, float) or None
        Depth strip averaged, m; None: ``strip_width`` centred on the push focus.
    strip_width : float
        Width of the default depth strip, m.
    reverberation_frames : int
        Frames after the push dropped (reverberation of the push).
    drift : bool
        Remove a constant velocity per line, estimated where no wave is present.
    max_wave_speed : float
        Fastest shear wave assumed, m/s: a line at distance x is wave-free before x / max_wave_speed.
    lowpass : float or None
        Cut-off of the zero-phase low-pass on the velocity, Hz (None: none).
    lowpass_order : int
        Order of the Butterworth response whose squared magnitude is applied.
    side : {"positive", "negative"}
        The lines kept: beyond the push axis (x > push_x), or before it (mirrored to distances).
    """

    estimator: str = "loupas"
    reference: str = "fixed"
    lag: int = 1
    kernel_wavelengths: float = 3.0
    ensemble: int = 1
    depth: tuple[float, float] | None = None
    strip_width: float = 1.6e-3
    reverberation_frames: int = 2
    drift: bool = True
    max_wave_speed: float = 10.0
    lowpass: float | None = 1000.0
    lowpass_order: int = 4
    side: str = "positive"

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}; got {self.estimator!r}")
        if self.reference not in REFERENCES:
            raise ValueError(f"reference must be one of {REFERENCES}; got {self.reference!r}")
        for name, lo in (("lag", 1), ("ensemble", 1), ("reverberation_frames", 0), ("lowpass_order", 1)):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= lo):
                raise ValueError(f"{name} must be an integer >= {lo}; got {v!r}")
        if not (0.5 <= self.kernel_wavelengths <= 50):
            raise ValueError(f"kernel_wavelengths must be in [0.5, 50]; got {self.kernel_wavelengths}")
        if not (1e-5 <= self.strip_width <= 0.05):
            raise ValueError(f"strip_width = {self.strip_width:.6g} m is outside 10 um-5 cm: give it in m")
        if self.depth is not None:
            lo, hi = (float(v) for v in self.depth)
            if not (0 <= lo < hi <= 0.5):
                raise ValueError(f"depth must be (start, end) in m with 0 <= start < end <= 0.5; got {self.depth}")
            object.__setattr__(self, "depth", (lo, hi))
        if not (0.1 <= self.max_wave_speed <= 100):
            raise ValueError(f"max_wave_speed must be in [0.1, 100] m/s; got {self.max_wave_speed}")
        if self.lowpass is not None and not (1.0 <= self.lowpass <= 1e6):
            raise ValueError(f"lowpass must be None or a cut-off in Hz (1 Hz-1 MHz); got {self.lowpass}")
        if self.side not in ("positive", "negative"):
            raise ValueError(f"side must be 'positive' or 'negative'; got {self.side!r}")


# ------------------------------------------------------------------------------------ kernels


def _boxcar(a: Tensor, width: int, dim: int) -> Tensor:
    """Sum of the ``width`` samples centred on each one along ``dim`` (same size; the window is cut
    at the ends): S[i] = sum of a[i - (width - 1) // 2 .. i + width // 2]."""
    if width <= 1:
        return a
    a = a.movedim(dim, -1)
    n = a.shape[-1]
    c = torch.cumsum(a, -1)
    left = c.new_zeros(c.shape[:-1] + ((width - 1) // 2 + 1,))
    right = c[..., -1:].expand(c.shape[:-1] + (width // 2,))
    p = torch.cat([left, c, right], -1)  # p[j] = C[j - (width - 1) // 2 - 1], 0 before, C[n - 1] after
    return (p[..., width : width + n] - p[..., :n]).movedim(-1, dim)


def _unwrap(phase: Tensor, dim: int) -> Tensor:
    """Phase unwrapped along ``dim`` (steps folded into (-pi, pi], then cumulated)."""
    d = torch.diff(phase, dim=dim)
    d = torch.remainder(d + math.pi, 2 * math.pi) - math.pi
    first = phase.narrow(dim, 0, 1)
    return torch.cat([first, first + torch.cumsum(d, dim)], dim)


def _kernel_samples(data: IQData, wavelengths: float) -> int:
    return max(1, int(round(wavelengths * data.wavelength / data.dz)))


def _centre_frequency(iq: Tensor, data: IQData) -> Tensor:
    """Loupas' centre frequency of the echoes [..., 1, 1, lines], Hz: f0 plus the phase of the axial
    lag-one autocorrelation per depth step, summed over the depths and frames of ``iq`` [..., frames,
    depth, lines] for each line.

    Baseband IQ (the convention) advances by 4 pi (f_c - f0) dz / c per depth step; IQ beamformed
    with a phase rotation (MUST's delay-and-sum) keeps the whole carrier, 4 pi f_c dz / c. The
    reading closer to f0 is taken (they part while f_c is within f0 / 2 of f0 at a quarter-wavelength
    step).
    """
    r = (torch.conj(iq[..., :-1, :]) * iq[..., 1:, :]).sum(dim=(-3, -2), keepdim=True)
    per_hz = data.c / (4 * math.pi * data.dz)
    phase = torch.angle(r)
    baseband = phase * per_hz
    carrier = torch.remainder(phase - data.f0 / per_hz + math.pi, 2 * math.pi) - math.pi
    rotated = carrier * per_hz
    return data.f0 + torch.where(baseband.abs() <= rotated.abs(), baseband, rotated)


def frames_used(data: IQData, options: TrackOptions) -> np.ndarray:
    """Which frames the estimates use [frames]: the references (t < 0) and the frames after the
    push and its ``reverberation_frames`` (never a frame inside the push)."""
    t = data.t
    push_end = float(data.push_duration) if data.push_duration is not None else 0.0
    use = t < 0
    after = np.nonzero(t >= push_end - 1e-9 * max(push_end, data.dt))[0]
    if after.size:
        use[after[0] + options.reverberation_frames :] = True
    return use


def displacement(data: IQData, options: TrackOptions, depth_index: slice) -> tuple[Tensor, np.ndarray]:
    """Axial displacement [..., frames, lines] (m, positive away from the probe) of the depth strip
    ``depth_index``, relative to the last frame before the push, and which frames it holds
    (:func:`frames_used`; the others are zero).

    Kasai: the phase of each depth's gate (the gate reaches beyond the strip by half its length,
    so the strip's edges see a full gate), at f0, averaged over the strip. Loupas: the phase of the
    autocorrelation summed over the strip, at the line's centre frequency from the axial
    autocorrelation summed over the same depths and the frames used; both weigh each depth by its
    echo power, so the speckle's local departures from the centre frequency, which move a gate's
    phase by the displacement times that departure, cancel between the two (Kasai's per-line error
    of several % falls to about 1 %).
    """
    iq = data.iq
    before = np.nonzero(data.t < 0)[0]
    if before.size == 0:
        raise ValueError(
            f"no reference frame: every frame is at t >= 0 (t from {data.t[0]:.4g} s); t must be 0 at the push "
            "start, with the references before it"
        )
    ref = int(before[-1])
    use = frames_used(data, options)
    order = np.nonzero(use)[0]
    idx = torch.as_tensor(order, device=iq.device)
    k_ref = int(np.nonzero(order == ref)[0][0])
    scale = -data.c / (4 * math.pi)  # displacement = scale * phase / f_c
    if options.estimator == "loupas":
        sub = iq[..., idx, depth_index, :]
        fc = _centre_frequency(sub, data)  # [..., 1, 1, lines]

        def phase_of(r: Tensor) -> Tensor:  # [..., pairs, depth, lines] -> [..., pairs, 1, lines]
            return torch.angle(r.sum(-2, keepdim=True))

    else:
        gate = _kernel_samples(data, options.kernel_wavelengths)
        lo = max(0, depth_index.start - gate)
        hi = min(iq.shape[-2], depth_index.stop + gate)
        sub = iq[..., idx, lo:hi, :]
        inner = slice(depth_index.start - lo, depth_index.stop - lo)
        fc = torch.full((), float(data.f0), dtype=sub.real.dtype, device=sub.device)

        def phase_of(r: Tensor) -> Tensor:
            return torch.angle(_boxcar(r, gate, -2)[..., inner, :])

    if options.reference == "fixed":
        phase = _unwrap(phase_of(torch.conj(sub[..., k_ref : k_ref + 1, :, :]) * sub), -3)
        u_sub = scale * (phase - phase[..., k_ref : k_ref + 1, :, :]) / fc
    else:
        k = options.lag
        n = sub.shape[-3]
        if n <= k:
            raise ValueError(f"lag {k} needs more than {k} frames; {n} are used")

        def steps(lag: int) -> Tensor:  # displacement per frame interval over ``lag`` intervals
            r = _boxcar(torch.conj(sub[..., :-lag, :, :]) * sub[..., lag:, :, :], options.ensemble, -3)
            return scale * phase_of(r) / (lag * fc)

        per = steps(1)  # [..., n - 1, depth, lines]: each interval between consecutive used frames
        if k > 1:
            # each interval's step: the mean of the lag-k estimates that span it, from frames k frame
            # intervals apart (never across the push's gap; the intervals no such pair spans keep lag 1)
            tt = data.t[order]
            even = np.abs((tt[k:] - tt[:-k]) - k * data.dt) <= 1e-3 * data.dt
            du = steps(k) * torch.as_tensor(even, dtype=per.dtype, device=per.device)[:, None, None]
            acc = torch.zeros_like(per)
            cnt = torch.zeros(n - 1, dtype=per.dtype, device=per.device)
            w = torch.as_tensor(even, dtype=per.dtype, device=per.device)
            for j in range(k):
                acc[..., j : j + du.shape[-3], :, :] += du
                cnt[j : j + du.shape[-3]] += w
            per = torch.where((cnt > 0)[:, None, None], acc / cnt.clamp_min(1)[:, None, None], per)
        u_sub = torch.cat([torch.zeros_like(per[..., :1, :, :]), torch.cumsum(per, -3)], -3)
        u_sub = u_sub - u_sub[..., k_ref : k_ref + 1, :, :]
    u_sub = u_sub.mean(-2)  # the strip's mean (Loupas: one value already)
    u = u_sub.new_zeros(u_sub.shape[:-2] + (iq.shape[-3],) + u_sub.shape[-1:])
    u[..., idx, :] = u_sub
    return u, use


def strip_of(data: IQData, options: TrackOptions) -> tuple[slice, tuple[float, float]]:
    """The depth samples of the strip (a slice of z) and its (start, end) in m."""
    if options.depth is not None:
        lo, hi = options.depth
    elif data.focus is not None:
        lo, hi = data.focus - 0.5 * options.strip_width, data.focus + 0.5 * options.strip_width
    else:
        raise ValueError(
            "no depth strip: give depth=(start, end) in m (CLI --depth A B) or the push focus (IQData.focus)"
        )
    idx = np.nonzero((data.z >= lo - 1e-12) & (data.z <= hi + 1e-12))[0]
    if idx.size == 0:
        raise ValueError(
            f"the depth strip {lo * 1e3:.4g}-{hi * 1e3:.4g} mm holds no sample of z "
            f"({data.z[0] * 1e3:.4g}-{data.z[-1] * 1e3:.4g} mm)"
        )
    return slice(int(idx[0]), int(idx[-1]) + 1), (float(lo), float(hi))


def _drift_line(num: Tensor, den: Tensor, x: Tensor) -> Tensor:
    """The drift a + b x at every line: least squares over all quiet samples of all lines, from
    the per-line sums ``num`` [..., lines] over ``den`` [lines] samples. Pooled over the lines, the
    drift's own noise stays far below that of one line's mean of its few quiet samples, whose
    per-line offsets bias the f(k) peaks; motion of the probe or the tissue is smooth across the lines."""
    w = den.to(num.dtype)
    n_quiet = int((w > 0).sum())
    if n_quiet == 0:
        return torch.zeros_like(num)
    xc = x - (w * x).sum() / w.sum()
    s0, s1, s2 = w.sum(), (w * xc).sum(), (w * xc * xc).sum()
    t0, t1 = num.sum(-1), (num * xc).sum(-1)
    det = s0 * s2 - s1 * s1
    if n_quiet < 2 or float(det) <= 1e-12 * float(s0 * s2):
        return (t0 / s0)[..., None].expand_as(num).clone()
    a = (s2 * t0 - s1 * t1) / det
    b = (s0 * t1 - s1 * t0) / det
    return a[..., None] + b[..., None] * xc


def track(
    data: IQData, options: TrackOptions | None = None, dtype: torch.dtype = torch.float32, **settings: Any
) -> SWEData:
    """Particle velocity v [..., lines, samples] (m/s) along the depth strip, as :class:`SWEData`.

    ``x`` is the distance of each kept line from the push axis (m), ``t`` the time of each velocity
    sample (the midpoint of its two frames, s, 0 at the push start); ``meta["tracking"]`` records the
    settings, the strip, the frames used and ``tracking_s`` (the time this call took).
    """
    t_start = time.perf_counter()
    opts = options or TrackOptions()
    if settings:
        opts = TrackOptions(**{**asdict(opts), **settings})
    cdtype = torch.complex64 if dtype == torch.float32 else torch.complex128
    data = IQData(
        data.iq.to(cdtype),
        data.z,
        data.x,
        data.t,
        data.f0,
        data.c,
        data.focus,
        data.push_x,
        data.push_duration,
        data.meta,
    )
    rows, strip = strip_of(data, opts)
    u, use_np = displacement(data, opts, rows)  # [..., frames, lines]
    # velocity between consecutive frames that are both used (the gap of the push is skipped)
    dt = data.dt
    steps = np.diff(data.t)
    pairs = np.nonzero(use_np[:-1] & use_np[1:] & (np.abs(steps - dt) <= 1e-3 * dt))[0]
    after = pairs[data.t[pairs] >= 0]
    if after.size < 4:
        raise ValueError(f"fewer than 4 frame pairs after the push ({after.size}); nothing to track")
    v = (u[..., after + 1, :] - u[..., after, :]) / dt  # [..., samples, lines]
    t_v = data.t[after] + 0.5 * dt
    # lines: distances from the push axis on the chosen side
    dx = data.x - float(data.push_x)
    keep = np.nonzero(dx > 0)[0] if opts.side == "positive" else np.nonzero(dx < 0)[0][::-1]
    if keep.size < 4:
        raise ValueError(f"fewer than 4 lines on the {opts.side} side of the push axis x = {data.push_x:.4g} m")
    v = v[..., keep].transpose(-1, -2)  # [..., lines, samples]
    x_v = np.abs(dx[keep])
    drift_how = "none"
    if opts.drift:
        pre = pairs[data.t[pairs + 1] < 0]
        v_pre = (u[..., pre + 1, :] - u[..., pre, :])[..., keep].transpose(-1, -2) / dt  # [..., lines, n_pre]
        quiet = torch.as_tensor(t_v[None, :] < x_v[:, None] / opts.max_wave_speed)  # [lines, samples]
        num = v_pre.sum(-1) + (v * quiet.to(v.dtype)).sum(-1)  # [..., lines]
        den = float(pre.size) + quiet.sum(-1).to(v.dtype)  # [lines]
        ok = den > 0
        v = v - _drift_line(num, den, torch.as_tensor(x_v, dtype=v.dtype))[..., None]
        drift_how = (
            f"a velocity constant in time and linear across the lines, least squares over {pre.size} pre-push "
            f"frame pairs and the samples before x / {opts.max_wave_speed:g} m/s ({int(ok.sum())} of "
            f"{ok.numel()} lines)"
        )
    if opts.lowpass is not None and opts.lowpass < 0.5 / dt:
        v = _lowpass(v, dt, opts.lowpass, opts.lowpass_order)
    info = {
        **{k: (list(val) if isinstance(val, tuple) else val) for k, val in asdict(opts).items()},
        "strip": list(strip),
        "gate_samples": _kernel_samples(data, opts.kernel_wavelengths),
        "reference_frame": int(np.nonzero(data.t < 0)[0][-1]),
        "frames_dropped": [int(i) for i in np.nonzero(~use_np)[0]],
        "drift_removed": drift_how,
        "lowpass_applied": opts.lowpass is not None and opts.lowpass < 0.5 / dt,
        "f0": float(data.f0),
        "c": float(data.c),
        "push_x": float(data.push_x),
        "dtype": str(dtype),
    }
    info["tracking_s"] = time.perf_counter() - t_start
    meta = {**data.meta, "tracking": info}
    return SWEData(v.detach().to(torch.float64).cpu().numpy(), x_v, t_v, meta)
