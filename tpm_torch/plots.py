"""Figures a researcher draws by hand: x-t data, normalised f-k maps, twin peaks, objective bowls,
storage and loss moduli. Each function draws into a given matplotlib Axes (or makes one) and
returns it; display units (mm, ms, kPa) are used here only.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from .acquisition import Acquisition
from .peaks import TwinPeaks, fk_spectrum
from .rheology import get_model

__all__ = [
    "plot_xt",
    "plot_fk",
    "plot_twin_peaks",
    "plot_landscape",
    "plot_moduli",
    "plot_candidate_moduli",
    "fit_report",
    "plot_bmode",
    "plot_map",
]


def _axes(ax):
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots(figsize=(5, 4))
    return ax


def _np(a) -> np.ndarray:
    return a.detach().cpu().numpy() if isinstance(a, torch.Tensor) else np.asarray(a)


def plot_xt(v, acq: Acquisition, ax=None, title: str = "particle velocity"):
    """x-t image of v [nx, nt] (x in mm, t in ms)."""
    ax = _axes(ax)
    v = _np(v)
    lim = np.abs(v).max() or 1.0
    ext = [acq.t0 * 1e3, acq.t_max * 1e3, acq.x0 * 1e3, acq.x_max * 1e3]
    im = ax.imshow(v, aspect="auto", origin="lower", extent=ext, cmap="RdBu_r", vmin=-lim, vmax=lim)
    ax.set_xlabel("t (ms)")
    ax.set_ylabel("x (mm)")
    ax.set_title(title)
    ax.figure.colorbar(im, ax=ax, label="v (m/s)")
    return ax


def plot_bmode(bmode, z, x, strip=None, ax=None, title: str = "B-mode (reference frame)"):
    """B-mode [depth, lines] in dB (x, z in mm) with the tracked depth strip (m) drawn."""
    ax = _axes(ax)
    b = _np(bmode)
    ext = [float(x[0]) * 1e3, float(x[-1]) * 1e3, float(z[-1]) * 1e3, float(z[0]) * 1e3]
    im = ax.imshow(b, aspect="auto", extent=ext, cmap="gray", vmin=float(b.min()), vmax=0.0)
    if strip is not None:
        for edge in strip:
            ax.axhline(float(edge) * 1e3, color="tab:orange", lw=1.2)
        ax.text(ext[0], float(strip[0]) * 1e3, " tracked strip", color="tab:orange", va="bottom", fontsize=8)
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("depth (mm)")
    ax.set_title(title)
    ax.figure.colorbar(im, ax=ax, label="dB")
    return ax


def plot_fk(
    v,
    acq: Acquisition,
    normalise: str = "k",
    f_max: float | None = None,
    k_max: float | None = None,
    peaks: TwinPeaks | None = None,
    ax=None,
    ranges: tuple | None = None,
):
    """|V(k, f)| normalised per k (``"k"``: shows f(k)), per f (``"f"``: shows k(f)) or globally.

    ``ranges`` ((f_lo, f_hi), (k_lo, k_hi)) draws the matching ranges as dotted lines.
    """
    ax = _axes(ax)
    f, k, mag = fk_spectrum(torch.as_tensor(_np(v)), acq)
    f, k, mag = _np(f), _np(k), _np(mag)
    if normalise == "k":
        mag = mag / np.maximum(mag.max(axis=1, keepdims=True), 1e-300)
    elif normalise == "f":
        mag = mag / np.maximum(mag.max(axis=0, keepdims=True), 1e-300)
    else:
        mag = mag / max(mag.max(), 1e-300)
    f_max = f_max or f[-1]
    k_max = k_max or k[-1]
    fm, km = f <= f_max, k <= k_max
    ax.pcolormesh(k[km], f[fm], mag[np.ix_(km, fm)].T, shading="auto", cmap="viridis")
    if ranges is not None:
        (f_lo, f_hi), (k_lo, k_hi) = ranges
        for f_line in (f_lo, f_hi):
            ax.axhline(f_line, color="w", ls=":", lw=1)
        for k_line in (k_lo, k_hi):
            ax.axvline(k_line, color="w", ls=":", lw=1)
    if peaks is not None:
        ax.plot(_np(peaks.k), _np(peaks.f_of_k).reshape(-1, len(peaks.k))[0], "w-", lw=1.5, label="f(k)")
        ax.plot(
            _np(peaks.k_of_f).reshape(-1, len(peaks.f))[0],
            _np(peaks.f),
            "r--",
            lw=1.5,
            label="k(f)",
        )
        ax.legend(loc="upper left", fontsize=8)
    ax.set_xlabel("k (rad/m)")
    ax.set_ylabel("f (Hz)")
    ax.set_title({"k": "|V| normalised per k", "f": "|V| normalised per f"}.get(normalise, "|V|"))
    return ax


def plot_twin_peaks(
    measured: TwinPeaks | Sequence[TwinPeaks],
    fitted: TwinPeaks | Sequence[TwinPeaks] | None = None,
    ax=None,
    label: str = "fitted",
):
    """Twin peaks in the f-k plane: measured dashed, fitted solid."""
    ax = _axes(ax)
    meas = list(measured) if isinstance(measured, (list, tuple)) else [measured]
    fits = [] if fitted is None else (list(fitted) if isinstance(fitted, (list, tuple)) else [fitted])
    for i, m in enumerate(meas):
        lab = "measured" if i == 0 else None
        ax.plot(_np(m.k), _np(m.f_of_k).reshape(-1), "b--", label=None if lab is None else "f(k) " + lab)
        ax.plot(_np(m.k_of_f).reshape(-1), _np(m.f), "r--", label=None if lab is None else "k(f) " + lab)
    for i, p in enumerate(fits):
        lab = label if i == 0 else None
        ax.plot(_np(p.k), _np(p.f_of_k).reshape(-1), "b-", label=None if lab is None else "f(k) " + lab)
        ax.plot(_np(p.k_of_f).reshape(-1), _np(p.f), "r-", label=None if lab is None else "k(f) " + lab)
    ax.set_xlabel("k (rad/m)")
    ax.set_ylabel("f (Hz)")
    ax.set_title("twin peaks")
    ax.legend(fontsize=8)
    return ax


_DISPLAY = {"Pa": (1e-3, "kPa"), "s": (1e3, "ms"), "1/s": (1.0, "1/s"), "": (1.0, "")}


def plot_landscape(
    land: Mapping[str, Any],
    model: str = "kv",
    best: Mapping[str, float] | None = None,
    truth: Mapping[str, float] | None = None,
    ax=None,
):
    """Objective bowl from :func:`tpm_torch.fit.landscape` (log10 of eq. 23)."""
    ax = _axes(ax)
    mdl = get_model(model)
    na, nb = land["names"]
    sa, ua = _DISPLAY.get(mdl.units[na], (1.0, mdl.units[na]))
    sb, ub = _DISPLAY.get(mdl.units[nb], (1.0, mdl.units[nb]))
    obj = np.log10(np.maximum(land["objective"], 1e-12))
    cs = ax.contourf(np.asarray(land["b"]) * sb, np.asarray(land["a"]) * sa, obj, levels=30, cmap="magma_r")
    ax.figure.colorbar(cs, ax=ax, label="log10 objective")
    if best:
        ax.plot(best[nb] * sb, best[na] * sa, "c*", ms=12, label="fit")
    if truth:
        ax.plot(truth[nb] * sb, truth[na] * sa, "wx", ms=10, label="truth")
    if best or truth:
        ax.legend(fontsize=8)
    ax.set_xlabel(f"{nb} ({ub})")
    ax.set_ylabel(f"{na} ({ua})")
    ax.set_title("objective (eq. 23)")
    return ax


def plot_moduli(
    model: str,
    params: Mapping[str, float],
    f_range: Sequence[float] = (50.0, 600.0),
    ax=None,
    label: str | None = None,
    extra: Sequence[Mapping[str, Any]] = (),
):
    """Storage G' and loss G'' moduli (kPa) against frequency for fitted parameters.

    ``extra`` adds model-free curves: dicts with ``f``, ``storage``, ``loss`` and ``label``.
    """
    ax = _axes(ax)
    mdl = get_model(model)
    f = np.linspace(float(f_range[0]), float(f_range[1]), 200)
    g = mdl.complex_modulus(
        torch.as_tensor(2 * np.pi * f),
        {k: torch.tensor(v, dtype=torch.float64) for k, v in params.items()},
    )
    g = _np(g)
    lab = label or mdl.name
    ax.plot(f, g.real * 1e-3, "b-", label=f"G' {lab}")
    ax.plot(f, g.imag * 1e-3, "r-", label=f"G'' {lab}")
    for e in extra:
        ax.plot(
            e["f"],
            np.asarray(e["storage"]) * 1e-3,
            "b:",
            marker="o",
            ms=3,
            label=f"G' {e.get('label', '')}",
        )
        ax.plot(
            e["f"],
            np.asarray(e["loss"]) * 1e-3,
            "r:",
            marker="s",
            ms=3,
            label=f"G'' {e.get('label', '')}",
        )
    ax.set_xlabel("f (Hz)")
    ax.set_ylabel("modulus (kPa)")
    ax.set_title("storage and loss moduli")
    ax.legend(fontsize=8)
    return ax


def plot_candidate_moduli(
    candidates: Sequence[Mapping[str, Any]],
    f_range: Sequence[float] = (50.0, 600.0),
    selected: str | None = None,
    ax=None,
):
    """Storage (solid) and loss (dashed) moduli, kPa, of each candidate model of a model selection.

    ``candidates`` are the rows of ``FitResult.candidates`` (model, params, criterion).
    """
    ax = _axes(ax)
    f = np.linspace(float(f_range[0]), float(f_range[1]), 200)
    w = torch.as_tensor(2 * np.pi * f)
    for i, c in enumerate(candidates):
        g = _np(
            get_model(c["model"]).complex_modulus(
                w, {k: torch.tensor(v, dtype=torch.float64) for k, v in c["params"].items()}
            )
        )
        tag = f"{c['model']} (BIC {c['criterion']:.1f}{', selected' if c['model'] == selected else ''})"
        color = f"C{i}"
        width = 2.2 if c["model"] == selected else 1.2
        ax.plot(f, g.real * 1e-3, "-", color=color, lw=width, label=f"G' {tag}")
        ax.plot(f, g.imag * 1e-3, "--", color=color, lw=width, label=f"G'' {tag}")
    ax.set_xlabel("f (Hz)")
    ax.set_ylabel("modulus (kPa)")
    ax.set_title("candidate models: storage (solid) and loss (dashed)")
    ax.legend(fontsize=7)
    return ax


def fit_report(
    result,
    data,
    acq: Acquisition,
    path,
    land: Mapping[str, Any] | None = None,
    truth: Mapping[str, float] | None = None,
):
    """A one-page figure: x-t, f-k maps, twin peaks, bowl (if given) and moduli; saved to ``path``."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    v = data.v if data.v.ndim == 2 else data.v.reshape(-1, *data.v.shape[-2:])[0]
    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    axes = axes.ravel()
    meas = result.measured[0] if isinstance(result.measured, list) else result.measured
    plot_xt(v, acq, ax=axes[0])
    fmax = 2.0 * float(_np(meas.f).max())
    kmax = 2.0 * float(_np(meas.k).max())
    plot_fk(v, acq, "k", f_max=fmax, k_max=kmax, ax=axes[1])
    plot_fk(v, acq, "f", f_max=fmax, k_max=kmax, ax=axes[2])
    plot_twin_peaks(result.measured, result.fitted, ax=axes[3])
    plot_moduli(result.model, result.params, (max(1.0, result.f_range[0]), result.f_range[1]), ax=axes[4])
    if land is not None:
        plot_landscape(land, result.model, best=result.params, truth=truth, ax=axes[5])
    elif getattr(result, "candidates", None):
        plot_candidate_moduli(
            result.candidates, (max(1.0, result.f_range[0]), result.f_range[1]), result.model, axes[5]
        )
    else:
        axes[5].axis("off")
    txt = ", ".join(f"{k}={v:.4g}" for k, v in result.params.items())
    fig.suptitle(f"TPM fit ({result.model}, {result.dims}D): {txt}; objective {result.fun:.3g}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_map(result, out: str | None = None, bmode: Mapping[str, Any] | None = None, truth: Mapping | None = None):
    """The figure of a local map (:class:`tpm_torch.maps.MapResult`).

    One line: each parameter along x with one-sigma error bars; valid windows filled, invalid ones
    hollow and grey (their reasons are in the result); valid windows whose lines reach a change of
    the medium the map found (``quality["change_reached"]``, where a uniform medium from the push
    does not hold) as squares, the change a dashed line. A volume: one image per parameter with a
    colour bar, invalid windows masked (hatched), the change a dashed line where valid windows
    reach it, beside the B-mode when ``bmode`` (``{"image":
    dB [depth, lines], "z": m, "x": m}``) is given. ``truth``: ``{name: values at result.x}``, drawn
    as steps between the window centres, or ``{"x": positions (m), name: values there}``, drawn as
    given (a fine grid shows a step where it lies), on a profile. Returns the figure (written to
    ``out`` when given).
    """
    import matplotlib

    if out is not None:
        matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    names = list(result.params)
    rheo = get_model(result.model)
    units = rheo.units
    x_mm = np.asarray(result.x) * 1e3
    valid = np.asarray(result.valid)
    truth_x, style = (np.asarray(truth["x"]) * 1e3, "default") if truth and "x" in truth else (x_mm, "steps-mid")
    if result.z is None:
        fig, axes = plt.subplots(len(names), 1, figsize=(6.5, 2.6 * len(names)), sharex=True, squeeze=False)
        q = result.quality
        disc = np.flatnonzero(np.isfinite(np.asarray(q.get("disc_centre", np.full(x_mm.size, np.nan)))))
        reached = np.isfinite(np.asarray(q.get("change_reached", np.full(x_mm.size, np.nan)), dtype=float))
        shown = valid & reached
        at = np.nanmedian(np.asarray(q["change_reached"], dtype=float)) * 1e3 if shown.any() else np.nan
        for ax, n in zip(axes[:, 0], names):
            scale, unit = _DISPLAY.get(units[n], (1.0, units[n]))
            y, e = np.asarray(result.params[n]) * scale, np.asarray(result.std[n]) * scale
            if truth is not None and n in truth:
                ax.plot(truth_x, np.asarray(truth[n]) * scale, "k-", lw=1, drawstyle=style, label="truth")
            if disc.size:  # the inclusion path's disc: its extent and its medium with one sigma
                i = disc[0]
                c, a = q["disc_centre"][i] * 1e3, q["disc_radius"][i] * 1e3
                lo, hi = c - a, c + a
                m, sd = q[f"disc_{n}"][i] * scale, q[f"disc_{n}_std"][i] * scale
                ax.axvspan(lo, hi, color="C1", alpha=0.12, lw=0)
                ax.fill_between([lo, hi], m - sd, m + sd, color="C1", alpha=0.25, lw=0)
                ax.plot([lo, hi], [m, m], color="C1", lw=1.5, label="fitted disc")
            plain = valid & ~reached
            ax.errorbar(x_mm[plain], y[plain], yerr=e[plain], fmt="o", color="C0", ms=4, capsize=2, label="valid")
            if shown.any():
                ax.axvline(at, color="C3", ls="--", lw=1, label=f"change the map finds ({at:.1f} mm)")
                ax.errorbar(
                    x_mm[shown],
                    y[shown],
                    yerr=e[shown],
                    fmt="s",
                    color="C3",
                    ms=4,
                    capsize=2,
                    label="valid, reaching the change",
                )
            if (~valid).any():
                ax.errorbar(
                    x_mm[~valid],
                    y[~valid],
                    yerr=e[~valid],
                    fmt="o",
                    mfc="none",
                    color="0.6",
                    ms=4,
                    capsize=2,
                    label="not valid",
                )
            ax.set_ylabel(f"{n} ({unit})" if unit else n)
            ax.grid(alpha=0.3)
            if rheo.parameter(n).log:  # a positive parameter: a wide error bar does not take the axis below 0
                ax.set_ylim(bottom=max(ax.get_ylim()[0], 0.0))
        axes[0, 0].legend(fontsize=8, loc="best")
        axes[0, 0].set_title(f"local {result.model} map, window {result.window * 1e3:.3g} mm ({result.method})")
        axes[-1, 0].set_xlabel("window centre x (mm from the push)")
    else:
        z_mm = np.asarray(result.z) * 1e3
        cols = len(names) + (1 if bmode is not None else 0)
        fig, axes = plt.subplots(1, cols, figsize=(4.2 * cols, 3.8), squeeze=False)
        axes = list(axes[0])
        if bmode is not None:
            plot_bmode(bmode["image"], bmode["z"], bmode["x"], ax=axes.pop(0))
        dx = (x_mm[1] - x_mm[0]) if x_mm.size > 1 else result.window * 1e3
        dz = (z_mm[1] - z_mm[0]) if z_mm.size > 1 else 1.0
        extent = (x_mm[0] - dx / 2, x_mm[-1] + dx / 2, z_mm[-1] + dz / 2, z_mm[0] - dz / 2)
        reached = np.asarray(result.quality.get("change_reached", np.full(valid.shape, np.nan)), dtype=float)
        at = np.nanmedian(reached) * 1e3 if np.isfinite(reached[valid]).any() else np.nan
        for ax, n in zip(axes, names):
            scale, unit = _DISPLAY.get(units[n], (1.0, units[n]))
            img = np.ma.masked_where(~valid, np.asarray(result.params[n]) * scale)
            ax.set_facecolor("0.85")
            im = ax.imshow(img, extent=extent, aspect="auto", cmap="viridis", interpolation="nearest")
            for iz, iw in zip(*np.nonzero(~valid)):
                x_lo, z_lo = x_mm[iw] - dx / 2, z_mm[iz] - dz / 2
                ax.add_patch(Rectangle((x_lo, z_lo), dx, dz, fill=False, hatch="//", lw=0, ec="0.4"))
            fig.colorbar(im, ax=ax, label=f"{n} ({unit})" if unit else n)
            ax.set_xlabel("x (mm from the push)")
            ax.set_ylabel("depth (mm)")
            title = f"{n}, window {result.window * 1e3:.3g} mm (hatched: not valid)"
            if np.isfinite(at):
                ax.axvline(at, color="w", ls="--", lw=1)
                title += f"\ndashed: the change the map finds ({at:.1f} mm)"
            ax.set_title(title, fontsize=9)
    fig.tight_layout()
    if out is not None:
        fig.savefig(out, dpi=120)
        plt.close(fig)
    return fig
