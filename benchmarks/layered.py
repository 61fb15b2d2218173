"""Two half-spaces (:func:`tpm_torch.two_layer_velocity`) against the homogeneous model and the
heterogeneous FD solver, its cost, and what its far windows read (markdown).

    python benchmarks/layered.py > docs/benchmarks/layered.md

The two-region medium of ``docs/benchmarks/maps.md`` (2 -> 6 kPa, 0.5 -> 0.3 ms across x = 12 mm,
:mod:`benchmarks.map_media`, the FD solver's field, noise-free); lines from 2 mm to 27 mm every
0.25 mm, frames every 0.1 ms to 20 ms.
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from machine import machine_line
from scipy.optimize import minimize

sys.path.insert(0, str(Path(__file__).parent))
from map_media import far_windows, fields  # noqa: E402

import tpm_torch as tpm  # noqa: E402
from tpm_torch.fitting import FitOptions  # noqa: E402
from tpm_torch.maps import local_map, window_starts  # noqa: E402

F64 = torch.float64
NEAR, FAR, INTERFACE = (2000.0, 0.5e-3), (6000.0, 0.3e-3), 12e-3


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def kv(g0: float, tau: float) -> dict:
    return {"G0": torch.tensor([g0], dtype=F64), "tau": torch.tensor([tau], dtype=F64)}


def section_homogeneous() -> None:
    print("## Where both media are one: against `simulate(dims=2)` (paper grid)\n")
    print("| model | lines from | relative L2 |")
    print("|---|---|---|")
    paper = tpm.Acquisition.paper()
    for name, p in (("kv", {"G0": 2000.0, "tau": 0.5e-3}), ("springpot", {"G0": 3000.0, "alpha": 0.2})):
        for i in (7, 11):
            a = paper.replace(x=paper.x[i:])
            got = tpm.two_layer_velocity(name, p, p, 10e-3, a)[0]
            ref = tpm.simulate(name, {k: torch.tensor([v], dtype=F64) for k, v in p.items()}, a)[0]
            print(f"| {name} | {a.x[0] * 1e3:.1f} mm | {float((got - ref).norm() / ref.norm()):.1e} |")


def section_solver(acq, v) -> None:
    x = np.asarray(acq.x)
    a = tpm.Acquisition(x=tuple(x), t=tuple(acq.t), density=1000.0)
    layered = tpm.two_layer_velocity("kv", dict(zip(("G0", "tau"), FAR)), dict(zip(("G0", "tau"), NEAR)), INTERFACE, a)[
        0
    ]
    near_only = tpm.simulate("kv", kv(*NEAR), a)[0]
    far_only = tpm.simulate("kv", kv(*FAR), a)[0]
    print("\n## Against the FD solver's two-region field\n")
    print(
        "Relative L2 of each model's field against the solver's (`tpm_torch.heterogeneous`), "
        "by side of the interface.\n"
    )
    print("| lines | two half-spaces | near medium alone (uniform) | far medium alone (uniform) |")
    print("|---|---|---|---|")
    for label, sel in (("2-12 mm (incident + reflected)", x < INTERFACE), ("12-27 mm (transmitted)", x > INTERFACE)):
        cells = " | ".join(f"{rel(m.numpy()[sel], v[sel]):.2e}" for m in (layered, near_only, far_only))
        print(f"| {label} | {cells} |")


def section_cost(acq) -> None:
    print("\n## Cost (float64, 2 threads)\n")
    print("| call | wall time (median of 5) |")
    print("|---|---|")
    x, t = np.asarray(acq.x), np.asarray(acq.t)
    for b in (1, 8):
        lines = torch.stack([torch.as_tensor(x[40 + 3 * j : 64 + 3 * j], dtype=F64) for j in range(b)])
        a = tpm.Acquisition(x=tuple(x[40:64]), t=tuple(t), density=1000.0)
        far = {"G0": torch.full((b,), FAR[0], dtype=F64), "tau": torch.full((b,), FAR[1], dtype=F64)}
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            tpm.two_layer_velocity("kv", far, dict(zip(("G0", "tau"), NEAR)), INTERFACE, a, lines=lines)
            times.append(time.perf_counter() - t0)
        print(f"| {b} window(s) of 24 lines x {t.size} frames | {np.median(times) * 1e3:.0f} ms |")


def fit_far(v_w, x_w, t, ranges, start, near, interface) -> tuple:
    """(G0, tau) of one window by two half-spaces through ``near`` and ``interface`` (Nelder-Mead, log)."""
    a = FitOptions.build().replace(dk=50.0, n_starts=1).acquisition(tpm.SWEData(v_w, x_w, t))
    fr, kr = ranges
    meas = tpm.twin_peaks(torch.from_numpy(np.ascontiguousarray(v_w)), a, fr, kr)

    def loss(p) -> float:
        sim = tpm.two_layer_velocity("kv", kv(*np.exp(p)), kv(*near), interface, a)
        return float(tpm.objective(meas, tpm.twin_peaks(sim[0], a, fr, kr)))

    r = minimize(loss, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-9})
    return tuple(np.exp(r.x))


def section_far(acq, v) -> None:
    x, t = np.asarray(acq.x), np.asarray(acq.t)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = local_map(tpm.SWEData(v, x, t))
    n_lines, starts = window_starts(x.size, float(x[1] - x[0]), m.window, m.step)
    paths = {
        "true path": (NEAR, INTERFACE),
        "near tau +5 %": ((NEAR[0], NEAR[1] * 1.05), INTERFACE),
        "near G0 +5 %": ((NEAR[0] * 1.05, NEAR[1]), INTERFACE),
        "interface +0.5 mm": (NEAR, INTERFACE + 0.5e-3),
    }
    print("\n## The far windows by two half-spaces (noise-free)\n")
    print(
        "The default map's windows centred more than W beyond the interface, each refitted alone by two half-spaces "
        "on the map's ranges and processing (Nelder-Mead in the log parameters from the map's estimate), through the "
        "true path and through paths with one part off. Errors against the true far medium (6 kPa, 0.3 ms).\n"
    )
    print("| x (mm) | map: G0 / tau error | " + " | ".join(f"{k}: G0 / tau error" for k in paths) + " |")
    print("|---|---|" + "---|" * len(paths))
    errs: dict[str, list] = {k: [] for k in ("map", *paths)}
    for i, s0, ranges, start in far_windows(m, starts, INTERFACE):
        row = {"map": tuple(np.exp(start))}
        for k, (near, d) in paths.items():
            row[k] = fit_far(v[s0 : s0 + n_lines], x[s0 : s0 + n_lines], t, ranges, start, near, d)
        cells = []
        for k, (g, tau) in row.items():
            e = ((g / FAR[0] - 1) * 100, (tau / FAR[1] - 1) * 100)
            errs[k].append(np.abs(e))
            cells.append(f"{e[0]:+.1f} / {e[1]:+.1f} %")
        print(f"| {m.x[i] * 1e3:.1f} | " + " | ".join(cells) + " |")
    mean = {k: np.mean(e, 0) for k, e in errs.items()}
    print("| mean abs | " + " | ".join(f"{g:.1f} / {tau:.1f} %" for g, tau in mean.values()) + " |")
    amp = mean["near tau +5 %"][1] / 5.0
    print(
        f"\nThrough the true path the far windows read G0 and tau within {mean['true path'][0]:.1f} / "
        f"{mean['true path'][1]:.1f} % (mean abs; the map's uniform model: {mean['map'][0]:.1f} / "
        f"{mean['map'][1]:.1f} %). "
        f"A near tau 5 % off moves the far tau by {mean['near tau +5 %'][1]:.1f} % on average ({amp:.1f} times the "
        f"near error), a near G0 5 % off by {mean['near G0 +5 %'][1]:.1f} %, an interface 0.5 mm off by "
        f"{mean['interface +0.5 mm'][1]:.1f} %: the far windows' tau is only as good as the path's.\n"
    )


def main() -> None:
    torch.set_num_threads(2)
    print("# Two half-spaces: the line push across a flat interface\n")
    print(machine_line() + "\n")
    print(__doc__.split("\n\n", 2)[2].strip() + "\n")
    t0 = time.perf_counter()
    acq, _, vs, _ = fields(verbose=False)
    v = vs["two regions"]
    section_homogeneous()
    section_solver(acq, v)
    section_cost(acq)
    section_far(acq, v)
    print(f"_(total {time.perf_counter() - t0:.0f} s)_")


if __name__ == "__main__":
    main()
