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
            acq=_paper(), model=KV, params={"G0": 2000.0, "tau": tau * 1e-3}, dims=2, hand=WIDE if tau <= 0.5 else NARROW
        )
    for tau in (0.3, 0.7):
        out[f"paper grid, tau {tau:g} ms, 3D fit"] = dict(
            acq=_paper(), model=KV, params={"G0": 2000.0, "tau": tau * 1e-3}, dims=3, hand=WIDE if tau <= 0.5 else NARROW
        )
    out["ex vivo 21 x 40, 3 replicates, joint 3D fit"] = dict(
        acq=_grid(EX_VIVO), model=KV, params={"G0": 2000.0, "tau": 0.5e-3}, dims=3, replicates=3,
        hand=((20.0, 200.0), (100.0, 1200.0)),
    )
    for name, g in (("in vivo 21 x 60", IN_VIVO_SMALL), ("in vivo 51 x 201", IN_VIVO)):
        out[f"{name}, noise 0.30 / 0.02, 3D fit"] = dict(
            acq=_grid(g), model=KV, params={"G0": 2000.0, "tau": 0.5e-3}, dims=3, noise=(0.30, 0.02),
            hand=((60.0, 170.0), (300.0, 800.0)),
        )
    out["spring-pot (alpha 0.4), 2D fit"] = dict(acq=_paper(), model="springpot", params={"G0": 2000.0, "alpha": 0.4}, dims=2, hand=WIDE)
    zener = {"G0": 3000.0, "Ginf": 2000.0, "beta": 2000.0}
    out["Zener, 2D fit"] = dict(acq=_paper(), model="zener", params=zener, dims=2, hand=WIDE)
    out["Zener, 3D fit"] = dict(acq=_paper(), model="zener", params=zener, dims=3, hand=WIDE)
    out["stiff, G0 10 kPa, tau 0.3 ms, 3D fit"] = dict(acq=_paper(), model=KV, params={"G0": 10000.0, "tau": 0.3e-3}, dims=3, hand=WIDE)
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--only", nargs="*", help="rows whose name contains one of these words")
    args = ap.parse_args()
    torch.set_num_threads(2)
    print("# Defaults against the raw processing, every protocol class\n")
    print(machine_line() + "\n")
    print(
        f"Each cell: mean absolute error in % over {args.draws} noise draws ± its standard error, one "
        "value per parameter in the model's order (kv: G0 / tau; spring-pot: G0 / alpha; Zener: G0 / "
        "Ginf / beta). Data: 3D model, axial push std 5 mm, noise 0.30 / 0.007 unless the row says "
        "otherwise. default - raw: the mean difference of absolute errors (points) on the same draws; "
        "holds: at most +0.5 point or one standard error of that difference.\n"
    )
    table = rows()
    names = [n for n in table if not args.only or any(w.lower() in n.lower() for w in args.only)]
    held_rows = []
    t_all = time.perf_counter()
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
            hand = f"{row['hand'][0]} Hz, {row['hand'][1]} rad/m" if ranges == "hand" else "auto"
            print(
                f"| {name} | {hand} | {cell(errs['raw'])} | {cell(errs['default'])} | {cell(errs['previous'])} | "
                f"{diff} | {'yes' if held else 'no'} | {over} |",
                flush=True,
            )
        print()
    print(f"Held in {sum(held_rows)} of {len(held_rows)} rows; {time.perf_counter() - t_all:.0f} s in all.")


if __name__ == "__main__":
    main()
