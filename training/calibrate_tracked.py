"""Calibrate a learned prior's sigma on tracked velocity: ``python -m training.calibrate_tracked``.

The prior is trained on eq. 24 noise; a tracker's velocity carries other errors (the beam's and
the strip's smoothing, the low-pass, the frame-difference noise of the displacement). This script
draws synthetic IQ (:func:`tpm_torch.iqsim.simulate_iq`) of random media, grids, echo SNR,
centre frequencies, amplitudes and push lengths, tracks it with the default tracker, runs the
prior and fits, per parameter and in the box space, a linear model of the tracker's bias and a
log-linear model of the sigma on tracked data

    estimate_tracked = estimate - mean_coef . covariates      (median regression)
    sigma_tracked = sigma_net * exp(coef . covariates)         (maximum likelihood of the residuals)

(sigma_net: the network's own sigma, before any calibration; the covariates of
:func:`tpm_torch.prior.tracked_covariates`: the frame interval, the record's lateral length and
duration, the axial push length and the network's estimate), then one factor so that one sigma
covers 68.3 % of the residuals. The result goes into
the checkpoint JSON's ``calibration.tracked``; :meth:`tpm_torch.prior.LearnedPrior.predict` uses
it for data marked as tracked.

    python -m training.calibrate_tracked --model kv --draws 200 --cache runs/tracked_kv_0.npz
    python -m training.calibrate_tracked --model kv --draws 200 --start 200 --cache runs/tracked_kv_1.npz
    python -m training.calibrate_tracked --cache runs/tracked_kv_0.npz runs/tracked_kv_1.npz --write

The shipped ``kv`` calibration comes from ``training/calibration/tracked_kv.npz`` (draws 0-399):
``python -m training.calibrate_tracked --cache training/calibration/tracked_kv.npz --write``.
The draws are cached (``--cache``: read when present, else written), so ``--write`` can be rerun
without tracking again; several caches are read together.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch

import tpm_torch as tpm
from tpm_torch.iqsim import simulate_iq
from tpm_torch.prior import TRACKED_COVARIATES, LearnedPrior, to_box, tracked_covariates
from tpm_torch.protocol import descriptors
from tpm_torch.tracking import TrackOptions, track

#: the draws' domain (SI); seeds start at SEED0, away from the benchmarks' seeds
MEDIA = {"G0": (800.0, 10000.0), "tau": (8e-5, 1.2e-3)}
SNR_DB = (15.0, 45.0)
SEED0 = 50_000
#: the echo-SNR bands whose coverage the fit balances
BANDS = ((15.0, 25.0), (25.0, 35.0), (35.0, 45.0))
TARGET = 0.683
#: the tracker's settings the calibration holds for (the defaults; a file tracked otherwise is warned about)
TRACKING_KEYS = ("estimator", "reference", "kernel_wavelengths", "strip_width", "drift", "lowpass", "lowpass_order")


def design(i: int) -> dict:
    """Draw ``i``'s medium, grid, push, echo SNR, centre frequency and amplitude (SI)."""
    rng = np.random.default_rng(SEED0 + i)
    params = {n: float(np.exp(rng.uniform(*np.log(lim)))) for n, lim in MEDIA.items()}
    dx = float(rng.choice([0.3e-3, 0.4e-3, 0.5e-3, 0.6e-3]))
    nx = int(round(float(rng.uniform(18e-3, 32e-3)) / dx))
    dt = float(rng.choice([1e-4, 1.25e-4, 1.6e-4, 2e-4]))
    nt = int(round(float(rng.uniform(12e-3, 18e-3)) / dt))
    sigma_z = float(np.exp(rng.uniform(np.log(3e-3), np.log(8e-3))))
    snr = float(rng.uniform(*SNR_DB))
    f0 = float(rng.uniform(5e6, 9e6))
    amp = float(rng.uniform(4e-6, 12e-6))
    acq = tpm.Acquisition.from_grid(dx, dx, nx, 0.0, dt, nt, push_sigma_z=sigma_z)
    return {"params": params, "acquisition": acq, "snr": snr, "f0": f0, "amp": amp, "sigma_z": sigma_z}


def draw(model: str, prior: LearnedPrior, i: int) -> dict:
    """One tracked acquisition of draw ``i`` and the prior's raw output on it."""
    if model != "kv":
        raise ValueError(f"tracked calibration draws Kelvin-Voigt media; got model {model!r}")
    d = design(i)
    data, _ = simulate_iq(
        model, d["params"], d["acquisition"], f0=d["f0"], snr_db=d["snr"], peak_displacement=d["amp"], seed=SEED0 + i
    )
    v = track(data)
    est = prior.predict(v.v, v.acquisition(push_sigma_z=d["sigma_z"]), warn=False)
    truth = to_box(
        {n: torch.tensor([p], dtype=torch.float64) for n, p in d["params"].items()}, prior.prior, prior.names
    )
    # the network's own sigma: undo the validation split's scale
    raw = est.u_sigma[0] / prior.sigma_scale
    return {
        "index": i,
        "u_mean": est.u_mean[0].numpy(),
        "sigma": raw.numpy(),
        "truth": truth[0].numpy(),
        "valid": bool(est.valid[0]),
        "snr": d["snr"],
    }


def covariates(rows: dict) -> np.ndarray:
    """[N, P, C] covariates of the cached draws (their acquisitions rebuilt from the seeds)."""
    out = []
    for n, i in enumerate(rows["index"]):
        d = design(int(i))
        desc = torch.as_tensor(descriptors(d["acquisition"]))[None]
        out.append(tracked_covariates(desc, torch.as_tensor(rows["u_mean"][n : n + 1]))[0].numpy())
    return np.stack(out)


def fit_bias(err: np.ndarray, sigma: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Coefficients of the bias err ~ cov . b: a median regression of err / sigma (iteratively
    reweighted least squares), so that the failures of the hardest draws do not set it."""
    w = 1.0 / sigma
    b = np.zeros(cov.shape[1])
    for _ in range(100):
        r = np.abs(err - cov @ b) * w
        ww = w / np.maximum(r, 1e-3)
        a = cov * ww[:, None]
        b_new = np.linalg.solve(cov.T @ a + 1e-9 * np.eye(cov.shape[1]), a.T @ err)
        if np.max(np.abs(b_new - b)) < 1e-10:
            return b_new
        b = b_new
    return b


def fit_log_linear(err: np.ndarray, sigma: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Coefficients of log(s / sigma) = cov . coef maximising the Gaussian likelihood of ``err``,
    then shifted so that one s covers 68.3 % of the errors."""
    from scipy.optimize import minimize

    z2 = (err / sigma) ** 2

    def nll(c):
        ls = cov @ c
        w = z2 * np.exp(-2 * ls)
        return float(np.sum(ls + 0.5 * w)), cov.T @ (1 - w)

    coef = minimize(nll, np.zeros(cov.shape[1]), jac=True, method="BFGS").x
    ratio = np.abs(err) / (sigma * np.exp(cov @ coef))
    coef[0] += math.log(float(np.quantile(ratio, TARGET)))  # covariate 0 is the constant
    return coef


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="kv")
    ap.add_argument("--checkpoint", default=None, help="checkpoint stem (default: the model's shipped one)")
    ap.add_argument("--draws", type=int, default=200)
    ap.add_argument("--start", type=int, default=0, help="first draw index (to split the work)")
    ap.add_argument("--cache", nargs="+", default=None, help=".npz of the draws: read when present, else written")
    ap.add_argument("--write", action="store_true", help="write calibration.tracked into the checkpoint JSON")
    args = ap.parse_args(argv)

    stem = Path(args.checkpoint) if args.checkpoint else LearnedPrior.find(args.model)
    prior = LearnedPrior.load(str(stem))
    caches = [Path(c) for c in args.cache or []]
    if caches and all(c.exists() for c in caches):
        parts = [dict(np.load(c)) for c in caches]
        rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    else:
        t0 = time.perf_counter()
        out = [draw(args.model, prior, i) for i in range(args.start, args.start + args.draws)]
        rows = {k: np.stack([np.asarray(o[k]) for o in out]) for k in out[0]}
        print(f"{args.draws} draws in {time.perf_counter() - t0:.0f} s")
        if len(caches) == 1:
            caches[0].parent.mkdir(parents=True, exist_ok=True)
            np.savez(caches[0], **rows)
    keep = rows["valid"].astype(bool)
    err = (rows["u_mean"] - rows["truth"])[keep]
    sigma, snr = rows["sigma"][keep], rows["snr"][keep]
    cov = covariates({k: v[keep] for k, v in rows.items()})
    coefs, biases = [], []
    for j, n in enumerate(prior.names):
        bias = fit_bias(err[:, j], sigma[:, j], cov[:, j])
        res = err[:, j] - cov[:, j] @ bias
        coef = fit_log_linear(res, sigma[:, j], cov[:, j])
        biases.append(bias.tolist())
        coefs.append(coef.tolist())
        s = sigma[:, j] * np.exp(cov[:, j] @ coef)
        bands = []
        for lo, hi in BANDS:
            m = (snr >= lo) & (snr < hi)
            bands.append(f"{lo:g}-{hi:g} dB {100 * np.mean(np.abs(res[m]) <= s[m]):.0f} %")
        before = 100 * np.mean(np.abs(err[:, j]) <= sigma[:, j] * float(prior.sigma_scale[j]))
        print(
            f"{n}: bias {np.round(bias, 3).tolist()}, log-sigma {np.round(coef, 3).tolist()}; coverage {before:.0f} % "
            f"-> {', '.join(bands)}; median abs error {np.median(np.abs(err[:, j])):.3f} -> "
            f"{np.median(np.abs(res)):.3f}"
        )
    print(f"{int(keep.sum())} of {len(keep)} draws flagged valid")
    if args.write:
        path = Path(f"{stem}.json")
        config = json.loads(path.read_text())
        config.setdefault("calibration", {})["tracked"] = {
            "method": (
                "box space: estimate - mean_coef . covariates (median regression) and sigma = sigma_net * "
                "exp(coef . covariates) (maximum likelihood of the residuals, shifted so that one sigma covers "
                "68.3 %), on synthetic tracked IQ with the default tracking"
            ),
            "covariates": list(TRACKED_COVARIATES),
            "tracking": {k: getattr(TrackOptions(), k) for k in TRACKING_KEYS},
            "mean_coef": biases,
            "coef": coefs,
            "draws": int(len(keep)),
            "media": {n: list(lim) for n, lim in MEDIA.items()},
            "snr_db": list(SNR_DB),
            "tpm_torch": tpm.__version__,
        }
        path.write_text(json.dumps(config, indent=2) + "\n")
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
