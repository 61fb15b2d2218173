"""Tracking benchmark: synthetic beamformed IQ to velocity to G0 and tau (markdown).

    python benchmarks/tracking.py > docs/benchmarks/tracking.md
    python benchmarks/tracking.py --draws 3 --prior-draws 20   # a quick look

Synthetic IQ (:func:`tpm_torch.iqsim.simulate_iq`) of the paper-grid Kelvin-Voigt medium (G0 2 kPa,
tau 0.5 ms, 3D push of axial std 5 mm at 20 mm depth, lines 0.25-30 mm, frames every 0.1 ms to
15 ms), 8 um peak displacement, 20 scatterers per resolution cell, 60 % bandwidth, 7.6 MHz, echo SNR
40 and 20 dB. Sections: the tracked velocity against the truth (the strip mean of the field's frame
differences); the centre-frequency downshift; TPM fits of the tracked velocity (3D model, push told);
the learned prior on tracked data; the tracking time.
"""

from __future__ import annotations

import argparse
import math
import resource
import time
import warnings

import numpy as np
import torch
from machine import machine_line

import tpm_torch as tpm
from tpm_torch.iqsim import simulate_iq
from tpm_torch.prior import LearnedPrior
from tpm_torch.tracking import IQData, track

TRUTH = {"G0": 2000.0, "tau": 5e-4}
SIGMA_Z = 5e-3


def paper() -> tpm.Acquisition:
    return tpm.Acquisition.paper(push_sigma_z=SIGMA_Z)


def score(out, truth) -> tuple[float, float, float]:
    """(correlation with the truth over the whole field, amplitude: the least-squares slope of the
    tracked on the true velocity, the same over the lines from 2 mm)."""
    vt = truth.velocity(tuple(out.meta["tracking"]["strip"]), out.t)
    corr = float(np.corrcoef(out.v.ravel(), vt.ravel())[0, 1])
    amp = float((out.v * vt).sum() / (vt * vt).sum())
    far = out.x >= 2e-3
    amp_far = float((out.v[far] * vt[far]).sum() / (vt[far] * vt[far]).sum())
    return corr, amp, amp_far


def section_velocity(draws: int) -> None:
    print("## Tracked velocity against the truth (paper grid, 120 lines)\n")
    print(
        "Correlation with the true velocity over the whole field (lines x samples) and the amplitude "
        "(least-squares slope of tracked on true: over all lines, and over the lines from 2 mm, away from "
        f"the push, where the beam's width and the low-pass do not cut the push's fastest motion), mean over "
        f"{draws} draws of speckle and noise. Raw: no low-pass; LP: the default zero-phase 1 kHz low-pass; drift "
        "removal on in both.\n"
    )
    print(
        "| echo SNR | estimator | reference | correlation raw | amplitude raw (from 2 mm) | correlation LP | "
        "amplitude LP (from 2 mm) |"
    )
    print("|---|---|---|---|---|---|---|")
    for snr in (None, 40.0, 20.0):
        rows: dict = {}
        for d in range(draws):
            data, truth = simulate_iq("kv", TRUTH, paper(), snr_db=snr, seed=100 + d)
            for est, ref in (("loupas", "fixed"), ("kasai", "fixed"), ("kasai", "progressive")):
                for lp in (None, 1000.0):
                    rows.setdefault((est, ref, lp), []).append(
                        score(track(data, estimator=est, reference=ref, lowpass=lp), truth)
                    )
        for est, ref in (("loupas", "fixed"), ("kasai", "fixed"), ("kasai", "progressive")):
            raw = np.mean(rows[(est, ref, None)], 0)
            lp = np.mean(rows[(est, ref, 1000.0)], 0)
            label = "noise-free" if snr is None else f"{snr:g} dB"
            print(
                f"| {label} | {est} | {ref} | {raw[0]:.3f} | {raw[1]:.3f} ({raw[2]:.3f}) | {lp[0]:.3f} | "
                f"{lp[1]:.3f} ({lp[2]:.3f}) |",
                flush=True,
            )
    print()


def section_downshift() -> None:
    print("## Centre-frequency downshift (noise-free, 10 % below f0)\n")
    print(
        "Amplitude over the lines from 2 mm, no low-pass, the same speckle; the last column divides by the "
        "estimator's own amplitude without the downshift (the bias the downshift adds).\n"
    )
    print("| downshift | Kasai amplitude | Loupas amplitude | Kasai / unshifted | Loupas / unshifted |")
    print("|---|---|---|---|---|")
    base = None
    for shift in (0.0, 0.10):
        data, truth = simulate_iq("kv", TRUTH, paper(), downshift=shift, seed=7)
        k = score(track(data, estimator="kasai", lowpass=None), truth)[2]
        lo = score(track(data, estimator="loupas", lowpass=None), truth)[2]
        base = base or (k, lo)
        print(f"| {100 * shift:.0f} % | {k:.3f} | {lo:.3f} | {k / base[0]:.3f} | {lo / base[1]:.3f} |", flush=True)
    print()


def section_fits(draws: int) -> None:
    print("## IQ to G0 and tau: TPM fits of the tracked velocity (3D model, push told)\n")
    print(
        f"{draws} draws of speckle and noise per SNR; default tracking (fixed-reference Loupas, 1.6 mm strip "
        "at the focus, 1 kHz low-pass) and default fit. over 3 sd: fits flagged converged without a "
        "poor-fit note whose error exceeds 3 reported std in a parameter.\n"
    )
    print(
        "| echo SNR | mean abs G0 err | mean abs tau err | max abs G0 err | max abs tau err | converged | "
        "poor | over 3 sd |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for snr in (40.0, 20.0):
        errs, conv, poor, over = [], 0, 0, 0
        for d in range(draws):
            data, _ = simulate_iq("kv", TRUTH, paper(), snr_db=snr, seed=200 + d)
            v = track(data)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = tpm.fit(v, "kv", dims=3, push_sigma_z=SIGMA_Z)
            e = [100 * (r.params[n] / TRUTH[n] - 1) for n in TRUTH]
            errs.append(e)
            conv += bool(r.success)
            poor += bool(r.quality["poor"])
            z = max(abs(r.params[n] - TRUTH[n]) / r.std[n] if r.std.get(n) else math.inf for n in TRUTH)
            over += bool(z > 3 and r.success and not r.quality["poor"])
        a = np.abs(np.array(errs))
        print(
            f"| {snr:g} dB | {a[:, 0].mean():.1f} % | {a[:, 1].mean():.1f} % | {a[:, 0].max():.1f} % | "
            f"{a[:, 1].max():.1f} % | {conv}/{draws} | {poor}/{draws} | {over} |",
            flush=True,
        )
    print()


def section_prior(draws: int) -> None:
    print("## The learned prior on tracked data\n")
    rng = np.random.default_rng(3)
    prior = LearnedPrior.load("kv")
    rows: dict[float, dict] = {}
    for d in range(draws):
        g0 = float(np.exp(rng.uniform(np.log(1000.0), np.log(8000.0))))
        tau = float(np.exp(rng.uniform(np.log(1e-4), np.log(1e-3))))
        snr = float(rng.choice([40.0, 30.0, 20.0]))
        acq = tpm.Acquisition.from_grid(0.5e-3, 0.5e-3, 60, 0.0, 1e-4, 150, push_sigma_z=SIGMA_Z)
        data, _ = simulate_iq("kv", {"G0": g0, "tau": tau}, acq, snr_db=snr, seed=300 + d)
        v = track(data)
        a = v.acquisition(push_sigma_z=SIGMA_Z)
        row = rows.setdefault(snr, {"n": 0, "valid": 0, "inside": [], "err": [], "inside0": [], "err0": []})
        row["n"] += 1
        plain = prior.predict(v.v, a, warn=False)
        est = prior.predict(v.v, a, warn=False, tracked=True)
        if bool(est.valid[0]):
            row["valid"] += 1
            for n, truth in (("G0", g0), ("tau", tau)):
                for e, inside, err in ((est, "inside", "err"), (plain, "inside0", "err0")):
                    lo, hi = float(e.params[n][0] - e.std[n][0]), float(e.params[n][0] + e.std[n][0])
                    row[inside].append(lo <= truth <= hi)
                    row[err].append(abs(float(e.params[n][0]) / truth - 1))
    print(
        f"{draws} draws of media (G0 1-8 kPa, tau 0.1-1 ms, log-uniform) and echo SNR (40, 30, 20 dB), 60 lines of "
        "0.5 mm, 15 ms, default tracking; coverage: the share of the valid estimates' parameters whose one-sigma "
        "interval (estimate +- std) holds the truth (a calibrated sigma: 68 %). Tracked calibration: "
        "`predict(..., tracked=True)` (what `tpm predict` and the fit's start use on a tracked file), calibrated "
        "on other draws (training/calibrate_tracked.py: other seeds, grids, centre frequencies, amplitudes, push "
        "lengths and echo SNR 15-45 dB); eq. 24 calibration: the same network as for untracked data.\n"
    )
    print(
        "| echo SNR | draws | flagged valid | coverage, tracked calibration | coverage, eq. 24 calibration | "
        "median abs error, tracked | median abs error, eq. 24 |"
    )
    print("|---|---|---|---|---|---|---|")
    total = {"n": 0, "valid": 0, "inside": [], "err": [], "inside0": [], "err0": []}

    def pct(x, f):
        return f"{100 * f(x):.{0 if f is np.mean else 1}f} %" if x else "-"

    for snr in sorted(rows, reverse=True) + ["all"]:
        r = total if snr == "all" else rows[snr]
        if snr != "all":
            for k in total:
                total[k] = total[k] + r[k]
        label = snr if snr == "all" else f"{snr:g} dB"
        print(
            f"| {label} | {r['n']} | {r['valid']} | {pct(r['inside'], np.mean)} | {pct(r['inside0'], np.mean)} | "
            f"{pct(r['err'], np.median)} | {pct(r['err0'], np.median)} |"
        )
    print()


def section_speed() -> None:
    print("## Tracking time (128 lines x 256 depth samples x 150 frames, float32)\n")
    gen = torch.Generator().manual_seed(0)
    shape = (150, 256, 128)
    iq = torch.complex(torch.randn(shape, generator=gen), torch.randn(shape, generator=gen))
    z = 18e-3 + np.arange(256) * 0.05e-3
    x = np.arange(128) * 0.25e-3 + 0.25e-3
    t = np.concatenate([-1e-4 * np.arange(3, 0, -1), 4e-4 + 1e-4 * np.arange(147)])
    data = IQData(iq, z, x, t, 7.6e6, 1540.0, focus=24e-3, push_duration=4e-4)
    print("| estimator | reference | median of 7 (s) | min (s) |")
    print("|---|---|---|---|")
    for est, ref in (("loupas", "fixed"), ("kasai", "fixed"), ("kasai", "progressive")):
        track(data, estimator=est, reference=ref)
        times = []
        for _ in range(7):
            t0 = time.perf_counter()
            track(data, estimator=est, reference=ref)
            times.append(time.perf_counter() - t0)
        print(f"| {est} | {ref} | {np.median(times):.4f} | {min(times):.4f} |", flush=True)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nPeak resident memory of this process so far: {peak:.0f} MiB. GPU: not measured (no device lent).\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--prior-draws", type=int, default=100)
    ap.add_argument("--only", nargs="+", choices=("velocity", "downshift", "fits", "prior", "speed"))
    args = ap.parse_args()
    torch.set_num_threads(2)
    only = set(args.only or ("velocity", "downshift", "fits", "prior", "speed"))
    print("# Tracking: beamformed IQ to velocity to G0 and tau\n")
    print(machine_line() + "\n")
    t0 = time.perf_counter()
    if "speed" in only:
        section_speed()
    if "velocity" in only:
        section_velocity(max(1, args.draws // 3))
    if "downshift" in only:
        section_downshift()
    if "fits" in only:
        section_fits(args.draws)
    if "prior" in only:
        section_prior(args.prior_draws)
    print(f"_(total {time.perf_counter() - t0:.0f} s)_")


if __name__ == "__main__":
    main()
