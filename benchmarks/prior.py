"""Learned prior evaluation (markdown tables).

    python benchmarks/prior.py [--model kv] [--fits 40]

1. Prior-only error on fresh noisy synthetic data from the training protocol with another seed.
2. Prior-only error on another protocol: the paper's grid (0.25-30 mm, 0-15 ms), random parameters
   from the prior box and random eq. 24 noise.
3. Fits of the paper-grid data from learned vs grid init: final error, objective, iterations,
   wall time (single fits and one batched call).
4. Inference time.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch
from machine import machine_line

from tpm_torch import Acquisition, SWEData, add_noise, fit, fit_batch, simulate
from tpm_torch.datasets import PRIORS, draw_group, draw_parameters
from tpm_torch.prior import LearnedPrior


def _errors(est, truth, names):
    return {n: np.abs(np.asarray(est[n]) / np.asarray(truth[n]) - 1) for n in names}


def _row(label, err, names):
    cells = " | ".join(f"{100 * np.median(err[n]):.1f}% / {100 * np.quantile(err[n], 0.9):.1f}%" for n in names)
    return f"| {label} | {cells} |"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="kv")
    ap.add_argument("--fits", type=int, default=40)
    ap.add_argument("--groups", type=int, default=24)
    args = ap.parse_args()
    print(machine_line() + "\n")
    prior = LearnedPrior.load(args.model)
    names = prior.names
    cfg = prior.config
    print(
        f"Learned prior {args.model!r}: trained on {cfg['dataset']['n']} samples "
        f"(test median relative error {cfg['metrics']['test_median_rel_error']})\n"
    )

    # 1. fresh synthetic data, same protocol, other seed
    feats, desc, truth = [], [], {n: [] for n in names}
    for g in range(args.groups):
        grp = draw_group(args.model, 987654, g, 64)
        feats.append(torch.as_tensor(grp.features))
        from tpm_torch.features import acquisition_descriptors

        desc.append(torch.as_tensor(acquisition_descriptors(grp.acquisition))[None].expand(64, -1))
        for n in names:
            truth[n].append(grp.params[n])
    feats, desc = torch.cat(feats), torch.cat(desc)
    truth = {n: np.concatenate(v) for n, v in truth.items()}
    t0 = time.perf_counter()
    est, _ = prior.predict_features(feats, desc)
    t_inf = (time.perf_counter() - t0) / feats.shape[0]
    err_syn = _errors({n: est[n].numpy() for n in names}, truth, names)

    # 2. another protocol: the paper's grid
    acq = Acquisition.paper()
    rng = np.random.default_rng(4321)
    n_paper = 256
    p = draw_parameters(args.model, n_paper, rng)
    v = simulate(args.model, {k: torch.as_tensor(x) for k, x in p.items()}, acq)
    noise = np.stack([rng.uniform(0, 0.35, n_paper), rng.uniform(0, 0.01, n_paper)], -1)
    v = add_noise(
        v, torch.as_tensor(noise[:, 0]), torch.as_tensor(noise[:, 1]), generator=torch.Generator().manual_seed(5)
    )
    fr, kr = (100.0, 500.0), (500.0, 1500.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        est_p, valid = prior.predict(v, acq, fr, kr)
    err_paper = _errors({n: est_p[n].numpy() for n in names}, p, names)

    print("## Prior-only relative error (median / 90th percentile)\n")
    print("| data | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    print(_row(f"training protocol, fresh seed ({feats.shape[0]} samples, noisy and clean)", err_syn, names))
    print(_row(f"paper grid, f 100-500 Hz, k 500-1500 rad/m ({n_paper} samples)", err_paper, names))
    print(
        f"\n{int(valid.sum())}/{n_paper} paper-grid estimates inside the prior's domain; "
        f"inference {t_inf * 1e6:.1f} us per sample (batch {feats.shape[0]}, CPU).\n"
    )

    # 3. fits from learned vs grid init on paper-grid data
    n_fit = args.fits
    sel = np.arange(n_fit)
    datas = [SWEData(v[i].numpy(), acq.x_array(), acq.t_array()) for i in sel]
    rows = {}
    for how in ("grid", "learned"):
        times, its, funs, errs = [], [], [], {n: [] for n in names}
        for i, d in enumerate(datas):
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r = fit(d, args.model, fr, kr, init=how, uncertainty=False)
            times.append(time.perf_counter() - t0)
            its.append(r.nit)
            funs.append(r.fun)
            for n in names:
                errs[n].append(abs(r.params[n] / p[n][sel[i]] - 1))
        rows[how] = (np.array(times), np.array(its), np.array(funs), {n: np.array(e) for n, e in errs.items()})
    t_b = {}
    for how in ("grid", "learned"):
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            fit_batch(datas, args.model, fr, kr, init=how, uncertainty=False)
        t_b[how] = time.perf_counter() - t0
    g, lrn = rows["grid"], rows["learned"]
    worse = int(np.sum(lrn[2] > g[2] * (1 + 1e-3) + 1e-6))
    other_basin = int(np.sum(lrn[2] > g[2] * 1.01 + 1e-6))
    print(f"## Refinement from learned vs grid init ({n_fit} noisy paper-grid acquisitions)\n")
    print(
        "| init | median time per fit | total (single fits) | batched fit_batch total | median iterations | "
        "median objective | " + " | ".join(f"median {n} error" for n in names) + " |"
    )
    print("|---|---|---|---|---|---|" + "---|" * len(names))
    for how, (t, it, fu, er) in rows.items():
        cells = " | ".join(f"{100 * np.median(er[n]):.1f}%" for n in names)
        print(
            f"| {how} | {np.median(t):.2f} s | {t.sum():.1f} s | {t_b[how]:.1f} s | {np.median(it):.0f} | "
            f"{np.median(fu):.4f} | {cells} |"
        )
    print(
        f"\nLearned init: {np.median(g[0]) / np.median(lrn[0]):.2f}x faster per single fit "
        f"({g[0].sum() / lrn[0].sum():.2f}x in total, {t_b['grid'] / t_b['learned']:.2f}x batched); "
        f"final objective higher than from grid init by > 0.1 % in {worse}/{n_fit} fits, by > 1 % (another "
        f"basin) in {other_basin}/{n_fit}; "
        f"prior domain {PRIORS[args.model]}."
    )


if __name__ == "__main__":
    main()
