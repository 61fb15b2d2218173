"""What the learned prior knows: parameter boxes, the acquisitions it is trained on, how it
describes an acquisition, and its fixed processing of x-t data into features.

Both the dataset generator (:mod:`tpm_torch.datasets`) and the prior (:mod:`tpm_torch.prior`)
import this module, so training data and inference can never drift apart.

* :data:`PRIORS`: per model, the box each parameter is drawn from (SI units).
* :class:`Protocol`: the distribution of acquisitions (grid, window, push, noise); its
  :meth:`Protocol.check` names every descriptor of an acquisition outside it.
* :func:`descriptors`: an acquisition (and what is known of its axial push length) as numbers.
* :func:`prior_features`: twin peaks of x-t data over the whole band the acquisition shows, read at
  fixed physical frequencies and wavenumbers, with the level of each peak and validity masks. The
  features do not depend on any matching range chosen by a user.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .acquisition import Acquisition, next_fast_len
from .peaks import check_data, cross_plan_bins, measured_lines

__all__ = [
    "PRIORS",
    "Protocol",
    "DEFAULT_PROTOCOL",
    "FeatureGrid",
    "DEFAULT_GRID",
    "DESCRIPTOR_NAMES",
    "PRIOR_PAD_FACTOR",
    "descriptors",
    "prior_acquisition",
    "prior_features",
    "draw_parameters",
]

#: parameter boxes: model -> name -> (low, high, log-uniform?), SI units. Zener draws Ginf as a
#: fraction of G0 (0.2-0.95, so that G0 > Ginf); the box below is the range that produces, in Pa.
PRIORS: dict[str, dict[str, tuple[float, float, bool]]] = {
    "kv": {"G0": (500.0, 20000.0, True), "tau": (0.02e-3, 2e-3, True)},
    "springpot": {"G0": (500.0, 20000.0, True), "alpha": (0.05, 0.95, False)},
    "fkv": {"G0": (500.0, 20000.0, True), "tau": (0.02e-3, 2e-3, True), "alpha": (0.2, 0.95, False)},
    "maxwell": {"G0": (500.0, 20000.0, True), "tau": (0.5e-3, 50e-3, True)},
    "zener": {"G0": (700.0, 30000.0, True), "Ginf": (140.0, 28500.0, True), "beta": (50.0, 5000.0, True)},
}
_ZENER_FRACTION = (0.2, 0.95)

#: zero padding of the prior's transforms (generation and inference alike)
PRIOR_PAD_FACTOR = 2.0

DESCRIPTOR_NAMES = (
    "dx",
    "x0",
    "x_length",
    "dt",
    "t0",
    "t_length",
    "push_sigma",
    "push_duration",
    "inv_push_sigma_z",
    "push_sigma_z_known",
)


@dataclass(frozen=True)
class Protocol:
    """Distribution of training acquisitions (uniform draws unless noted; SI units).

    Lateral grid: step ``dx``, first position ``x0`` (distance of the window from the push axis),
    length ``x_length`` with at least ``nx_min`` and at most ``nx_max`` points. Time grid: step
    ``dt``, first sample ``t0`` after the push start, length ``t_length`` with ``nt_min`` to
    ``nt_max`` samples. Push: lateral std ``push_sigma``, duration ``push_duration``, axial std
    ``push_sigma_z`` log-uniform, or an infinitely long push with probability ``p_line_push``.
    Noise: eq. 24 with levels drawn per sample, none with probability ``p_noise_free``; then, with
    probability ``p_tracking``, a speckle tracker's noise
    (:func:`tpm_torch.noise.add_tracking_noise`) of a level drawn log-uniform over
    ``noise_tracking`` (relative to max|v|, before the filter), the whole line low-passed at
    ``tracking_lowpass`` Hz with probability ``p_tracking_lowpass`` (the tracker's default filter).
    Windows at the push, where the near field shapes the peaks most, get extra weight: with
    probability ``p_x0_log`` the first position is drawn log-uniform over ``x0`` instead of
    uniform, and with probability ``p_t0_zero`` the window starts at the push (t0 = 0).
    """

    dx: tuple[float, float] = (0.1e-3, 0.6e-3)
    x0: tuple[float, float] = (0.1e-3, 12e-3)
    x_length: tuple[float, float] = (3e-3, 35e-3)
    nx_min: int = 16
    nx_max: int = 200
    dt: tuple[float, float] = (0.05e-3, 0.3e-3)
    t0: tuple[float, float] = (0.0, 4e-3)
    t_length: tuple[float, float] = (5e-3, 30e-3)
    nt_min: int = 32
    nt_max: int = 400
    push_sigma: tuple[float, float] = (0.15e-3, 0.8e-3)
    push_duration: tuple[float, float] = (50e-6, 800e-6)
    push_sigma_z: tuple[float, float] = (1.5e-3, 20e-3)
    p_line_push: float = 0.2
    noise_multiplicative: tuple[float, float] = (0.0, 0.4)
    noise_additive: tuple[float, float] = (0.0, 0.012)
    p_noise_free: float = 0.2
    noise_tracking: tuple[float, float] = (0.01, 0.6)
    p_tracking: float = 0.0
    tracking_lowpass: float = 1000.0
    p_tracking_lowpass: float = 0.75
    p_x0_log: float = 0.4
    p_t0_zero: float = 0.3
    density: float = 1000.0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Protocol:
        names = {f.name for f in fields(cls)}
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in names})

    # ------------------------------------------------------------------ the domain
    def check(self, acq: Acquisition, push_sigma_z_known: bool = True, tol: float = 0.02) -> list[str]:
        """Why ``acq`` lies outside the training distribution (empty when inside), one phrase each."""
        out = []

        def rng(name: str, value: float, lo: float, hi: float, unit: str, scale: float) -> None:
            if not (lo * (1 - tol) - 1e-15 <= value <= hi * (1 + tol) + 1e-15):
                out.append(f"{name} {value * scale:.4g} {unit} outside {lo * scale:.4g}-{hi * scale:.4g} {unit}")

        rng("dx", acq.dx, *self.dx, "mm", 1e3)
        rng("first x", acq.x0, *self.x0, "mm", 1e3)
        rng("x length", acq.x_max - acq.x0, *self.x_length, "mm", 1e3)
        rng("dt", acq.dt, *self.dt, "ms", 1e3)
        rng("first t", acq.t0, *self.t0, "ms", 1e3)
        rng("t length", acq.t_max - acq.t0, *self.t_length, "ms", 1e3)
        rng("push_sigma", acq.push_sigma, *self.push_sigma, "mm", 1e3)
        rng("push_duration", acq.push_duration, *self.push_duration, "us", 1e6)
        if not self.nx_min <= acq.nx <= self.nx_max:
            out.append(f"nx {acq.nx} outside {self.nx_min}-{self.nx_max}")
        if not self.nt_min <= acq.nt <= self.nt_max:
            out.append(f"nt {acq.nt} outside {self.nt_min}-{self.nt_max}")
        if push_sigma_z_known and acq.push_sigma_z is not None:
            rng("push_sigma_z", acq.push_sigma_z, *self.push_sigma_z, "mm", 1e3)
        if abs(acq.density - self.density) > tol * self.density:
            out.append(f"density {acq.density:g} kg/m^3, trained at {self.density:g}")
        return out

    # ------------------------------------------------------------------ sampling
    def draw(self, rng: np.random.Generator) -> tuple[Acquisition, bool]:
        """One acquisition of the distribution, and whether its push is a line push."""
        dx = rng.uniform(*self.dx)
        nx = int(np.clip(round(rng.uniform(*self.x_length) / dx) + 1, self.nx_min, self.nx_max))
        dt = rng.uniform(*self.dt)
        nt = int(np.clip(round(rng.uniform(*self.t_length) / dt) + 1, self.nt_min, self.nt_max))
        # keep the lengths inside their ranges after the point counts were clipped
        nx = min(nx, int(self.x_length[1] / dx) + 1)
        nt = min(nt, int(self.t_length[1] / dt) + 1)
        x0 = float(np.exp(rng.uniform(*np.log(self.x0)))) if rng.uniform() < self.p_x0_log else rng.uniform(*self.x0)
        t0 = 0.0 if rng.uniform() < self.p_t0_zero else rng.uniform(*self.t0)
        line = rng.uniform() < self.p_line_push
        sz = None if line else float(np.exp(rng.uniform(*np.log(self.push_sigma_z))))
        acq = Acquisition.from_grid(
            x0,
            dx,
            nx,
            t0,
            dt,
            nt,
            push_sigma=rng.uniform(*self.push_sigma),
            push_duration=rng.uniform(*self.push_duration),
            push_sigma_z=sz,
            density=self.density,
        )
        return acq, line

    def draw_noise(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Noise levels per sample: [n, 2] eq. 24 levels (multiplicative, additive; zero rows for
        noise-free samples), and where ``p_tracking`` > 0 two more columns: the tracker's noise level
        and its low-pass cutoff (Hz; 0 for none), both 0 for samples without it."""
        noise = np.stack([rng.uniform(*self.noise_multiplicative, n), rng.uniform(*self.noise_additive, n)], -1)
        noise[rng.uniform(size=n) < self.p_noise_free] = 0.0
        if self.p_tracking <= 0:
            return noise
        level = np.exp(rng.uniform(*np.log(self.noise_tracking), n))
        on = rng.uniform(size=n) < self.p_tracking
        cutoff = np.where(rng.uniform(size=n) < self.p_tracking_lowpass, self.tracking_lowpass, 0.0)
        return np.concatenate([noise, (level * on)[:, None], (cutoff * on)[:, None]], -1)


DEFAULT_PROTOCOL = Protocol()


def draw_parameters(model: str, n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """n parameter draws from the model's box (SI)."""
    if model not in PRIORS:
        raise ValueError(f"no prior box for model {model!r}; available: {sorted(PRIORS)}")
    out = {}
    for name, (lo, hi, log) in PRIORS[model].items():
        if model == "zener" and name == "Ginf":
            continue
        out[name] = np.exp(rng.uniform(math.log(lo), math.log(hi), n)) if log else rng.uniform(lo, hi, n)
    if model == "zener":
        out["Ginf"] = rng.uniform(*_ZENER_FRACTION, n) * out["G0"]
        out = {k: out[k] for k in PRIORS["zener"]}
    return out


# --------------------------------------------------------------------------------------------
# description of an acquisition


def descriptors(acq: Acquisition, push_sigma_z_known: bool = True) -> np.ndarray:
    """The acquisition as :data:`DESCRIPTOR_NAMES` (SI): the grid, the window, the push.

    ``inv_push_sigma_z`` is 1 / push_sigma_z (1/m; 0 for a line push) and ``push_sigma_z_known``
    1; when the axial push length is not known both are 0 and the prior's estimate is marginal
    over the push lengths it was trained on.
    """
    inv = 0.0 if (acq.push_sigma_z is None or not push_sigma_z_known) else 1.0 / acq.push_sigma_z
    return np.array(
        [
            acq.dx,
            acq.x0,
            acq.x_max - acq.x0,
            acq.dt,
            acq.t0,
            acq.t_max - acq.t0,
            acq.push_sigma,
            acq.push_duration,
            inv,
            1.0 if push_sigma_z_known else 0.0,
        ]
    )


def hide_push_sigma_z(desc: Tensor, hide: Tensor | None = None) -> Tensor:
    """Descriptors [B, 10] with the axial push length marked unknown where ``hide`` [B] (all rows
    when None): ``inv_push_sigma_z`` and ``push_sigma_z_known`` set to 0, as :func:`descriptors`
    writes them for an unknown length."""
    out = desc.clone()
    rows = slice(None) if hide is None else hide
    out[rows, 8:10] = 0.0
    return out


def descriptor_inputs(desc: Tensor) -> Tensor:
    """Network inputs from descriptors [B, 10]: logs of the scales, t0 relative to the window."""
    d = desc.to(torch.float32)
    logs = torch.log(d[:, :8].clamp_min(1e-9))
    t0_rel = d[:, 4:5] / d[:, 5:6].clamp_min(1e-9)
    inv_z = d[:, 8:9] * 5e-3  # 1 for a 5 mm axial std, 0 for a line push
    return torch.cat([logs[:, :4], t0_rel, logs[:, 5:8], inv_z, d[:, 9:10]], dim=-1)


N_DESCRIPTOR_INPUTS = 10


# --------------------------------------------------------------------------------------------
# features


@dataclass(frozen=True)
class FeatureGrid:
    """Geometric grids (Hz and rad/m) at which the prior reads the peaks, and the processing.

    The prior's spectrum is zero padded to ``pad_factor`` times the window and at least
    ``min_fft`` points per axis (short windows get the finer sampling their few bins need); grid
    points below ``band_periods`` periods of the window (in t for f, in x for k) are left out.
    """

    f_min: float = 20.0
    f_max: float = 3000.0
    n_f: int = 40
    k_min: float = 60.0
    k_max: float = 30000.0
    n_k: int = 40
    pad_factor: float = PRIOR_PAD_FACTOR
    min_fft: int = 256
    band_periods: float = 1.0

    def __post_init__(self):
        if not (0 < self.f_min < self.f_max and 0 < self.k_min < self.k_max and self.n_f >= 2 and self.n_k >= 2):
            raise ValueError(f"feature grid needs 0 < min < max and >= 2 points per axis; got {self}")
        if self.pad_factor < 1 or self.min_fft < 1 or self.band_periods <= 0:
            raise ValueError(
                "feature grid needs pad_factor >= 1, min_fft >= 1 and band_periods > 0; got "
                f"{self.pad_factor}, {self.min_fft}, {self.band_periods}"
            )

    @property
    def f(self) -> np.ndarray:
        return np.geomspace(self.f_min, self.f_max, self.n_f)

    @property
    def k(self) -> np.ndarray:
        return np.geomspace(self.k_min, self.k_max, self.n_k)

    @property
    def n_features(self) -> int:
        """Per grid point: the phase-speed-like value, the peak level and a mask."""
        return 3 * (self.n_f + self.n_k)

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeatureGrid:
        """The grid a manifest or checkpoint records; those written before ``pad_factor``,
        ``min_fft`` and ``band_periods`` existed used 2x padding and a two-period band."""
        return cls(**{"pad_factor": 2.0, "min_fft": 1, "band_periods": 2.0, **d})


DEFAULT_GRID = FeatureGrid()


def prior_acquisition(acq: Acquisition, grid: FeatureGrid = DEFAULT_GRID) -> Acquisition:
    """The acquisition with the prior's fixed processing: the padding of ``grid``, no taper, raw peaks."""
    nfx = next_fast_len(max(math.ceil(grid.pad_factor * acq.nx), grid.min_fft))
    nft = next_fast_len(max(math.ceil(grid.pad_factor * acq.nt), grid.min_fft))
    return acq.replace(
        pad_factor=grid.pad_factor, nfft_x=nfx, nfft_t=nft, df=None, dk=None, taper=None, peak_smoothing=0.0
    )


@lru_cache(maxsize=256)
def _prior_bins(acq: Acquisition, grid: FeatureGrid):
    """FFT bins nearest to the grid points inside the band the acquisition shows, and for every
    grid point the position of its bin (-1 outside the band): (f_bins, k_bins, f_pos, k_pos)."""
    nfx, nft = acq.fft_shape
    df, dk = 1.0 / (nft * acq.dt), 2 * math.pi / (nfx * acq.dx)
    # the band: band_periods periods of the window at the low end, below the aliasing region at the top
    f_lo, f_hi = grid.band_periods / (acq.nt * acq.dt), 0.45 / acq.dt
    k_lo, k_hi = grid.band_periods * 2 * math.pi / (acq.nx * acq.dx), 0.6 * math.pi / acq.dx

    def one(values, lo, hi, step, n_max):
        idx = np.clip(np.rint(values / step).astype(np.int64), 1, n_max)
        inside = (values >= lo) & (values <= hi)
        bins = np.unique(idx[inside])
        pos = np.full(values.size, -1, dtype=np.int64)
        pos[inside] = np.searchsorted(bins, idx[inside])
        return bins, pos

    f_bins, f_pos = one(grid.f, f_lo, f_hi, df, nft // 2)
    k_bins, k_pos = one(grid.k, k_lo, k_hi, dk, nfx // 2)
    return f_bins, k_bins, f_pos, k_pos


def prior_features(v: Tensor, acquisition: Acquisition, grid: FeatureGrid = DEFAULT_GRID) -> Tensor:
    """Features of x-t data [B, nx, nt] (one acquisition) for the learned prior: [B, grid.n_features]
    in the dtype of v (float32 suffices: the peaks move by < 1e-3 bin).

    For every grid frequency f inside the band, ln(2 pi f_bin / k(f_bin) / (1 m/s)) at its nearest
    FFT bin, the level log10(|V| at that peak / the largest peak of the acquisition), and 1; for every
    grid wavenumber likewise with f(k); zeros outside the band. Processing: :func:`prior_acquisition`.
    """
    acq = prior_acquisition(acquisition, grid)
    v = check_data(torch.as_tensor(v), acq, finite=False)  # measured_lines checks finiteness
    v = v.reshape(-1, acq.nx, acq.nt)
    b = v.shape[0]
    f_bins, k_bins, f_pos, k_pos = _prior_bins(acq, grid)
    out = v.new_zeros(b, grid.n_features)
    if f_bins.size == 0 or k_bins.size == 0:
        check_data(v, acq)  # no measured_lines below to check finiteness
        return out
    plan = cross_plan_bins(acq, tuple(int(i) for i in f_bins), tuple(int(i) for i in k_bins))
    pk, lev_f, lev_k = plan.peaks(*measured_lines(v, plan), levels=True)
    top = torch.maximum(lev_f.amax(-1), lev_k.amax(-1)).clamp_min(torch.finfo(v.dtype).tiny)[:, None]
    c_kf = torch.log((2 * math.pi * pk.f[None, :] / pk.k_of_f.clamp_min(1e-6)).clamp_min(1e-6))
    c_fk = torch.log((2 * math.pi * pk.f_of_k.clamp_min(1e-6) / pk.k[None, :]).clamp_min(1e-6))
    l_kf = torch.log10((lev_k / top).clamp_min(1e-8))
    l_fk = torch.log10((lev_f / top).clamp_min(1e-8))
    nf, nk = grid.n_f, grid.n_k
    fp, kp = torch.as_tensor(f_pos), torch.as_tensor(k_pos)
    fin, kin = fp >= 0, kp >= 0
    # layout: [speed(f) | level(f) | mask(f) | speed(k) | level(k) | mask(k)]
    out[:, :nf][:, fin] = c_kf[:, fp[fin]]
    out[:, nf : 2 * nf][:, fin] = l_kf[:, fp[fin]]
    out[:, 2 * nf : 3 * nf][:, fin] = 1.0
    o = 3 * nf
    out[:, o : o + nk][:, kin] = c_fk[:, kp[kin]]
    out[:, o + nk : o + 2 * nk][:, kin] = l_fk[:, kp[kin]]
    out[:, o + 2 * nk : o + 3 * nk][:, kin] = 1.0
    return out
