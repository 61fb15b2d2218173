"""A cylindrical inclusion (:func:`tpm_torch.inclusion_velocity`) against the homogeneous model and
the heterogeneous FD solver, its cost, and what the windows inside the disc read (markdown).

    python benchmarks/inclusion.py > docs/benchmarks/inclusion.md

The inclusions of ``docs/benchmarks/maps.md`` (:mod:`benchmarks.map_media`, the FD solver's fields,
noise-free) in the 2 kPa / 0.5 ms background; lines from 2 mm to 27 mm every 0.25 mm, frames every
0.1 ms to 20 ms.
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
from map_media import BACKGROUND, fields  # noqa: E402

import tpm_torch as tpm  # noqa: E402
from tpm_torch.fitting import FitOptions  # noqa: E402
from tpm_torch.maps import local_map, window_starts  # noqa: E402

F64 = torch.float64
#: the inclusions of the maps benchmark: (field's medium, centre m, radius m, inside (G0, tau))
DISCS = {
    "inclusion 3x": (False, 15e-3, 3e-3, (6000.0, 0.3e-3)),
    "inclusion 0.5x": (False, 15e-3, 3e-3, (1000.0, 0.8e-3)),
    "3x inclusion r 2.5 mm at 12 mm": (True, 12e-3, 2.5e-3, (6000.0, 0.3e-3)),
    "0.5x inclusion r 4 mm at 18 mm": (True, 18e-3, 4e-3, (1000.0, 0.8e-3)),
}


def kvd(g0: float, tau: float) -> dict:
    return {"G0": g0, "tau": tau}


def rel(a, b) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b)) / np.linalg.norm(np.asarray(b)))


def section_homogeneous() -> None:
    print("## Where the disc is the background: against `simulate(dims=2)` (paper grid)\n")
    print("| model | lines from | relative L2 |")
    print("|---|---|---|")
    paper = tpm.Acquisition.paper()
    for name, p in (("kv", {"G0": 2000.0, "tau": 0.5e-3}), ("springpot", {"G0": 3000.0, "alpha": 0.2})):
        for i in (7, 11):
            a = paper.replace(x=paper.x[i:])
            got = tpm.inclusion_velocity(name, p, p, 8e-3, 2e-3, a)[0]
            ref = tpm.simulate(name, {k: torch.tensor([v], dtype=F64) for k, v in p.items()}, a)[0]
            print(f"| {name} | {a.x[0] * 1e3:.1f} mm | {float((got - ref).norm() / ref.norm()):.1e} |")


def section_solver(main, more) -> None:
    print("\n## Against the FD solver's inclusion fields\n")
    print(
        "Relative L2 of the series' field against the solver's (`tpm_torch.heterogeneous`, the fields the maps "
        "benchmark maps), on the lines before, inside and beyond the disc, and of the background alone (the "
        "homogeneous model) on the lines from the disc's near edge on.\n"
    )
    print("| medium | before the disc | inside | beyond | all lines | background alone, from the disc on |")
    print("|---|---|---|---|---|---|")
    for name, (is_more, c, a, inside) in DISCS.items():
        acq, _, vs, _ = more if is_more else main
        x, v = np.asarray(acq.x), vs[name]
        got = tpm.inclusion_velocity("kv", kvd(*inside), kvd(*BACKGROUND), c, a, acq)[0].numpy()
        alone = tpm.inclusion_velocity("kv", kvd(*BACKGROUND), kvd(*BACKGROUND), c, a, acq)[0].numpy()
        parts = (x < c - a, np.abs(x - c) < a, x > c + a, np.ones_like(x, bool))
        cells = " | ".join(f"{rel(got[s], v[s]):.2e}" for s in parts)
        from_disc = x > c - a
        print(f"| {name} | {cells} | {rel(alone[from_disc], v[from_disc]):.2e} |")


def section_cost(acq) -> None:
    print("\n## Cost (float64, 2 threads; the orders by recurrence, scipy's Bessel functions)\n")
    print("| call | wall time (median of 5) |")
    print("|---|---|")
    x = np.asarray(acq.x)
    for label, lines in (("101 lines x 200 frames", x), ("one window: 24 lines x 200 frames", x[40:64])):
        for name, (_, c, a, inside) in list(DISCS.items())[:2]:
            times = []
            for _ in range(5):
                t0 = time.perf_counter()
                tpm.inclusion_velocity("kv", kvd(*inside), kvd(*BACKGROUND), c, a, acq, lines=lines)
                times.append(time.perf_counter() - t0)
            print(f"| {label}, {name} | {np.median(times) * 1e3:.0f} ms |")


def fit_inside(v_w, x_w, t, ranges, start, background, c, a) -> tuple:
    """(G0, tau) of the disc from one window, background and geometry held (Nelder-Mead, log)."""
    acq_w = FitOptions.build().replace(dk=50.0, n_starts=1).acquisition(tpm.SWEData(v_w, x_w, t))
    fr, kr = ranges
    meas = tpm.twin_peaks(torch.from_numpy(np.ascontiguousarray(v_w)), acq_w, fr, kr)

    def loss(p) -> float:
        sim = tpm.inclusion_velocity("kv", kvd(*np.exp(p)), kvd(*background), c, a, acq_w)
        return float(tpm.objective(meas, tpm.twin_peaks(sim[0], acq_w, fr, kr)))

    r = minimize(loss, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-9})
    return tuple(np.exp(r.x))


def section_inside(main) -> None:
    acq, _, vs, _ = main
    x, t = np.asarray(acq.x), np.asarray(acq.t)
    print("\n## The windows inside the disc by the series (noise-free)\n")
    print(
        "The default map's windows centred inside the disc, each refitted alone by the series on the map's ranges and "
        "processing (Nelder-Mead in the log parameters of the disc from the map's estimate, the background and the "
        "geometry held), through the true background and geometry and through ones with one part off. Errors "
        "against the true inside medium; contrast: the mean G0 (tau) of these windows over the mean of the map's "
        "valid background windows clear of the disc (centre more than R + W/2 away), against the true contrast.\n"
    )
    for name in ("inclusion 3x", "inclusion 0.5x"):
        _, c, a, inside = DISCS[name]
        v = vs[name]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = local_map(tpm.SWEData(v, x, t))
        n_lines, starts = window_starts(x.size, float(x[1] - x[0]), m.window, m.step)
        paths = {
            "true": (BACKGROUND, c, a),
            "radius +0.5 mm": (BACKGROUND, c, a + 0.5e-3),
            "centre +0.5 mm": (BACKGROUND, c + 0.5e-3, a),
            "background tau +5 %": ((BACKGROUND[0], BACKGROUND[1] * 1.05), c, a),
        }
        clear = m.valid & (np.abs(m.x - c) > a + m.window / 2)
        bg = {n: float(np.mean(m.params[n][clear])) for n in ("G0", "tau")}
        print(f"### {name} (inside {inside[0]:.0f} Pa, {inside[1] * 1e3:.1f} ms)\n")
        print("| x (mm) | map: G0 / tau error | " + " | ".join(f"{k}: G0 / tau error" for k in paths) + " |")
        print("|---|---|" + "---|" * len(paths))
        est: dict[str, list] = {k: [] for k in ("map", *paths)}
        q = m.quality
        for i, s0 in enumerate(starts):
            if not abs(m.x[i] - c) < a:
                continue
            ranges = ((q["f_lo"][i], q["f_hi"][i]), (q["k_lo"][i], q["k_hi"][i]))
            start = np.log([m.params["G0"][i], m.params["tau"][i]])
            row = {"map": tuple(np.exp(start))}
            for k, (b, cc, aa) in paths.items():
                row[k] = fit_inside(v[s0 : s0 + n_lines], x[s0 : s0 + n_lines], t, ranges, start, b, cc, aa)
            for k, g in row.items():
                est[k].append(g)
            cells = [
                f"{(g / inside[0] - 1) * 100:+.1f} / {(tau / inside[1] - 1) * 100:+.1f} %" for g, tau in row.values()
            ]
            print(f"| {m.x[i] * 1e3:.1f} | " + " | ".join(cells) + " |")
        true_c = (inside[0] / BACKGROUND[0], inside[1] / BACKGROUND[1])
        con = {
            k: (np.mean([e[0] for e in v_]) / bg["G0"], np.mean([e[1] for e in v_]) / bg["tau"])
            for k, v_ in est.items()
        }
        print(
            f"| contrast G0 / tau (true {true_c[0]:.2f} / {true_c[1]:.2f}) | "
            + " | ".join(f"{g:.2f} / {tau:.2f}" for g, tau in con.values())
            + " |\n"
        )
        off = ", ".join(
            f"{label} off gives {con[k][0]:.2f} / {con[k][1]:.2f}"
            for k, label in (
                ("radius +0.5 mm", "a radius 0.5 mm"),
                ("centre +0.5 mm", "a centre 0.5 mm"),
                ("background tau +5 %", "a background tau 5 %"),
            )
        )
        print(
            f"Through the true background and geometry the windows inside the {name} give a G0 / tau contrast of "
            f"{con['true'][0]:.2f} / {con['true'][1]:.2f} (true {true_c[0]:.2f} / {true_c[1]:.2f}; the map's uniform "
            f"model: {con['map'][0]:.2f} / {con['map'][1]:.2f}); {off}.\n"
        )


def main() -> None:
    torch.set_num_threads(2)
    print("# A cylindrical inclusion: the line push with a circular scatterer\n")
    print(machine_line() + "\n")
    print(__doc__.split("\n\n", 2)[2].strip() + "\n")
    t0 = time.perf_counter()
    main_fields, more_fields = fields(verbose=False), fields(verbose=False, more=True)
    section_homogeneous()
    section_solver(main_fields, more_fields)
    section_cost(main_fields[0])
    section_inside(main_fields)
    print(f"_(total {time.perf_counter() - t0:.0f} s)_")


if __name__ == "__main__":
    main()
