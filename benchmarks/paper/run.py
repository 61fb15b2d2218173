"""Reproduce the paper's in silico results: ``python benchmarks/paper/run.py``.

Writes figures to ``docs/figures/`` and tables to ``docs/results.md``, each beside the paper's
numbers: Fig. 2 (f-k maps, twin peaks), Fig. 3 (time vs frequency forward models, two windows),
Table 1 (3D data, 2D and 3D inversion), Figs. 4/6/8 objective bowls, Fig. 6c-d (10 noise draws per
tau), Figs. 5/7 (TPM vs AMUSE vs fw2DFT moduli and errors), Fig. 8 (spring-pot).
``--quick`` uses 3 noise draws instead of 10.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from tpm_torch import Acquisition, Simulator, SWEData, add_noise, fit, fit_batch, landscape, objective, simulate  # noqa: E402
from tpm_torch.baselines import amuse, fw2dft, post_fit, tpm_moduli  # noqa: E402
from tpm_torch.fitting import RAW_PROCESSING as RAW  # noqa: E402
from tpm_torch.peaks import twin_peaks  # noqa: E402
from tpm_torch.plots import plot_fk, plot_landscape, plot_twin_peaks  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "benchmarks"))
from machine import compare, machine_line  # noqa: E402

FIG = ROOT / "docs" / "figures"
SIGMA_Z = 5e-3
TAUS = (0.1, 0.3, 0.5, 0.7, 1.0)
PAPER_T1 = {0.1: (2.05, 0.125), 0.3: (2.02, 0.29), 0.5: (2.04, 0.51), 0.7: (1.97, 0.68), 1.0: (2.03, 0.96)}


def ranges_for(tau_ms: float):
    return ((100.0, 500.0), (500.0, 1500.0)) if tau_ms <= 0.5 + 1e-9 else ((100.0, 200.0), (300.0, 800.0))


def sim(acq, model="kv", dims=3, n=1, noise=None, seed=0, **params):
    p = {k: torch.full((n,), float(v), dtype=torch.float64) for k, v in params.items()}
    v = simulate(model, p, acq, dims=dims)
    if noise:
        v = add_noise(v, *noise, generator=torch.Generator().manual_seed(seed))
    return v


def data_of(v, acq):
    return SWEData(v.numpy(), acq.x_array(), acq.t_array())


def save(fig, name):
    FIG.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(FIG / name, dpi=100)
    plt.close(fig)
    return f"figures/{name}"


def fig2(out):
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    v = sim(acq, G0=2000.0, tau=5e-4)[0]
    pk = twin_peaks(v, acq, (100, 500), (500, 1500))
    fig, ax = plt.subplots(1, 4, figsize=(18, 4))
    plot_fk(v, acq, "none", f_max=1000, k_max=3000, ax=ax[0])
    plot_fk(v, acq, "k", f_max=1000, k_max=3000, ax=ax[1])
    plot_fk(v, acq, "f", f_max=1000, k_max=3000, ax=ax[2])
    plot_twin_peaks(pk, ax=ax[3])
    out.append("## Fig. 2: f-k response and twin peaks (G0 2 kPa, tau 0.5 ms, 3D data)\n")
    out.append(f"![fig2]({save(fig, 'fig2_fk_twin_peaks.png')})\n")
    c_kf = (2 * np.pi * pk.f / pk.k_of_f).mean().item()
    c_fk = (2 * np.pi * pk.f_of_k / pk.k).mean().item()
    gap = 100 * (c_kf / c_fk - 1)
    out.append(
        f"Mean phase speed along k(f) {c_kf:.2f} m/s and along f(k) {c_fk:.2f} m/s (sqrt(G0/rho) = 1.41 m/s): "
        f"the k(f) curve is {abs(gap):.0f} % {'faster' if gap > 0 else 'slower'} than the f(k) curve "
        f"({'the divergence of the paper' if gap > 0 else 'unlike the paper'}'s Fig. 2d).\n"
    )


def fig3(out):
    out.append("## Fig. 3: time-domain vs frequency-domain forward models (2D, G0 2 kPa, tau 0.5 ms)\n")
    out.append("| window | peak objective (eq. 23) between the routes | relative L2 difference of v |")
    out.append("|---|---|---|")
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    p = {"G0": torch.tensor([2000.0], dtype=torch.float64), "tau": torch.tensor([5e-4], dtype=torch.float64)}
    objs = []
    for i, (xmax, tmax) in enumerate(((30e-3, 15e-3), (90e-3, 45e-3))):
        acq = Acquisition.from_grid(
            0.25e-3, 0.25e-3, int(round(xmax / 0.25e-3)), 0.0, 0.1e-3, int(round(tmax / 0.1e-3))
        )
        vt = Simulator(acq, "kv", 2, "time", torch.float64)(p)
        vf = Simulator(acq, "kv", 2, "frequency", torch.float64, frequency_reference=False)(p)
        pt, pf = twin_peaks(vt, acq, (100, 500), (500, 1500)), twin_peaks(vf, acq, (100, 500), (500, 1500))
        plot_twin_peaks(pt, pf, ax=ax[i], label="frequency route")
        ax[i].set_title(f"x_max {xmax * 1e3:.0f} mm, t_max {tmax * 1e3:.0f} ms (dashed: time route)")
        objs.append(objective(pt, pf).item())
        out.append(
            f"| {xmax * 1e3:.0f} mm / {tmax * 1e3:.0f} ms | {objs[-1]:.2e} | "
            f"{((vt - vf).norm() / vt.norm()).item():.2e} |"
        )
    out.append(f"\n![fig3]({save(fig, 'fig3_time_vs_frequency.png')})\n")
    ratio = objs[0] / objs[1]
    out.append(
        "Both routes share the wavenumber quadrature, chosen from the window. The peak mismatch between the "
        f"routes is {objs[0]:.1e} at the small window and {objs[1]:.1e} at the large one (ratio {ratio:.2f}); "
        "the paper saw a larger deviation at the small window, from its frequency-domain model's finite "
        f"spatial box, which ours does not have{'' if ratio < 2 else ', yet ours also deviates more there'}.\n"
    )


def table1(out):
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    out.append(f"## Table 1: noise-free 3D data (push_sigma_z {SIGMA_Z * 1e3:g} mm), 2D and 3D inversion\n")
    out.append(
        "| tau (ms) | 2D: G0 (kPa) | 2D: tau (ms) | 2D err G0 / tau | paper: G0, tau | paper err | 3D: err G0 / tau |"
    )
    out.append("|---|---|---|---|---|---|---|")
    err2, err3 = [], []
    for tau in TAUS:
        fr, kr = ranges_for(tau)
        d = data_of(sim(acq, G0=2000.0, tau=tau * 1e-3)[0], acq)
        r2 = fit(d, "kv", fr, kr, dims=2, init="grid", uncertainty=False, **RAW)
        r3 = fit(d, "kv", fr, kr, dims=3, push_sigma_z=SIGMA_Z, init="grid", uncertainty=False, **RAW)
        pg, pt = PAPER_T1[tau]
        for errs, r in ((err2, r2), (err3, r3)):
            errs += [abs(r.params["G0"] / 2000 - 1), abs(r.params["tau"] / (tau * 1e-3) - 1)]
        out.append(
            f"| {tau:.1f} | {r2.params['G0'] / 1e3:.3f} | {r2.params['tau'] * 1e3:.3f} | "
            f"{100 * (r2.params['G0'] / 2000 - 1):+.1f}% / {100 * (r2.params['tau'] / (tau * 1e-3) - 1):+.1f}% | "
            f"{pg:.2f}, {pt:.3f} | {100 * (pg / 2 - 1):+.1f}% / {100 * (pt / tau - 1):+.1f}% | "
            f"{100 * (r3.params['G0'] / 2000 - 1):+.2f}% / {100 * (r3.params['tau'] / (tau * 1e-3) - 1):+.2f}% |"
        )
    out.append(
        "\nDifferences from the paper: its 3D data came from a Field II push (F/N 1.25, 0.5 dB/cm/MHz) "
        "whose axial profile is not our 5 mm Gaussian, so the 2D-model bias differs in size. Largest "
        f"|error| over both parameters: 2D model {100 * max(err2):.2f} %, 3D model with the right "
        f"push_sigma_z {100 * max(err3):.3f} %.\n"
    )


def bowls(out, noisy_kv, noisy_sp):
    out.append("## Figs. 4, 6a and 8b: objective bowls\n")
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    clean = data_of(sim(acq, G0=2000.0, tau=5e-4)[0], acq)
    grid = {"G0": np.linspace(1500, 2600, 31), "tau": np.linspace(0.25e-3, 0.8e-3, 31)}
    fig, ax = plt.subplots(1, 3, figsize=(16, 4.2))
    cases = (
        (clean, "noise-free 3D data (Fig. 4a)", "paper: 2.04 kPa, 0.51 ms"),
        (noisy_kv, "noisy 3D data (Fig. 6a)", "the paper shows this bowl without numbers"),
    )
    for i, (d, title, paper) in enumerate(cases):
        land = landscape(d, "kv", grid, (100, 500), (500, 1500), **RAW)
        r = fit(d, "kv", (100, 500), (500, 1500), init="grid", uncertainty=False, **RAW)
        plot_landscape(land, "kv", best=r.params, truth={"G0": 2000.0, "tau": 5e-4}, ax=ax[i])
        ax[i].set_title(title)
        out.append(f"- {title}: fit G0 {r.params['G0']:.0f} Pa, tau {r.params['tau'] * 1e3:.3f} ms ({paper})")
    land = landscape(
        noisy_sp,
        "springpot",
        {"G0": np.linspace(1500, 2600, 31), "alpha": np.linspace(0.25, 0.55, 31)},
        (100, 500),
        (500, 1500),
        **RAW,
    )
    r = fit(noisy_sp, "springpot", (100, 500), (500, 1500), init="grid", uncertainty=False, **RAW)
    plot_landscape(land, "springpot", best=r.params, truth={"G0": 2000.0, "alpha": 0.4}, ax=ax[2])
    ax[2].set_title("spring-pot, noisy 3D data (Fig. 8b)")
    out.append(f"\n![bowls]({save(fig, 'fig4_6_8_bowls.png')})\n")


def fig6(out, draws):
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    out.append(f"## Fig. 6c-d: noisy 3D data (0.30 / 0.007), {draws} draws per tau, 2D inversion\n")
    out.append("| tau (ms) | G0 error mean +- sd | tau error mean +- sd | paper (Fig. 6c-d) |")
    out.append("|---|---|---|---|")
    stats = []
    for tau in TAUS:
        fr, kr = ranges_for(tau)
        v = sim(acq, n=draws, noise=(0.30, 0.007), seed=int(tau * 100), G0=2000.0, tau=tau * 1e-3)
        rs = fit_batch(data_of(v, acq), "kv", fr, kr, init="grid", uncertainty=False, **RAW)
        eg = np.array([100 * (r.params["G0"] / 2000 - 1) for r in rs])
        et = np.array([100 * (r.params["tau"] / (tau * 1e-3) - 1) for r in rs])
        stats.append((eg, et))
        paper = "G0 < 5 %; tau ~10 %" if tau <= 0.45 else "G0 < 5 %; tau ~5 %"
        out.append(
            f"| {tau:.1f} | {eg.mean():+.1f} +- {eg.std():.1f} % | {et.mean():+.1f} +- {et.std():.1f} % | {paper} |"
        )
    fig, ax = plt.subplots(1, 2, figsize=(10, 4))
    for j, name in enumerate(("G0", "tau")):
        m = np.array([np.abs(s[j]).mean() for s in stats])
        sd = np.array([s[j].std() for s in stats])
        ax[j].errorbar(TAUS, m, yerr=sd, marker="o", capsize=3)
        ax[j].set_xlabel("tau (ms)")
        ax[j].set_ylabel(f"|{name} error| (%)")
    out.append(f"\n![fig6]({save(fig, 'fig6cd_noise_errors.png')})\n")
    g_mean = [np.abs(s[0]).mean() for s in stats]
    trend = "grow" if all(b >= a for a, b in zip(g_mean, g_mean[1:])) else "vary"
    out.append(
        f"Mean |G0 error| on 3D data goes from {g_mean[0]:.1f} % at tau {TAUS[0]} ms to {g_mean[-1]:.1f} % at "
        f"{TAUS[-1]} ms (they {trend} with tau; the 2D-model bias of Table 1 adds to the noise); "
        f"{sum(g < 5 for g in g_mean)} of {len(TAUS)} tau values are below the paper's 5 %.\n"
    )
    return stats


def fig5_7(out, draws):
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    out.append("## Figs. 5 and 7: TPM vs AMUSE vs fw2DFT (G0 2 kPa, tau 0.5 ms, 3D data)\n")
    f_true = np.linspace(100, 500, 41)
    w = 2 * np.pi * f_true
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    rows, band_err = [], {}
    for col, noise in enumerate((None, (0.30, 0.007))):
        d = data_of(sim(acq, noise=noise, seed=42, G0=2000.0, tau=5e-4)[0], acq)
        r = fit(d, "kv", (100, 500), (500, 1500), init="grid", uncertainty=False, **RAW)
        mods = [tpm_moduli(r, f_true), amuse(d.v, acq, (100, 500)), fw2dft(d.v, acq, (100, 500))]
        if noise is None:
            # relative error of |G*| in the lower and upper halves of the band, per method (Fig. 5)
            g_true = 2000.0 * np.abs(1 + 1j * w * 5e-4)
            for m in mods:
                gm = np.interp(f_true, m.f, np.abs(m.storage + 1j * m.loss))
                e = np.abs(gm / g_true - 1)
                band_err[m.method] = (np.nanmedian(e[f_true < 300]), np.nanmedian(e[f_true >= 300]))
        for m, style in zip(mods, ("r-", "b:o", "g:s")):
            ax[col].plot(m.f, m.storage / 1e3, style, ms=3, label=f"G' {m.method}")
            ax[col].plot(m.f, m.loss / 1e3, style, ms=3, alpha=0.5, label=f"G'' {m.method}")
            pf = post_fit(m, "kv") if m.method != "tpm" else r.params
            rows.append((("noise-free", "noisy")[col], m.method, pf))
        ax[col].plot(f_true, np.full_like(f_true, 2.0), "k--", lw=1, label="true G'")
        ax[col].plot(f_true, 2.0 * w * 5e-4, "k-.", lw=1, label="true G''")
        ax[col].set_xlabel("f (Hz)")
        ax[col].set_ylabel("modulus (kPa)")
        ax[col].set_title(("noise-free (Fig. 5)", "noisy (Fig. 7a-b)")[col])
        ax[col].legend(fontsize=7)
    out.append(f"![fig5_7]({save(fig, 'fig5_7_moduli.png')})\n")
    out.append("| data | method | G0 (Pa) | tau (ms) | G0 error | tau error |")
    out.append("|---|---|---|---|---|---|")
    for data, meth, p in rows:
        out.append(
            f"| {data} | {meth} | {p['G0']:.0f} | {p['tau'] * 1e3:.3f} | {100 * (p['G0'] / 2000 - 1):+.1f}% | "
            f"{100 * (p['tau'] / 5e-4 - 1):+.1f}% |"
        )
    # Fig. 7c-d: errors over draws and tau, model-free methods post-fitted with Kelvin-Voigt
    out.append(f"\n### Fig. 7c-d: mean |error| over {draws} noisy draws (AMUSE and fw2DFT post-fitted with KV)\n")
    out.append(
        "TPM 2D is the paper's setting (2D model on 3D data); TPM 3D uses the 3D model with the right push_sigma_z.\n"
    )
    out.append(
        "| tau (ms) | TPM 2D G0 | TPM 3D G0 | AMUSE G0 | fw2DFT G0 | TPM 2D tau | TPM 3D tau | AMUSE tau | fw2DFT tau |"
    )
    out.append("|---|---|---|---|---|---|---|---|---|")
    means = {m: [] for m in ("tpm", "tpm3", "amuse", "fw2dft")}
    for tau in TAUS:
        fr, kr = ranges_for(tau)
        v = sim(acq, n=draws, noise=(0.30, 0.007), seed=int(tau * 1000) + 7, G0=2000.0, tau=tau * 1e-3)
        rs = fit_batch(data_of(v, acq), "kv", fr, kr, init="grid", uncertainty=False, **RAW)
        rs3 = fit_batch(
            data_of(v, acq), "kv", fr, kr, dims=3, push_sigma_z=SIGMA_Z, init="grid", uncertainty=False, **RAW
        )
        errs = {m: ([], []) for m in ("tpm", "tpm3", "amuse", "fw2dft")}
        for i, r in enumerate(rs):
            for name, p in (
                ("tpm", r.params),
                ("tpm3", rs3[i].params),
                ("amuse", _safe_post(amuse(v[i].numpy(), acq, fr))),
                ("fw2dft", _safe_post(fw2dft(v[i].numpy(), acq, fr))),
            ):
                errs[name][0].append(abs(p["G0"] / 2000 - 1) * 100)
                errs[name][1].append(abs(p["tau"] / (tau * 1e-3) - 1) * 100)
        cells = [f"{np.nanmean(errs[m][0]):.1f}%" for m in errs] + [f"{np.nanmean(errs[m][1]):.1f}%" for m in errs]
        for m in errs:
            means[m].append((np.nanmean(errs[m][0]), np.nanmean(errs[m][1])))
        out.append(f"| {tau:.1f} | " + " | ".join(cells) + " |")
    band = "; ".join(
        f"{m} {100 * lo:.1f} % below 300 Hz and {100 * hi:.1f} % above" for m, (lo, hi) in band_err.items()
    )
    avg = {m: (np.mean([a for a, _ in v]), np.mean([b for _, b in v])) for m, v in means.items()}
    names = {"tpm": "TPM 2D", "tpm3": "TPM 3D", "amuse": "AMUSE", "fw2dft": "fw2DFT"}
    best_g = min(avg, key=lambda m: avg[m][0])
    best_t = min(avg, key=lambda m: avg[m][1])
    out.append(
        f"\nNoise-free moduli (Fig. 5), median |G*| error: {band}. Mean |error| over all tau: "
        + ", ".join(f"{names[m]} G0 {g:.1f} % / tau {t:.1f} %" for m, (g, t) in avg.items())
        + f". Lowest G0 error: {names[best_g]}; lowest tau error: {names[best_t]}"
        + (
            " (the paper's Fig. 7 found TPM best for both)."
            if {best_g, best_t} - {"tpm", "tpm3"}
            else ", as in the paper's Fig. 7."
        )
        + f" 2D TPM's G0 error is {compare(avg['tpm'][0], avg['fw2dft'][0], 'lower than', 'higher than', 'equal to')}"
        " fw2DFT's; on 3D data 2D TPM carries the 2D-model bias of Table 1, which the 3D model removes.\n"
    )


def _safe_post(m):
    try:
        return post_fit(m, "kv")
    except ValueError:
        return {"G0": np.nan, "tau": np.nan}


def fig8(out):
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    v = sim(acq, "springpot", noise=(0.30, 0.007), seed=8, G0=2000.0, alpha=0.4)[0]
    d = data_of(v, acq)
    r = fit(d, "springpot", (100, 500), (500, 1500), init="grid", uncertainty=False, **RAW)
    fig, ax = plt.subplots(figsize=(5, 4))
    plot_twin_peaks(r.measured, r.fitted, ax=ax)
    out.append("## Fig. 8: spring-pot (G0 2000 Pa, alpha 0.4), noisy 3D data, 2D inversion\n")
    out.append(f"![fig8]({save(fig, 'fig8_springpot_peaks.png')})\n")
    out.append("| | G0 (Pa) | alpha | G0 error | alpha error |")
    out.append("|---|---|---|---|---|")
    out.append(
        f"| ours | {r.params['G0']:.1f} | {r.params['alpha']:.4f} | {100 * (r.params['G0'] / 2000 - 1):+.2f}% | "
        f"{100 * (r.params['alpha'] / 0.4 - 1):+.2f}% |"
    )
    out.append("| paper | 1975.2 | 0.4070 | -1.24% | +1.75% |\n")
    out.append(
        "One noise draw (seed 8); the spread over draws is in `python benchmarks/accuracy.py --only springpot`.\n"
    )
    return d


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="3 noise draws instead of 10")
    args = ap.parse_args()
    draws = 3 if args.quick else 10
    t0 = time.perf_counter()
    out = [
        "# Reproduction of the paper's in silico results\n",
        f"Generated by `python benchmarks/paper/run.py`. {machine_line()} Paper numbers beside ours.\n",
    ]
    fig2(out)
    fig3(out)
    table1(out)
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    noisy_kv = data_of(sim(acq, noise=(0.30, 0.007), seed=6, G0=2000.0, tau=5e-4)[0], acq)
    noisy_sp = fig8(out)
    bowls(out, noisy_kv, noisy_sp)
    fig6(out, draws)
    fig5_7(out, draws)
    out.append(f"\n_Total run time {time.perf_counter() - t0:.0f} s._\n")
    (ROOT / "docs").mkdir(exist_ok=True)
    (ROOT / "docs" / "results.md").write_text("\n".join(out))
    print("\n".join(out))


if __name__ == "__main__":
    main()
