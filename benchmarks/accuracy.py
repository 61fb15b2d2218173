"""Inversion accuracy and speed of the TPM fit (markdown tables).

    python benchmarks/accuracy.py                 # every section
    python benchmarks/accuracy.py --only table1 noise
    python benchmarks/accuracy.py --robustness-draws 50   # a quicker robustness run

Sections: inverse crime (2D data, 2D model); the paper's Table 1 analogue (3D data, 2D and 3D
models); near field (the paper's ex vivo window); noise (eq. 24, 10 draws per tau) with the paper's
processing and with the fit's defaults; spring-pot; the frequency route's time step (the
acquisition's against 16x finer); speed (single and batched fits); robustness from grid init
against a dense grid. Every section but ``noise_defaults`` uses the paper's raw
processing (``RAW_PROCESSING``: no window, raw argmax) and its hand-picked ranges, as the paper did.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from machine import machine_line

from tpm_torch import Acquisition, Simulator, SWEData, add_noise, fit, fit_batch, objective, simulate, twin_peaks
from tpm_torch.fitting import RAW_PROCESSING as RAW
from tpm_torch.forward import get_simulator

PAPER_T1 = {0.1: (2.05, 0.125), 0.3: (2.02, 0.29), 0.5: (2.04, 0.51), 0.7: (1.97, 0.68), 1.0: (2.03, 0.96)}
SIGMA_Z = 5e-3


def ranges_for(tau: float):
    """The paper's matching ranges: wider for tau <= 0.5 ms, narrower above."""
    if tau <= 0.5e-3 + 1e-12:
        return (100.0, 500.0), (500.0, 1500.0)
    return (100.0, 200.0), (300.0, 800.0)


def make(acq, model, dims, n=1, noise=None, seed=0, **params):
    p = {k: torch.full((n,), float(v), dtype=torch.float64) for k, v in params.items()}
    v = simulate(model, p, acq, dims=dims)
    if noise:
        v = add_noise(v, *noise, generator=torch.Generator().manual_seed(seed))
    return SWEData(v.numpy() if n > 1 else v[0].numpy(), acq.x_array(), acq.t_array())


def pct(a, b):
    return 100.0 * (a / b - 1.0)


def section_inverse_crime():
    acq = Acquisition.paper()
    print("## Inverse crime (2D data, 2D model, paper grid, noise-free)\n")
    print("| G0 (kPa) | tau (ms) | G0 fit | tau fit | G0 error | tau error | objective | iterations | time (s) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for tau in (0.1e-3, 0.3e-3, 0.5e-3, 0.7e-3, 1.0e-3):
        fr, kr = ranges_for(tau)
        r = fit(make(acq, "kv", 2, G0=2000.0, tau=tau), "kv", fr, kr, init="grid", **RAW)
        print(
            f"| 2.00 | {tau * 1e3:.1f} | {r.params['G0'] / 1e3:.4f} | {r.params['tau'] * 1e3:.4f} | "
            f"{pct(r.params['G0'], 2000):+.3f}% | {pct(r.params['tau'], tau):+.3f}% | {r.fun:.1e} | {r.nit} | "
            f"{r.time_s:.2f} |"
        )
    print()


def section_table1():
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    print(f"## Paper Table 1 analogue: 3D data (push_sigma_z {SIGMA_Z * 1e3:g} mm), noise-free\n")
    print(
        "| tau (ms) | 2D fit G0 err | 2D fit tau err | paper G0 err | paper tau err | 3D fit G0 err | "
        "3D fit tau err | 3D fit time (s) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for tau_ms, (pg, pt) in PAPER_T1.items():
        tau = tau_ms * 1e-3
        fr, kr = ranges_for(tau)
        d = make(acq, "kv", 3, G0=2000.0, tau=tau)
        r2 = fit(d, "kv", fr, kr, dims=2, init="grid", **RAW)
        r3 = fit(d, "kv", fr, kr, dims=3, push_sigma_z=SIGMA_Z, init="grid", **RAW)
        print(
            f"| {tau_ms:.1f} | {pct(r2.params['G0'], 2000):+.2f}% | {pct(r2.params['tau'], tau):+.2f}% | "
            f"{pct(pg, 2.0):+.1f}% | {pct(pt, tau_ms):+.1f}% | {pct(r3.params['G0'], 2000):+.3f}% | "
            f"{pct(r3.params['tau'], tau):+.3f}% | {r3.time_s:.2f} |"
        )
    print()


def section_near_field():
    acq = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40, push_sigma_z=SIGMA_Z)
    fr, kr = (0.0, 200.0), (0.0, 1200.0)
    print(
        f"## Near field: x 4-10 mm (dx 0.3 mm), t 0.535-10 ms (dt 0.24 ms), 3D data (push_sigma_z "
        f"{SIGMA_Z * 1e3:g} mm), f {fr} Hz, k {kr} rad/m\n"
    )
    print("| G0 (kPa) | tau (ms) | 2D G0 err | 2D tau err | 3D G0 err | 3D tau err | 3D fit time (s) |")
    print("|---|---|---|---|---|---|---|")
    for g0, tau in ((2000.0, 0.5e-3), (2000.0, 1.0e-3), (4000.0, 0.5e-3), (1000.0, 0.3e-3)):
        d = make(acq, "kv", 3, G0=g0, tau=tau)
        r2 = fit(d, "kv", fr, kr, dims=2, init="grid", **RAW)
        r3 = fit(d, "kv", fr, kr, dims=3, push_sigma_z=SIGMA_Z, init="grid", **RAW)
        print(
            f"| {g0 / 1e3:.1f} | {tau * 1e3:.1f} | {pct(r2.params['G0'], g0):+.1f}% | "
            f"{pct(r2.params['tau'], tau):+.1f}% | {pct(r3.params['G0'], g0):+.2f}% | "
            f"{pct(r3.params['tau'], tau):+.2f}% | {r3.time_s:.2f} |"
        )
    print()


def section_noise(draws: int = 10, processing: str = "raw"):
    """Noisy fits with the 2D model: the paper's processing and ranges, or the fit's defaults."""
    what = (
        "the paper's raw peaks and ranges"
        if processing == "raw"
        else "the fit's defaults (automatic ranges; for a 2D fit the raw peaks)"
    )
    print(f"## Noise (eq. 24, 0.30 / 0.007), {draws} draws per tau, G0 2 kPa, paper grid, 2D model, {what}\n")
    print("| data / model | tau (ms) | mean abs G0 err | sd G0 err | mean abs tau err | sd tau err | converged |")
    print("|---|---|---|---|---|---|---|")
    for label, dims_data in (("2D / 2D", 2), ("3D / 2D", 3)):
        acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
        for tau_ms in (0.1, 0.3, 0.5, 0.7, 1.0):
            tau = tau_ms * 1e-3
            rng = ranges_for(tau) if processing == "raw" else ("auto", "auto")
            kw = RAW if processing == "raw" else {}
            d = make(acq, "kv", dims_data, n=draws, noise=(0.30, 0.007), seed=int(tau_ms * 1000), G0=2000.0, tau=tau)
            rs = fit_batch(d, "kv", *rng, dims=2, init="grid", uncertainty=False, **kw)
            eg = np.array([pct(r.params["G0"], 2000.0) for r in rs])
            et = np.array([pct(r.params["tau"], tau) for r in rs])
            ok = sum(r.success for r in rs)
            print(
                f"| {label} | {tau_ms:.1f} | {np.abs(eg).mean():.1f}% | {eg.std():.1f}% | {np.abs(et).mean():.1f}% | "
                f"{et.std():.1f}% | {ok}/{draws} |"
            )
    print()


def section_springpot():
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    fr, kr = (100.0, 500.0), (500.0, 1500.0)
    print("## Spring-pot (G0 2000 Pa, alpha 0.4, omega0 = 2 pi 200 rad/s)\n")
    print("| data | model | G0 fit (Pa) | alpha fit | G0 err | alpha err | time (s) | paper |")
    print("|---|---|---|---|---|---|---|---|")
    cases = (("2D, noise-free", 2, None), ("3D, noise-free", 3, None), ("3D, noise 0.30/0.007", 3, (0.30, 0.007)))
    for label, dims, noise in cases:
        d = make(acq, "springpot", dims, noise=noise, seed=5, G0=2000.0, alpha=0.4)
        r = fit(d, "springpot", fr, kr, dims=2, init="grid", **RAW)
        paper = "1975.2 Pa, 0.4070 (1.2%, 1.75%)" if noise else ""
        print(
            f"| {label} | 2D | {r.params['G0']:.1f} | {r.params['alpha']:.4f} | {pct(r.params['G0'], 2000):+.2f}% | "
            f"{pct(r.params['alpha'], 0.4):+.2f}% | {r.time_s:.2f} | {paper} |"
        )
    print()
    draws = 10
    print(f"Spring-pot, {draws} noise draws (0.30 / 0.007), 2D model; mean |error| (min-max over draws):\n")
    print("| data | peaks | G0 | alpha | converged |")
    print("|---|---|---|---|---|")
    for dims in (2, 3):
        d = make(acq, "springpot", dims, n=draws, noise=(0.30, 0.007), seed=11, G0=2000.0, alpha=0.4)
        for smoothing in (0.0, 0.5):
            rs = fit_batch(
                d, "springpot", fr, kr, dims=2, init="grid", uncertainty=False, **{**RAW, "peak_smoothing": smoothing}
            )
            eg = np.abs([pct(r.params["G0"], 2000) for r in rs])
            ea = np.abs([pct(r.params["alpha"], 0.4) for r in rs])
            label = "raw (paper)" if smoothing == 0 else f"peak_smoothing={smoothing}"
            print(
                f"| {dims}D | {label} | {eg.mean():.1f} % ({eg.min():.1f}-{eg.max():.1f}) | "
                f"{ea.mean():.1f} % ({ea.min():.1f}-{ea.max():.1f}) | {sum(r.success for r in rs)}/{draws} |"
            )
    print()


def section_frequency_step(n: int = 48):
    """The frequency route on the acquisition's time step against ``frequency_oversample=16``."""
    acq = Acquisition.paper()
    fr, kr = (100.0, 500.0), (500.0, 1500.0)
    rng = np.random.default_rng(2)

    def logu(lo, hi):
        return np.exp(rng.uniform(np.log(lo), np.log(hi), n))

    draws = {
        "springpot": {"G0": logu(200, 3e4), "alpha": rng.uniform(0.0, 0.95, n)},
        "maxwell": {"G0": logu(300, 2e4), "tau": logu(3e-5, 1e-1)},
        "fkv": {"G0": logu(300, 2e4), "tau": logu(1e-6, 3e-3), "alpha": rng.uniform(0.05, 0.95, n)},
        "zener": {"G0": logu(1e3, 2e4), "Ginf": logu(300, 900), "beta": np.exp(rng.uniform(4, 10, n))},
    }
    i_push = int(round(acq.push_duration / acq.dt))  # the sample at t = T (t0 = 0)
    print(
        f"## Frequency route: the acquisition's time step against 16x finer (paper grid, 2D, {n} random samples "
        "per model, float64)\n"
    )
    print(
        "| model | frequency_oversample | eq. 23 median | 95th percentile | max | samples with a peak jump "
        "(> 5 % at one bin) | v at t = 0 and T (of max abs v) | the samples after | elsewhere |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for model, values in draws.items():
        p = {k: torch.tensor(v, dtype=torch.float64) for k, v in values.items()}
        with torch.inference_mode():
            ref = Simulator(acq, model, 2, "frequency", torch.float64, frequency_oversample=16)
            pk_ref, v_ref = ref.twin_peaks(p, fr, kr), ref(p)
            for ov in (1, 2):
                sim = Simulator(acq, model, 2, "frequency", torch.float64, frequency_oversample=ov)
                pk = sim.twin_peaks(p, fr, kr)
                e = objective(pk_ref, pk, squared=True)
                rel = torch.cat([(pk.f_of_k / pk_ref.f_of_k - 1).abs(), (pk.k_of_f / pk_ref.k_of_f - 1).abs()], -1)
                jumps = int((rel.amax(-1) > 0.05).sum())
                err = (sim(p) - v_ref).abs().amax(-2) / v_ref.abs().amax((-2, -1))[:, None]  # [n, nt]
                kink = err[:, [0, i_push]].max().item()
                after = err[:, [1, i_push + 1]].max().item()
                rest = torch.cat([err[:, 2:i_push], err[:, i_push + 2 :]], 1).max().item()
                q = torch.quantile(e, torch.tensor([0.5, 0.95], dtype=e.dtype))
                print(
                    f"| {model} | {ov} | {q[0]:.0e} | {q[1]:.0e} | {e.max():.0e} | {jumps} | {kink:.1e} | "
                    f"{after:.1e} | {rest:.1e} |"
                )
    print(
        "\nThe modal response has kinks at t = 0 and t = T, where a Fourier series converges slowest. A peak "
        "jump is a peak line with two near-equal maxima that swap between the two time steps.\n"
    )


def section_speed(n_batch: int = 100):
    acq = Acquisition.paper()
    fr, kr = (100.0, 500.0), (500.0, 1500.0)
    d = make(acq, "kv", 2, G0=2000.0, tau=5e-4)
    fit(d, "kv", fr, kr, init="grid", **RAW)  # warm caches
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        r = fit(d, "kv", fr, kr, init="grid", **RAW)
        times.append(time.perf_counter() - t0)
    rng = np.random.default_rng(1)
    g0 = np.exp(rng.uniform(np.log(1000), np.log(8000), n_batch))
    tau = np.exp(rng.uniform(np.log(1e-4), np.log(1e-3), n_batch))
    v = simulate("kv", {"G0": torch.tensor(g0), "tau": torch.tensor(tau)}, acq)
    v = add_noise(v, 0.30, 0.007, generator=torch.Generator().manual_seed(2))
    data = SWEData(v.numpy(), acq.x_array(), acq.t_array())
    t0 = time.perf_counter()
    rs = fit_batch(data, "kv", fr, kr, init="grid", uncertainty=False, **RAW)
    t_batch = time.perf_counter() - t0
    eg = np.median([abs(pct(r.params["G0"], g)) for r, g in zip(rs, g0)])
    print(f"## Speed ({torch.get_num_threads()} CPU threads)\n")
    print("| case | wall time | per fit | notes |")
    print("|---|---|---|---|")
    print(
        f"| one Kelvin-Voigt fit, paper grid, grid init | {np.median(times):.2f} s | {np.median(times):.2f} s | "
        f"{r.nit} iterations, {r.nfev} evaluations |"
    )
    print(
        f"| {n_batch} noisy acquisitions, fit_batch | {t_batch:.1f} s | {t_batch / n_batch * 1e3:.0f} ms | "
        f"median abs G0 error {eg:.1f}%, {sum(x.success for x in rs)}/{n_batch} converged |"
    )
    print()


def section_robustness(draws: int = 200, noise=(0.30, 0.007)):
    """Fits from grid init against the optimum of a dense grid (same data, same objective)."""
    acq = Acquisition.paper()
    fr, kr = (100.0, 500.0), (500.0, 1500.0)
    rng = np.random.default_rng(7)
    g0 = np.exp(rng.uniform(np.log(500), np.log(20000), draws))
    tau = np.exp(rng.uniform(np.log(0.05e-3), np.log(2e-3), draws))
    v = simulate("kv", {"G0": torch.tensor(g0), "tau": torch.tensor(tau)}, acq)
    v = add_noise(v, *noise, generator=torch.Generator().manual_seed(3))
    meas = twin_peaks(v, acq, fr, kr)
    # dense grid over a box wider than the draws; shared by all draws
    ng = 80
    gg, tt = np.meshgrid(
        np.exp(np.linspace(np.log(300), np.log(30000), ng)),
        np.exp(np.linspace(np.log(0.02e-3), np.log(3e-3), ng)),
        indexing="ij",
    )
    sim = get_simulator(acq.replace(max_wave_speed=7.2), "kv", 2, "auto", torch.float64)
    best = np.full(draws, np.inf)
    best_p = np.zeros((draws, 2))
    gpar, tpar = torch.tensor(gg.reshape(-1)), torch.tensor(tt.reshape(-1))
    t0 = time.perf_counter()
    with torch.no_grad():
        for i in range(0, gpar.numel(), 256):
            pk = twin_peaks(sim({"G0": gpar[i : i + 256], "tau": tpar[i : i + 256]}), acq, fr, kr)
            from tpm_torch.peaks import TwinPeaks

            obj = objective(TwinPeaks(meas.k, meas.f_of_k[:, None], meas.f, meas.k_of_f[:, None]), pk).numpy()
            j = obj.argmin(1)
            better = obj[np.arange(draws), j] < best
            best[better] = obj[np.arange(draws), j][better]
            best_p[better] = np.stack([gpar[i + j].numpy(), tpar[i + j].numpy()], -1)[better]
    t_grid = time.perf_counter() - t0
    t0 = time.perf_counter()
    rs = fit_batch(
        SWEData(v.numpy(), acq.x_array(), acq.t_array()), "kv", fr, kr, init="grid", uncertainty=False, **RAW
    )
    t_fit = time.perf_counter() - t0
    fun = np.array([r.fun for r in rs])
    fitted = np.array([[r.params["G0"], r.params["tau"]] for r in rs])
    cell = np.array([np.log(gg[1, 0] / gg[0, 0]), np.log(tt[0, 1] / tt[0, 0])])
    cells = np.abs(np.log(fitted / best_p)) / cell
    lower = fun <= best * (1 + 1e-3) + 1e-6
    near = np.all(cells <= 1.5, axis=1)
    reached = lower | near
    miss = np.nonzero(~reached)[0]
    print(f"## Robustness: {draws} noisy draws (G0 0.5-20 kPa, tau 0.05-2 ms, log-uniform), grid init\n")
    print(
        "Reached = objective no higher than the dense grid's best, or the fit within 1.5 grid cells of "
        "that grid point (the noisy objective is rough at the scale of a cell).\n"
    )
    print(
        f"Dense reference grid {ng} x {ng} ({t_grid:.0f} s); batched fits {t_fit:.0f} s "
        f"({t_fit / draws * 1e3:.0f} ms per fit).\n"
    )
    print(
        "| reached the global optimum | objective <= grid best | within 1.5 grid cells of it | "
        "median objective ratio fit / grid | median abs G0 error | median abs tau error |"
    )
    print("|---|---|---|---|---|---|")
    eg = np.median(np.abs([pct(r.params["G0"], g) for r, g in zip(rs, g0)]))
    et = np.median(np.abs([pct(r.params["tau"], t) for r, t in zip(rs, tau)]))
    print(
        f"| {reached.sum()}/{draws} ({100 * reached.mean():.1f}%) | {lower.sum()} | {near.sum()} | "
        f"{np.median(fun / best):.3f} | {eg:.1f}% | {et:.1f}% |"
    )
    for i in miss[:10]:
        print(
            f"\n- missed draw {i}: truth G0 {g0[i]:.0f} Pa, tau {tau[i] * 1e3:.3f} ms; fit {rs[i].params} "
            f"objective {fun[i]:.4f} vs grid {best[i]:.4f} at {best_p[i].tolist()} ({cells[i].round(1).tolist()} cells)"
        )
    print()


SECTIONS = {
    "inverse": section_inverse_crime,
    "table1": section_table1,
    "nearfield": section_near_field,
    "noise": section_noise,
    "noise_defaults": lambda: section_noise(processing="defaults"),
    "springpot": section_springpot,
    "frequency_step": section_frequency_step,
    "speed": section_speed,
    "robustness": section_robustness,
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", nargs="*", choices=sorted(SECTIONS), help="sections to run (default: all)")
    ap.add_argument("--robustness-draws", type=int, default=200)
    args = ap.parse_args()
    print(machine_line() + "\n")
    for name in args.only or list(SECTIONS):
        t0 = time.perf_counter()
        if name == "robustness":
            section_robustness(args.robustness_draws)
        else:
            SECTIONS[name]()
        print(f"_(section {name}: {time.perf_counter() - t0:.0f} s)_\n", flush=True)


if __name__ == "__main__":
    main()
