"""Maps benchmark: local TPM across heterogeneous media (markdown).

    python benchmarks/maps.py > docs/benchmarks/maps.md
    python benchmarks/maps.py --draws 2 --sections media    # a quick look
    python benchmarks/maps.py --sections tracked --tracked-draws 2   # the IQ section, fewer draws
    python benchmarks/maps.py --sections paired     # the change gates against the whole record
    python benchmarks/maps.py --sections more       # the reflection gate on more media
    python benchmarks/maps.py --sections path       # the layered path against the uniform model
    python benchmarks/maps.py --sections targets    # the issue's targets, each path

Media (:mod:`benchmarks.map_media`, simulated by :mod:`tpm_torch.heterogeneous`): uniform 2 kPa /
0.5 ms; two regions across a flat interface at x = 12 mm (2 -> 6 kPa, 0.5 -> 0.3 ms); a cylindrical
inclusion of radius 3 mm centred 15 mm from the push, 3x stiffer (6 kPa, 0.3 ms) or 0.5x (1 kPa,
0.8 ms), in the uniform background. Lines from 2 mm to 27 mm every 0.25 mm, frames every 0.1 ms
to 20 ms; eq. 24 noise (0.30 / 0.007) referred to the lines kept, seeded draws. The truth of a
window is the medium at its centre.
"""

from __future__ import annotations

import argparse
import math
import resource
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from machine import machine_line

sys.path.insert(0, str(Path(__file__).parent))
from map_media import BACKGROUND, far_windows, fields  # noqa: E402

import tpm_torch as tpm  # noqa: E402
from tpm_torch.heterogeneous import Medium, default_step, interface_coefficients, simulate_medium, solver_grid  # noqa: E402
from tpm_torch.maps import MapOptions, local_map, phase_velocity_map  # noqa: E402

INTERFACE = 12e-3
CENTRE, RADIUS = 15e-3, 3e-3
PV_FREQUENCY = 100.0
SECTIONS = (
    "media",
    "targets",
    "windows",
    "gate",
    "paired",
    "more",
    "path",
    "disc",
    "auto",
    "incoming",
    "polish",
    "tracked",
    "tracked-disc",
    "reached",
    "speed",
    "solver",
)


def noisy(v: np.ndarray, seed: int) -> np.ndarray:
    g = torch.Generator().manual_seed(seed)
    return tpm.add_noise(torch.from_numpy(v), 0.30, 0.007, generator=g).numpy()


def draws_of(acq, v: np.ndarray, draws: int) -> list:
    """The noise-free field (first) and ``draws`` noisy ones (seeds 1000, 1001, ...) as SWEData."""
    fields_ = [v] + [noisy(v, seed) for seed in range(1000, 1000 + draws)]
    return [tpm.SWEData(vv, np.asarray(acq.x), np.asarray(acq.t)) for vv in fields_]


def run_maps(acq, v: np.ndarray, draws: int, window: float, prior_only: bool = False) -> list:
    """[(map, phase-velocity map)] for the noise-free field (first) and ``draws`` noisy ones."""
    return [
        (local_map(d, window=window, prior_only=prior_only), phase_velocity_map(d, PV_FREQUENCY, window=window))
        for d in draws_of(acq, v, draws)
    ]


def region_errors(m, truth: dict, sel: np.ndarray) -> tuple[float, float, float]:
    """(mean abs % G0, mean abs % tau, share valid) over the windows ``sel``."""
    ok = sel & m.valid
    if not ok.any():
        return math.nan, math.nan, 0.0
    eg = np.abs(m.params["G0"][ok] / truth["G0"][ok] - 1).mean() * 100
    et = np.abs(m.params["tau"][ok] / truth["tau"][ok] - 1).mean() * 100
    return eg, et, ok.sum() / max(sel.sum(), 1)


def inclusion_contrast(m, values: np.ndarray, window: float, centre: float = CENTRE, radius: float = RADIUS) -> float:
    """Mean of ``values`` over the valid windows centred within 1.5 mm of the inclusion's centre over
    that of the valid background windows clear of it (centre more than R + W/2 away); NaN where
    either set is empty."""
    inside = (np.abs(m.x - centre) <= 1.5e-3) & m.valid
    outside = (np.abs(m.x - centre) > radius + window / 2) & m.valid
    if not inside.any() or not outside.any():
        return math.nan
    return values[inside].mean() / values[outside].mean()


def edge_width(x: np.ndarray, g: np.ndarray, lo: float, hi: float) -> float:
    """10-90 % width (m) of a rising profile g(x) from level lo to hi (first crossings)."""

    def cross(level: float) -> float:
        above = np.flatnonzero(g >= level)
        if above.size == 0 or above[0] == 0:
            return math.nan
        i = above[0]
        return x[i - 1] + (level - g[i - 1]) / (g[i] - g[i - 1]) * (x[i] - x[i - 1])

    return cross(lo + 0.9 * (hi - lo)) - cross(lo + 0.1 * (hi - lo))


def mean_valid_profile(maps, n: str) -> np.ndarray:
    """The mean over ``maps`` of each window's estimate of ``n``, over the maps where it is valid."""
    return np.nanmean([np.where(m.valid, m.params[n], np.nan) for m in maps], 0)


def uniform_spread(maps, n: str) -> float:
    """The spread of each map's valid estimates of ``n`` over their mean reported std, mean over the
    maps with at least 3 valid windows (NaN where none has): 1 for a calibrated std on a uniform medium."""
    got = [np.std(m.params[n][m.valid], ddof=1) / np.mean(m.std[n][m.valid]) for m in maps if m.valid.sum() >= 3]
    return float(np.mean(got)) if got else math.nan


def own_std(m, n: str) -> np.ndarray:
    """The curvature std of each window's own fit, before the pooled noise floor."""
    return m.std_noise[n] / m.quality["std_floor"]


def std_of(m, n: str, kind: str) -> np.ndarray:
    """The reported std (``"reported"``), its noise part (``"noise"``) or each window's own curvature std."""
    return own_std(m, n) if kind == "own" else {"reported": m.std, "noise": m.std_noise}[kind][n]


#: where each medium's G0 and tau change along the line (m)
EDGES = {
    "uniform": (),
    "two regions": (INTERFACE,),
    "inclusion 3x": (CENTRE - RADIUS, CENTRE + RADIUS),
    "inclusion 0.5x": (CENTRE - RADIUS, CENTRE + RADIUS),
}


def z_scores(runs, medium: Medium, kind: str = "reported", edges: tuple = (), near: bool | None = None) -> np.ndarray:
    """|estimate - truth| / std for every valid window and parameter of the noisy draws (the std
    :func:`std_of` ``kind``; ``near`` True / False: only the windows whose centre lies within /
    beyond W of one of ``edges``)."""
    zs = []
    for m, _ in runs[1:]:
        truth = medium.profile(m.x)
        dist = np.min(np.abs(m.x[:, None] - np.asarray(edges)[None, :]), 1) if edges else np.full(m.x.size, np.inf)
        where = np.ones(m.x.size, bool) if near is None else (dist <= m.window) == near
        for n in ("G0", "tau"):
            sd = std_of(m, n, kind)
            ok = m.valid & where & np.isfinite(sd) & (sd > 0)
            zs.append(np.abs(m.params[n][ok] - truth[n][ok]) / sd[ok])
    return np.concatenate(zs) if zs else np.zeros(0)


def fmt(v: float, spec: str = ".1f") -> str:
    return "-" if not np.isfinite(v) else format(v, spec)


def section_media(acq, media, vs, draws: int, window: float) -> dict:
    print(f"## Local TPM maps (window W = {window * 1e3:.3g} mm, step W / 4; {draws} noisy draws)\n")
    runs = {name: run_maps(acq, vs[name], draws, window) for name in media}
    W = window

    # --- two regions
    print("### Two regions across a flat interface at 12 mm (2 -> 6 kPa, 0.5 -> 0.3 ms)\n")
    print(
        "Windows whose centre lies more than W from the interface; mean abs error over the valid windows, "
        "then the mean over draws (noise-free: its own row). Phase velocity: rho c^2 at "
        f"{PV_FREQUENCY:.0f} Hz from the same windows, against G0 (G' of Kelvin-Voigt).\n"
    )
    print(
        "| data | region | windows | valid | G0 error (TPM) | tau error (TPM) | rho c^2 error (phase velocity) |\n"
        "|---|---|---|---|---|---|---|"
    )
    m0 = media["two regions"]
    rows = {"clean": runs["two regions"][:1], "noisy": runs["two regions"][1:]}
    summary = {}
    for label, rr in rows.items():
        for region, side in (("near (2 kPa)", -1), ("far (6 kPa)", +1)):
            eg, et, val, epv, count = [], [], [], [], 0
            for m, pv in rr:
                truth = m0.profile(m.x)
                sel = (m.x - INTERFACE) * side > W
                count = int(sel.sum())
                a, b, c = region_errors(m, truth, sel)
                eg.append(a), et.append(b), val.append(c)
                epv.append(np.abs(pv["G"][sel] / truth["G0"][sel] - 1).mean() * 100 if sel.any() else math.nan)
            summary[(label, region)] = (np.nanmean(eg), np.nanmean(et), np.mean(val))
            print(
                f"| {label} | {region} | {count} | {np.mean(val) * 100:.0f} % | {fmt(np.nanmean(eg))} % | "
                f"{fmt(np.nanmean(et))} % | {fmt(np.nanmean(epv))} % |"
            )
    # edge width from the mean noisy G0 profile
    mean_g = mean_valid_profile([m for m, _ in runs["two regions"][1:]], "G0")
    x = runs["two regions"][0][0].x
    width = edge_width(x, mean_g, 2000.0, 6000.0)
    clean_w = edge_width(x, runs["two regions"][0][0].params["G0"], 2000.0, 6000.0)
    print(
        f"\n10-90 % edge width of the G0 profile: {fmt(width * 1e3, '.2f')} mm = {fmt(width / W, '.2f')} W "
        f"(mean noisy profile), {fmt(clean_w * 1e3, '.2f')} mm noise-free.\n"
    )
    print("Profile of the noise-free map and the mean of the noisy ones (valid windows):\n")
    print(
        "| x (mm) | true G0 (kPa) | G0 noise-free | G0 noisy mean | true tau (ms) | tau noise-free | tau noisy mean |"
    )
    print("|---|---|---|---|---|---|---|")
    mean_t = mean_valid_profile([m for m, _ in runs["two regions"][1:]], "tau")
    m_clean = runs["two regions"][0][0]
    truth = m0.profile(x)
    for i, xi in enumerate(x):
        print(
            f"| {xi * 1e3:.1f} | {truth['G0'][i] / 1e3:.1f} | {m_clean.params['G0'][i] / 1e3:.2f} | "
            f"{fmt(mean_g[i] / 1e3, '.2f')} | {truth['tau'][i] * 1e3:.2f} | {m_clean.params['tau'][i] * 1e3:.3f} | "
            f"{fmt(mean_t[i] * 1e3, '.3f')} |"
        )

    # --- calibration
    print("\n### Reported std against the error (valid windows of the noisy draws, G0 and tau pooled)\n")
    print(
        "The reported std (its noise part and the map's variation across the window, `MapOptions.edge_span` = "
        "1 W, in quadrature) beside the map without the variation term (`edge_span=0`: the noise part alone, the "
        "curvature std raised to the noise level its neighbours' fits pool, `MapOptions.noise_pool` = 1.5 W; its "
        "own valid windows), and each window's own curvature std on those windows (`noise_pool=0`).\n"
    )
    print(
        "| medium | valid windows x parameters | > 3 std | > 5 std | median abs error / std | "
        "edge_span=0: valid windows x parameters | > 3 std | > 5 std | own std: > 3 std | > 5 std |\n"
        "|---|---|---|---|---|---|---|---|---|---|"
    )
    for name, medium in media.items():
        # the noisy draws only (z_scores reads from the second entry on)
        without = [None] + [
            (local_map(d, map_options=MapOptions(edge_span=0.0)), None) for d in draws_of(acq, vs[name], draws)[1:]
        ]
        z = z_scores(runs[name], medium)
        zn, zo = z_scores(without, medium), z_scores(without, medium, "own")
        if z.size:
            print(
                f"| {name} | {z.size} | {np.mean(z > 3) * 100:.1f} % | {np.mean(z > 5) * 100:.1f} % | "
                f"{np.median(z):.2f} | {zn.size} | {np.mean(zn > 3) * 100:.1f} % | {np.mean(zn > 5) * 100:.1f} % | "
                f"{np.mean(zo > 3) * 100:.1f} % | {np.mean(zo > 5) * 100:.1f} % |"
            )
    print(
        "\nThe same, split by where the window's centre lies: within W of a change of the medium (the interface, "
        "the inclusion's boundary on the line) or beyond it.\n"
    )
    print(
        "| medium | within W: windows x parameters | > 3 std | > 5 std | "
        "beyond W: windows x parameters | > 3 std | > 5 std |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, medium in media.items():
        cells = []
        for near in (True, False):
            z = z_scores(runs[name], medium, edges=EDGES[name], near=near)
            cells.append(
                f"{z.size} | {np.mean(z > 3) * 100:.1f} % | {np.mean(z > 5) * 100:.1f} %" if z.size else "0 | - | -"
            )
        print(f"| {name} | {cells[0]} | {cells[1]} |")

    # --- inclusions
    print(f"\n### Inclusions (radius {RADIUS * 1e3:.0f} mm, centre {CENTRE * 1e3:.0f} mm)\n")
    print(
        "Contrast = mean estimate of the valid windows centred within 1.5 mm of the inclusion's centre over "
        "that of the valid background windows clear of it (centre more than R + W/2 away); error against the "
        "true contrast, mean over the noisy draws (noise-free in brackets).\n"
    )
    print(
        "| medium | true G0 contrast | G0 contrast (TPM) | error | rho c^2 contrast (phase velocity) | error | "
        "true tau contrast | tau contrast (TPM) |\n|---|---|---|---|---|---|---|---|"
    )
    for name in ("inclusion 3x", "inclusion 0.5x"):
        medium = media[name]
        inc = medium.regions[0]
        true_g, true_t = inc.G0 / medium.G0, inc.tau / medium.tau

        def pv_contrast(m, pv):
            inside = np.abs(pv["x"] - CENTRE) <= 1.5e-3
            outside = np.abs(pv["x"] - CENTRE) > RADIUS + W / 2
            return pv["G"][inside].mean() / pv["G"][outside].mean()

        cg = [inclusion_contrast(m, m.params["G0"], W) for m, _ in runs[name]]
        ct = [inclusion_contrast(m, m.params["tau"], W) for m, _ in runs[name]]
        cp = [pv_contrast(m, pv) for m, pv in runs[name]]
        print(
            f"| {name} | {true_g:.2f} | {fmt(np.nanmean(cg[1:]), '.2f')} ({fmt(cg[0], '.2f')}) | "
            f"{fmt((np.nanmean(cg[1:]) / true_g - 1) * 100, '+.0f')} % | {np.mean(cp[1:]):.2f} ({cp[0]:.2f}) | "
            f"{(np.mean(cp[1:]) / true_g - 1) * 100:+.0f} % | {true_t:.2f} | {fmt(np.nanmean(ct[1:]), '.2f')} "
            f"({fmt(ct[0], '.2f')}) |"
        )

    # --- uniform
    print("\n### Uniform medium (2 kPa, 0.5 ms)\n")
    print(
        "Per noisy draw: the spread (std over the valid windows) of the estimates over the mean reported std; "
        "mean over draws.\n"
    )
    print(
        "| parameter | mean abs error | spread / reported std | spread / noise std | spread / own std | valid |\n"
        "|---|---|---|---|---|---|"
    )
    for n, true in (("G0", 2000.0), ("tau", 0.5e-3)):
        ratio = {"reported": [], "noise": [], "own": []}
        err, val = [], []
        for m, _ in runs["uniform"][1:]:
            ok = m.valid
            val.append(ok.mean())
            if ok.sum() >= 3:
                spread = np.std(m.params[n][ok], ddof=1)
                for kind, got in ratio.items():
                    got.append(spread / np.mean(std_of(m, n, kind)[ok]))
                err.append(np.abs(m.params[n][ok] / true - 1).mean() * 100)
        print(
            f"| {n} | {fmt(np.mean(err))} % | "
            + " | ".join(fmt(np.mean(r), ".2f") for r in ratio.values())
            + f" | {np.mean(val) * 100:.0f} % |"
        )
    return summary


#: the paths of :func:`section_targets`, the default first
TARGET_PATHS = ("uniform", "layered", "inclusion", "auto")


def _target_rows(maps: dict, media, window: float) -> list[tuple[str, str, Any, list[float]]]:
    """(measure, target, test, one value per path) of :func:`section_targets`; ``maps[path][medium]``
    the noise-free map then the noisy ones."""
    W, rows = window, []
    two = media["two regions"]

    def per_path(fn) -> list[float]:
        return [fn(maps[p]) for p in TARGET_PATHS]

    def far(k: int):
        def fn(by: dict) -> float:
            got = []
            for m in by["two regions"][1:]:
                sel = (m.x - INTERFACE) > W
                got.append(region_errors(m, two.profile(m.x), sel)[k])
            return float(np.nanmean(got) if k < 2 else np.mean(got) * 100)

        return fn

    def width(by: dict) -> float:
        runs = by["two regions"]
        mean_g = mean_valid_profile(runs[1:], "G0")
        return edge_width(runs[0].x, mean_g, 2000.0, 6000.0) / W

    rows.append(("two regions, far windows: G0 error (%)", "<= 5", lambda v: v <= 5, per_path(far(0))))
    rows.append(("two regions, far windows: tau error (%)", "<= 15", lambda v: v <= 15, per_path(far(1))))
    rows.append(("two regions, far windows: valid (%)", ">= 50", lambda v: v >= 50, per_path(far(2))))
    rows.append(("two regions: 10-90 % edge width (W)", "<= 1.5", lambda v: v <= 1.5, per_path(width)))
    for name, medium in media.items():
        for limit, target, test in ((3, "<= 2", lambda v: v <= 2), (5, "0", lambda v: v == 0)):

            def beyond(by: dict, name=name, medium=medium, limit=limit) -> float:
                z = z_scores([(m, None) for m in by[name]], medium)
                return float(np.mean(z > limit) * 100) if z.size else math.nan

            rows.append((f"{name}: valid windows x parameters > {limit} std (%)", target, test, per_path(beyond)))
    for name in ("inclusion 3x", "inclusion 0.5x"):
        inc = media[name].regions[0]
        for n, true in (("G0", inc.G0 / media[name].G0), ("tau", inc.tau / media[name].tau)):

            def contrast(by: dict, name=name, n=n, true=true) -> float:
                c = [inclusion_contrast(m, m.params[n], W) for m in by[name][1:]]
                return float((np.nanmean(c) / true - 1) * 100) if np.isfinite(c).any() else math.nan

            if n == "G0":
                rows.append(
                    (f"{name}: G0 contrast error (%)", "within +-20", lambda v: abs(v) <= 20, per_path(contrast))
                )
            else:
                rows.append((f"{name}: tau contrast error (%)", "reported", None, per_path(contrast)))
    for n in ("G0", "tau"):

        def ratio(by: dict, n=n) -> float:
            return uniform_spread(by["uniform"][1:], n)

        rows.append((f"uniform: {n} spread / reported std", "0.5-1.5", lambda v: 0.5 <= v <= 1.5, per_path(ratio)))
    return rows


def section_targets(acq, media, vs, draws: int, window: float) -> None:
    print(f"\n## The targets, each path (noise-free and {draws} noisy draws)\n")
    print(
        "The targets of the maps (two regions: the windows centred more than W from the interface, their mean "
        "abs error over the valid windows; the edge width of the mean noisy G0 profile; every medium: the share "
        "of the valid windows x parameters more than 3 and 5 reported std off the truth, pooled over the noisy "
        "draws; inclusions: the contrast of the tables above; uniform: the spread of a draw's valid estimates "
        "over their mean reported std), mean over the noisy draws where not pooled, for the default map and "
        "each `MapOptions.path`. A value in bold misses its target.\n"
    )
    maps: dict = {}
    times: dict = {}
    for path in TARGET_PATHS:
        maps[path], times[path] = {}, []
        for name in media:
            runs, t = _timed_maps(acq, vs[name], draws, MapOptions(window=window, path=path))
            maps[path][name] = runs
            times[path].append(t)
    rows = _target_rows(maps, media, window)
    heads = [f"`{p}`" + (" (default)" if p == "uniform" else "") for p in TARGET_PATHS]
    print("| measure | target | " + " | ".join(heads) + " |")
    print("|---|---|" + "---|" * len(heads))
    missed = {p: [] for p in TARGET_PATHS}
    for label, target, test, values in rows:
        cells = []
        for p, v in zip(TARGET_PATHS, values):
            text = fmt(v, ".2f" if "(W)" in label or "spread" in label else ".1f")
            if test is not None and not (np.isfinite(v) and test(v)):
                missed[p].append(label)
                text = f"**{text}**"
            cells.append(text)
        print(f"| {label} | {target} | " + " | ".join(cells) + " |")
    print()
    for p in TARGET_PATHS:
        t = float(np.mean(times[p]))
        if missed[p]:
            print(f"`{p}` misses {len(missed[p])} of the targets ({'; '.join(missed[p])}); {t:.1f} s a map (mean).\n")
        else:
            print(f"`{p}` meets every target; {t:.1f} s a map (mean).\n")


def section_windows(acq, media, vs, draws: int) -> None:
    print("\n## Window width\n")
    print(
        f"Mean over {draws} noisy draws: region errors (windows more than W from the interface, valid ones), the "
        "10-90 % edge width of the mean G0 profile, and the G0 contrast of the 3x inclusion (the valid windows "
        "centred within 1.5 mm of its centre over the valid background windows clear of it).\n"
    )
    print(
        "| W | near windows | near G0 / tau error | far windows | far G0 / tau error | edge width | "
        "3x inclusion G0 contrast |\n|---|---|---|---|---|---|---|"
    )
    for w in (4e-3, 6e-3, 8e-3):
        two = run_maps(acq, vs["two regions"], draws, w)[1:]
        inc = run_maps(acq, vs["inclusion 3x"], draws, w)[1:]
        cells = []
        for side in (-1, +1):
            errs = []
            for m, _ in two:
                sel = (m.x - INTERFACE) * side > w
                errs.append(region_errors(m, media["two regions"].profile(m.x), sel))
            n = int(((two[0][0].x - INTERFACE) * side > w).sum())
            eg, et = np.nanmean([e[0] for e in errs]), np.nanmean([e[1] for e in errs])
            cells.append(f"{n} | {fmt(eg)} / {fmt(et)} %")
        mean_g = mean_valid_profile([m for m, _ in two], "G0")
        width = edge_width(two[0][0].x, mean_g, 2000.0, 6000.0)
        cg = [inclusion_contrast(m, m.params["G0"], w) for m, _ in inc]
        print(
            f"| {w * 1e3:.0f} mm | {cells[0]} | {cells[1]} | {fmt(width * 1e3, '.2f')} mm "
            f"({fmt(width / w, '.2f')} W) | {fmt(np.nanmean(cg), '.2f')} (true 3) |"
        )


def _medium_iq(acq, medium, depth: tuple[float, float], seed: int, line: dict | None = None):
    """Synthetic IQ (7.6 MHz, 40 dB echo SNR, 20 mm focus) of a medium's line-push displacement
    (:func:`tpm_torch.heterogeneous.displacement_field`, the same at every depth); ``line`` keeps
    the displacement between calls for one medium."""
    from tpm_torch.heterogeneous import displacement_field
    from tpm_torch.iqsim import simulate_iq

    line = {} if line is None else line

    def field(x, t, depths):
        if "u" not in line:
            line["u"] = displacement_field(medium, x, t, np.zeros(1))[:, 0]
        return np.broadcast_to(line["u"][:, None, :], (t.size, depths.size, x.size)).copy()

    iq, _ = simulate_iq(
        "kv",
        {"G0": medium.G0, "tau": medium.tau},
        acq.replace(push_sigma_z=None),
        field=field,
        depth=depth,
        snr_db=40.0,
        seed=seed,
    )
    return iq


_TRACKED: dict = {}


def tracked_maps(acq, medium, draws: int) -> list:
    """The default maps of ``draws`` tracked IQ draws of ``medium`` (:func:`_medium_iq`, seeds 3000,
    3001, ...), made once per medium and number of draws for every section that reads them."""
    from tpm_torch.tracking import track

    key = (repr(medium), draws)
    if key not in _TRACKED:
        line: dict = {}
        maps = []
        for seed in range(draws):
            iq = _medium_iq(acq, medium, (19e-3, 21e-3), 3000 + seed, line)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                maps.append(local_map(track(iq)))
        _TRACKED[key] = maps
    return _TRACKED[key]


def section_tracked(acq, media, draws: int) -> None:
    from tpm_torch.tracking import track

    print(f"\n## Tracked synthetic IQ at 40 dB ({draws} draw{'s' if draws != 1 else ''} of speckle and noise)\n")
    print(
        "The media's displacement (`tpm_torch.heterogeneous.displacement_field`, a line push) imaged as IQ "
        "(`simulate_iq(field=...)`: 7.6 MHz, 60 % bandwidth, 8 um peak, depths 19-21 mm around a 20 mm focus, "
        "echo SNR 40 dB), tracked with the default settings (`track`), mapped with the defaults (the reflection "
        "gate, `MapOptions.change_gate='reflection'`), with the whole record (`change_gate=0`), with the change "
        f"gate at {GATES[1]:g}, with the layered path (`MapOptions(path='layered')`) and, for the two regions, "
        f"with the record gate at {GATES[1]:g}. Same definitions as above.\n"
    )
    print("| medium | valid | near G0 / tau error | far G0 / tau error | G0 contrast (true) |\n|---|---|---|---|---|")
    W = 6e-3
    calibration = []
    for name in ("two regions", "inclusion 3x"):
        medium = media[name]
        maps, whole, gated, changed, layered = [], [], [], [], []
        line: dict = {}
        for seed in range(draws):
            iq = _medium_iq(acq, medium, (19e-3, 21e-3), 3000 + seed, line)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                tracked = track(iq)
                maps.append(local_map(tracked))
                whole.append(local_map(tracked, map_options=MapOptions(change_gate=0)))
                changed.append(local_map(tracked, map_options=MapOptions(change_gate=GATES[1])))
                layered.append(local_map(tracked, map_options=MapOptions(path="layered")))
                if name == "two regions":
                    gated.append(local_map(tracked, map_options=MapOptions(gate=GATES[1], change_gate=0)))
        rows = [(name, maps), (f"{name}, whole record", whole), (f"{name}, change gate {GATES[1]:g}", changed)]
        rows.append((f"{name}, layered path", layered))
        for label, runs in ((name, maps), (f"{name}, layered path", layered)):
            calibration.append((label, z_scores([(None, None)] + [(m, None) for m in runs], medium)))
        if name == "two regions":
            rows.insert(2, (f"{name}, gate {GATES[1]:g}", gated))
            for label, runs in rows:
                valid = np.mean([m.valid.mean() for m in runs])
                cells = []
                for side in (-1, +1):
                    errs = [region_errors(m, medium.profile(m.x), (m.x - INTERFACE) * side > W) for m in runs]
                    cells.append(f"{fmt(np.nanmean([e[0] for e in errs]))} / {fmt(np.nanmean([e[1] for e in errs]))} %")
                print(f"| {label} | {valid * 100:.0f} % | {cells[0]} | {cells[1]} | - |")
        else:
            true = medium.regions[0].G0 / medium.G0
            for label, runs in rows:
                valid = np.mean([m.valid.mean() for m in runs])
                cg = [inclusion_contrast(m, m.params["G0"], W) for m in runs]
                print(f"| {label} | {valid * 100:.0f} % | - | - | {fmt(np.nanmean(cg), '.2f')} ({true:.2f}) |")
    print(
        "\nThe reported std against the error on the tracked data: the valid windows x parameters of every draw "
        "(median abs error / std: about 0.67 for a calibrated Gaussian std).\n"
    )
    uniform = tracked_maps(acq, media["uniform"], draws)
    calibration.insert(0, ("uniform", z_scores([(None, None)] + [(m, None) for m in uniform], media["uniform"])))
    spread = {n: uniform_spread(uniform, n) for n in ("G0", "tau")}
    print("| medium | valid windows x parameters | > 3 std | > 5 std | median abs error / std |\n|---|---|---|---|---|")
    for label, z in calibration:
        if z.size:
            share = f"{np.mean(z > 3) * 100:.1f} % | {np.mean(z > 5) * 100:.1f} %"
            print(f"| {label} | {z.size} | {share} | {np.median(z):.2f} |")
    print(
        "\nThe uniform medium's map, as in the targets (the spread of a draw's valid estimates over their mean "
        f"reported std, mean over the draws; target 0.5-1.5): G0 {fmt(spread['G0'], '.2f')}, tau "
        f"{fmt(spread['tau'], '.2f')}.\n"
    )


def section_tracked_disc(acq, media, draws: int) -> None:
    from tpm_torch.tracking import track

    print(f"\n## The inclusion path on tracked synthetic IQ at 40 dB ({draws} draws of speckle and noise)\n")
    print(
        "The inclusions imaged and tracked as in the previous section (same seeds), mapped with the defaults and "
        "with `MapOptions(path='inclusion')`: the share of valid windows, the window contrast of the tables above "
        "(mean over the draws where it is defined, their number in brackets) and the fitted disc's (its medium over "
        "the background's true one; mean over the draws that fitted one) with its centre and radius.\n"
    )
    print("| medium | map | valid | window G0 / tau contrast | fitted disc: G0 / tau contrast | centre / radius (mm) |")
    print("|---|---|---|---|---|---|")
    for name in ("inclusion 3x", "inclusion 0.5x"):
        medium = media[name]
        disc = medium.regions[0]
        runs: dict[str, list] = {"defaults": [], "inclusion path": []}
        line: dict = {}
        for seed in range(draws):
            iq = _medium_iq(acq, medium, (19e-3, 21e-3), 3000 + seed, line)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                tracked = track(iq)
                runs["defaults"].append(local_map(tracked))
                runs["inclusion path"].append(local_map(tracked, map_options=MapOptions(path="inclusion")))
        truth = f"{disc.G0 / medium.G0:.2f} / {disc.tau / medium.tau:.2f}"
        for label, ms in runs.items():
            valid = np.mean([m.valid.mean() for m in ms]) * 100
            con = [[inclusion_contrast(m, m.params[n], m.window) for m in ms] for n in ("G0", "tau")]
            ok = np.isfinite(con[0]) & np.isfinite(con[1])
            window = f"{np.mean(np.asarray(con[0])[ok]):.2f} / {np.mean(np.asarray(con[1])[ok]):.2f} ({ok.sum()})"
            fitted = [
                [m.quality[f"disc_{k}"][i[0]] for k in ("G0", "tau", "centre", "radius")]
                for m in ms
                if (i := np.flatnonzero(np.isfinite(m.quality["disc_centre"]))).size
            ]
            if fitted:
                f = np.mean(fitted, 0)
                disc_cells = (
                    f"{f[0] / medium.G0:.2f} / {f[1] / medium.tau:.2f} ({len(fitted)})",
                    f"{f[2] * 1e3:.2f} / {f[3] * 1e3:.2f}",
                )
            else:
                disc_cells = ("-", "-")
            print(f"| {name} (true {truth}) | {label} | {valid:.0f} % | {window} | {disc_cells[0]} | {disc_cells[1]} |")


def _reached_row(label: str, maps: list, medium: Medium, first: float | None, noisy_from: int = 1) -> tuple:
    """(printed row, beyond-3 shares marked / unmarked, beyond-5 shares) of :func:`section_reached`
    for ``maps`` (the noise-free map first where ``noisy_from`` is 1)."""
    noisy = maps[noisy_from:]
    fired, at = 0, []
    z = {True: [], False: []}
    for m in noisy:
        truth = medium.profile(m.x)
        mark = np.isfinite(m.quality["change_reached"])
        fired += bool((mark & m.valid).any())
        if mark.any():
            at.append(float(np.nanmedian(m.quality["change_reached"])))
        for n in ("G0", "tau"):
            for side in (True, False):
                ok = m.valid & (mark == side)
                z[side].extend(np.abs(m.params[n][ok] - truth[n][ok]) / m.std[n][ok])
    zs = {k: np.asarray(v) for k, v in z.items()}

    def share(side: bool, limit: float) -> float:
        return float(np.mean(zs[side] > limit) * 100) if zs[side].size else math.nan

    change = f"{first * 1e3:.1f} mm" if first is not None else "none"
    where = f"{np.median(at) * 1e3:.1f} mm" if at else "-"
    cells = " | ".join(f"{zs[side].size} | {fmt(share(side, 3))} | {fmt(share(side, 5))}" for side in (True, False))
    row = f"| {label} | {change} | {fired} of {len(noisy)} | {where} | {cells} |"
    return row, share(True, 3), share(False, 3), share(False, 5), zs[True].size, zs[False].size


def section_reached(acq, media, vs, draws: int, tracked_draws: int) -> None:
    from map_media import MORE_FIRST_CHANGE

    print(f"\n## Windows that reach a change of the medium (noise-free and {draws} noisy draws)\n")
    print(
        "Every medium of the tables above, the further media and three media on another grid (lines from 1.5 mm "
        "every 0.2 mm, frames every 0.08 ms: `benchmarks.map_media.other_media`, on which no setting was tuned) "
        "mapped with the defaults, and three media as tracked synthetic IQ at 40 dB (as in the tracked section, "
        f"{tracked_draws} draws of speckle and noise). Marked: the valid windows whose lines reach the change "
        "of the medium that the map finds ahead of its uniform near medium (`quality['change_reached']`, the "
        "warning of `local_map`); fired: the noisy draws where the map marks any; located: the median over "
        "those draws of the change's x. Beyond 3 / 5 std: the share of the valid windows x parameters more "
        "than 3 / 5 reported std off the medium at the window's centre, pooled over the noisy draws.\n"
    )
    print(
        "| medium | first change | fired | located | marked: windows x parameters | > 3 std (%) | > 5 std (%) | "
        "unmarked: windows x parameters | > 3 std (%) | > 5 std (%) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    sets = [(media, [None, INTERFACE, CENTRE - RADIUS, CENTRE - RADIUS], acq, vs)]
    _, more, vs_more, _ = fields(verbose=False, more=True)
    sets.append((more, list(MORE_FIRST_CHANGE), acq, vs_more))
    other_acq, other, vs_other, _ = fields(verbose=False, other=True)
    sets.append((other, [10e-3, 10.5e-3, None], other_acq, vs_other))
    results = []
    for ms, firsts, a, vs in sets:
        for (name, medium), first in zip(ms.items(), firsts):
            maps = _gate_maps(a, vs[name], draws, MapOptions())
            row, *rest = _reached_row(name, maps, medium, first)
            print(row)
            results.append(rest)
    for name, first in (("uniform", None), ("two regions", INTERFACE), ("inclusion 0.5x", CENTRE - RADIUS)):
        maps = tracked_maps(acq, media[name], tracked_draws)
        row, *rest = _reached_row(f"{name}, tracked IQ", maps, media[name], first, noisy_from=0)
        print(row)
        results.append(rest)
    r = np.array(results, dtype=float)
    marked_3 = np.nansum(r[:, 0] / 100 * r[:, 3])
    total_3 = marked_3 + np.nansum(r[:, 1] / 100 * r[:, 4])
    print(
        f"\nOver these {len(results)} media the marked windows hold {marked_3:.0f} of the {total_3:.0f} valid windows "
        "x parameters more than 3 std off; the unmarked ones are more than 3 std off in at most "
        f"{np.nanmax(r[:, 1]):.1f} % and more than 5 std off in at most {np.nanmax(r[:, 2]):.1f} % of their windows "
        "x parameters on any medium.\n"
    )


def section_polish(acq, media, vs, draws: int) -> None:
    print("\n## The fit's polish in maps\n")
    print(
        f"Each medium noise-free and {draws} noisy draws, mapped with the defaults (`MapOptions.polish` off) and "
        "with the compass polish on: the window estimates that differ at all, and the wall time of all maps.\n"
    )
    print("| medium | maps | window estimates (x parameters) | differing | time, polish off | time, polish on |")
    print("|---|---|---|---|---|---|")
    for name in media:
        n_diff = n_all = 0
        times = {False: 0.0, True: 0.0}
        for d in draws_of(acq, vs[name], draws):
            got = {}
            for polish in (False, True):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0 = time.perf_counter()
                    got[polish] = local_map(d, map_options=MapOptions(polish=polish))
                    times[polish] += time.perf_counter() - t0
            for n in ("G0", "tau"):
                a, b = got[False].params[n], got[True].params[n]
                n_diff += int((~((a == b) | (np.isnan(a) & np.isnan(b)))).sum())
                n_all += a.size
        print(f"| {name} | {draws + 1} | {n_all} | {n_diff} | {times[False]:.1f} s | {times[True]:.1f} s |")


GATES = (0.0, 3.0, 4.0)
#: the gate column's rows: every window gated by each of GATES, then the change gate (only the
#: positions with a change ahead of them gated, at GATES[1])
GATE_ROWS = (
    ("0", MapOptions(change_gate=0)),
    ("reflection (default)", MapOptions()),
    *((f"{g:g}", MapOptions(gate=g, change_gate=0)) for g in GATES[1:]),
    (f"change, {GATES[1]:g}", MapOptions(change_gate=GATES[1])),
)
GATE_LINES = ((2000.0, 0.5e-3), (8000.0, 0.5e-3), (20000.0, 0.3e-3), (2000.0, 2e-3), (5000.0, 1e-3))


def _gate_maps(acq, v: np.ndarray, draws: int, mo: MapOptions) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [local_map(d, map_options=mo) for d in draws_of(acq, v, draws)]


def _gated_share(runs) -> float:
    """Share (%) of the window positions of the noisy draws' maps that were gated."""
    return float(np.mean([(m.quality["gate"] > 0).mean() for m in runs[1:]]) * 100)


def section_gate(acq, media, vs, draws: int) -> None:
    print("\n## The record gate (`MapOptions.gate`)\n")
    print(
        f"Each medium noise-free and {draws} noisy draws, mapped with the whole record (gate 0, `change_gate=0`), "
        "with the default (the reflection gate: the positions whose record holds the reflection of a change that "
        "the refined map's profile shows ahead, gated where it arrives and refitted, `change_gate='reflection'`) "
        "and with each window's record ending gate W / c after the wave's peak passes its far edge; the 'change' "
        f"rows gate (at {GATES[1]:g}) only the window positions that the learned prior's G0 profile shows a change "
        "of the medium ahead of (`MapOptions.change_gate`), the others keep the whole record. Two regions and "
        "inclusions: the definitions of the tables above (mean over the noisy draws; noise-free in brackets). "
        "Uniform lines (the analytic 2D model on the same grid, not the heterogeneous solver): mean abs error "
        "of the valid windows, their mean reported std, the share of valid windows x parameters more than 3 "
        "std off, and the median record a window keeps. Gated: the share of window positions gated (noisy "
        "draws).\n"
    )
    print("| medium | gate | near G0 / tau error | far G0 / tau error | far valid | median record | gated |")
    print("|---|---|---|---|---|---|---|")
    name = "two regions"
    for label, mo in GATE_ROWS:
        runs = _gate_maps(acq, vs[name], draws, mo)
        x = runs[0].x
        g, ta = media[name].sample(x, np.zeros_like(x))
        truth = {"G0": g, "tau": ta}
        near, far = x < INTERFACE - runs[0].window, x > INTERFACE + runs[0].window
        e = np.array([region_errors(m, truth, near)[:2] + region_errors(m, truth, far) for m in runs])
        rec = np.median(runs[0].quality["t_end"]) * 1e3
        print(
            f"| {name} | {label} | {np.nanmean(e[1:, 0]):.1f} / {np.nanmean(e[1:, 1]):.1f} % "
            f"({e[0, 0]:.1f} / {e[0, 1]:.1f}) | {np.nanmean(e[1:, 2]):.1f} / {np.nanmean(e[1:, 3]):.1f} % "
            f"({e[0, 2]:.1f} / {e[0, 3]:.1f}) | {e[1:, 4].mean() * 100:.0f} % | {rec:.1f} ms | "
            f"{_gated_share(runs):.0f} % |"
        )
    print("\n| medium | gate | G0 contrast (true) | tau contrast (true) | valid | gated |\n|---|---|---|---|---|---|")
    for name in ("inclusion 3x", "inclusion 0.5x"):
        inside = media[name].regions[0]
        for label, mo in GATE_ROWS:
            runs = _gate_maps(acq, vs[name], draws, mo)
            c = np.array([[inclusion_contrast(m, m.params[n], m.window) for n in ("G0", "tau")] for m in runs])
            valid = np.mean([m.valid.mean() for m in runs[1:]]) * 100
            print(
                f"| {name} | {label} | {c[1:, 0].mean():.2f} ({c[0, 0]:.2f}; {inside.G0 / BACKGROUND[0]:.2f}) | "
                f"{c[1:, 1].mean():.2f} ({c[0, 1]:.2f}; {inside.tau / BACKGROUND[1]:.2f}) | {valid:.0f} % | "
                f"{_gated_share(runs):.0f} % |"
            )
    print(
        "\n| uniform line | gate | G0 / tau error | reported std G0 / tau | > 3 std | valid | median record | gated |"
        "\n|---|---|---|---|---|---|---|---|"
    )
    for G, tau in GATE_LINES:
        p = {"G0": torch.tensor([G], dtype=torch.float64), "tau": torch.tensor([tau], dtype=torch.float64)}
        v = tpm.simulate("kv", p, acq, dims=2)[0].numpy()
        for label, mo in GATE_ROWS:
            rows = []
            runs = _gate_maps(acq, v, draws, mo)
            for m in runs[1:]:
                ok = m.valid
                err = [np.abs(m.params[n][ok] / T - 1).mean() * 100 for n, T in (("G0", G), ("tau", tau))]
                sd = [np.mean(m.std[n][ok] / T) * 100 for n, T in (("G0", G), ("tau", tau))]
                z = np.concatenate([np.abs(m.params[n][ok] - T) / m.std[n][ok] for n, T in (("G0", G), ("tau", tau))])
                rows.append(err + sd + [np.mean(z > 3) * 100, ok.mean() * 100, np.median(m.quality["t_end"]) * 1e3])
            r = np.nanmean(np.array(rows), 0)
            print(
                f"| {G / 1e3:g} kPa, {tau * 1e3:g} ms | {label} | {r[0]:.2f} / {r[1]:.2f} % | {r[2]:.2f} / "
                f"{r[3]:.2f} % | {r[4]:.1f} % | {r[5]:.0f} % | {r[6]:.1f} ms | {_gated_share(runs):.0f} % |"
            )


def _paired(a, b) -> tuple[float, float, float, float]:
    """(mean of a, mean of b, mean of b - a, its standard error) over the noisy draws (entries 1:)."""
    a, b = np.asarray(a, dtype=float)[1:], np.asarray(b, dtype=float)[1:]
    d = b - a
    return float(a.mean()), float(b.mean()), float(d.mean()), float(d.std(ddof=1) / math.sqrt(d.size))


PAIRED_GATES = ("reflection", 1.5, GATES[1])


def _gate_name(g) -> str:
    """A column's name in the draw-by-draw table."""
    return "reflection gate (default)" if g == "reflection" else f"change gate {g:g}"


def _verdict(d: float, se: float, lower: bool = True) -> str:
    """'gains' or 'loses' where a paired difference ``d`` lies beyond 2 standard errors (``lower``:
    a lower value is better), else 'within noise'."""
    if abs(d) <= 2 * se:
        return "within noise"
    return "gains" if (d < 0) == lower else "loses"


def section_change_paired(acq, media, vs, draws: int, gates: tuple = PAIRED_GATES) -> None:
    print(f"\n## The change gates against the whole record, draw by draw ({draws} noisy draws)\n")
    print(
        "Each noisy draw mapped with the whole record (`MapOptions(change_gate=0)`), with the default reflection "
        "gate (`change_gate='reflection'`: the refined map's G0 profile locates the change ahead of each window "
        "position, and a position whose record holds that change's reflection, after the incident pulse's "
        "trailing half, is gated where the reflection arrives and refitted) and with the prior-based change gate "
        "at fixed gates (`change_gate=G`); the difference of each measure is taken draw by draw and its mean "
        "given with its standard error (std of the differences over the square root of the draws), so the noise "
        "the maps share drops out. A measure of error (lower is better): the mean abs error of a region's valid "
        "windows (windows centred more than W from the interface), the 10-90 % edge width of the draw's G0 "
        "profile (valid windows), the abs error of an inclusion's contrast (the definition above), the mean abs "
        "error of the valid background windows the contrast divides by (centre more than R + W/2 from the "
        "inclusion's) and of the windows it divides (centre within 1.5 mm of the inclusion's); the share of "
        "valid windows (higher is better). Verdict: 'gains' or 'loses' where the difference is beyond 2 "
        "standard errors, else 'within noise'.\n"
    )
    head = " | ".join(f"{_gate_name(g)} | difference | verdict" for g in gates)
    print(f"| medium | measure | whole record | {head} |\n|---|---|---|" + "---|---|---|" * len(gates))
    verdicts: dict = {g: [] for g in gates}
    contrast_parts: dict = {}
    for name in media:
        opts = [("whole", MapOptions(change_gate=0))] + [(g, MapOptions(change_gate=g)) for g in gates]
        runs = {label: _gate_maps(acq, vs[name], draws, mo) for label, mo in opts}
        if name == "uniform":
            same = [
                sum(
                    all(np.array_equal(a.params[n], b.params[n], equal_nan=True) for n in ("G0", "tau"))
                    for a, b in zip(runs["whole"][1:], runs[g][1:])
                )
                for g in gates
            ]
            cells = " | ".join(f"| {k} of {draws} draws | -" for k in same)
            print(f"| uniform | maps bit-identical | {cells} |")
            continue
        rows = []  # (label, {run: [value per map]}, lower is better)
        medium = media[name]
        if name == "two regions":
            for region, side in (("near", -1), ("far", +1)):
                for j, n in enumerate(("G0", "tau")):
                    vals = {
                        k: [region_errors(m, medium.profile(m.x), side * (m.x - INTERFACE) > m.window)[j] for m in rs]
                        for k, rs in runs.items()
                    }
                    rows.append((f"{region} {n} error (%)", vals, True))
            widths = {
                k: [edge_width(m.x, np.where(m.valid, m.params["G0"], np.nan), 2000.0, 6000.0) * 1e3 for m in rs]
                for k, rs in runs.items()
            }
            rows.append(("edge width (mm)", widths, True))
        else:
            inside = medium.regions[0]
            for n, true in (("G0", inside.G0 / BACKGROUND[0]), ("tau", inside.tau / BACKGROUND[1])):
                errs = {
                    k: [abs(inclusion_contrast(m, m.params[n], m.window) - true) for m in rs] for k, rs in runs.items()
                }
                rows.append((f"{n} contrast error (true {true:.2f})", errs, True))
            for where, pick in (
                ("background", lambda m: np.abs(m.x - CENTRE) > RADIUS + m.window / 2),
                ("inside", lambda m: np.abs(m.x - CENTRE) <= 1.5e-3),
            ):
                for j, n in enumerate(("G0", "tau")):
                    errs = {
                        k: [region_errors(m, medium.profile(m.x), pick(m))[j] for m in rs] for k, rs in runs.items()
                    }
                    rows.append((f"{where} windows' {n} error (%)", errs, True))
        rows.append(("valid windows (%)", {k: [m.valid.mean() * 100 for m in rs] for k, rs in runs.items()}, False))
        for label, vals, lower in rows:
            cells = []
            a = None
            for g in gates:
                a, b, d, se = _paired(vals["whole"], vals[g])
                verdict = _verdict(d, se, lower)
                verdicts[g].append((name, label, verdict))
                if name != "two regions":
                    unchanged = bool(np.array_equal(vals["whole"][1:], vals[g][1:], equal_nan=True))
                    contrast_parts.setdefault((g, name), {})[label] = (verdict, unchanged)
                cells.append(f"{b:.3f} | {d:+.3f} +- {se:.3f} | {verdict}")
            print(f"| {name} | {label} | {a:.3f} | " + " | ".join(cells) + " |")
    print()
    # where a gate loses on a contrast: do the windows it divides lose, or only the ratio?
    for (g, name), parts in contrast_parts.items():
        lost = [lab for lab, (v, _) in parts.items() if "contrast" in lab and v == "loses"]
        if not lost:
            continue
        inside_same = all(u for lab, (_, u) in parts.items() if lab.startswith("inside"))
        background = [parts[lab][0] for lab in parts if lab.startswith("background")]
        print(
            f"The {_gate_name(g)} loses on the {name}'s {' and '.join(lab.split(' error')[0] for lab in lost)}: "
            + ("its inside windows are the whole record's in every draw" if inside_same else "its inside windows move")
            + f"; its background windows' G0 / tau errors: {' / '.join(background)}"
            + (
                ". The contrast's error grows because the background windows no longer err as the inside ones do.\n"
                if inside_same and "loses" not in background and "gains" in background
                else ".\n"
            )
        )
    for g in gates:
        losses = [f"{name} {label}" for name, label, v in verdicts[g] if v == "loses"]
        gains = [f"{name} {label}" for name, label, v in verdicts[g] if v == "gains"]
        print(
            f"The {_gate_name(g)} gains on {len(gains)} measures ({'; '.join(gains) or 'none'}) and loses on "
            f"{len(losses)} ({'; '.join(losses) or 'none'}).\n"
        )


def section_more(draws: int) -> None:
    from map_media import MORE_FIRST_CHANGE

    acq, media, vs, _ = fields(verbose=False, more=True)
    print(f"\n## The reflection gate on more media (noise-free and {draws} noisy draws)\n")
    print(
        "Media beyond the targets' (`benchmarks.map_media.more_media`, same lines, record and noise), mapped with "
        "the whole record (`change_gate=0`) and with the default reflection gate, draw by draw as above. Near: "
        "the valid windows centred more than W before the medium's first change along the line; all: every "
        "valid window, against the medium at its centre. Gated: the window positions the default gated in the "
        "noise-free map.\n"
    )
    print(
        "| medium | gated (noise-free) | measure | whole record | reflection gate | difference | verdict | "
        "noise-free: whole record | noise-free: reflection gate |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    tally = {"gains": 0, "loses": 0, "within noise": 0}
    for (name, medium), first in zip(media.items(), MORE_FIRST_CHANGE):
        opts = (("whole", MapOptions(change_gate=0)), ("r", MapOptions()))
        runs = {k: _gate_maps(acq, vs[name], draws, mo) for k, mo in opts}
        ref = runs["r"][0]
        gated = ", ".join(f"{x * 1e3:.1f}" for x, g in zip(ref.x, ref.quality["gate"]) if g > 0) or "none"
        for label, sel in (
            ("near", lambda m, first=first: m.x < first - m.window),
            ("all", lambda m: np.ones(m.x.size, bool)),
        ):
            for j, n in enumerate(("G0", "tau")):
                vals = {k: [region_errors(m, medium.profile(m.x), sel(m))[j] for m in rs] for k, rs in runs.items()}
                if not np.isfinite(vals["whole"]).any():
                    continue
                a, b, d, se = _paired(vals["whole"], vals["r"])
                verdict = _verdict(d, se)
                tally[verdict] += 1
                print(
                    f"| {name} | {gated} mm | {label} {n} error (%) | {a:.2f} | {b:.2f} | {d:+.2f} +- {se:.2f} | "
                    f"{verdict} | {vals['whole'][0]:.2f} | {vals['r'][0]:.2f} |"
                )
        vals = {k: [m.valid.mean() * 100 for m in rs] for k, rs in runs.items()}
        a, b, d, se = _paired(vals["whole"], vals["r"])
        verdict = _verdict(d, se, lower=False)
        tally[verdict] += 1
        print(
            f"| {name} | {gated} mm | valid windows (%) | {a:.1f} | {b:.1f} | {d:+.1f} +- {se:.1f} | {verdict} | "
            f"{vals['whole'][0]:.1f} | {vals['r'][0]:.1f} |"
        )
    print(
        f"\nOver these media the reflection gate gains on {tally['gains']} measures, loses on {tally['loses']} and "
        f"is within noise on {tally['within noise']}.\n"
    )


def _timed_maps(acq, v: np.ndarray, draws: int, mo: MapOptions) -> tuple[list, float]:
    """The maps of :func:`_gate_maps` and their mean wall time, s."""
    t0 = time.perf_counter()
    runs = _gate_maps(acq, v, draws, mo)
    return runs, (time.perf_counter() - t0) / len(runs)


def _beyond_3_std(runs, medium: Medium, sel) -> float:
    """Share (%) of the noisy draws' valid windows x parameters at ``sel`` more than 3 reported std off."""
    z = []
    for m in runs[1:]:
        truth = medium.profile(m.x)
        ok = m.valid & sel(m)
        for n in ("G0", "tau"):
            z.extend(np.abs(m.params[n][ok] - truth[n][ok]) / m.std[n][ok])
    return float(np.mean(np.asarray(z) > 3) * 100) if z else math.nan


def _spread_ratio(runs, layered, n: str) -> float:
    """Median over the window positions refitted in at least half of the ``layered`` maps' noisy
    draws of the spread (std over those draws) of ``runs``' valid estimates of ``n`` over their mean
    reported std (1 for a calibrated std)."""
    refit = np.array([np.isfinite(m.quality["interface"]) for m in layered[1:]])
    est = np.array([np.where(m.valid, m.params[n], np.nan) for m in runs[1:]])
    sd = np.array([np.where(m.valid, m.std[n], np.nan) for m in runs[1:]])
    ratios = []
    for j in np.flatnonzero(refit.sum(0) * 2 >= refit.shape[0]):
        ok = refit[:, j] & np.isfinite(est[:, j])
        if ok.sum() >= 3:
            ratios.append(np.std(est[ok, j], ddof=1) / np.mean(sd[ok, j]))
    return float(np.median(ratios)) if ratios else math.nan


def section_path(draws: int) -> None:
    from map_media import MORE_FIRST_CHANGE

    print(f"\n## The layered path against the uniform model, draw by draw (noise-free and {draws} noisy draws)\n")
    print(
        "Each medium mapped with the defaults (every window uniform from the push) and with "
        "`MapOptions(path='layered')` (the windows beyond a change refitted by two half-spaces, "
        "`tpm_torch.map_path`), draw by draw as above (lower is better but for the valid share). The two regions' "
        "and the inclusions' measures are those of the tables above; for the media of the previous section, near: "
        "the valid windows centred more than W before the first change, beyond: those centred more than W beyond "
        "it, all: every valid window. Beyond 3 std: the share of the valid windows x parameters (pooled over the "
        "noisy draws) more than 3 reported std off the truth; spread / reported std: at the window positions "
        "refitted in at least half of the noisy draws, the std over those draws of the valid estimates over their "
        "mean reported std (median over the positions; 1 for a calibrated std). Refitted: the window positions the "
        "noise-free map refitted; time: the mean wall time of one map.\n"
    )
    print(
        "| medium | refitted (noise-free) | measure | uniform | layered | difference | verdict | "
        "noise-free: uniform | noise-free: layered |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    tally = {"gains": [], "loses": [], "within noise": []}
    times = {"uniform": [], "layered": []}
    main = fields(verbose=False)
    more = fields(verbose=False, more=True)
    cases = [(main[0], name, main[1][name], main[2][name], INTERFACE) for name in main[1]]
    cases += [(more[0], n, more[1][n], more[2][n], first) for n, first in zip(more[1], MORE_FIRST_CHANGE)]
    for acq, name, medium, v, first in cases:
        runs, t_u = _timed_maps(acq, v, draws, MapOptions())
        lay, t_l = _timed_maps(acq, v, draws, MapOptions(path="layered"))
        times["uniform"].append(t_u)
        times["layered"].append(t_l)
        runs = {"u": runs, "l": lay}
        refit = ", ".join(f"{x * 1e3:.1f}" for x, d in zip(lay[0].x, lay[0].quality["interface"]) if np.isfinite(d))
        refit = (refit or "none") + (" mm" if refit else "")
        rows = []
        if name.startswith("inclusion"):
            inside = medium.regions[0]
            for n, true in (("G0", inside.G0 / BACKGROUND[0]), ("tau", inside.tau / BACKGROUND[1])):
                rows.append(
                    (
                        f"{n} contrast error (true {true:.2f})",
                        {
                            k: [abs(inclusion_contrast(m, m.params[n], m.window) - true) for m in rs]
                            for k, rs in runs.items()
                        },
                        True,
                    )
                )
            sels = (
                ("background", lambda m: np.abs(m.x - CENTRE) > RADIUS + m.window / 2),
                ("inside", lambda m: np.abs(m.x - CENTRE) <= 1.5e-3),
            )
        else:
            sels = (
                ("near", lambda m, first=first: m.x < first - m.window),
                ("beyond", lambda m, first=first: m.x > first + m.window),
                ("all", lambda m: np.ones(m.x.size, bool)),
            )
        for where, sel in sels:
            for j, n in enumerate(("G0", "tau")):
                vals = {k: [region_errors(m, medium.profile(m.x), sel(m))[j] for m in rs] for k, rs in runs.items()}
                if np.isfinite(vals["u"]).any() or np.isfinite(vals["l"]).any():
                    rows.append((f"{where} {n} error (%)", vals, True))
        if name == "two regions":
            rows.append(
                (
                    "edge width (mm)",
                    {
                        k: [
                            edge_width(m.x, np.where(m.valid, m.params["G0"], np.nan), 2000.0, 6000.0) * 1e3 for m in rs
                        ]
                        for k, rs in runs.items()
                    },
                    True,
                )
            )
        rows.append(("valid windows (%)", {k: [m.valid.mean() * 100 for m in rs] for k, rs in runs.items()}, False))
        for label, vals, lower in rows:
            a, b, d, se = _paired(vals["u"], vals["l"])
            if not (math.isfinite(d) and math.isfinite(se)):
                continue
            verdict = "same" if np.array_equal(vals["u"], vals["l"], equal_nan=True) else _verdict(d, se, lower)
            if verdict != "same":
                tally[verdict].append(f"{name} {label}")
            print(
                f"| {name} | {refit} | {label} | {a:.2f} | {b:.2f} | {d:+.2f} +- {se:.2f} | {verdict} | "
                f"{vals['u'][0]:.2f} | {vals['l'][0]:.2f} |"
            )
        beyond = (
            (lambda m: np.abs(m.x - CENTRE) <= RADIUS + m.window / 2)
            if name.startswith("inclusion")
            else (lambda m, first=first: m.x > first + m.window)
        )
        z_u, z_l = (_beyond_3_std(runs[k], medium, beyond) for k in ("u", "l"))
        where = "near the inclusion" if name.startswith("inclusion") else "beyond"
        print(f"| {name} | {refit} | beyond 3 std, {where} (%) | {z_u:.1f} | {z_l:.1f} | | | | |")
        for n in ("G0", "tau"):
            r_u, r_l = _spread_ratio(runs["u"], lay, n), _spread_ratio(runs["l"], lay, n)
            if math.isfinite(r_l):
                label = f"refitted windows: {n} spread / reported std"
                print(f"| {name} | {refit} | {label} | {r_u:.2f} | {r_l:.2f} | | | | |")
    print(
        f"\nThe layered path gains on {len(tally['gains'])} measures ({'; '.join(tally['gains']) or 'none'}), "
        f"loses on {len(tally['loses'])} ({'; '.join(tally['loses']) or 'none'}) and is within noise on "
        f"{len(tally['within noise'])}; where it refits nothing the maps are the same. One map takes "
        f"{np.mean(times['uniform']):.1f} s with the uniform model and {np.mean(times['layered']):.1f} s with the "
        f"layered path (mean over these media's maps; {np.max(times['layered']):.1f} s at most).\n"
    )


def section_disc(draws: int, path: str = "inclusion") -> None:
    title = {"inclusion": "inclusion path", "auto": "auto path"}[path]
    what = {
        "inclusion": "where a strip's profile departs from the near medium and returns, a disc and the background "
        "fitted by the disc's exact field and the strip's windows refitted through it, `tpm_torch.map_inclusion`",
        "auto": "each depth strip the inclusion path where it finds a disc, else the layered path",
    }[path]
    print(f"\n## The {title} against the uniform model, draw by draw (noise-free and {draws} noisy draws)\n")
    print(
        f"Each medium mapped with the defaults and with `MapOptions(path='{path}')` ({what}), draw by draw as above "
        "(lower is better but for the valid share). "
        "Inclusions: the contrast of the tables above about each inclusion's own centre and radius (valid windows "
        "centred within 1.5 mm of its centre over the valid ones centred more than R + W/2 from it), the mean abs "
        "error of those inside and background windows and of the edge windows (centred outside the disc, within "
        "R + W/2 of its centre: their truth is the background), and the share of the valid windows x parameters "
        "centred within R + W/2 of the centre more than 3 reported std off the truth (pooled over the noisy draws). "
        "Other media: every valid window against the medium at its centre. The media of the tables above, the "
        "further media and the three on another grid (lines from 1.5 mm every 0.2 mm, frames every 0.08 ms: "
        "`benchmarks.map_media.other_media`, on which no setting was tuned). Refitted: the window positions the "
        "noise-free map refitted; time: the mean wall time of one map.\n"
    )
    print(
        f"| medium | refitted (noise-free) | measure | uniform | {title} | difference | verdict | "
        f"noise-free: uniform | noise-free: {title} |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    tally: dict[str, list] = {"gains": [], "loses": [], "within noise": []}
    times: dict[str, list] = {"uniform": [], path: []}
    discs = []
    sets = fields(verbose=False), fields(verbose=False, more=True), fields(verbose=False, other=True)
    cases = [(acq, n, ms[n], vs[n]) for acq, ms, vs, _ in sets for n in ms]
    for acq, name, medium, v in cases:
        uni, t_u = _timed_maps(acq, v, draws, MapOptions())
        inc, t_i = _timed_maps(acq, v, draws, MapOptions(path=path))
        times["uniform"].append(t_u)
        times[path].append(t_i)
        runs = {"u": uni, "l": inc}
        q0 = inc[0].quality
        refit = ", ".join(
            f"{x * 1e3:.1f}"
            for x, c, d in zip(inc[0].x, q0["disc_centre"], q0["interface"])
            if np.isfinite(c) or np.isfinite(d)
        )
        refit = (refit or "none") + (" mm" if refit else "")
        disc = next((r for r in medium.regions if r.shape == "disc"), None)
        rows = []
        if disc is not None:
            for n, true in (("G0", disc.G0 / medium.G0), ("tau", disc.tau / medium.tau)):
                vals = {
                    k: [abs(inclusion_contrast(m, m.params[n], m.window, disc.x0, disc.radius) - true) for m in rs]
                    for k, rs in runs.items()
                }
                rows.append((f"{n} contrast error (true {true:.2f})", vals, True))
            sels = (
                ("background", lambda m, d=disc: np.abs(m.x - d.x0) > d.radius + m.window / 2),
                (
                    "edge",
                    lambda m, d=disc: (np.abs(m.x - d.x0) > d.radius) & (np.abs(m.x - d.x0) <= d.radius + m.window / 2),
                ),
                ("inside", lambda m, d=disc: np.abs(m.x - d.x0) <= 1.5e-3),
            )
            discs.append((name, disc, medium, inc))
        else:
            sels = (("all", lambda m: np.ones(m.x.size, bool)),)
        for where, sel in sels:
            for j, n in enumerate(("G0", "tau")):
                vals = {k: [region_errors(m, medium.profile(m.x), sel(m))[j] for m in rs] for k, rs in runs.items()}
                if np.isfinite(vals["u"]).any() or np.isfinite(vals["l"]).any():
                    rows.append((f"{where} {n} error (%)", vals, True))
        rows.append(("valid windows (%)", {k: [m.valid.mean() * 100 for m in rs] for k, rs in runs.items()}, False))
        for label, vals, lower in rows:
            # a measure undefined in a draw (no valid window inside) leaves that draw out of both
            both = np.isfinite(vals["u"]) & np.isfinite(vals["l"])
            both[0] = True
            if both[1:].sum() < 2:
                print(f"| {name} | {refit} | {label} | - | - | defined in {int(both[1:].sum())} draws | | | |")
                continue
            if not both.all():
                label = f"{label}, the {int(both[1:].sum())} draws where both are defined"
                vals = {k: np.asarray(v, dtype=float)[both] for k, v in vals.items()}
            a, b, d, se = _paired(vals["u"], vals["l"])
            verdict = "same" if np.array_equal(vals["u"], vals["l"], equal_nan=True) else _verdict(d, se, lower)
            if verdict != "same":
                tally[verdict].append(f"{name} {label}")
            print(
                f"| {name} | {refit} | {label} | {a:.2f} | {b:.2f} | {d:+.2f} +- {se:.2f} | {verdict} | "
                f"{vals['u'][0]:.2f} | {vals['l'][0]:.2f} |"
            )
        if disc is not None:
            near = lambda m, d=disc: np.abs(m.x - d.x0) <= d.radius + m.window / 2  # noqa: E731
            z_u, z_l = (_beyond_3_std(runs[k], medium, near) for k in ("u", "l"))
            print(f"| {name} | {refit} | beyond 3 std, near the inclusion (%) | {z_u:.1f} | {z_l:.1f} | | | | |")
    print(
        f"\nThe {title} gains on {len(tally['gains'])} measures ({'; '.join(tally['gains']) or 'none'}), "
        f"loses on {len(tally['loses'])} ({'; '.join(tally['loses']) or 'none'}) and is within noise on "
        f"{len(tally['within noise'])}; where it refits nothing the maps are the same. One map takes "
        f"{np.mean(times['uniform']):.1f} s with the uniform model and {np.mean(times[path]):.1f} s with the "
        f"{title} (mean over these media's maps; {np.max(times[path]):.1f} s at most).\n"
    )
    print(
        "The disc each map fitted (stage 1, `quality['disc_centre']`, `['disc_radius']`, `['disc_G0']`, "
        "`['disc_tau']` and their `_std`): mean over the noisy draws of the error and of its abs over the reported "
        "std (a calibrated std: about 0.8), the mean abs error in brackets; the fitted disc's contrast is its medium "
        "over the background's true one.\n"
    )
    print(
        "| medium | maps with a disc | centre error (mm) | radius error (mm) | disc G0 / tau error | "
        "abs error / std: centre, radius, G0, tau | G0 / tau contrast of the fitted disc (true) |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, disc, medium, inc in discs:
        got = []
        for m in inc[1:]:
            q = m.quality
            i = np.flatnonzero(np.isfinite(q["disc_centre"]))
            if i.size:
                got.append([q[f"disc_{k}"][i[0]] for k in ("centre", "radius", "G0", "tau")])
                got[-1] += [q[f"disc_{k}_std"][i[0]] for k in ("centre", "radius", "G0", "tau")]
        if not got:
            print(f"| {name} | 0 of {len(inc) - 1} | - | - | - | - | - |")
            continue
        g = np.array(got)
        truth = np.array([disc.x0, disc.radius, disc.G0, disc.tau])
        err = g[:, :4] - truth
        z = np.abs(err) / g[:, 4:]
        rel = err[:, 2:] / truth[2:] * 100
        geo = " | ".join(f"{err[:, j].mean() * 1e3:+.2f} ({np.abs(err[:, j]).mean() * 1e3:.2f})" for j in (0, 1))
        print(
            f"| {name} | {len(got)} of {len(inc) - 1} | {geo} | "
            f"{rel[:, 0].mean():+.1f} / {rel[:, 1].mean():+.1f} % ({np.abs(rel[:, 0]).mean():.1f} / "
            f"{np.abs(rel[:, 1]).mean():.1f}) | "
            + ", ".join(f"{v:.2f}" for v in z.mean(0))
            + f" | {g[:, 2].mean() / medium.G0:.2f} / {g[:, 3].mean() / medium.tau:.2f} "
            f"({disc.G0 / medium.G0:.2f} / {disc.tau / medium.tau:.2f}) |"
        )


def _first_line_model(v_w: np.ndarray, x_w: np.ndarray, dt: float, g0: float, tau: float, rho: float) -> np.ndarray:
    """The window's first line carried through a uniform Kelvin-Voigt medium to its other lines
    (2D outgoing waves: the ratio of Hankel functions H0(2)(k x) / H0(2)(k x0), x_w the lines'
    distances from the wave's source), on the record's times."""
    nt = v_w.shape[1]
    n = 4 * nt
    w = 2 * np.pi * np.fft.rfftfreq(n, dt)
    ratio = _outgoing_ratio(_kv_wavenumber(w, g0, tau, rho), x_w)
    return np.fft.irfft(np.fft.rfft(v_w[0], n=n)[None, :] * ratio, n=n, axis=-1)[:, :nt]


def _kv_wavenumber(w: np.ndarray, g0: float, tau: float, rho: float) -> np.ndarray:
    """k*(omega) of a Kelvin-Voigt medium (a tiny k at omega = 0, so the Hankel functions stay finite)."""
    k = w * np.sqrt(rho / (g0 * (1 + 1j * w * tau)))
    k[0] = 1e-12
    return k


def _outgoing_ratio(k: np.ndarray, r: np.ndarray) -> np.ndarray:
    """H0(2)(k r) / H0(2)(k r[0]) [len(r), len(k)]: a 2D outgoing wave at the distances r from its
    source, relative to the first (1 at omega = 0)."""
    from scipy.special import hankel2e

    ratio = hankel2e(0, k[None, :] * r[:, None]) / hankel2e(0, k * r[0])[None, :]
    ratio *= np.exp(-1j * k[None, :] * (r - r[0])[:, None])
    ratio[:, 0] = 1.0
    return ratio


def _long_record(lines: np.ndarray, t: np.ndarray, g0: float, tau: float, rho: float) -> np.ndarray:
    """v [nx, 2 nt] of the map's push model (2D Kelvin-Voigt, G0 ``g0``, tau ``tau``) at the
    distances ``lines`` on a record twice as long as ``t``, for the models below that filter it in
    frequency and cut it back to ``t``, so the record's end falls where the data's does."""
    dt = float(t[1] - t[0])
    a = tpm.Acquisition(
        x=tuple(lines),
        t=tuple(t[0] + dt * np.arange(2 * t.size)),
        density=rho,
        max_wave_speed=max(5.0, 2 * math.sqrt(g0 / rho)),
    )
    p = {"G0": torch.tensor([g0], dtype=torch.float64), "tau": torch.tensor([tau], dtype=torch.float64)}
    return tpm.simulate("kv", p, a)[0].numpy()


def _geometry_model(x_w: np.ndarray, r_w: np.ndarray, t: np.ndarray, g0: float, tau: float, rho: float) -> np.ndarray:
    """The map's push model with the wavefront of a source at the distances ``r_w`` instead of
    ``x_w``: each line's spectrum times the ratio of the 2D outgoing waves at r_w and at x_w
    (relative to the first line, :func:`_outgoing_ratio`), so its spectrum at the first line, which
    the wave brings from the push, is the model's own; simulated on a record twice as long and cut."""
    v = _long_record(x_w, t, g0, tau, rho)
    n = 4 * t.size
    k = _kv_wavenumber(2 * np.pi * np.fft.rfftfreq(n, float(t[1] - t[0])), g0, tau, rho)
    geometry = _outgoing_ratio(k, r_w) / _outgoing_ratio(k, x_w)
    return np.fft.irfft(np.fft.rfft(v, n=n, axis=-1) * geometry, n=n, axis=-1)[:, : t.size]


def _line_spectrum(v: np.ndarray, n: int) -> np.ndarray:
    """The rms over lines of |rfft| of v [nx, nt] padded to n samples."""
    return np.sqrt(np.mean(np.abs(np.fft.rfft(v, n=n, axis=-1)) ** 2, axis=0))


def _spectrum_model(v_w: np.ndarray, x_w: np.ndarray, t: np.ndarray, g0: float, tau: float, rho: float) -> np.ndarray:
    """The map's push model with the data's spectrum in place of its own: every line's spectrum times
    the zero-phase gain that makes the model window's spectrum (:func:`_line_spectrum` of its record)
    that of the measured window ``v_w``; simulated on a record twice as long, gained, and cut."""
    nt = t.size
    v = _long_record(x_w, t, g0, tau, rho)
    n = 4 * nt
    own = _line_spectrum(v[:, :nt], n)
    gain = _line_spectrum(v_w, n) / np.maximum(own, 1e-12 * own.max())
    return np.fft.irfft(np.fft.rfft(v, n=n, axis=-1) * gain[None], n=n, axis=-1)[:, :nt]


def _tau_doubled(loss, g0: float, tau: float) -> float:
    """How much the objective rises when tau doubles at (g0, tau), G0 held: loss(g0, 2 tau) - loss(g0, tau)."""
    return loss(np.log([g0, 2 * tau])) - loss(np.log([g0, tau]))


def _spectrum_table(rows: list) -> None:
    """The table of the windows in ``rows`` fitted by :func:`_spectrum_model` (noise-free)."""

    from tpm_torch.objective import objective

    print(
        "\nThe same windows fitted by the map's push model with the measured window's spectrum in place of its own "
        "(each line's spectrum times the zero-phase gain that makes the model window's rms line spectrum the "
        "measured one; `_spectrum_model`): what the twin peaks then read of tau comes from the window alone, "
        "not from the spectrum the wave brings. Sensitivity: how much the objective rises when tau doubles "
        "(G0 held) at each model's estimate.\n"
    )
    print(
        "| medium | x (mm) | G0 error (map) | tau error (map) | G0 error (data's spectrum) | "
        "tau error (data's spectrum) | objective rise, tau x2 (map) | objective rise, tau x2 (data's spectrum) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    tau_err: dict[str, list] = {}
    rise_ratio: dict[str, list] = {}
    for name, x_mm, t, v_w, x_w, a, fr, kr, meas, start, g_true, t_true in rows:

        def map_loss(p, x_w=x_w, a=a, fr=fr, kr=kr, meas=meas, t=t):
            q = {"G0": torch.tensor([math.exp(p[0])], dtype=torch.float64)}
            q["tau"] = torch.tensor([math.exp(p[1])], dtype=torch.float64)
            return float(objective(meas, tpm.twin_peaks(tpm.simulate("kv", q, a)[0], a, fr, kr)))

        model = lambda g0, tau, v_w=v_w, x_w=x_w, a=a, t=t: _spectrum_model(v_w, x_w, t, g0, tau, a.density)  # noqa: E731
        spectrum_loss = _window_loss(model, a, fr, kr, meas)
        (g_m, t_m), (g_s, t_s) = np.exp(start), _nelder_mead(spectrum_loss, start)
        rise_m, rise_s = _tau_doubled(map_loss, g_m, t_m), _tau_doubled(spectrum_loss, g_s, t_s)
        tau_err.setdefault(name, []).append((t_s / t_true - 1) * 100)
        rise_ratio.setdefault(name, []).append(rise_s / rise_m)
        print(
            f"| {name} | {x_mm:.1f} | {(g_m / g_true - 1) * 100:+.1f} % | {(t_m / t_true - 1) * 100:+.1f} % | "
            f"{(g_s / g_true - 1) * 100:+.1f} % | {(t_s / t_true - 1) * 100:+.1f} % | {rise_m:.2e} | {rise_s:.2e} |"
        )
    u, f = np.asarray(tau_err["uniform"]), np.asarray(tau_err["two regions"])
    print(
        f"\nWith the data's spectrum, the uniform medium's windows read tau within {np.abs(u).max():.1f} % and the "
        f"objective's rise for a doubled tau is {np.median(rise_ratio['uniform']):.2f} of the map model's (median): "
        "the window's own structure carries part of what the twin peaks see of tau. Beyond the interface the "
        f"same model reads tau {f.min():+.0f} % to {f.max():+.0f} % off: there, the structure of the window is "
        "not that of a uniform medium's window.\n"
    )


def _paraxial_distance(medium: Medium, x: np.ndarray) -> np.ndarray:
    """Radius of the wavefront of a line source at x = 0 in the medium along the line y = 0, taken as
    layered (paraxial rays, c = sqrt(G0 / rho)): R(x) = (1/c(x)) int_0^x c(s) ds; x for a uniform medium."""
    s = np.linspace(0.0, float(x.max()), 4001)
    c = np.sqrt(medium.profile(s)["G0"] / medium.density)
    path = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * np.diff(s))])
    return np.interp(x, s, path) / np.sqrt(medium.profile(x)["G0"] / medium.density)


def _layered_path_model(
    medium: Medium, x_w: np.ndarray, t: np.ndarray, g0: float, tau: float, rho: float
) -> np.ndarray:
    """The map's push model carried through the medium's path to the window, taken as layered along
    y = 0 (paraxial rays): the true medium up to its last change before the window (x_c), the window
    medium (g0, tau) from there on. The model's lines sit at R = (1/c) int_0^x c(s) ds, and its
    spectrum is multiplied by the path's transmission (the product of the normal-incidence
    coefficients 2 Z_j / (Z_j + Z_j+1), Z = sqrt(rho G*)) and exp(-i (int_0^x_c k*(s) ds -
    k* R(x_c))), the path's delay and loss in place of the model's own; simulated on a record twice
    as long and cut to the window's, so the record's end falls where the data's does."""
    x0, dt = float(x_w[0]), float(t[1] - t[0])
    s = np.linspace(0.0, x0, 2001)
    prof = medium.profile(s)
    changed = np.flatnonzero((np.diff(prof["G0"]) != 0) | (np.diff(prof["tau"]) != 0))
    x_c = float(s[changed[-1] + 1]) if changed.size else 0.0
    s = s[s <= x_c] if changed.size else s[:1]
    gs, ts = prof["G0"][: s.size], prof["tau"][: s.size]
    c, cw = np.sqrt(gs / rho), math.sqrt(g0 / rho)
    r_c = float(np.sum(0.5 * (c[1:] + c[:-1]) * np.diff(s))) / cw
    v = _long_record(r_c + (x_w - x_c), t, g0, tau, rho)
    if not changed.size:
        return v[:, : t.size]
    n = 4 * t.size
    w = 2 * np.pi * np.fft.rfftfreq(n, dt)
    w[0] = w[1] * 1e-6
    k = w[:, None] * np.sqrt(rho / (gs[None] * (1 + 1j * w[:, None] * ts[None])))  # [nw, ns]
    moduli = np.concatenate([gs[None] * (1 + 1j * w[:, None] * ts[None]), (g0 * (1 + 1j * w * tau))[:, None]], 1)
    z = np.sqrt(rho * moduli)
    trans = np.prod(2 * z[:, :-1] / (z[:, :-1] + z[:, 1:]), axis=1)
    phase = np.sum(0.5 * (k[:, 1:] + k[:, :-1]) * np.diff(s)[None], axis=1)
    kw = w * np.sqrt(rho / (g0 * (1 + 1j * w * tau)))
    filt = trans * np.exp(-1j * (phase - kw * r_c))
    filt[0] = abs(filt[1])
    return np.fft.irfft(np.fft.rfft(v, n=n, axis=-1) * filt[None], n=n, axis=-1)[:, : t.size]


class _Layered:
    """A medium of two layers along x (``near`` up to ``x_c``, ``far`` beyond; (G0 Pa, tau s) each),
    for :func:`_layered_path_model` (its ``profile`` and ``density`` only)."""

    def __init__(self, near: tuple, far: tuple, x_c: float, density: float) -> None:
        self.near, self.far, self.x_c, self.density = near, far, x_c, density

    def profile(self, x: np.ndarray) -> dict:
        x = np.asarray(x, dtype=float)
        return {n: np.where(x < self.x_c, a, b) for n, a, b in zip(("G0", "tau"), self.near, self.far)}


class _MapProfile:
    """A map's own estimates as the medium along the line (for :func:`_layered_path_model`): the
    valid windows centred before ``upto`` (m), each standing for the medium nearest its centre."""

    def __init__(self, m, upto: float, density: float) -> None:
        ok = m.valid & (m.x < upto)
        self.xc, self.density = m.x[ok], density
        self.g0, self.tau = m.params["G0"][ok], m.params["tau"][ok]

    def profile(self, x: np.ndarray) -> dict:
        j = np.argmin(np.abs(np.asarray(x, dtype=float)[:, None] - self.xc[None]), axis=1)
        return {"G0": self.g0[j], "tau": self.tau[j]}


def _map_path(m, window: float) -> tuple[tuple, float]:
    """The path a map gives a layered two-region medium: the near medium (median G0 and tau of its
    valid windows centred more than W before the true interface) and the interface (where its
    log G0 profile first crosses the mean of the two regions' median log G0, interpolated)."""
    ok = m.valid
    near = ok & (m.x < INTERFACE - window)
    far = ok & (m.x > INTERFACE + window)
    g1, t1 = float(np.median(m.params["G0"][near])), float(np.median(m.params["tau"][near]))
    lg = np.log(m.params["G0"])
    mid = 0.5 * (math.log(g1) + float(np.median(lg[far])))
    j = int(np.flatnonzero(ok[:-1] & ok[1:] & (lg[:-1] < mid) & (lg[1:] >= mid))[0])
    x_c = m.x[j] + (mid - lg[j]) / (lg[j + 1] - lg[j]) * (m.x[j + 1] - m.x[j])
    return (g1, t1), float(x_c)


def _window_loss(model, a, fr, kr, meas):
    """Eq. 23 between the measured peaks ``meas`` and those of ``model(G0, tau)`` (v [nx, nt] on the
    window's acquisition ``a`` and ranges), as a function of the log parameters (1e3 where the model
    is not finite)."""
    from tpm_torch.objective import objective

    def loss(p) -> float:
        vm = model(math.exp(p[0]), math.exp(p[1]))
        if not np.all(np.isfinite(vm)):
            return 1e3
        return float(objective(meas, tpm.twin_peaks(torch.from_numpy(np.ascontiguousarray(vm)), a, fr, kr)))

    return loss


def _nelder_mead(loss, start: np.ndarray) -> tuple:
    """(G0, tau) where Nelder-Mead from the log parameters ``start`` ends on ``loss``."""
    from scipy.optimize import minimize

    r = minimize(loss, start, method="Nelder-Mead", options={"xatol": 1e-4, "fatol": 1e-8})
    return tuple(np.exp(r.x))


def _path_fit(medium, v_w: np.ndarray, x_w: np.ndarray, t: np.ndarray, ranges: tuple, start: np.ndarray) -> tuple:
    """(G0, tau) of one window fitted by :func:`_layered_path_model` through ``medium`` (Nelder-Mead
    from ``start``, log parameters), with the map's ranges ``(f_range, k_range)`` and processing."""
    from tpm_torch.fitting import FitOptions

    a = FitOptions.build().replace(dk=50.0, n_starts=1).acquisition(tpm.SWEData(v_w, x_w, t))
    fr, kr = ranges
    meas = tpm.twin_peaks(torch.from_numpy(v_w), a, fr, kr)
    model = lambda g0, tau: _layered_path_model(medium, x_w, t, g0, tau, a.density)  # noqa: E731
    return _nelder_mead(_window_loss(model, a, fr, kr, meas), start)


def section_path_noisy(acq, media, vs, draws: int, near_gate: float = 1.0) -> None:
    from tpm_torch.maps import window_starts

    print(f"\n## The path as the far windows' model, noisy draws (two regions, {draws} draws)\n")
    print(
        "The far windows of the two-region medium (centre more than W beyond the interface, valid in the "
        "default map) fitted as in the (path) columns above, on noisy draws: by the map, by the layered path "
        "model through the true medium, and through the path the maps themselves give (`_map_path`: the near "
        f"medium from a map with the change gate at {near_gate:g}, `MapOptions(change_gate={near_gate:g})`: "
        f"a gated window's record ends {near_gate:g} W / c after the wave's peak passes its far edge, and a "
        "reflection from an interface D beyond that edge comes back 2 D / c after it; and the interface where "
        "that map's log G0 profile crosses the mid level), and through that map's own profile (`_MapProfile`: "
        "each of its valid windows centred before the window's first line stands for the medium nearest its "
        "centre; no interface is looked for). Mean abs errors over each draw's far windows; the noise-free "
        "field's row is not in the mean.\n"
    )
    print(
        "| draw | far windows | G0 / tau error (map) | G0 / tau error (true path) | G0 / tau error (map's path) "
        "| G0 / tau error (map's profile) | map's near medium: G0 / tau error | map's interface |"
    )
    print("|---|---|---|---|---|---|---|---|")
    x, t = np.asarray(acq.x), np.asarray(acq.t)
    medium = media["two regions"]
    true_near = tuple(float(medium.profile(np.array([0.0]))[n][0]) for n in ("G0", "tau"))
    true_far = tuple(float(medium.profile(np.array([x.max()]))[n][0]) for n in ("G0", "tau"))
    rows = []
    for seed in [None, *range(1000, 1000 + draws)]:
        v = vs["two regions"] if seed is None else noisy(vs["two regions"], seed)
        d = tpm.SWEData(v, x, t)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = local_map(d)
            gated = local_map(d, map_options=MapOptions(change_gate=near_gate))
        (g1, t1), x_c = _map_path(gated, m.window)
        paths = (medium, _Layered((g1, t1), true_far, x_c, medium.density))
        n_lines, starts = window_starts(x.size, float(x[1] - x[0]), m.window, m.step)
        truth = medium.profile(m.x)
        errs = []
        for i, s0, ranges, start in far_windows(m, starts, INTERFACE):
            fits = [tuple(np.exp(start))]
            own = _MapProfile(gated, float(x[s0]), medium.density)
            fits += [
                _path_fit(pm, d.v[s0 : s0 + n_lines], x[s0 : s0 + n_lines], t, ranges, start) for pm in (*paths, own)
            ]
            errs.append([[abs(g / truth["G0"][i] - 1) * 100, abs(tt / truth["tau"][i] - 1) * 100] for g, tt in fits])
        e = np.asarray(errs).mean(0)  # [4 fits, 2 parameters]
        if seed is not None:
            rows.append(e)
        cells = " | ".join(f"{g:.1f} / {tt:.1f} %" for g, tt in e)
        print(
            f"| {seed or 'noise-free'} | {len(errs)} | {cells} | {(g1 / true_near[0] - 1) * 100:+.1f} / "
            f"{(t1 / true_near[1] - 1) * 100:+.1f} % | {x_c * 1e3:.2f} mm |"
        )
    mean = np.mean(rows, 0)
    print(f"| mean of the {draws} noisy draws | | " + " | ".join(f"{g:.1f} / {tt:.1f} %" for g, tt in mean) + " | | |")
    print(
        f"\nOver {draws} draws the far windows' mean abs tau error is {mean[0, 1]:.1f} % by the map, "
        f"{mean[1, 1]:.1f} % with the true path, {mean[2, 1]:.1f} % with the path from the maps' own "
        f"estimates and {mean[3, 1]:.1f} % through the change-gated map's own profile.\n"
    )


def section_incoming(acq, media, vs) -> None:

    from tpm_torch.fitting import FitOptions
    from tpm_torch.maps import window_starts

    print("\n## The incoming wave as the model's source (noise-free)\n")
    print(
        "Each window fitted twice with the map's ranges and processing: by the map's model (a uniform medium from "
        "the push to the window) and by a model that takes the window's own first line, the exact incoming wave, "
        "and carries it through a uniform medium to the window's other lines (2D outgoing waves, causal: the "
        "record's truncation is the data's), fitted by Nelder-Mead from the map's estimate; the (first line, "
        "R) columns carry the first line from the distance a layered medium gives its wavefront, R = (1/c(x)) "
        "int_0^x c ds (paraxial rays through the flat interface, c = sqrt(G0 / rho) of the true medium: R = x "
        "where the medium is uniform, 12 mm c1 / c2 + (x - 12 mm) beyond the interface). The (map's model, R) "
        "columns keep the map's push model and change only its wavefront: each line's spectrum times the ratio "
        "of the 2D outgoing waves at R and at x (phase and modulus, relative to the first line; "
        "`_geometry_model`), so the spectrum the model brings to the window is its own. The (path) columns keep the "
        "map's push model but carry it through the path, taken as layered: the true medium up to the interface, "
        "the window's medium beyond; its lines at that R, its spectrum times the path's normal-incidence "
        "transmission, delay and loss in place of its own up to the interface (`_layered_path_model`; where the "
        "medium is uniform, R = x and no filter: the map's own model), fitted likewise. The (path, near from the "
        "map) columns take the near medium from the noise-free map with the change gate at 3 (median G0 and tau "
        "of its valid windows centred more than W before the interface) and the true interface; the (path, "
        "interface from the map) columns the true near medium and the interface where that map's log G0 profile "
        "crosses the mean of its two regions' levels (`_map_path`). Errors against the medium at the window's "
        "centre.\n"
    )
    x, t = np.asarray(acq.x), np.asarray(acq.t)
    opts = FitOptions.build().replace(dk=50.0, n_starts=1)
    print(
        "| medium | x (mm) | G0 error (map) | tau error (map) | G0 error (first line) | tau error (first line) | "
        "G0 error (first line, R) | tau error (first line, R) | G0 error (map's model, R) | "
        "tau error (map's model, R) | G0 error (path) | tau error (path) | "
        "G0 error (path, near from the map) | tau error (path, near from the map) | "
        "G0 error (path, interface from the map) | tau error (path, interface from the map) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    far_tau: dict[str, list] = {"map": [], "geometry": [], "path": [], "near": [], "interface": []}
    spectrum_rows = []
    for name in ("uniform", "two regions"):
        v = vs[name]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            m = local_map(tpm.SWEData(v, x, t))
            if name == "two regions":
                gated = local_map(tpm.SWEData(v, x, t), map_options=MapOptions(change_gate=3.0))
                near_map, x_c_map = _map_path(gated, m.window)
                medium = media[name]
                true_near = tuple(float(medium.profile(np.array([0.0]))[n][0]) for n in ("G0", "tau"))
                true_far = tuple(float(medium.profile(np.array([x.max()]))[n][0]) for n in ("G0", "tau"))
                paths = [
                    medium,
                    _Layered(near_map, true_far, INTERFACE, medium.density),
                    _Layered(true_near, true_far, x_c_map, medium.density),
                ]
        n_lines, starts = window_starts(x.size, float(x[1] - x[0]), m.window, m.step)
        truth = media[name].profile(m.x)
        for i, s0 in enumerate(starts):
            if name == "two regions" and m.x[i] - INTERFACE <= m.window:
                continue
            x_w, v_w = x[s0 : s0 + n_lines], v[s0 : s0 + n_lines]
            a = opts.acquisition(tpm.SWEData(v_w, x_w, t))
            q = m.quality
            fr, kr = (q["f_lo"][i], q["f_hi"][i]), (q["k_lo"][i], q["k_hi"][i])
            meas = tpm.twin_peaks(torch.from_numpy(v_w), a, fr, kr)

            start = np.log([m.params["G0"][i], m.params["tau"][i]])
            spectrum_rows.append(
                (name, m.x[i] * 1e3, t, v_w, x_w, a, fr, kr, meas, start, truth["G0"][i], truth["tau"][i])
            )
            fitted = []
            for r_w in (x_w, _paraxial_distance(media[name], x_w)):
                if fitted and np.allclose(r_w, x_w, rtol=1e-12, atol=0.0):
                    fitted.append(fitted[0])  # a uniform medium: R = x, the same fit
                    continue
                model = lambda g0, tau, r_w=r_w, v_w=v_w, a=a: _first_line_model(  # noqa: E731
                    v_w, r_w, float(t[1] - t[0]), g0, tau, a.density
                )
                fitted.append(_nelder_mead(_window_loss(model, a, fr, kr, meas), start))
            (g_fl, t_fl), (g_r, t_r) = fitted
            if name == "uniform":
                # R = x, no filter: the map's own model
                path_fits = [(m.params["G0"][i], m.params["tau"][i])] * 4
            else:
                r_w = _paraxial_distance(media[name], x_w)

                model = lambda g0, tau, x_w=x_w, r_w=r_w, a=a: _geometry_model(  # noqa: E731
                    x_w, r_w, t, g0, tau, a.density
                )
                path_fits = [_nelder_mead(_window_loss(model, a, fr, kr, meas), start)]
                for medium in paths:
                    model = lambda g0, tau, x_w=x_w, a=a, medium=medium: _layered_path_model(  # noqa: E731
                        medium, x_w, t, g0, tau, a.density
                    )
                    path_fits.append(_nelder_mead(_window_loss(model, a, fr, kr, meas), start))

            def err(e: float, n: str, i: int = i, truth: dict = truth) -> float:
                return (e / truth[n][i] - 1) * 100

            paths_text = " | ".join(f"{err(g, 'G0'):+.1f} % | {err(tt, 'tau'):+.1f} %" for g, tt in path_fits)
            print(
                f"| {name} | {m.x[i] * 1e3:.1f} | {err(m.params['G0'][i], 'G0'):+.1f} % | "
                f"{err(m.params['tau'][i], 'tau'):+.1f} % | {err(g_fl, 'G0'):+.1f} % | {err(t_fl, 'tau'):+.1f} % | "
                f"{err(g_r, 'G0'):+.1f} % | {err(t_r, 'tau'):+.1f} % | {paths_text} |"
            )
            if name == "two regions":
                far_tau["map"].append(abs(err(m.params["tau"][i], "tau")))
                for key, (_, tt) in zip(("geometry", "path", "near", "interface"), path_fits):
                    far_tau[key].append(abs(err(tt, "tau")))
    g1, t1 = near_map
    print(
        f"\nThe map's path: near medium {g1:.0f} Pa, {t1 * 1e3:.3f} ms "
        f"({(g1 / true_near[0] - 1) * 100:+.1f} % / {(t1 / true_near[1] - 1) * 100:+.1f} %), interface at "
        f"{x_c_map * 1e3:.2f} mm (true {INTERFACE * 1e3:.0f} mm). Mean abs tau error of the windows beyond the "
        f"interface: {np.mean(far_tau['map']):.1f} % by the map, {np.mean(far_tau['geometry']):.1f} % by the map's "
        f"model with the wavefront at R, {np.mean(far_tau['path']):.1f} % with the true path, "
        f"{np.mean(far_tau['near']):.1f} % with the map's near medium, {np.mean(far_tau['interface']):.1f} % with "
        "the map's interface."
    )
    _spectrum_table(spectrum_rows)


def figure(acq, media, vs, path: str) -> None:
    from tpm_torch.plots import plot_map

    d = tpm.SWEData(noisy(vs["two regions"], 1000), np.asarray(acq.x), np.asarray(acq.t))
    m = local_map(d)
    xs = np.linspace(m.x[0], m.x[-1], 1001)
    plot_map(m, path, truth={"x": xs, **media["two regions"].profile(xs)})


def inclusion_figure(acq, media, vs, path: str) -> None:
    """The 0.5x inclusion (one noisy draw) mapped with the defaults and with the inclusion path, one
    profile figure each (``PATH`` and ``PATH`` with ``_default`` before its suffix)."""
    from pathlib import Path

    from tpm_torch.plots import plot_map

    d = tpm.SWEData(noisy(vs["inclusion 0.5x"], 1000), np.asarray(acq.x), np.asarray(acq.t))
    xs = np.linspace(d.x[0], d.x[-1], 1001)
    truth = {"x": xs, **media["inclusion 0.5x"].profile(xs)}
    out = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        plot_map(local_map(d, map_options=MapOptions(path="inclusion")), out, truth=truth)
        plot_map(local_map(d), out.with_name(out.stem + "_default" + out.suffix), truth=truth)


VOLUME_DEPTHS = (17e-3, 23e-3, 6)


def volume_figure(acq, media, path: str) -> None:
    """The 3x inclusion imaged as IQ (40 dB, depths 16-24 mm) and mapped from the IQ file by the CLI,
    as a user would: ``tpm map iq.npz --iq --depths 0.017 0.023 6 --plot PATH``."""
    import tempfile

    from tpm_torch.cli import main as cli
    from tpm_torch.iqio import save_iq

    iq = _medium_iq(acq, media["inclusion 3x"], (16e-3, 24e-3), 3000)
    with tempfile.TemporaryDirectory() as tmp:
        f = save_iq(f"{tmp}/iq.npz", iq)
        a, b, n = VOLUME_DEPTHS
        rc = cli(["map", str(f), "--iq", "--depths", str(a), str(b), str(n), "--plot", path, "--force", "--quiet"])
    if rc != 0:
        raise SystemExit(f"tpm map exited with {rc}")


def section_speed(acq, vs, window: float, repeats: int = 5) -> None:
    print("\n## Speed: 520 windows (26 along x, 20 depth strips)\n")
    v = vs["two regions"]
    vol = np.stack([noisy(v, 2000 + i) for i in range(20)])
    d = tpm.SWEData(vol, np.asarray(acq.x), np.asarray(acq.t), {"z": list(np.linspace(15e-3, 25e-3, 20))})
    step = 0.75e-3
    # the fit's own limits: waves up to the speed of the modulus' upper bound, L-BFGS to a gradient of 1e-7
    unlimited = MapOptions(speed_margin=0, gtol=1e-7)
    print(
        f"Wall and CPU time of `local_map` (W = {window * 1e3:.3g} mm, step {step * 1e3:.3g} mm), median of "
        f"{repeats} runs with the slowest beside it (this machine's wall times drift between runs: the reference "
        "workload below is timed in the same run). "
        "The last row maps with the fit's own limits instead of the map's (`MapOptions(speed_margin=0, "
        "gtol=1e-7)`: waves up to the speed of the modulus' upper bound, L-BFGS to a gradient of 1e-7), "
        "and the last column is the largest relative difference of its G0, tau and their std from the "
        "default map's.\n"
    )
    print("| mode | windows | wall time (median / slowest) | CPU time | valid | largest difference |")
    print("|---|---|---|---|---|---|")
    maps = {}
    medians = {}
    for label, kw, n in (
        ("prior only", dict(prior_only=True), repeats),
        ("refined", {}, repeats),
        ("refined, the fit's limits", dict(map_options=unlimited), 1),
    ):
        walls, cpus = [], []
        for _ in range(n):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                t0, c0 = time.perf_counter(), time.process_time()
                m = local_map(d, window=window, step=step, **kw)
                walls.append(time.perf_counter() - t0)
                cpus.append(time.process_time() - c0)
        maps[label] = m
        diff = "-"
        if label.startswith("refined, "):
            ref = maps["refined"]
            worst = 0.0
            for n_ in ("G0", "tau"):
                for a, b in ((m.params[n_], ref.params[n_]), (m.std[n_], ref.std[n_])):
                    ok = np.isfinite(a) & np.isfinite(b) & (b != 0)
                    worst = max(worst, float(np.max(np.abs(a[ok] / b[ok] - 1))))
            same = int((m.valid == ref.valid).sum())
            diff = f"{worst:.1e} (validity the same in {same} of {m.valid.size})"
        medians[label] = float(np.median(walls))
        wall = f"{np.median(walls):.2f} s / {max(walls):.2f} s" if n > 1 else f"{walls[0]:.2f} s"
        print(
            f"| {label} | {m.valid.size} | {wall} | {np.median(cpus):.1f} s | {m.valid.mean() * 100:.0f} % | {diff} |"
        )
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"\nPeak resident memory of the benchmark process so far: {rss:.0f} MiB.\n")
    # a fixed workload timed in the same run, so runs on a machine whose speed drifts can be compared
    p = {"G0": torch.full((64,), 2000.0, dtype=torch.float64), "tau": torch.full((64,), 5e-4, dtype=torch.float64)}
    ref = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(16):
            tpm.simulate("kv", p, acq, dims=2)
        ref.append(time.perf_counter() - t0)
    print(
        f"Reference workload in the same run (16 x 64 Kelvin-Voigt simulations on the benchmark grid, float64): "
        f"{np.median(ref):.2f} s median of {repeats}. The refined map takes {medians['refined'] / np.median(ref):.1f} "
        "times the reference workload's time: on a machine where that workload takes 0.64 s, about "
        f"{medians['refined'] / np.median(ref) * 0.64:.1f} s.\n"
    )


def _against_closed_form(medium: Medium, acq, h: float, ref, ref_peaks) -> tuple:
    """(grid, wall time s, rel. L2 over x >= 1 mm, max relative twin-peak difference) of the solver
    at node step ``h`` against the closed-form field ``ref`` and its peaks."""
    g = solver_grid(acq, [medium], h=h)
    t0 = time.perf_counter()
    v = simulate_medium(medium, acq, grid=g)[0]
    el = time.perf_counter() - t0
    sel = np.asarray(acq.x) >= 1e-3
    err = float((v - ref)[sel].norm() / ref[sel].norm())
    p = tpm.twin_peaks(v, acq, (100.0, 500.0), (500.0, 1500.0))
    dp = max(
        float(((p.f_of_k - ref_peaks.f_of_k).abs() / ref_peaks.f_of_k).max()),
        float(((p.k_of_f - ref_peaks.k_of_f).abs() / ref_peaks.k_of_f).max()),
    )
    return g, el, err, dp


def section_solver(facts: dict) -> None:
    print("## The heterogeneous solver\n")
    print(
        f"The four benchmark media: one batched run on {facts['nodes'][0]} x {facts['nodes'][1]} nodes "
        f"(h = {facts['h_mm']:.3g} mm), step {facts['dt_us']:.2f} us, {facts['seconds']:.0f} s (2 cores, float64).\n"
    )
    print("Uniform media on the paper grid against `simulate(..., dims=2)` (relative L2 over x >= 1 mm):\n")
    print("| G0, tau | h | nodes | time step | wall time | rel. L2 | max twin-peak difference |")
    print("|---|---|---|---|---|---|---|")
    acq = tpm.Acquisition.paper()
    for g0, tau in ((2000.0, 0.5e-3), (6000.0, 0.3e-3)):
        m = Medium.uniform(g0, tau)
        ref = tpm.simulate(
            "kv", {"G0": torch.tensor([g0], dtype=torch.float64), "tau": torch.tensor([tau], dtype=torch.float64)}, acq
        )[0]
        pr = tpm.twin_peaks(ref, acq, (100.0, 500.0), (500.0, 1500.0))
        for h in (0.5e-3, 0.25e-3, 0.125e-3):
            if h < 0.2e-3 and g0 > 3000:
                continue
            g, el, err, dp = _against_closed_form(m, acq, h, ref, pr)
            print(
                f"| {g0 / 1e3:.0f} kPa, {tau * 1e3:.1f} ms | {h * 1e3:.3g} mm | {g.nx} x {g.ny} | "
                f"{g.dt * 1e6:.2f} us | {el:.1f} s | {err:.2e} | {dp * 100:.2f} % |"
            )
    print(
        "\nA uniform standard linear solid (the `zener` model: G0 3 kPa, Ginf 2 kPa, beta 1000 1/s; "
        "`Medium.zener`, the relaxation mechanism's memory variables) on a 10 mm x 8 ms grid against "
        '`simulate("zener", ..., dims=2)` (the frequency route):\n'
    )
    print("| h | nodes | time step | wall time | rel. L2 | max twin-peak difference |")
    print("|---|---|---|---|---|---|")
    acq_z = tpm.Acquisition.from_grid(0.25e-3, 0.25e-3, 40, 0.0, 0.1e-3, 80)
    zp = {"G0": 3000.0, "Ginf": 2000.0, "beta": 1000.0}
    mz = Medium.zener(zp["G0"], zp["Ginf"], zp["beta"])
    ref = tpm.simulate("zener", {k: torch.tensor([v], dtype=torch.float64) for k, v in zp.items()}, acq_z)[0]
    pr = tpm.twin_peaks(ref, acq_z, (100.0, 500.0), (500.0, 1500.0))
    for h in (0.25e-3, 0.125e-3, 0.0625e-3):
        g, el, err, dp = _against_closed_form(mz, acq_z, h, ref, pr)
        default = " (default)" if abs(h - default_step(acq_z, [mz])) < 1e-12 else ""
        print(
            f"| {h * 1e3:.3g} mm{default} | {g.nx} x {g.ny} | {g.dt * 1e6:.2f} us | {el:.1f} s | {err:.2e} | "
            f"{dp * 100:.4f} % |"
        )
    print(
        "\nPlane wave at normal incidence on 2 -> 6 kPa (0.5 -> 0.3 ms): reflection and transmission at one "
        "frequency against R = (Z1 - Z2) / (Z1 + Z2), T = 2 Z1 / (Z1 + Z2), Z = sqrt(rho G*):\n"
    )
    print("| h | f | R closed form | R solver | rel. error | T closed form | T solver | rel. error |")
    print("|---|---|---|---|---|---|---|---|")
    near, far = (2000.0, 0.5e-3), (6000.0, 0.3e-3)
    freqs = (100.0, 200.0, 400.0)
    for h in (0.25e-3, 0.125e-3):
        got = interface_coefficients(near, far, freqs, h=h, interface=INTERFACE)
        for f0, r, t in zip(freqs, got["R"], got["T"]):
            w = 2 * np.pi * f0
            z1, z2 = (np.sqrt(1000 * a * (1 + 1j * w * b)) for a, b in (near, far))
            rc, tc = (z1 - z2) / (z1 + z2), 2 * z1 / (z1 + z2)
            print(
                f"| {h * 1e3:.3g} mm | {f0:.0f} Hz | {rc:.4f} | {r:.4f} | {abs(r - rc) / abs(rc):.1e} | {tc:.4f} | "
                f"{t:.4f} | {abs(t - tc) / abs(tc):.1e} |"
            )
    print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=10)
    ap.add_argument("--window", type=float, default=None, help="window width, m (default: the library's)")
    ap.add_argument("--tracked-draws", type=int, default=10, help="IQ draws of speckle and noise per medium")
    ap.add_argument(
        "--sections",
        nargs="+",
        choices=SECTIONS,
        default=SECTIONS,
    )
    ap.add_argument("--figure", metavar="PNG", help="only write the figure of docs/maps.md")
    ap.add_argument("--volume-figure", metavar="PNG", help="only write the volume figure of docs/maps.md (from IQ)")
    ap.add_argument("--inclusion-figure", metavar="PNG", help="only write the inclusion path's figures of docs/maps.md")
    args = ap.parse_args()
    torch.set_num_threads(2)
    from tpm_torch.maps import DEFAULT_WINDOW

    window = args.window or DEFAULT_WINDOW
    if args.figure or args.volume_figure or args.inclusion_figure:
        acq, media, vs, _ = fields(verbose=False)
        if args.figure:
            figure(acq, media, vs, args.figure)
        if args.inclusion_figure:
            inclusion_figure(acq, media, vs, args.inclusion_figure)
        if args.volume_figure:
            volume_figure(acq, media, args.volume_figure)
        return
    print("# Local viscoelastic maps\n")
    print(machine_line() + "\n")
    print(__doc__.split("\n\n", 2)[2].strip() + "\n")
    t0 = time.perf_counter()
    acq, media, vs, facts = fields(verbose=False)
    if "media" in args.sections:
        section_media(acq, media, vs, args.draws, window)
    if "targets" in args.sections:
        section_targets(acq, media, vs, args.draws, window)
    if "windows" in args.sections:
        section_windows(acq, media, vs, max(2, args.draws // 3))
    if "gate" in args.sections:
        section_gate(acq, media, vs, args.draws)
    if "paired" in args.sections:
        section_change_paired(acq, media, vs, args.draws)
    if "more" in args.sections:
        section_more(args.draws)
    if "path" in args.sections:
        section_path(args.draws)
    if "disc" in args.sections:
        section_disc(args.draws)
    if "auto" in args.sections:
        section_disc(args.draws, "auto")
    if "incoming" in args.sections:
        section_incoming(acq, media, vs)
        section_path_noisy(acq, media, vs, args.draws)
    if "polish" in args.sections:
        section_polish(acq, media, vs, max(2, args.draws // 3))
    if "tracked" in args.sections:
        section_tracked(acq, media, args.tracked_draws)
    if "tracked-disc" in args.sections:
        section_tracked_disc(acq, media, args.tracked_draws)
    if "reached" in args.sections:
        section_reached(acq, media, vs, args.draws, args.tracked_draws)
    if "speed" in args.sections:
        section_speed(acq, vs, window)
    if "solver" in args.sections:
        section_solver(facts)
    print(f"_(total {time.perf_counter() - t0:.0f} s)_")


if __name__ == "__main__":
    main()
