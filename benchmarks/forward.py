"""Forward-model throughput on the paper's grid: twin peaks of simulated data, every route.

Prints a markdown table: per-sample time of the fused path (``Simulator.twin_peaks``, no v
formed), of v followed by ``twin_peaks`` and of v alone, single and batched (B = 256), float32 and
float64, 2D and 3D Kelvin-Voigt and the frequency route of every other model; the 3D / 2D cost again in
rounds that alternate the two (the machine's speed can change between the table's rows); the gradient
cost a fit pays; and, in the same run, a plain numpy/scipy implementation of the same computation
(complex-arithmetic modal response, J0 kernel, padded 2D FFT, argmax + parabola).

    python benchmarks/forward.py [--batch 256] [--repeats 5] [--device cpu|cuda] [--default-allocator]

Freed memory is retained for reuse (``tpm_torch.retain_freed_memory``, as the ``tpm`` command
does) unless ``--default-allocator``; the headline row is then also measured in a separate process
with the allocator's defaults.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import sys
import time

import numpy as np
import torch
from machine import allocator_line, machine_line

from tpm_torch import Acquisition, Simulator, retain_freed_memory, twin_peaks
from tpm_torch.forward import (
    ENDPOINT_TERMS,
    endpoint_correction,
    kv_moments,
    push_integrals,
    radial_kernel,
    wavenumber_grid,
)

F_RANGE, K_RANGE = (100.0, 500.0), (500.0, 1500.0)


def _timeit(fn, repeats: int) -> float:
    fn()  # warm-up (kernels, caches)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def _paired_ratio(fn_num, fn_den, rounds: int) -> tuple[float, float, float]:
    """Median, lowest and highest of fn_num's time over fn_den's in ``rounds`` rounds that alternate
    which of the two runs first, so a change in the machine's speed reaches both alike."""
    fn_num()
    fn_den()
    ratios = []
    for r in range(rounds):
        order = (("num", fn_num), ("den", fn_den)) if r % 2 == 0 else (("den", fn_den), ("num", fn_num))
        times = {}
        for name, fn in order:
            t0 = time.perf_counter()
            fn()
            if torch.cuda.is_available():
                torch.cuda.synchronize()
            times[name] = time.perf_counter() - t0
        ratios.append(times["num"] / times["den"])
    return statistics.median(ratios), min(ratios), max(ratios)


def numpy_reference(acq: Acquisition, G0: float, tau: float, quad, kern) -> tuple[np.ndarray, np.ndarray]:
    """The same computation in plain numpy/scipy (one sample)."""
    c2 = G0 / acq.density
    k = quad.kappa
    wn = np.sqrt(c2) * k
    a = 0.5 * c2 * k**2 * tau
    root = np.sqrt(a.astype(complex) ** 2 - wn**2)
    lam1, lam2 = -a + root, -a - root
    t = acq.t_array()

    def g(tt):
        tt = np.maximum(tt, 0.0)[:, None]
        with np.errstate(all="ignore"):
            out = (np.exp(lam1 * tt) - np.exp(lam2 * tt)) / (lam1 - lam2)
        out = np.where(np.abs(lam1 - lam2) < 1e-9 * wn, tt * np.exp(-a * tt), out)
        return out.real

    m = g(t) - np.where((t > acq.push_duration)[:, None], g(t - acq.push_duration), 0.0)
    v = kern @ m.T  # [nx, nt]
    # the 2D midpoint rule's endpoint error (0 in 3D), from the closed-form Kelvin-Voigt moments
    r = torch.tensor(push_integrals(t, acq.push_duration, 2 * ENDPOINT_TERMS - 1))
    moments = kv_moments(torch.tensor([c2], dtype=torch.float64), torch.tensor([tau], dtype=torch.float64), r)
    v = v + endpoint_correction(acq, quad, moments)[0].numpy()
    nfx, nft = acq.fft_shape
    spec = np.fft.ifft(np.fft.rfft(v, n=nft, axis=1), n=nfx, axis=0)[: nfx // 2 + 1]
    mag = np.abs(spec)
    df, dk = 1 / (nft * acq.dt), 2 * math.pi / (nfx * acq.dx)
    kb = np.arange(nfx // 2 + 1) * dk
    fb = np.arange(nft // 2 + 1) * df
    ks = np.nonzero((kb >= K_RANGE[0] - 1e-6) & (kb <= K_RANGE[1] + 1e-6))[0]
    fs = np.nonzero((fb >= F_RANGE[0] - 1e-6) & (fb <= F_RANGE[1] + 1e-6))[0]

    def refine(row):
        i = int(np.argmax(row[1:])) + 1
        if i >= len(row) - 1:
            return float(i)
        y0, y1, y2 = row[i - 1], row[i], row[i + 1]
        den = y0 - 2 * y1 + y2
        return i + (0.5 * (y0 - y2) / den if den < 0 else 0.0)

    f_of_k = np.array([refine(mag[j]) for j in ks]) * df
    k_of_f = np.array([refine(mag[:, i]) for i in fs]) * dk
    return f_of_k, k_of_f


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--default-allocator", action="store_true", help="leave glibc's allocator settings as they are")
    ap.add_argument("--headline", action="store_true", help=argparse.SUPPRESS)  # one row, JSON (child process)
    args = ap.parse_args()
    retained = False if args.default_allocator else retain_freed_memory()
    if args.headline:
        print(json.dumps({"ms_per_sample": headline(args) * 1e3}))
        return
    dev = torch.device(args.device)
    acq = Acquisition.paper()
    acq3 = acq.replace(push_sigma_z=5e-3)
    rng = np.random.default_rng(0)
    b_big = args.batch

    def kv_params(b, dtype):
        g0 = torch.as_tensor(np.exp(rng.uniform(np.log(1000), np.log(8000), b)), dtype=dtype, device=dev)
        tau = torch.as_tensor(np.exp(rng.uniform(np.log(1e-4), np.log(1e-3), b)), dtype=dtype, device=dev)
        return {"G0": g0, "tau": tau}

    def time_sim(sim, p, a):
        b = next(iter(p.values())).numel()

        def fused():
            with torch.inference_mode():
                sim.twin_peaks(p, F_RANGE, K_RANGE)

        def via_v():
            with torch.inference_mode():
                twin_peaks(sim(p), a, F_RANGE, K_RANGE)

        def v_only():
            with torch.inference_mode():
                sim(p)

        return _timeit(fused, args.repeats) / b, _timeit(via_v, args.repeats) / b, _timeit(v_only, args.repeats) / b

    rows = []
    for dims, a in ((2, acq), (3, acq3)):
        for dtype in (torch.float32, torch.float64):
            sim = Simulator(a, "kv", dims, "time", dtype, dev)
            for b in (1, b_big):
                rows.append(
                    (f"kv {dims}D (time route)", dtype, b, sim.kappa.numel(), *time_sim(sim, kv_params(b, dtype), a))
                )
    model_params = {
        "springpot": lambda b: {
            "G0": np.exp(rng.uniform(np.log(1000), np.log(8000), b)),
            "alpha": rng.uniform(0.1, 0.8, b),
        },
        "zener": lambda b: {"G0": np.full(b, 4000.0), "Ginf": np.full(b, 1500.0), "beta": np.exp(rng.uniform(5, 8, b))},
        "fkv": lambda b: {"G0": np.full(b, 2000.0), "tau": np.full(b, 5e-4), "alpha": rng.uniform(0.3, 0.9, b)},
        "maxwell": lambda b: {"G0": np.full(b, 3000.0), "tau": np.exp(rng.uniform(np.log(2e-3), np.log(3e-2), b))},
    }
    for model, make in model_params.items():
        sim = Simulator(acq, model, 2, "frequency", torch.float32, dev)
        p = {k: torch.as_tensor(v, dtype=torch.float32, device=dev) for k, v in make(b_big).items()}
        rows.append((f"{model} 2D (frequency route)", torch.float32, b_big, sim.kappa.numel(), *time_sim(sim, p, acq)))

    # gradient cost (what a fit pays per evaluation of one row)
    def with_grad(sim, p):
        b = next(iter(p.values())).numel()
        q = {k: v.clone().requires_grad_(True) for k, v in p.items()}

        def run():
            pk = sim.twin_peaks(q, F_RANGE, K_RANGE)
            (pk.f_of_k.sum() + pk.k_of_f.sum()).backward()

        return _timeit(run, args.repeats) / b

    sim = Simulator(acq, "kv", 2, "time", torch.float64, dev)
    t_grad1, t_grad64 = with_grad(sim, kv_params(1, torch.float64)), with_grad(sim, kv_params(64, torch.float64))
    sim_sp = Simulator(acq, "springpot", 2, "frequency", torch.float64, dev)

    def sp_params(b):
        return {k: torch.as_tensor(v, dtype=torch.float64, device=dev) for k, v in model_params["springpot"](b).items()}

    t_sp1, t_sp64 = with_grad(sim_sp, sp_params(1)), with_grad(sim_sp, sp_params(64))
    # the numpy/scipy reference, same quadrature
    quad = wavenumber_grid(acq, 2)
    kern = radial_kernel(acq, quad)
    quad3 = wavenumber_grid(acq3, 3)
    kern3 = radial_kernel(acq3, quad3)
    t_np = _timeit(lambda: numpy_reference(acq, 2000.0, 5e-4, quad, kern), args.repeats)
    t_np3 = _timeit(lambda: numpy_reference(acq3, 2000.0, 5e-4, quad3, kern3), args.repeats)
    f_np, k_np = numpy_reference(acq, 2000.0, 5e-4, quad, kern)
    sim64 = Simulator(acq, "kv", 2, "time", torch.float64)
    p1 = {"G0": torch.tensor([2000.0], dtype=torch.float64), "tau": torch.tensor([5e-4], dtype=torch.float64)}
    pk = sim64.twin_peaks(p1, F_RANGE, K_RANGE)
    dev_f = np.abs(pk.f_of_k[0].numpy() - f_np).max()
    dev_k = np.abs(pk.k_of_f[0].numpy() - k_np).max()
    t_kern = _timeit(lambda: radial_kernel(acq3, quad3), 1)
    # the 3D / 2D cost in alternating rounds (the table's rows are measured one after another)
    p_big = kv_params(b_big, torch.float32)
    sims = [Simulator(a, "kv", dims, "time", torch.float32, dev) for dims, a in ((3, acq3), (2, acq))]

    def fused_of(sim):
        def run():
            with torch.inference_mode():
                sim.twin_peaks(p_big, F_RANGE, K_RANGE)

        return run

    ratio_3d = _paired_ratio(fused_of(sims[0]), fused_of(sims[1]), 4 * args.repeats)

    print(machine_line(str(dev)))
    print(allocator_line(retained))
    print(
        f"Grid: {acq.nx} x {acq.nt} (paper), FFT {acq.fft_shape}, f {F_RANGE} Hz, k {K_RANGE} rad/m, "
        "push_sigma 0.3 mm\n"
    )
    print(
        "| forward | dtype | batch | modes | fused peaks (ms/sample) | v then twin_peaks (ms/sample) "
        "| v only (ms/sample) | fused samples/s |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, dt, b, nk, tf, tv, ts in rows:
        dts = str(dt).replace("torch.", "")
        print(f"| {name} | {dts} | {b} | {nk} | {tf * 1e3:.3f} | {tv * 1e3:.3f} | {ts * 1e3:.3f} | {1 / tf:.0f} |")
    print(f"| numpy/scipy kv 2D (v then peaks) | float64 | 1 | {quad.n} | | {t_np * 1e3:.2f} | | |")
    print(f"| numpy/scipy kv 3D (v then peaks) | float64 | 1 | {quad3.n} | | {t_np3 * 1e3:.2f} | | |")
    print()

    def row(name, dtype, b):
        return next(r for r in rows if r[0] == name and r[1] == dtype and r[2] == b)

    b2, b3 = row("kv 2D (time route)", torch.float32, b_big), row("kv 3D (time route)", torch.float32, b_big)
    s2 = row("kv 2D (time route)", torch.float32, 1)
    freq = [r for r in rows if "frequency" in r[0]]
    print(
        f"- forward + twin peaks, float32 2D batch {b_big}: {1 / b2[4]:.0f} samples/s fused "
        f"({1 / b2[5]:.0f} samples/s through v); target >= 2500: {'met' if 1 / b2[4] >= 2500 else 'missed'}"
    )
    if retained:
        cmd = [sys.executable, __file__, "--headline", "--default-allocator", "--batch", str(b_big)]
        cmd += ["--repeats", str(args.repeats), "--device", args.device]
        child = json.loads(
            subprocess.run(cmd, capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
        )
        print(
            f"- the same with the allocator's defaults (a separate process): {1e3 / child['ms_per_sample']:.0f} "
            f"samples/s fused"
        )
    r3, lo3, hi3 = ratio_3d
    print(
        f"- 3D / 2D cost (fused, batched float32, median of {4 * args.repeats} alternating rounds, range "
        f"{lo3:.2f}-{hi3:.2f}): {r3:.2f}x (target <= 1.3x: {'met' if r3 <= 1.3 else 'missed'}); the table's rows "
        f"give {b3[4] / b2[4]:.2f}x; 3D kernel {t_kern:.2f} s once"
    )
    print(
        "- frequency route (fused, float32, batch "
        + f"{b_big}): "
        + ", ".join(f"{r[0].split()[0]} {1 / r[4]:.0f}" for r in freq)
        + f" samples/s; target >= 1500: {'met' if min(1 / r[4] for r in freq) >= 1500 else 'missed'}"
    )
    print(f"- one forward (B=1, float32, 2D, fused): {s2[4] * 1e3:.2f} ms")
    print(
        f"- float64 fused peaks with gradient (a fit's evaluation): {t_grad1 * 1e3:.1f} ms for one row, "
        f"{t_grad64 * 1e3:.2f} ms per row in a batch of 64"
    )
    print(
        f"- the same for the spring-pot (frequency route): {t_sp1 * 1e3:.1f} ms for one row, "
        f"{t_sp64 * 1e3:.2f} ms per row in a batch of 64"
    )
    print(
        f"- the frequency route's inverse real FFT (FFT length {sim_sp.freq_n} on the paper grid), ns per "
        "output for batches of 3 x 330 transforms (complex64): "
        + ", ".join(f"{n}: {t * 1e9:.2f}" for n, t in fft_lengths(args.repeats, dev).items())
    )
    print(
        f"- torch vs numpy/scipy reference: max |f(k)| difference {dev_f:.2e} Hz, max |k(f)| difference "
        f"{dev_k:.2e} rad/m; speed-up {t_np / s2[4]:.0f}x single, {t_np / b2[4]:.0f}x batched"
    )


def fft_lengths(repeats: int, dev) -> dict[int, float]:
    """Seconds per output sample of torch.fft.irfft at 5-smooth lengths near the paper grid's
    frequency-route length (the multiples of 16 that ``forward.frequency.frequency_length`` picks and the others)."""
    out = {}
    for n in (375, 384, 400, 432, 450, 480, 500, 512):
        spec = torch.randn(3, 330, n // 2 + 1, dtype=torch.complex64, device=dev)

        def run(spec=spec, n=n):
            for _ in range(20):
                torch.fft.irfft(spec, n=n, dim=-1)

        out[n] = _timeit(run, repeats) / (20 * 3 * 330 * n)
    return out


def headline(args) -> float:
    """Seconds per sample of the fused Kelvin-Voigt 2D float32 forward at the benchmark's batch."""
    dev = torch.device(args.device)
    acq = Acquisition.paper()
    rng = np.random.default_rng(0)
    b = args.batch
    g0 = torch.as_tensor(np.exp(rng.uniform(np.log(1000), np.log(8000), b)), dtype=torch.float32, device=dev)
    tau = torch.as_tensor(np.exp(rng.uniform(np.log(1e-4), np.log(1e-3), b)), dtype=torch.float32, device=dev)
    sim = Simulator(acq, "kv", 2, "time", torch.float32, dev)

    def fused():
        with torch.inference_mode():
            sim.twin_peaks({"G0": g0, "tau": tau}, F_RANGE, K_RANGE)

    return _timeit(fused, args.repeats) / b


if __name__ == "__main__":
    main()
