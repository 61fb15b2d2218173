"""Fit throughput: one fit at a time against fit_batch, in the same run (markdown).

    python benchmarks/fits.py [--n 64] [--singles 16] [--repeats 3] [--memory-batch 256] [--default-allocator]

Noisy paper-grid acquisitions (Kelvin-Voigt, G0 1-8 kPa and tau 0.1-1 ms log-uniform, eq. 24 noise
0.30 / 0.007), learned and grid starts. Reports time per fit, the batched speed-up, the largest
relative difference between a batched result and its single fit, iterations and evaluations, and
the peak resident memory of fit_batch on a batch of ``--memory-batch`` (a separate process). Each
time is the median of ``--repeats`` rounds that alternate the single fits and the batch, so a
change in the machine's speed during the run reaches both sides alike.
Freed memory is retained for reuse (``tpm_torch.retain_freed_memory``, as the ``tpm`` command does)
unless ``--default-allocator``; the batched learned-start fit is then also timed in a separate
process with the allocator's defaults.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
import warnings

import numpy as np
import torch
from machine import allocator_line, machine_line

from tpm_torch import Acquisition, SWEData, add_noise, fit, fit_batch, retain_freed_memory, simulate


def acquisitions(n: int, seed: int = 1) -> SWEData:
    acq = Acquisition.paper()
    rng = np.random.default_rng(seed)
    g0 = np.exp(rng.uniform(np.log(1000), np.log(8000), n))
    tau = np.exp(rng.uniform(np.log(1e-4), np.log(1e-3), n))
    v = simulate("kv", {"G0": torch.tensor(g0), "tau": torch.tensor(tau)}, acq)
    v = add_noise(v, 0.30, 0.007, generator=torch.Generator().manual_seed(seed + 1))
    return SWEData(v.numpy(), acq.x_array(), acq.t_array())


def _child(code: str) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def peak_memory(n: int, retain: bool) -> dict:
    """Run in a child process: resident memory after set-up and at the peak of fit_batch (MiB)."""
    code = (
        "import resource, json, warnings, sys; sys.path.insert(0, 'benchmarks'); warnings.simplefilter('ignore');"
        "from fits import acquisitions; from tpm_torch import fit_batch, retain_freed_memory;"
        f"_ = {retain} and retain_freed_memory();"
        f"d = acquisitions({n}); base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss;"
        "fit_batch(d, 'kv', init='learned', uncertainty='none');"
        "peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss;"
        "print(json.dumps({'base_mib': base / 1024, 'peak_mib': peak / 1024}))"
    )
    return _child(code)


def batched_default_allocator(n: int) -> float:
    """Seconds per fit of fit_batch (learned start) in a child process with the allocator's defaults."""
    code = (
        "import json, time, warnings, sys; sys.path.insert(0, 'benchmarks'); warnings.simplefilter('ignore');"
        "from fits import acquisitions; from tpm_torch import SWEData, fit_batch;"
        f"d = acquisitions({n}); fit_batch(SWEData(d.v[:4], d.x, d.t), 'kv', init='learned', uncertainty='none');"
        "t0 = time.perf_counter(); fit_batch(d, 'kv', init='learned', uncertainty='none');"
        f"print(json.dumps({{'s_per_fit': (time.perf_counter() - t0) / {n}}}))"
    )
    return _child(code)["s_per_fit"]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=64)
    ap.add_argument("--singles", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--memory-batch", type=int, default=256)
    ap.add_argument("--default-allocator", action="store_true", help="leave glibc's allocator settings as they are")
    args = ap.parse_args()
    retained = False if args.default_allocator else retain_freed_memory()
    warnings.simplefilter("ignore")
    data = acquisitions(args.n)
    singles = [SWEData(data.v[i], data.x, data.t) for i in range(args.singles)]
    print(machine_line())
    print(allocator_line(retained) + "\n")
    print(f"{args.n} noisy paper-grid acquisitions (Kelvin-Voigt, noise 0.30 / 0.007), float64 fits\n")
    print(
        "| start | one fit at a time (ms/fit) | fit_batch (ms/fit) | batched speed-up | "
        "max abs(batched / single - 1) | median iterations | median evaluations | converged |"
    )
    print("|---|---|---|---|---|---|---|---|")
    summary, spread = {}, []
    for init in ("learned", "grid"):
        fit(singles[0], "kv", init=init, uncertainty="none")  # warm caches
        t_ones, t_manys = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            one = [fit(d, "kv", init=init, uncertainty="none") for d in singles]
            t_ones.append((time.perf_counter() - t0) / len(singles))
            t0 = time.perf_counter()
            many = fit_batch(data, "kv", init=init, uncertainty="none")
            t_manys.append((time.perf_counter() - t0) / args.n)
        t_one, t_many = float(np.median(t_ones)), float(np.median(t_manys))
        spread.append(
            f"{init}: one at a time {min(t_ones) * 1e3:.0f}-{max(t_ones) * 1e3:.0f}, "
            f"fit_batch {min(t_manys) * 1e3:.0f}-{max(t_manys) * 1e3:.0f}"
        )
        diff = max(abs(a.params[k] / b.params[k] - 1) for a, b in zip(one, many) for k in a.params)
        summary[init] = (t_one, t_many)
        print(
            f"| {init} | {t_one * 1e3:.0f} | {t_many * 1e3:.0f} | {t_one / t_many:.1f}x | {diff:.1e} | "
            f"{np.median([r.nit for r in many]):.0f} | {np.median([r.nfev for r in many]):.0f} | "
            f"{sum(r.success for r in many)}/{args.n} |"
        )
    print(f"\nMedians of {args.repeats} alternating rounds; their range (ms/fit): " + "; ".join(spread) + ".")
    mem = peak_memory(args.memory_batch, retained)
    print(
        f"\nPeak resident memory of fit_batch on {args.memory_batch} acquisitions (learned start, separate "
        f"process): {mem['peak_mib']:.0f} MiB, {mem['peak_mib'] - mem['base_mib']:.0f} MiB above the "
        f"{mem['base_mib']:.0f} MiB after loading the data.\n"
    )
    (lo, lb), (go, gb) = summary["learned"], summary["grid"]
    if retained:
        t_def = batched_default_allocator(args.n)
        print(f"fit_batch, learned start, allocator defaults (separate process): {t_def * 1e3:.0f} ms/fit.\n")
    targets = [
        ("fit_batch, learned start <= 40 ms/fit", lb <= 0.040, f"{lb * 1e3:.0f} ms"),
        ("batched >= 8x faster than one at a time (learned)", lo / lb >= 8, f"{lo / lb:.1f}x"),
        ("fit_batch, grid start <= 120 ms/fit", gb <= 0.120, f"{gb * 1e3:.0f} ms"),
        ("one fit, learned start <= 120 ms", lo <= 0.120, f"{lo * 1e3:.0f} ms"),
        ("one fit, grid start <= 250 ms", go <= 0.250, f"{go * 1e3:.0f} ms"),
    ]
    for name, ok, val in targets:
        print(f"- {name}: {val} ({'met' if ok else 'missed'})")


if __name__ == "__main__":
    main()
