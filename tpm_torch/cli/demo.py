"""``tpm demo``."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .common import check_outputs


def register(sub, common) -> None:
    """Add the ``tpm demo`` parser to ``sub`` (its handler: :func:`cmd_demo`)."""
    p = sub.add_parser("demo", parents=[common], help="simulate a noisy phantom, fit it, print a table, write figures")
    p.add_argument("--out", default="tpm-demo", metavar="DIR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dims", type=int, choices=(2, 3), default=3, help="dims of the phantom's simulation")
    p.set_defaults(handler=cmd_demo)


DEMO_FILES = ("phantom.npz", "results.json", "fit_2d.png", "fit_3d.png")


def cmd_demo(args) -> int:
    import torch

    from ..acquisition import Acquisition
    from ..fitting import PAPER_RANGES, RAW_PROCESSING, fit, landscape
    from ..forward import simulate
    from ..io import SWEData, save, save_json
    from ..noise import add_noise
    from ..plots import fit_report

    out = Path(args.out)
    check_outputs(args, *(out / n for n in DEMO_FILES))
    out.mkdir(parents=True, exist_ok=True)
    truth = {"G0": 2000.0, "tau": 0.5e-3}
    sigma_z = 5e-3
    acq = Acquisition.paper(push_sigma_z=sigma_z)
    print(
        f"simulating a Kelvin-Voigt phantom (G0 {truth['G0'] / 1e3:g} kPa, tau {truth['tau'] * 1e3:g} ms), "
        f"{args.dims}D push (sigma_z {sigma_z * 1e3:g} mm), paper grid {acq.nx} x {acq.nt}, noise 0.30 / 0.007, "
        f"seed {args.seed}"
    )
    t0 = time.perf_counter()
    v = simulate(
        "kv",
        {k: torch.tensor([val], dtype=torch.float64) for k, val in truth.items()},
        acq,
        dims=args.dims,
    )
    v = add_noise(v, 0.30, 0.007, generator=torch.Generator().manual_seed(args.seed))[0]
    data = SWEData(v.numpy(), acq.x_array(), acq.t_array())
    save(out / "phantom.npz", data, {"model": "kv", "params": json.dumps(truth), "dims": args.dims})
    rows = []
    results = {}
    for dims in (2, 3):
        r = fit(data, "kv", push_sigma_z=sigma_z if dims == 3 else None, dims=dims, init="auto")
        results[dims] = r
        rows.append((f"TPM {dims}D", r))
    # the axial push length not told: estimated with the fit
    r_unknown = fit(data, "kv", push_sigma_z="unknown", init="auto")
    rows.append((f"TPM 3D, push length estimated ({r_unknown.push['sigma_z'] * 1e3:.2g} mm)", r_unknown))
    # the paper's raw processing and hand-picked ranges, for comparison
    r_raw = fit(data, "kv", *PAPER_RANGES, push_sigma_z=sigma_z, dims=3, init="auto", **RAW_PROCESSING)
    rows.append(("TPM 3D, paper's raw processing and ranges", r_raw))
    land = landscape(
        data,
        "kv",
        {"G0": np.linspace(1500, 2600, 23), "tau": np.linspace(0.25e-3, 0.8e-3, 23)},
        results[2].f_range,
        results[2].k_range,
    )
    for d, name in ((2, "fit_2d.png"), (3, "fit_3d.png")):
        shown = acq.replace(**results[d].processing)
        fit_report(results[d], data, shown, out / name, **({"land": land} if d == 2 else {}), truth=truth)
    save_json(
        out / "results.json",
        {
            "truth": truth,
            "fits": {
                **{f"{d}D": r.to_dict(peaks=True) for d, r in results.items()},
                "3D_push_unknown": r_unknown.to_dict(peaks=True),
                "3D_raw": r_raw.to_dict(peaks=True),
            },
        },
    )
    print()
    print("| fit | G0 (kPa) | tau (ms) | G0 error | tau error | objective | iterations | time (s) |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| truth | {truth['G0'] / 1e3:.3f} | {truth['tau'] * 1e3:.3f} | | | | | |")
    for name, r in rows:
        eg = 100 * (r.params["G0"] / truth["G0"] - 1)
        et = 100 * (r.params["tau"] / truth["tau"] - 1)
        print(
            f"| {name} | {r.params['G0'] / 1e3:.3f} | {r.params['tau'] * 1e3:.3f} | {eg:+.1f}% | {et:+.1f}% | "
            f"{r.fun:.4f} | {r.nit} | {r.time_s:.2f} |"
        )
    print(
        f"\nfigures: {out / 'fit_2d.png'}, {out / 'fit_3d.png'}; results: {out / 'results.json'} "
        f"(total {time.perf_counter() - t0:.1f} s)"
    )
    return 0
