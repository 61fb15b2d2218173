"""The fit's default processing against the paper's raw processing on every protocol class (markdown).

    python benchmarks/defaults.py > docs/benchmarks/defaults.md
    python benchmarks/defaults.py --draws 4 --only exvivo tracker   # a quick look

Rows are protocol classes, each simulated with the 3D model (finite push, axial std 5 mm) but for the
last row (a line push), with fresh noise draws; columns are the ranges (the paper's hand-picked ones,
or automatic) crossed with the processing: the paper's raw peaks (``RAW_PROCESSING``), today's
default (``DEFAULT_PROCESSING``) and the previous default (Tukey window, one cell of smoothing).
Each cell is the mean absolute error in % over the draws with its standard error; ``crash`` counts
fits that raised. The verdict compares the default with raw on the same draws: it holds where the
default's mean absolute error is at most raw's plus 0.5 point or plus one standard error of the
paired difference, whichever is larger. ``over 3 sd`` counts default fits off by more than three
reported std (curvature) in a parameter that are flagged converged without a poor-fit warning.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings

import numpy as np
import torch
from machine import machine_line

import tpm_torch as tpm
from tpm_torch import Acquisition, SWEData, add_noise, simulate
from tpm_torch.fitting import DEFAULT_PROCESSING, RAW_PROCESSING

PREVIOUS = {"taper": "tukey", "peak_smoothing": 1.0}
PROCESSINGS = {"raw": RAW_PROCESSING, "default": DEFAULT_PROCESSING, "previous": PREVIOUS}
SIGMA_Z = 5e-3
WIDE, NARROW = ((100.0, 500.0), (500.0, 1500.0)), ((100.0, 200.0), (300.0, 800.0))
EX_VIVO = (4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40)
IN_VIVO_SMALL = (5e-3, 0.5e-3, 21, 0.0, 0.2e-3, 60)
IN_VIVO = (5e-3, 0.2e-3, 51, 0.0, 0.1e-3, 201)
KV = "kv"


def _paper() -> Acquisition:
    return Acquisition.paper(push_sigma_z=SIGMA_Z, max_wave_speed=10.0)


def _grid(g) -> Acquisition:
    return Acquisition.from_grid(*g, push_sigma_z=SIGMA_Z, max_wave_speed=10.0)


def rows() -> dict[str, dict]:
    """name -> row: acquisition, model and parameters, noise, replicates, fit dims, hand ranges."""
    out = {}
    for tau in (0.1, 0.3, 0.5, 0.7, 1.0):
        out[f"paper grid, tau {tau:g} ms, 2D fit"] = dict(
            acq=_paper(),
            model=KV,
            params={"G0": 2000.0, "tau": tau * 1e-3},
            dims=2,
            hand=WIDE if tau <= 0.5 else NARROW,
        )
    for tau in (0.3, 0.7):
        out[f"paper grid, tau {tau:g} ms, 3D fit"] = dict(
            acq=_paper(),
            model=KV,
            params={"G0": 2000.0, "tau": tau * 1e-3},
            dims=3,
            hand=WIDE if tau <= 0.5 else NARROW,
        )
    out["ex vivo 21 x 40, 3 replicates, joint 3D fit"] = dict(
        acq=_grid(EX_VIVO),
        model=KV,
        params={"G0": 2000.0, "tau": 0.5e-3},
        dims=3,
        replicates=3,
        hand=((20.0, 200.0), (100.0, 1200.0)),
    )
    for name, g in (("in vivo 21 x 60", IN_VIVO_SMALL), ("in vivo 51 x 201", IN_VIVO)):
        out[f"{name}, noise 0.30 / 0.02, 3D fit"] = dict(
            acq=_grid(g),
            model=KV,
            params={"G0": 2000.0, "tau": 0.5e-3},
            dims=3,
            noise=(0.30, 0.02),
            hand=((60.0, 170.0), (300.0, 800.0)),
        )
    out["spring-pot (alpha 0.4), 2D fit"] = dict(
        acq=_paper(), model="springpot", params={"G0": 2000.0, "alpha": 0.4}, dims=2, hand=WIDE
    )
    out["spring-pot (alpha 0.4), 3D fit"] = dict(
        acq=_paper(), model="springpot", params={"G0": 2000.0, "alpha": 0.4}, dims=3, hand=WIDE
    )
    zener = {"G0": 3000.0, "Ginf": 2000.0, "beta": 2000.0}
    out["Zener, 2D fit"] = dict(acq=_paper(), model="zener", params=zener, dims=2, hand=WIDE)
    out["Zener, 3D fit"] = dict(acq=_paper(), model="zener", params=zener, dims=3, hand=WIDE)
    out["Maxwell (tau 3 ms), 3D fit"] = dict(
        acq=_paper(), model="maxwell", params={"G0": 2000.0, "tau": 3e-3}, dims=3, hand=WIDE
    )
    out["fractional KV (tau 0.4 ms, alpha 0.6), 3D fit"] = dict(
        acq=_paper(), model="fkv", params={"G0": 2000.0, "tau": 4e-4, "alpha": 0.6}, dims=3, hand=WIDE
    )
    out["stiff, G0 10 kPa, tau 0.3 ms, 3D fit"] = dict(
        acq=_paper(), model=KV, params={"G0": 10000.0, "tau": 0.3e-3}, dims=3, hand=WIDE
    )
    out["tracker-like white noise (4.2 % of the peak), 3D fit"] = dict(
        acq=_paper(), model=KV, params={"G0": 2000.0, "tau": 0.5e-3}, dims=3, noise=(0.0, 0.042), hand=WIDE
    )
    out["line-push data (2D), tau 0.5 ms, 2D fit"] = dict(
        acq=_paper(), model=KV, params={"G0": 2000.0, "tau": 0.5e-3}, dims=2, data_dims=2, hand=WIDE
    )
    return out


def draws(row: dict, n: int, seed: int) -> list[list[SWEData]]:
    acq, reps = row["acq"], row.get("replicates", 1)
    p = {k: torch.full((n * reps,), v, dtype=torch.float64) for k, v in row["params"].items()}
    v = simulate(row["model"], p, acq, dims=row.get("data_dims", 3))
    v = add_noise(v, *row.get("noise", (0.30, 0.007)), generator=torch.Generator().manual_seed(seed))
    v = v.reshape(n, reps, acq.nx, acq.nt).numpy()
    return [[SWEData(v[i, j], acq.x_array(), acq.t_array()) for j in range(reps)] for i in range(n)]


def fit_cell(row: dict, data: list[list[SWEData]], ranges: str, processing: dict):
    """Errors [n, P] in % (NaN where a fit raised), and per fit whether it is over 3 sd and unflagged."""
    fr, kr = row["hand"] if ranges == "hand" else ("auto", "auto")
    kw = dict(dims=row["dims"], push_sigma_z=SIGMA_Z if row["dims"] == 3 else None, **processing)
    names, truth = list(row["params"]), row["params"]
    results = []
    with warnings.catch_warnings(record=True) as heard:
        warnings.simplefilter("always")
        if len(data[0]) == 1:
            try:
                results = tpm.fit_batch([d[0] for d in data], row["model"], fr, kr, **kw)
            except Exception:  # noqa: BLE001 - a crash is a result of this benchmark
                results = [None] * len(data)
        else:
            for d in data:
                try:
                    results.append(tpm.fit(d, row["model"], fr, kr, **kw))
                except Exception:  # noqa: BLE001
                    results.append(None)
    poor_warned = any("poor fit" in str(w.message) for w in heard)
    err = np.full((len(data), len(names)), np.nan)
    unflagged = 0
    for i, r in enumerate(results):
        if r is None:
            continue
        err[i] = [100 * (r.params[q] / truth[q] - 1) for q in names]
        z = max(abs(r.params[q] - truth[q]) / r.std[q] if r.std.get(q) else math.inf for q in names)
        if z > 3 and r.success and not (r.quality["poor"] and poor_warned):
            unflagged += 1
    return err, unflagged


def cell(err: np.ndarray) -> str:
    ok = err[~np.isnan(err).any(1)]
    crash = len(err) - len(ok)
    if len(ok) == 0:
        return f"crash {crash}"
    a = np.abs(ok)
    se = a.std(0, ddof=1) / math.sqrt(len(a)) if len(a) > 1 else np.zeros(a.shape[1])
    text = " / ".join(f"{m:.1f} ± {s:.1f}" for m, s in zip(a.mean(0), se))
    return text + (f" (crash {crash})" if crash else "")


def _mean_abs(err: np.ndarray) -> np.ndarray:
    ok = err[~np.isnan(err).any(1)]
    return np.abs(ok).mean(0) if len(ok) else np.full(err.shape[1], np.inf)


def verdict(default: np.ndarray, raw: np.ndarray) -> tuple[bool, str]:
    both = ~(np.isnan(default).any(1) | np.isnan(raw).any(1))
    if np.isnan(default).any():
        return False, "default crashed"
    d, r = np.abs(default[both]), np.abs(raw[both])
    diff = d - r
    se = diff.std(0, ddof=1) / math.sqrt(len(diff)) if len(diff) > 1 else np.zeros(diff.shape[1])
    margin = np.maximum(0.5, se)
    held = bool((diff.mean(0) <= margin).all())
    return held, " / ".join(f"{m:+.1f}" for m in diff.mean(0))


def _pct(value: float, truth: float) -> float:
    return 100 * (value / truth - 1)


def section_push(draws: int, seed: int) -> None:
    """The axial push length unknown: the 2D fit, the prior alone and push_sigma_z="unknown"."""
    from tpm_torch.prior import LearnedPrior

    prior = LearnedPrior.load("kv")
    line = {"push_duration": 400e-6, "push_sigma": 0.3e-3, "push_sigma_z": None, "density": 1000.0}
    print("## Push length unknown\n")
    print(
        "Paper grid, 3D data (Kelvin-Voigt, G0 2 kPa), the axial push std not told to the fit; errors "
        "G0 / tau in %. 2D fit: the default fit (a line push). Prior: the learned prior's estimate with "
        'the length unknown. Unknown: `push_sigma_z="unknown"`, with the fitted sigma_z. Known: the 3D '
        "fit told the true length (the reference). Automatic ranges and the default processing "
        "throughout.\n"
    )
    print("### Noise-free\n")
    print("| sigma_z (mm) | tau (ms) | 2D fit | prior | unknown | fitted sigma_z (mm) | known | unknown time (s) |")
    print("|---|---|---|---|---|---|---|---|")
    worst = np.zeros(2)
    for sz in (2e-3, 5e-3, 10e-3):
        acq = Acquisition.paper(push_sigma_z=sz, max_wave_speed=10.0)
        for tau in (0.1e-3, 0.3e-3, 0.5e-3, 0.7e-3, 1.0e-3):
            p = {"G0": torch.tensor([2000.0], dtype=torch.float64), "tau": torch.tensor([tau], dtype=torch.float64)}
            d = SWEData(simulate("kv", p, acq, dims=3)[0].numpy(), acq.x_array(), acq.t_array())
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                r2 = tpm.fit(d, "kv", uncertainty="none")
                est = prior.predict_data([d], line, push_sigma_z_known=False)
                t0 = time.perf_counter()
                ru = tpm.fit(d, "kv", push_sigma_z="unknown")
                t_u = time.perf_counter() - t0
                rk = tpm.fit(d, "kv", dims=3, push_sigma_z=sz, uncertainty="none")

            def pair(g0, t, tau=tau):
                return f"{_pct(g0, 2000.0):+.1f} / {_pct(t, tau):+.1f}"

            e_u = np.abs([_pct(ru.params["G0"], 2000.0), _pct(ru.params["tau"], tau)])
            worst = np.maximum(worst, e_u)
            print(
                f"| {sz * 1e3:g} | {tau * 1e3:g} | {pair(r2.params['G0'], r2.params['tau'])} | "
                f"{pair(float(est.params['G0'][0]), float(est.params['tau'][0]))} | "
                f"{pair(ru.params['G0'], ru.params['tau'])} | {ru.push['sigma_z'] * 1e3:.2f} | "
                f"{pair(rk.params['G0'], rk.params['tau'])} | {t_u:.1f} |",
                flush=True,
            )
    print(f"\nUnknown length, noise-free, worst over these 15 cases: G0 {worst[0]:.1f} %, tau {worst[1]:.1f} %.\n")
    print(f"### Noise 0.30 / 0.007, {draws} draws per case\n")
    print(
        "Mean absolute error G0 / tau in %. Coverage: share of the draws whose reported 95 % interval "
        "(interval95) holds the truth, G0 / tau; sigma_z: the median fitted length and the median of "
        "its reported 68 % interval's half-width factor.\n"
    )
    print(
        "| sigma_z (mm) | tau (ms) | 2D fit | prior | unknown | unknown 95 % coverage | fitted sigma_z (mm) | "
        "known | known 95 % coverage |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    means = []
    for k, (sz, tau) in enumerate(((2e-3, 0.3e-3), (2e-3, 1.0e-3), (5e-3, 0.5e-3), (10e-3, 0.3e-3), (10e-3, 0.7e-3))):
        acq = Acquisition.paper(push_sigma_z=sz, max_wave_speed=10.0)
        p = {
            "G0": torch.full((draws,), 2000.0, dtype=torch.float64),
            "tau": torch.full((draws,), tau, dtype=torch.float64),
        }
        v = add_noise(
            simulate("kv", p, acq, dims=3), 0.30, 0.007, generator=torch.Generator().manual_seed(seed + 77 + k)
        )
        ds = [SWEData(v[i].numpy(), acq.x_array(), acq.t_array()) for i in range(draws)]
        truth = {"G0": 2000.0, "tau": tau}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r2 = tpm.fit_batch(ds, "kv", uncertainty="none")
            est = prior.predict_data(ds, line, push_sigma_z_known=False)
            ru = tpm.fit_batch(ds, "kv", push_sigma_z="unknown")
            rk = tpm.fit_batch(ds, "kv", dims=3, push_sigma_z=sz)

        def mean_abs(rs, truth=truth) -> np.ndarray:
            return np.mean([[abs(_pct(r.params[n], truth[n])) for n in truth] for r in rs], 0)

        def coverage(rs, truth=truth) -> str:
            return " / ".join(
                f"{100 * np.mean([r.interval95[n][0] <= truth[n] <= r.interval95[n][1] for r in rs]):.0f}"
                for n in truth
            )

        e_p = np.mean([[abs(_pct(float(est.params[n][i]), truth[n])) for n in truth] for i in range(draws)], 0)
        e_u = mean_abs(ru)
        means.append(e_u)
        sz_fit = np.median([r.push["sigma_z"] for r in ru]) * 1e3
        sz_x = np.median([math.exp(r.push["sigma_z_log_std"]) for r in ru])
        print(
            f"| {sz * 1e3:g} | {tau * 1e3:g} | "
            + " | ".join(" / ".join(f"{x:.1f}" for x in e) for e in (mean_abs(r2), e_p, e_u))
            + f" | {coverage(ru)} % | {sz_fit:.1f} (x/ {sz_x:.2f}) | "
            + " / ".join(f"{x:.1f}" for x in mean_abs(rk))
            + f" | {coverage(rk)} % |",
            flush=True,
        )
    m = np.max(means, 0)
    print(f"\nUnknown length, noisy, worst case mean: G0 {m[0]:.1f} %, tau {m[1]:.1f} %.\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", help="rows whose name contains one of these words")
    ap.add_argument("--sections", nargs="+", choices=("processing", "push"), default=("processing", "push"))
    args = ap.parse_args()
    torch.set_num_threads(2)
    print("# Defaults against the raw processing, every protocol class\n")
    print(machine_line() + "\n")
    t_all = time.perf_counter()
    if "processing" in args.sections:
        section_processing(args)
    if "push" in args.sections:
        section_push(args.draws, args.seed)
    print(f"_(total {time.perf_counter() - t_all:.0f} s)_")


def section_processing(args) -> None:
    print(
        f"Each cell: mean absolute error in % over {args.draws} noise draws ± its standard error, one "
        "value per parameter in the model's order (kv, Maxwell: G0 / tau; spring-pot: G0 / alpha; Zener: G0 / "
        "Ginf / beta; fractional KV: G0 / tau / alpha). Data: 3D model, axial push std 5 mm, noise 0.30 / 0.007 "
        "unless the row says otherwise. default - raw: the mean difference of absolute errors (points) on the "
        "same draws; holds: at most +0.5 point or one standard error of that difference.\n"
    )
    table = rows()
    names = [n for n in table if not args.only or any(w.lower() in n.lower() for w in args.only)]
    held_rows, gains = [], []
    for ranges in ("hand", "auto"):
        title = "the paper's hand-picked ranges" if ranges == "hand" else "automatic ranges"
        print(f"## With {title}\n")
        print("| row | hand ranges | raw | default | previous default | default - raw | holds | over 3 sd |")
        print("|---|---|---|---|---|---|---|---|")
        for k, name in enumerate(names):
            row = table[name]
            data = draws(row, args.draws, args.seed + 1000 * k)
            errs, over = {}, 0
            for pname, proc in PROCESSINGS.items():
                errs[pname], unflagged = fit_cell(row, data, ranges, proc)
                if pname == "default":
                    over = unflagged
            held, diff = verdict(errs["default"], errs["raw"])
            held_rows.append(held)
            gains.append((name, ranges, _mean_abs(errs["raw"]) - _mean_abs(errs["default"])))
            hand = f"{row['hand'][0]} Hz, {row['hand'][1]} rad/m" if ranges == "hand" else "auto"
            print(
                f"| {name} | {hand} | {cell(errs['raw'])} | {cell(errs['default'])} | {cell(errs['previous'])} | "
                f"{diff} | {'yes' if held else 'no'} | {over} |",
                flush=True,
            )
        print()
    print("## Summary\n")
    better = [g for g in gains if (g[2] > 0.5).any()]
    best = max(gains, key=lambda g: g[2].max())
    print(
        f"The default held against the raw processing in {sum(held_rows)} of {len(held_rows)} rows (hand and "
        f"automatic ranges). It was lower by more than 0.5 point in at least one parameter in {len(better)} rows, "
        f"by up to {best[2].max():.1f} points ({best[0]}, {best[1]} ranges); in the others it equals raw within "
        "the margin (a 2D fit's default is the raw processing).\n"
    )


if __name__ == "__main__":
    main()
