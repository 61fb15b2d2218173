"""Synthetic beamformed IQ of a shear wave: scatterers moved by a known displacement field.

The displacement u(x, z, t) comes from :func:`tpm_torch.simulate` with the 3D model at the depths of
the image (``Acquisition.line_depth``), integrated in time and scaled to a peak displacement. Each
frame's IQ is the sum over point scatterers (fully developed speckle: ``scatterers_per_cell`` per
resolution cell, Gaussian amplitudes) of a Gaussian pulse of centre frequency f_c and fractional
-6 dB bandwidth ``bandwidth`` in depth, a Gaussian beam of width ``beam_width`` (FWHM) in x, and the
carrier phase of the round trip, demodulated at f0 (the convention of :mod:`tpm_torch.tracking`):

    IQ(z, x_l) = sum_s a_s g(2 (z - z_s) / c) b(x_s - x_l) exp(-4 pi i f_c z_s / c) exp(4 pi i (f_c - f0) z / c),

with z_s the scatterer's depth moved by u. ``downshift`` sets f_c = f0 (1 - downshift) (the
attenuation's shift of the centre frequency); complex white noise gives an echo SNR of ``snr_db``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import torch

from .acquisition import Acquisition
from .forward import simulate
from .tracking import IQData

__all__ = ["IQTruth", "displacement_field", "frames_displacement", "simulate_iq"]


@dataclass
class IQTruth:
    """What made a synthetic IQ: the displacement field and the strip-mean velocity it implies.

    ``u`` [frames, depths, lines] (m) at the field's depths ``z_field``; ``velocity(strip)`` gives
    the frame-difference velocity of the strip mean, sampled as :func:`tpm_torch.track` samples.
    """

    u: np.ndarray
    z_field: np.ndarray
    x: np.ndarray
    t: np.ndarray
    scale: float  # m of displacement per unit of the simulator's displacement

    def strip_displacement(self, strip: tuple[float, float]) -> np.ndarray:
        """Mean displacement [frames, lines] over the depths of ``strip`` (m), by linear interpolation."""
        zs = np.linspace(strip[0], strip[1], 33)
        w = np.stack([np.interp(zs, self.z_field, np.eye(self.z_field.size)[j]) for j in range(self.z_field.size)])
        return np.einsum("fdl,d->fl", self.u, w.mean(1))

    def velocity(self, strip: tuple[float, float], t_samples: np.ndarray) -> np.ndarray:
        """Velocity [lines, samples] (m/s): the strip-mean displacement's change between the frames
        before and after each sample time, divided by the frame interval."""
        u = self.strip_displacement(strip)
        dt = float(np.median(np.diff(self.t)))
        out = []
        for ts in t_samples:
            a = int(np.argmin(np.abs(self.t - (ts - 0.5 * dt))))
            out.append((u[a + 1] - u[a]) / dt)
        return np.stack(out, -1)


def displacement_field(
    model: str,
    params: Mapping[str, float],
    x: np.ndarray,
    t: np.ndarray,
    depths: np.ndarray,
    push_sigma_z: float = 5e-3,
    oversample: int = 8,
    **push,
) -> np.ndarray:
    """u [frames, depths, lines] for a unit push: the 3D model's velocity at each depth offset from the
    push centre (``depths``, m) and lateral distance ``x`` (m), integrated over time (trapezoid on a
    grid ``oversample`` times finer than the frames), 0 before the push; frames at times ``t`` (s)."""
    t_last = float(t[-1])
    dt_f = float(np.median(np.diff(t))) / oversample
    nt = int(math.ceil(t_last / dt_f)) + 2
    out = np.zeros((t.size, depths.size, x.size))
    p = {k: torch.tensor([float(v)], dtype=torch.float64) for k, v in params.items()}
    for j, d in enumerate(depths):
        acq = Acquisition.from_grid(
            float(x[0]),
            float(x[1] - x[0]),
            x.size,
            0.0,
            dt_f,
            nt,
            push_sigma_z=push_sigma_z,
            line_depth=float(d),
            max_wave_speed=10.0,
            **push,
        )
        out[:, j] = frames_displacement(simulate(model, p, acq, dims=3)[0].numpy(), dt_f, t)
    return out


def frames_displacement(v: np.ndarray, dt_f: float, t: np.ndarray) -> np.ndarray:
    """u [frames, lines] at frame times ``t`` (s) from velocity v [lines, n] sampled every ``dt_f``
    from t = 0: the trapezoid rule on the fine grid, then linear interpolation (u = 0 at and
    before t = 0)."""
    n = v.shape[-1]
    u = np.concatenate([np.zeros((v.shape[0], 1)), np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]) * dt_f, -1)], -1)
    pos = np.clip(t / dt_f, 0.0, n - 1.000001)
    i0 = np.floor(pos).astype(int)
    w = pos - i0
    return (u[:, i0] * (1 - w) + u[:, i0 + 1] * w).T


def simulate_iq(
    model: str,
    params: Mapping[str, float],
    acquisition: Acquisition,
    *,
    focus: float = 20e-3,
    depth: tuple[float, float] | None = None,
    f0: float = 7.6e6,
    c: float = 1540.0,
    bandwidth: float = 0.6,
    beam_width: float | None = None,
    dz: float | None = None,
    peak_displacement: float = 8e-6,
    scatterers_per_cell: float = 20.0,
    snr_db: float | None = None,
    downshift: float = 0.0,
    n_references: int = 3,
    seed: int = 0,
    field_depth_step: float = 0.5e-3,
    field: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None,
) -> tuple[IQData, IQTruth]:
    """Synthetic IQ [frames, depth, lines] of a medium pushed at depth ``focus``, and its truth.

    Parameters
    ----------
    model, params
        Rheology and its parameters (SI), as for :func:`tpm_torch.simulate`.
    acquisition : Acquisition
        The lines (``x``: distances from the push axis, m), the frame interval (``dt``, s) and last
        time, and the push (duration, lateral and axial std). Frames: ``n_references`` before the
        push, then one at the end of the push and every ``dt`` after it, up to ``t_max``.
    focus : float
        Depth of the push centre, m.
    depth : (float, float)
        Depths imaged, m (default: the focus +- 3 mm).
    f0, c, bandwidth, beam_width, dz
        Demodulation frequency (Hz), speed of sound (m/s), fractional -6 dB bandwidth of the echo,
        lateral beam FWHM (m; default 1.5 wavelengths), depth sample step (m; default a quarter wavelength).
    peak_displacement : float
        Largest displacement of the field at the focus, m.
    scatterers_per_cell : float
        Scatterers per resolution cell (pulse FWHM x beam FWHM); about 10 or more is fully developed speckle.
    snr_db : float or None
        Echo power over noise power per sample, dB (None: no noise).
    downshift : float
        Relative shift of the echoes' centre frequency below f0.
    seed : int
        Seeds the scatterers and the noise.
    field : callable, optional
        ``field(x, t, depths)`` -> u [frames, depths, lines]: the displacement of a unit push at lateral
        distances ``x`` (m), frame times ``t`` (s, 0 before the push) and depth offsets ``depths`` from
        the push centre (m), in place of the 3D model of ``model`` and ``params`` (which then only
        label the data): a heterogeneous medium's field, for example
        (:func:`tpm_torch.heterogeneous.displacement_field`).
    """
    if field is None and acquisition.push_sigma_z is None:
        raise ValueError("simulate_iq needs a finite push: acquisition.push_sigma_z (m)")
    if not (0.05 <= bandwidth <= 2.0):
        raise ValueError(f"bandwidth must be a fraction of f0 in [0.05, 2]; got {bandwidth}")
    if not (0.0 <= downshift < 0.5):
        raise ValueError(f"downshift must be in [0, 0.5); got {downshift}")
    lam = c / f0
    beam_width = 1.5 * lam if beam_width is None else float(beam_width)
    dz = 0.25 * lam if dz is None else float(dz)
    lo, hi = depth if depth is not None else (focus - 3e-3, focus + 3e-3)
    z = np.arange(lo, hi + 0.5 * dz, dz)
    x = acquisition.x_array()
    dt = acquisition.dt
    t_after = np.arange(acquisition.push_duration, acquisition.t_max + 0.5 * dt, dt)
    t = np.concatenate([-dt * np.arange(n_references, 0, -1), t_after])
    fc = f0 * (1.0 - downshift)
    sigma_t = math.sqrt(2 * math.log(2)) / (math.pi * bandwidth * fc)
    sigma_z = 0.5 * c * sigma_t  # the echo envelope's std in depth
    sigma_x = beam_width / (2 * math.sqrt(2 * math.log(2)))
    # the displacement field at depths around the image, scaled to the peak displacement at the focus
    z_field = np.arange(lo - 3 * sigma_z, hi + 3 * sigma_z + field_depth_step, field_depth_step)
    push = {"push_duration": acquisition.push_duration, "push_sigma": acquisition.push_sigma}
    if field is None:
        u_unit = displacement_field(model, params, x, t, z_field - focus, acquisition.push_sigma_z, **push)
    else:
        u_unit = np.asarray(field(x, t, z_field - focus), dtype=float)
        want = (t.size, z_field.size, x.size)
        if u_unit.shape != want:
            raise ValueError(f"field must return u [frames, depths, lines] = {list(want)}; got {list(u_unit.shape)}")
    at_focus = _interp2(u_unit, z_field, x, np.full(x.size, focus), x)  # [frames, lines]
    scale = peak_displacement / max(float(np.abs(at_focus).max()), 1e-300)
    u_field = u_unit * scale
    # scatterers over the imaged region plus the reach of the pulse and the beam
    gen = torch.Generator().manual_seed(int(seed))
    x_lo, x_hi = x[0] - 4 * sigma_x, x[-1] + 4 * sigma_x
    z_lo, z_hi = lo - 4 * sigma_z, hi + 4 * sigma_z
    cell = (2 * math.sqrt(2 * math.log(2)) * sigma_z) * beam_width
    n_s = int(round(scatterers_per_cell * (x_hi - x_lo) * (z_hi - z_lo) / cell))
    xs = x_lo + (x_hi - x_lo) * torch.rand(n_s, generator=gen, dtype=torch.float64)
    zs = z_lo + (z_hi - z_lo) * torch.rand(n_s, generator=gen, dtype=torch.float64)
    amp = torch.randn(n_s, generator=gen, dtype=torch.float64)
    # each scatterer's displacement in every frame: linear interpolation of the field in x and z
    us = _interp2(u_field, z_field, x, zs.numpy(), xs.numpy())  # [frames, n_s]
    iq = _image(
        torch.as_tensor(us), xs, zs, amp, x, z, f0, fc, c, sigma_x, sigma_z
    )  # [frames, depth, lines] complex128
    if snr_db is not None:
        power = float((iq.abs() ** 2).mean())
        sd = math.sqrt(power / 10 ** (snr_db / 10) / 2)
        noise = torch.randn(iq.shape + (2,), generator=gen, dtype=torch.float64) * sd
        iq = iq + torch.view_as_complex(noise)
    data = IQData(
        iq.to(torch.complex64),
        z,
        x,
        t,
        f0,
        c,
        focus=focus,
        push_x=0.0,
        push_duration=acquisition.push_duration,
        meta={
            "synthetic": {
                "model": model,
                "params": dict(params),
                "f_c": fc,
                "bandwidth": bandwidth,
                "beam_width": beam_width,
                "snr_db": snr_db,
                "scatterers": n_s,
                "peak_displacement": peak_displacement,
            }
        },
    )
    return data, IQTruth(u_field, z_field, x, t, scale)


def _interp2(u: np.ndarray, zf: np.ndarray, xf: np.ndarray, zq: np.ndarray, xq: np.ndarray) -> np.ndarray:
    """u [frames, len(zf), len(xf)] at points (zq, xq) [n]: bilinear, clamped at the edges."""
    iz = np.clip(np.searchsorted(zf, zq) - 1, 0, zf.size - 2)
    ix = np.clip(np.searchsorted(xf, xq) - 1, 0, xf.size - 2)
    wz = np.clip((zq - zf[iz]) / (zf[iz + 1] - zf[iz]), 0.0, 1.0)
    wx = np.clip((xq - xf[ix]) / (xf[ix + 1] - xf[ix]), 0.0, 1.0)
    return (
        u[:, iz, ix] * (1 - wz) * (1 - wx)
        + u[:, iz + 1, ix] * wz * (1 - wx)
        + u[:, iz, ix + 1] * (1 - wz) * wx
        + u[:, iz + 1, ix + 1] * wz * wx
    )


def _image(us, xs, zs, amp, x, z, f0, fc, c, sigma_x, sigma_z, chunk: int = 4096, frames: int = 16) -> torch.Tensor:
    """IQ [frames, depth, lines] of scatterers at (xs, zs + us[frame]) with amplitudes ``amp``.

    Each scatterer reaches the samples within 3.5 std of its pulse and beam (a displacement of
    micrometres never moves that footprint), summed on a canvas padded so that every footprint
    lies on it; the carrier phase is taken in float64 (it is hundreds of radians), the sums in
    complex64.
    """
    n_f, n_z, n_l = us.shape[0], z.size, x.size
    dz, dx = float(z[1] - z[0]), float(x[1] - x[0])
    reach_z = int(math.ceil(3.5 * sigma_z / dz)) + 1
    reach_x = int(math.ceil(3.5 * sigma_x / dx)) + 1
    iz0 = torch.round((zs - z[0]) / dz).long()
    ix0 = torch.round((xs - x[0]) / dx).long()
    pz = max(0, -int(iz0.min()) + reach_z) if zs.numel() else reach_z
    px = max(0, -int(ix0.min()) + reach_x) if xs.numel() else reach_x
    h = max(n_z, int(iz0.max()) + reach_z + 1) + pz
    w = max(n_l, int(ix0.max()) + reach_x + 1) + px
    oz = torch.arange(-reach_z, reach_z + 1)
    ox = torch.arange(-reach_x, reach_x + 1)
    out = torch.zeros(n_f, h * w, dtype=torch.complex64)
    k = 4 * math.pi * fc / c
    for a in range(0, xs.numel(), chunk):
        s = slice(a, a + chunk)
        xs_c, zs_c, amp_c, us_c = xs[s], zs[s], amp[s], us[:, s]
        iz = iz0[s, None] + oz[None, :]  # [n, Z]
        ix = ix0[s, None] + ox[None, :]  # [n, X]
        zi = z[0] + iz.double() * dz
        beam = torch.exp(-0.5 * ((xs_c[:, None] - (x[0] + ix.double() * dx)) / sigma_x) ** 2)  # [n, X]
        carrier = torch.exp(4j * math.pi * (fc - f0) * zi / c)  # [n, Z]: the sample depth's demodulation
        static = (carrier[:, :, None] * beam[:, None, :]).to(torch.complex64)  # [n, Z, X]
        flat = ((iz + pz)[:, :, None] * w + (ix + px)[:, None, :]).reshape(-1)
        base = amp_c * torch.exp(-1j * k * zs_c)  # [n]
        d0 = (zi - zs_c[:, None]) / sigma_z  # [n, Z]
        for f_lo in range(0, n_f, frames):
            uf = us_c[f_lo : f_lo + frames] / sigma_z  # [F, n]
            env = torch.exp(-0.5 * (d0[None] - uf[:, :, None]) ** 2)  # [F, n, Z]
            ph = (base[None] * torch.exp(-1j * k * us_c[f_lo : f_lo + frames])).to(torch.complex64)  # [F, n]
            val = (ph[:, :, None] * env.to(torch.float32))[:, :, :, None] * static[None]  # [F, n, Z, X]
            out[f_lo : f_lo + frames].index_add_(1, flat, val.reshape(val.shape[0], -1))
    out = out.view(n_f, h, w)
    return out[:, pz : pz + n_z, px : px + n_l].to(torch.complex128).contiguous()
