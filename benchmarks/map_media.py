"""The heterogeneous media of the maps benchmark and their noise-free fields (cached).

    python benchmarks/map_media.py            # simulate and cache the fields (a few minutes)

Lines from 2 mm to 27 mm every 0.25 mm, frames every 0.1 ms to 20 ms, the analytic line push
(0.4 ms, push_sigma 0.3 mm), media uniform along the push (:mod:`tpm_torch.heterogeneous`).
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path

import numpy as np
import torch

import tpm_torch as tpm
from tpm_torch.heterogeneous import Medium, simulate_medium, solver_grid

CACHE = Path(__file__).with_name("cache")
BACKGROUND = (2000.0, 0.5e-3)


def acquisition() -> tpm.Acquisition:
    return tpm.Acquisition.from_grid(2e-3, 0.25e-3, 101, 0.1e-3, 0.1e-3, 200)


def media() -> dict[str, Medium]:
    return {
        "uniform": Medium.uniform(*BACKGROUND),
        "two regions": Medium.two_regions(12e-3, BACKGROUND, (6000.0, 0.3e-3)),
        "inclusion 3x": Medium.inclusion(15e-3, 3e-3, (6000.0, 0.3e-3), BACKGROUND),
        "inclusion 0.5x": Medium.inclusion(15e-3, 3e-3, (1000.0, 0.8e-3), BACKGROUND),
    }


def more_media() -> dict[str, Medium]:
    """Media beyond the targets' (``--sections more``): other interfaces, contrasts and inclusions,
    with the first change of the medium along the line (m) of each."""
    return {
        "2 -> 8 kPa at 14 mm": Medium.two_regions(14e-3, BACKGROUND, (8000.0, 0.3e-3)),
        "4 -> 1.5 kPa at 12 mm": Medium.two_regions(12e-3, (4000.0, 0.3e-3), (1500.0, 0.8e-3)),
        "2 -> 4 kPa at 16 mm": Medium.two_regions(16e-3, BACKGROUND, (4000.0, 0.5e-3)),
        "3x inclusion r 2.5 mm at 12 mm": Medium.inclusion(12e-3, 2.5e-3, (6000.0, 0.3e-3), BACKGROUND),
        "0.5x inclusion r 4 mm at 18 mm": Medium.inclusion(18e-3, 4e-3, (1000.0, 0.8e-3), BACKGROUND),
    }


def other_acquisition() -> tpm.Acquisition:
    """A grid beside the targets': lines from 1.5 mm every 0.2 mm (120), frames every 0.08 ms to 20 ms."""
    return tpm.Acquisition.from_grid(1.5e-3, 0.2e-3, 120, 0.08e-3, 0.08e-3, 250)


def other_media() -> dict[str, Medium]:
    """Media on :func:`other_acquisition` that no setting was tuned on: a 3x stiffer half-space
    close to the push, a 3x inclusion of radius 3.5 mm and a stiff uniform medium."""
    return {
        "3 -> 9 kPa at 10 mm (other grid)": Medium.two_regions(10e-3, (3000.0, 0.4e-3), (9000.0, 0.2e-3)),
        "3x inclusion r 3.5 mm at 14 mm (other grid)": Medium.inclusion(
            14e-3, 3.5e-3, (7500.0, 0.25e-3), (2500.0, 0.5e-3)
        ),
        "uniform 12 kPa (other grid)": Medium.uniform(12000.0, 0.2e-3),
    }


#: where each of :func:`more_media` first changes along the line, m
MORE_FIRST_CHANGE = (14e-3, 12e-3, 16e-3, 9.5e-3, 14e-3)


def _key(acq: tpm.Acquisition, ms: dict[str, Medium]) -> str:
    text = json.dumps([acq.describe(), [repr(m) for m in ms.values()], tpm.__version__], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fields(
    verbose: bool = True, more: bool = False, other: bool = False
) -> tuple[tpm.Acquisition, dict[str, Medium], dict[str, np.ndarray], dict]:
    """(acquisition, media, noise-free v [nx, nt] per medium, solver facts), from the cache when it
    holds this acquisition and these media (``more``: :func:`more_media` instead; ``other``:
    :func:`other_media` on :func:`other_acquisition`)."""
    if other:
        acq, ms = other_acquisition(), other_media()
    else:
        acq, ms = acquisition(), more_media() if more else media()
    path = CACHE / f"map_fields_{_key(acq, ms)}.npz"
    if path.exists():
        z = np.load(path, allow_pickle=False)
        facts = json.loads(str(z["facts"]))
        return acq, ms, {n: z[f"v{i}"] for i, n in enumerate(ms)}, facts
    g = solver_grid(acq, list(ms.values()))
    t0 = time.perf_counter()
    torch.set_num_threads(max(1, torch.get_num_threads()))
    v = simulate_medium(list(ms.values()), acq, grid=g).numpy()
    facts = {
        "h_mm": g.h * 1e3,
        "nodes": [g.nx, g.ny],
        "dt_us": g.dt * 1e6,
        "seconds": time.perf_counter() - t0,
        "media": len(ms),
    }
    if verbose:
        print(f"simulated {len(ms)} media on {g.nx} x {g.ny} nodes in {facts['seconds']:.1f} s")
    CACHE.mkdir(exist_ok=True)
    np.savez(path, facts=json.dumps(facts), **{f"v{i}": v[i] for i in range(len(ms))})
    return acq, ms, {n: v[i] for i, n in enumerate(ms)}, facts


if __name__ == "__main__":
    fields()


def far_windows(m, starts, interface: float):
    """(index, first line, (f_range, k_range), log (G0, tau)) of each valid window of the map ``m``
    (windows from ``starts``) whose centre lies more than W beyond ``interface`` (m): the far windows
    the benchmarks refit, on the map's own ranges and from its estimate."""
    q = m.quality
    for i, s0 in enumerate(starts):
        if m.x[i] - interface <= m.window or not m.valid[i]:
            continue
        ranges = ((q["f_lo"][i], q["f_hi"][i]), (q["k_lo"][i], q["k_hi"][i]))
        yield i, s0, ranges, np.log([m.params["G0"][i], m.params["tau"][i]])
