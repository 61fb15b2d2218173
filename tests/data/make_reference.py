"""Frozen reference values for tests/test_reference.py: ``python tests/data/make_reference.py``.

Float64 particle velocity on a small grid and twin peaks on the paper grid, per model, temporal
route and dims, and default fits of seeded noisy data; written to ``reference.npz`` beside this
script. Rerun only when a change of values is intended, and say so in the commit.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import torch

import tpm_torch as tpm

D = torch.float64
SIGMA_Z = 5e-3
F_RANGE, K_RANGE = (100.0, 500.0), (500.0, 1500.0)
#: (model, route, parameters) simulated in 2D and 3D
CASES = [
    ("kv", "time", {"G0": 2000.0, "tau": 5e-4}),
    ("kv", "frequency", {"G0": 2000.0, "tau": 5e-4}),
    ("springpot", "frequency", {"G0": 3000.0, "alpha": 0.3}),
    ("maxwell", "frequency", {"G0": 4000.0, "tau": 2e-3}),
    ("zener", "frequency", {"G0": 2000.0, "Ginf": 3000.0, "beta": 2000.0}),
    ("fkv", "frequency", {"G0": 2000.0, "tau": 5e-4, "alpha": 0.8}),
]
#: (model, parameters, dims) fitted with the defaults on seeded eq. 24 noise (0.30 / 0.007)
FITS = [
    ("kv", {"G0": 2000.0, "tau": 3e-4}, 2),
    ("kv", {"G0": 2000.0, "tau": 3e-4}, 3),
    ("springpot", {"G0": 3000.0, "alpha": 0.3}, 3),
]


def small() -> tpm.Acquisition:
    return tpm.Acquisition.from_grid(1e-3, 0.5e-3, 24, 0.0, 1e-4, 64, push_sigma_z=SIGMA_Z)


def paper() -> tpm.Acquisition:
    return tpm.Acquisition.paper(push_sigma_z=SIGMA_Z)


def tensors(params: dict) -> dict:
    return {n: torch.tensor([v], dtype=D) for n, v in params.items()}


def key(model: str, route: str, dims: int) -> str:
    return f"{model}_{route}_{dims}d"


def velocity(model: str, route: str, params: dict, dims: int, acq: tpm.Acquisition) -> torch.Tensor:
    return tpm.simulate(model, tensors(params), acq, dims=dims, method=route)


def noisy(model: str, params: dict, seed: int) -> tpm.SWEData:
    acq = paper()
    v = tpm.simulate(model, tensors(params), acq, dims=3)
    v = tpm.add_noise(v, 0.3, 0.007, generator=torch.Generator().manual_seed(seed))
    return tpm.SWEData(v[0].numpy(), acq.x_array(), acq.t_array())


def fit_case(i: int) -> dict:
    model, params, dims = FITS[i]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = tpm.fit(noisy(model, params, seed=10 + i), model, dims=dims, push_sigma_z=SIGMA_Z)
    return {"params": {n: float(r.params[n]) for n in r.params}, "fun": float(r.fun), "success": bool(r.success)}


def main() -> None:
    out: dict[str, np.ndarray] = {}
    for model, route, params in CASES:
        for dims in (2, 3):
            k = key(model, route, dims)
            out[f"v_{k}"] = velocity(model, route, params, dims, small())[0].numpy()
            pk = tpm.twin_peaks(velocity(model, route, params, dims, paper()), paper(), F_RANGE, K_RANGE)
            out[f"fk_{k}"] = pk.f_of_k[0].numpy()
            out[f"kf_{k}"] = pk.k_of_f[0].numpy()
    fits = [fit_case(i) for i in range(len(FITS))]
    out["fits_json"] = np.array(json.dumps(fits))
    out["version_json"] = np.array(json.dumps({"tpm_torch": tpm.__version__, "torch": torch.__version__}))
    path = Path(__file__).with_name("reference.npz")
    np.savez_compressed(path, **out)
    print(f"wrote {path} ({path.stat().st_size / 1024:.0f} KiB, {len(CASES) * 2} routes, {len(FITS)} fits)")


if __name__ == "__main__":
    main()
