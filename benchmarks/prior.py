"""Learned prior evaluation (markdown tables): accuracy, calibration, validity, refinement, speed.

    python benchmarks/prior.py [--model kv] [--cases 400] [--fit-cases 60] [--refine 200]

Held-out cases drawn like real acquisitions: three protocols (the paper's grid, the paper's ex vivo
window, the in vivo window) with finite pushes (axial std 2-10 mm, log-uniform), eq. 24 noise 0.30 /
0.007, G0 1-10 kPa and tau 0.1-1.2 ms (log-uniform) for Kelvin-Voigt (spring-pot: G0 1-10 kPa, alpha
0.1-0.8; Maxwell: G0 1-10 kPa, tau 1-10 ms log-uniform; Zener: G0 1-10 kPa, Ginf 0.3-0.9 G0, beta
200-2000 1/s log-uniform); plus fresh draws from the training protocol itself. For each: the prior
alone with the axial push length told and unknown (median / p90 relative error, 1-, 2- and 3-sigma
coverage in the prior's box space, the mean signed error (truth - estimate) in sigmas, which tells a
bias from a too-narrow spread, how many estimates are flagged valid, and how many valid ones lie
within 3 sigmas), beside the scatter of the full 3D TPM fit on the same cases. Then refinement from
the prior against the grid start, out-of-domain inputs, and inference throughput.
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np
import torch
from machine import machine_line

from tpm_torch import Acquisition, SWEData, add_noise, fit_batch, simulate
from tpm_torch.fitting.starts import grid_u
from tpm_torch.prior import LearnedPrior, to_box
from tpm_torch.protocol import Protocol
from tpm_torch.rheology import get_model

#: name -> (acquisition grid (x0, dx, nx, t0, dt, nt), f_range, k_range)
PROTOCOLS = {
    "paper grid": ((0.25e-3, 0.25e-3, 120, 0.0, 0.1e-3, 150), (100.0, 500.0), (500.0, 1500.0)),
    "ex vivo window": ((4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40), (20.0, 200.0), (100.0, 1200.0)),
    "in vivo window": ((5e-3, 0.2e-3, 51, 0.0, 0.1e-3, 201), (60.0, 170.0), (300.0, 800.0)),
}


def draw_truth(model: str, n: int, rng) -> dict[str, np.ndarray]:
    g0 = np.exp(rng.uniform(np.log(1000), np.log(10000), n))
    if model == "kv":
        return {"G0": g0, "tau": np.exp(rng.uniform(np.log(0.1e-3), np.log(1.2e-3), n))}
    if model == "maxwell":  # relaxation times whose viscosity the 20-1500 Hz bands of the protocols see
        return {"G0": g0, "tau": np.exp(rng.uniform(np.log(1e-3), np.log(10e-3), n))}
    if model == "zener":  # relaxed modulus 30-90 % of G0, relaxation rates inside the bands (30-300 Hz)
        return {
            "G0": g0,
            "Ginf": g0 * rng.uniform(0.3, 0.9, n),
            "beta": np.exp(rng.uniform(np.log(200.0), np.log(2000.0), n)),
        }
    if model == "fkv":  # relaxation times like the Kelvin-Voigt draws, orders 0.3-0.9
        return {
            "G0": g0,
            "tau": np.exp(rng.uniform(np.log(0.1e-3), np.log(1.2e-3), n)),
            "alpha": rng.uniform(0.3, 0.9, n),
        }
    if model != "springpot":
        raise SystemExit(f"benchmarks/prior.py has no test distribution for model {model!r}")
    return {"G0": g0, "alpha": rng.uniform(0.1, 0.8, n)}


def simulate_cases(model, grid, n, seed):
    """n noisy acquisitions on one grid, each with its own axial push std (2-10 mm)."""
    rng = np.random.default_rng(seed)
    truth = draw_truth(model, n, rng)
    sz = np.exp(rng.uniform(np.log(2e-3), np.log(10e-3), n))
    vs, acqs = [], []
    for i in range(n):
        acq = Acquisition.from_grid(*grid, push_sigma_z=float(sz[i]), max_wave_speed=6.0)
        p = {k: torch.tensor([v[i]], dtype=torch.float64) for k, v in truth.items()}
        v = simulate(model, p, acq, dims=3)
        v = add_noise(v, 0.30, 0.007, generator=torch.Generator().manual_seed(seed * 1000 + i))
        vs.append(v[0])
        acqs.append(acq)
    return truth, sz, vs, acqs


def prior_metrics(prior, truth, vs, acqs, known: bool):
    est, usig, umean, valid = {n: [] for n in prior.names}, [], [], []
    for v, a in zip(vs, acqs):
        e = prior.predict(v, a, push_sigma_z_known=known, warn=False)
        for n in prior.names:
            est[n].append(float(e.params[n][0]))
        usig.append(e.u_sigma[0])
        umean.append(e.u_mean[0])
        valid.append(bool(e.valid[0]))
    usig, umean, valid = torch.stack(usig), torch.stack(umean), np.array(valid)
    ut = to_box({n: torch.as_tensor(truth[n]) for n in prior.names}, prior.prior, prior.names)
    z = ((ut - umean) / usig).numpy()  # signed: (truth - estimate) / sigma in the box space
    err = {n: np.abs(np.array(est[n]) / truth[n] - 1) for n in prior.names}
    return err, z, valid


def fit_scatter(model, truth, vs, acqs):
    """3D TPM fits with the true axial push std, the fit's defaults (automatic ranges), grid start."""
    errs = {n: np.zeros(len(vs)) for n in truth}
    for i, (v, a) in enumerate(zip(vs, acqs)):  # the first len(vs) cases
        d = SWEData(v.numpy(), a.x_array(), a.t_array())
        r = fit_batch(d, model, dims=3, push_sigma_z=a.push_sigma_z, init="grid", uncertainty="none")[0]
        for n in truth:
            errs[n][i] = abs(r.params[n] / truth[n][i] - 1)
    return errs


def pct(a, q):
    return f"{100 * np.quantile(a, q):.1f}"


def table_rows(label, names, err, z, valid, fit_err=None):
    cells = [label]
    cells.append(" / ".join(f"{pct(err[n], 0.5)}" for n in names) + " %")
    cells.append(" / ".join(f"{pct(err[n], 0.9)}" for n in names) + " %")
    az = np.abs(z)
    for j in range(len(names)):
        cells.append(" / ".join(f"{100 * np.mean(az[:, j] <= k):.0f}" for k in (1, 2, 3)) + " %")
    cells.append(" / ".join(f"{np.mean(z[:, j]):+.2f}" for j in range(len(names))))
    within = np.all(az[valid] <= 3, axis=1).mean() if valid.any() else float("nan")
    cells.append(f"{valid.sum()}/{valid.size}")
    cells.append(f"{100 * within:.1f} %")
    if fit_err is not None:
        cells.append(" / ".join(f"{pct(fit_err[n], 0.5)}" for n in names) + " %")
        cells.append(" / ".join(f"{pct(fit_err[n], 0.9)}" for n in names) + " %")
    else:
        cells += ["", ""]
    return "| " + " | ".join(cells) + " |"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="kv")
    ap.add_argument("--cases", type=int, default=400, help="held-out cases per protocol for the prior")
    ap.add_argument("--fit-cases", type=int, default=60, help="of those, how many the 3D TPM fit also runs on")
    ap.add_argument("--refine", type=int, default=200)
    ap.add_argument("--no-fits", action="store_true", help="skip the 3D TPM fits beside the prior")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    prior = LearnedPrior.load(args.model)
    names = prior.names
    cfg = prior.config
    print(machine_line() + "\n")
    members = cfg["architecture"].get("members", 1)
    seeds = cfg["metrics"].get("member_seeds")
    net = f"an ensemble of {members} networks (seeds {seeds})" if members > 1 else "one network"
    ds = cfg["dataset"]
    print(
        f"Learned prior {args.model!r}: {net} trained on {ds['n']} samples (seed {ds['seed']}), "
        f"calibration: {cfg['calibration']['method']} (scales {np.round(cfg['calibration']['sigma_scale'], 3)}).\n"
    )
    head = (
        "| cases | median abs error " + "/".join(names) + " | p90 " + "/".join(names)
        + "".join(f" | coverage 1/2/3 sigma {n}" for n in names)
        + " | mean signed error in sigmas " + "/".join(names)
        + " | flagged valid | valid within 3 sigma | 3D TPM fit median " + "/".join(names)
        + " | 3D TPM fit p90 " + "/".join(names) + " |"
    )  # fmt: skip
    n_fit = min(args.fit_cases, args.cases)
    print("## Prior alone on held-out cases (noise 0.30 / 0.007, finite push 2-10 mm)\n")
    half = 100 * np.sqrt(0.68 * 0.32 / args.cases)
    beside = (
        "The 3D TPM fit was not run (--no-fits)."
        if args.no_fits
        else f"Beside it, the 3D TPM fit of the first {n_fit} of these cases with the true axial push length "
        "and the fit's defaults (automatic ranges, no window, automatic smoothing; grid start)."
    )
    print(
        f"{args.cases} cases per protocol (a 68 % coverage is measured to +-{half:.1f} points, one binomial "
        f"standard deviation). {beside} The mean signed "
        "error is (truth - estimate) / sigma in the box space: near 0 for an unbiased estimate, and a "
        "coverage below 68 % with a mean far from 0 is a bias rather than a too-narrow spread.\n"
    )
    print(head)
    print("|" + "---|" * (8 + len(names)))
    all_z, all_valid = [], []
    for i, (label, (grid, _fr, _kr)) in enumerate(PROTOCOLS.items()):
        truth, _, vs, acqs = simulate_cases(args.model, grid, args.cases, 100 + i)
        fit_err = None if args.no_fits else fit_scatter(args.model, truth, vs[:n_fit], acqs[:n_fit])
        for known in (True, False):
            err, z, valid = prior_metrics(prior, truth, vs, acqs, known)
            all_z.append(z)
            all_valid.append(valid)
            tag = f"{label}, push length {'told' if known else 'unknown'}"
            print(table_rows(tag, names, err, z, valid, fit_err if known else None))
    # fresh draws from the training protocol (another seed than any training group)
    proto = Protocol.from_dict(cfg["protocol"])
    from tpm_torch.datasets import draw_group

    errs, zs, vals = {n: [] for n in names}, [], []
    for g in range(args.cases // 4 + 1):
        grp = draw_group(args.model, 987654, g, 4, proto, prior.grid, keep_xt=True)
        e = prior.predict(torch.as_tensor(grp.xt), grp.acquisition, warn=False)
        truth = grp.params
        for n in names:
            errs[n].append(np.abs(e.params[n].numpy() / truth[n] - 1))
        ut = to_box({n: torch.as_tensor(truth[n]) for n in names}, prior.prior, names)
        zs.append(((ut - e.u_mean) / e.u_sigma).numpy())
        vals.append(e.valid.numpy())
    err = {n: np.concatenate(v) for n, v in errs.items()}
    print(table_rows("training protocol, fresh seed (noise 0-0.4 / 0-0.012)", names, err, np.concatenate(zs),
                     np.concatenate(vals)))  # fmt: skip
    z_all, v_all = np.concatenate(all_z), np.concatenate(all_valid)
    print(
        f"\nOver the three protocols: {v_all.sum()}/{v_all.size} estimates flagged valid, "
        f"{100 * np.all(np.abs(z_all[v_all]) <= 3, axis=1).mean():.1f} % of them within 3 sigmas of the truth "
        f"({'both parameters' if len(names) == 2 else f'all {len(names)} parameters'}).\n"
    )

    # out of the domain: each flagged with its reason
    print("## Inputs outside the training domain\n")
    odd = {
        "dx 1.2 mm (coarse grid)": Acquisition.from_grid(1.2e-3, 1.2e-3, 20, 0.0, 0.1e-3, 150),
        "window from 8 ms": Acquisition.from_grid(1e-3, 0.25e-3, 60, 8e-3, 0.1e-3, 100),
        "8 x 150 samples": Acquisition.from_grid(1e-3, 0.25e-3, 8, 0.0, 0.1e-3, 150),
        "axial std 40 mm": Acquisition.paper(push_sigma_z=40e-3),
    }
    for label, a in odd.items():
        v = simulate(args.model, {n: torch.tensor([float(np.sqrt(b[0] * b[1]))]) for n, b in prior.prior.items()}, a,
                     dims=3 if a.push_sigma_z else 2)  # fmt: skip
        e = prior.predict(v, a, warn=False)
        print(f"- {label}: valid {bool(e.valid[0])}; reason: {'; '.join(e.reasons[0])}")

    # refinement from the prior against the grid start, paper grid, noisy, finite push unknown to the fit
    n = args.refine
    grid, fr, kr = PROTOCOLS["paper grid"]
    rng = np.random.default_rng(5)
    truth = draw_truth(args.model, n, rng)
    acq = Acquisition.from_grid(*grid)
    v = simulate(args.model, {k: torch.tensor(x) for k, x in truth.items()}, acq)
    v = add_noise(v, 0.30, 0.007, generator=torch.Generator().manual_seed(6))
    data = SWEData(v.numpy(), acq.x_array(), acq.t_array())
    res = {}
    for how in ("grid", "learned"):
        t0 = time.perf_counter()
        rs = fit_batch(data, args.model, fr, kr, init=how, uncertainty="none")
        res[how] = (rs, time.perf_counter() - t0)
    n_grid = grid_u(get_model(args.model))[0].shape[0]
    fg = np.array([r.fun for r in res["grid"][0]])
    fl = np.array([r.fun for r in res["learned"][0]])
    evals_g = np.array([r.nfev for r in res["grid"][0]]) + n_grid
    evals_l = np.array([r.nfev for r in res["learned"][0]])
    ok = fl <= fg * 1.001 + 1e-12
    print(f"\n## Refinement from the prior vs the grid start ({n} noisy paper-grid fits, 2D data)\n")
    print("| start | median objective | median evaluations (grid points included) | time per fit (batched) |")
    print("|---|---|---|---|")
    for how, f, e in (("grid", fg, evals_g), ("learned", fl, evals_l)):
        print(f"| {how} | {np.median(f):.4f} | {np.median(e):.0f} | {res[how][1] / n * 1e3:.0f} ms |")
    print(
        f"\nLearned start no higher than the grid start's objective (+0.1 %) in {ok.sum()}/{n} "
        f"({100 * ok.mean():.1f} %); {np.median(evals_g) / np.median(evals_l):.1f}x fewer evaluations (median)."
    )

    # throughput: predict on a batch of paper-grid acquisitions, peak extraction included
    b = 2048
    g0 = torch.tensor(np.exp(np.random.default_rng(9).uniform(np.log(1000), np.log(10000), b)), dtype=torch.float32)
    other = {
        "kv": {"tau": torch.full((b,), 4e-4)},
        "maxwell": {"tau": torch.full((b,), 3e-3)},
        "zener": {"Ginf": 0.5 * g0, "beta": torch.full((b,), 600.0)},
        "fkv": {"tau": torch.full((b,), 4e-4), "alpha": torch.full((b,), 0.6)},
    }.get(args.model, {"alpha": torch.full((b,), 0.4)})
    vb = simulate(args.model, {"G0": g0, **other}, acq)
    prior.predict(vb[:64], acq, warn=False)
    times = []
    for _ in range(5):  # the fastest of five runs: the least disturbed by other work on the machine
        t0 = time.perf_counter()
        prior.predict(vb, acq, warn=False)
        times.append(time.perf_counter() - t0)
    print(
        f"\nInference: {b / min(times):.0f} acquisitions/s for a batch of {b} paper-grid acquisitions (x-t data in, "
        f"peak extraction and the network included, {torch.get_num_threads()} threads, fastest of 5 runs; median "
        f"{b / np.median(times):.0f}/s; target >= 5000)."
    )


if __name__ == "__main__":
    main()
