"""Beyond the paper: automatic ranges, model selection, bootstrap intervals, noise-robust defaults.

    python benchmarks/beyond.py                      # every section (about 20 min on 2 cores)
    python benchmarks/beyond.py --only ranges select
    python benchmarks/beyond.py --boot-cases 30      # a quicker bootstrap section

Sections (all with eq. 24 noise 0.30 / 0.007, seeded):

* ``ranges``: the paper's Table 1 cases (G0 2 kPa, finite push sigma_z 5 mm, 3D data, 3D fit with the
  true sigma_z, 10 draws per tau), fitted with automatic ranges, with the paper's hand-picked ranges,
  and with the whole admissible band; then the ex-vivo-like window (x 4-10 mm, t 0.535-10 ms) with
  3 noisy replicates fitted jointly (3D).
* ``select``: data made with kv, springpot and zener (2D), fitted with all three; which one BIC picks.
* ``boot``: coverage of the 95 % bootstrap interval and of the curvature interval (+-1.96 std) on
  random Kelvin-Voigt media (2D data and fit).
* ``defaults``: the fit's default processing (no window, automatic smoothing, automatic
  ranges) against the paper's raw processing with its default ranges, on the Table 1 cases.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from machine import machine_line

from tpm_torch import Acquisition, SWEData, add_noise, fit, fit_batch, simulate
from tpm_torch.fitting import DEFAULT_PROCESSING, PAPER_RANGES, RAW_PROCESSING
from tpm_torch.fitting.ranges import auto_ranges

NOISE = (0.30, 0.007)
SIGMA_Z = 5e-3
TAUS_MS = (0.1, 0.3, 0.5, 0.7, 1.0)
D = torch.float64


def hand_ranges(tau: float):
    """The paper's matching ranges: wider for tau <= 0.5 ms, narrower above."""
    return PAPER_RANGES if tau <= 0.5e-3 + 1e-12 else ((100.0, 200.0), (300.0, 800.0))


def make(acq, model, dims, n, seed, **params) -> SWEData:
    p = {k: torch.full((n,), float(v), dtype=D) for k, v in params.items()}
    v = add_noise(simulate(model, p, acq, dims=dims), *NOISE, generator=torch.Generator().manual_seed(seed))
    return SWEData(v.numpy(), acq.x_array(), acq.t_array())


def errors(rs, truth: dict) -> dict:
    return {k: np.array([100.0 * (r.params[k] / v - 1.0) for r in rs]) for k, v in truth.items()}


def whole_band(acq: Acquisition):
    c = auto_ranges([np.zeros((acq.nx, acq.nt))], acq, False, False)
    return c.f_range, c.k_range


def section_ranges(draws: int):
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    fb, kb = whole_band(acq)
    print(
        f"## Automatic ranges: Table 1 cases (G0 2 kPa, 3D data sigma_z {SIGMA_Z * 1e3:g} mm, 3D fit), {draws} "
        "draws per tau\n"
    )
    print(f"Whole admissible band: f {fb[0]:.0f}-{fb[1]:.0f} Hz, k {kb[0]:.0f}-{kb[1]:.0f} rad/m.\n")
    print(
        "| tau (ms) | ranges | mean abs G0 err | mean abs tau err | f range (median) | k range (median) | converged |"
    )
    print("|---|---|---|---|---|---|---|")
    summary = {"auto": [], "hand": [], "whole": []}
    for tau_ms in TAUS_MS:
        tau = tau_ms * 1e-3
        d = make(acq, "kv", 3, draws, int(tau_ms * 1000), G0=2000.0, tau=tau)
        for name, rng in (("auto", ("auto", "auto")), ("hand", hand_ranges(tau)), ("whole", (fb, kb))):
            rs = fit_batch(d, "kv", *rng, dims=3, push_sigma_z=SIGMA_Z, init="grid", uncertainty="none")
            e = errors(rs, {"G0": 2000.0, "tau": tau})
            g, t = np.abs(e["G0"]).mean(), np.abs(e["tau"]).mean()
            summary[name].append((g, t))
            fr = np.median([r.f_range for r in rs], axis=0)
            kr = np.median([r.k_range for r in rs], axis=0)
            print(
                f"| {tau_ms:.1f} | {name} | {g:.2f} % | {t:.2f} % | {fr[0]:.0f}-{fr[1]:.0f} Hz | "
                f"{kr[0]:.0f}-{kr[1]:.0f} rad/m | {sum(r.success for r in rs)}/{len(rs)} |"
            )
    print()
    worst_g = max(a[0] - h[0] for a, h in zip(summary["auto"], summary["hand"]))
    worst_t = max(a[1] - h[1] for a, h in zip(summary["auto"], summary["hand"]))
    auto_mean = np.mean(summary["auto"], axis=0)
    whole_mean = np.mean(summary["whole"], axis=0)
    print(
        f"Auto minus hand-picked, worst case over tau: G0 {worst_g:+.2f} points, tau {worst_t:+.2f} points. "
        f"Mean over tau: auto G0 {auto_mean[0]:.2f} % / tau {auto_mean[1]:.2f} %, whole band G0 "
        f"{whole_mean[0]:.2f} % / tau {whole_mean[1]:.2f} %.\n"
    )

    acq_ev = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40, push_sigma_z=SIGMA_Z)
    sets = 5
    print(
        "## Automatic ranges, ex-vivo-like window (x 4-10 mm, dx 0.3 mm; t 0.535-10 ms, dt 0.24 ms), 3 noisy "
        f"replicates per joint 3D fit, {sets} replicate sets per medium\n"
    )
    print(
        "| G0 (kPa) | tau (ms) | mean abs G0 err | max abs G0 err | mean abs tau err | max abs tau err | "
        "f range | k range |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for g0, tau in ((2000.0, 0.5e-3), (2000.0, 1.0e-3), (4000.0, 0.5e-3), (1000.0, 0.3e-3)):
        rs = []
        for s in range(sets):
            reps = make(acq_ev, "kv", 3, 3, 9000 + 17 * s + int(g0 + tau * 1e6), G0=g0, tau=tau)
            items = [SWEData(reps.v[i], reps.x, reps.t) for i in range(3)]
            rs.append(fit(items, "kv", "auto", "auto", dims=3, push_sigma_z=SIGMA_Z, init="grid", uncertainty="none"))
        e = errors(rs, {"G0": g0, "tau": tau})
        print(
            f"| {g0 / 1e3:.1f} | {tau * 1e3:.1f} | {np.abs(e['G0']).mean():.2f} % | {np.abs(e['G0']).max():.2f} % | "
            f"{np.abs(e['tau']).mean():.2f} % | {np.abs(e['tau']).max():.2f} % | "
            f"{rs[0].f_range[0]:.0f}-{rs[0].f_range[1]:.0f} Hz | {rs[0].k_range[0]:.0f}-{rs[0].k_range[1]:.0f} rad/m |"
        )
    print()


SELECT_TRUTHS = {
    "kv": ("kv", {"G0": 2500.0, "tau": 6e-4}),
    "springpot": ("springpot", {"G0": 2500.0, "alpha": 0.45}),
    "zener": ("zener", {"G0": 5000.0, "Ginf": 2000.0, "beta": 1250.0}),
    # closer to a Kelvin-Voigt solid over the band: shown, not part of the target
    "springpot (alpha 0.6)": ("springpot", {"G0": 2500.0, "alpha": 0.6}),
}


def section_select(draws: int):
    acq = Acquisition.paper()
    models = ["kv", "springpot", "zener"]
    print(
        f"## Model selection: 2D data from each model (paper grid), {draws} draws, fitted with {', '.join(models)}; "
        "BIC on the independent peak residuals\n"
    )
    print("Truths: " + "; ".join(f"{k}: {m} {p}" for k, (m, p) in SELECT_TRUTHS.items()) + ".\n")
    print("| data | " + " | ".join(f"picked {m}" for m in models) + " | correct | time (s) |")
    print("|---|" + "---|" * (len(models) + 2))
    for i, (label, (truth, params)) in enumerate(SELECT_TRUTHS.items()):
        d = make(acq, truth, 2, draws, 500 + i, **params)
        t0 = time.perf_counter()
        rs = fit_batch(d, models, init="grid", uncertainty="none")
        picked = [r.model for r in rs]
        counts = [picked.count(m) for m in models]
        print(
            f"| {label} | " + " | ".join(str(c) for c in counts) + f" | {100.0 * picked.count(truth) / draws:.0f} % | "
            f"{time.perf_counter() - t0:.0f} |"
        )
    print()


def section_boot(cases: int, n_boot: int):
    acq = Acquisition.paper()
    rng = np.random.default_rng(11)
    g0 = rng.uniform(1500.0, 5000.0, cases)
    tau = rng.uniform(0.2e-3, 1.0e-3, cases)
    p = {"G0": torch.tensor(g0, dtype=D), "tau": torch.tensor(tau, dtype=D)}
    v = add_noise(simulate("kv", p, acq), *NOISE, generator=torch.Generator().manual_seed(12))
    d = SWEData(v.numpy(), acq.x_array(), acq.t_array())
    t0 = time.perf_counter()
    rs = fit_batch(d, "kv", init="grid", uncertainty="bootstrap", n_boot=n_boot, seed=3)
    elapsed = time.perf_counter() - t0
    truth = {"G0": g0, "tau": tau}
    print(
        f"## Bootstrap intervals: {cases} random Kelvin-Voigt media (G0 1.5-5 kPa, tau 0.2-1 ms), 2D, {n_boot} "
        f"redraws each ({elapsed:.0f} s for all)\n"
    )
    print(
        "| parameter | 95 % bootstrap interval covers truth | curvature +-1.96 std covers truth | "
        "median bootstrap / curvature std |"
    )
    print("|---|---|---|---|")
    for name in ("G0", "tau"):
        t = truth[name]
        boot = np.mean([r.interval95[name][0] <= t[i] <= r.interval95[name][1] for i, r in enumerate(rs)])
        curv = np.mean([abs(r.params[name] - t[i]) <= 1.96 * r.std_curvature[name] for i, r in enumerate(rs)])
        ratio = np.median([r.std[name] / r.std_curvature[name] for r in rs])
        print(f"| {name} | {100 * boot:.0f} % | {100 * curv:.0f} % | {ratio:.2f} |")
    print()


def section_defaults(draws: int):
    acq = Acquisition.paper(push_sigma_z=SIGMA_Z)
    print(
        f"## Noise robustness of the defaults: Table 1 cases, 3D data sigma_z {SIGMA_Z * 1e3:g} mm, 3D fit with the "
        f"true sigma_z, {draws} draws per tau\n"
    )
    print(
        f"Defaults: `{DEFAULT_PROCESSING}` (for a 3D fit, smoothing of half the ranges' lower end in native "
        "cells, at most one), automatic ranges. Raw: the paper's processing "
        f"(`{RAW_PROCESSING}`) with its default ranges f {PAPER_RANGES[0]} Hz, k {PAPER_RANGES[1]} rad/m.\n"
    )
    print("| tau (ms) | processing | mean abs G0 err | mean abs tau err | G0 bias | tau bias |")
    print("|---|---|---|---|---|---|")
    worst = {"defaults": [0.0, 0.0], "raw": [0.0, 0.0]}
    for tau_ms in TAUS_MS:
        tau = tau_ms * 1e-3
        d = make(acq, "kv", 3, draws, int(tau_ms * 1000), G0=2000.0, tau=tau)
        raw = dict(f_range=PAPER_RANGES[0], k_range=PAPER_RANGES[1], **RAW_PROCESSING)
        for name, kw in (("defaults", {}), ("raw", raw)):
            rs = fit_batch(d, "kv", dims=3, push_sigma_z=SIGMA_Z, init="grid", uncertainty="none", **kw)
            e = errors(rs, {"G0": 2000.0, "tau": tau})
            g, t = np.abs(e["G0"]).mean(), np.abs(e["tau"]).mean()
            if tau_ms >= 0.3:
                worst[name] = [max(worst[name][0], g), max(worst[name][1], t)]
            print(
                f"| {tau_ms:.1f} | {name} | {g:.2f} % | {t:.2f} % | {e['G0'].mean():+.2f} % | "
                f"{e['tau'].mean():+.2f} % |"
            )
    print()
    print(
        f"Worst over tau 0.3-1.0 ms: defaults G0 {worst['defaults'][0]:.2f} % / tau {worst['defaults'][1]:.2f} %; "
        f"raw G0 {worst['raw'][0]:.2f} % / tau {worst['raw'][1]:.2f} %.\n"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", nargs="+", choices=("ranges", "select", "boot", "defaults"))
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--select-draws", type=int, default=20)
    ap.add_argument("--boot-cases", type=int, default=100)
    ap.add_argument("--n-boot", type=int, default=40)
    args = ap.parse_args()
    torch.manual_seed(0)
    print(f"# Beyond the paper\n\n{machine_line()}\n")
    only = set(args.only or ("ranges", "select", "boot", "defaults"))
    t0 = time.perf_counter()
    if "defaults" in only:
        section_defaults(args.draws)
    if "ranges" in only:
        section_ranges(args.draws)
    if "select" in only:
        section_select(args.select_draws)
    if "boot" in only:
        section_boot(args.boot_cases, args.n_boot)
    print(f"Total {time.perf_counter() - t0:.0f} s.")


if __name__ == "__main__":
    main()
