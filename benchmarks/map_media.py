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


def _key(acq: tpm.Acquisition, ms: dict[str, Medium]) -> str:
    text = json.dumps([acq.describe(), [repr(m) for m in ms.values()], tpm.__version__], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def fields(verbose: bool = True) -> tuple[tpm.Acquisition, dict[str, Medium], dict[str, np.ndarray], dict]:
    """(acquisition, media, noise-free v [nx, nt] per medium, solver facts), from the cache when it
    holds this acquisition and these media."""
    acq, ms = acquisition(), media()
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
