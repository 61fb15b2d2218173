"""Forward-model throughput: simulate + twin_peaks for Kelvin-Voigt on the paper's grid.

Prints a markdown table: per-sample time single and batched (B = 256), float32 and float64, the
dims=3 cost, and, in the same run, a plain numpy/scipy implementation of the same computation
(complex-arithmetic modal response, J0 kernel, padded 2D FFT, argmax + parabola).

    python benchmarks/forward.py [--batch 256] [--repeats 5] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch
from machine import machine_line

from tpm_torch import Acquisition, Simulator, twin_peaks
from tpm_torch.forward import radial_kernel, wavenumber_grid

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
    args = ap.parse_args()
    dev = torch.device(args.device)
    acq = Acquisition.paper()
    acq3 = acq.replace(push_sigma_z=5e-3)
    rng = np.random.default_rng(0)

    def params(b, dtype):
        g0 = torch.as_tensor(np.exp(rng.uniform(np.log(1000), np.log(8000), b)), dtype=dtype, device=dev)
        tau = torch.as_tensor(np.exp(rng.uniform(np.log(1e-4), np.log(1e-3), b)), dtype=dtype, device=dev)
        return {"G0": g0, "tau": tau}

    rows = []
    for dims, a in ((2, acq), (3, acq3)):
        for dtype in (torch.float32, torch.float64):
            sim = Simulator(a, "kv", dims, "time", dtype, dev)
            for b in (1, args.batch):
                p = params(b, dtype)

                def run(sim=sim, p=p, a=a):
                    with torch.inference_mode():
                        twin_peaks(sim(p), a, F_RANGE, K_RANGE)

                def sim_only(sim=sim, p=p):
                    with torch.inference_mode():
                        sim(p)

                t = _timeit(run, args.repeats)
                ts = _timeit(sim_only, args.repeats)
                rows.append((f"torch {dims}D", str(dtype).replace("torch.", ""), b, sim.kappa.numel(), t / b, ts / b))
    # gradient cost (what a fit pays per evaluation)
    sim = Simulator(acq, "kv", 2, "time", torch.float64, dev)
    p = params(1, torch.float64)

    def with_grad():
        q = {k: v.clone().requires_grad_(True) for k, v in p.items()}
        pk = twin_peaks(sim(q), acq, F_RANGE, K_RANGE)
        (pk.f_of_k.sum() + pk.k_of_f.sum()).backward()

    t_grad = _timeit(with_grad, args.repeats)
    # the numpy/scipy reference, same quadrature
    quad = wavenumber_grid(acq, 2)
    kern = radial_kernel(acq, quad)
    quad3 = wavenumber_grid(acq3, 3)
    kern3 = radial_kernel(acq3, quad3)
    t_np = _timeit(lambda: numpy_reference(acq, 2000.0, 5e-4, quad, kern), args.repeats)
    t_np3 = _timeit(lambda: numpy_reference(acq3, 2000.0, 5e-4, quad3, kern3), args.repeats)
    # agreement of the numpy reference with torch (peaks, Hz and rad/m)
    f_np, k_np = numpy_reference(acq, 2000.0, 5e-4, quad, kern)
    pk = twin_peaks(
        Simulator(acq, "kv", 2, "time", torch.float64)({"G0": torch.tensor([2000.0]), "tau": torch.tensor([5e-4])}),
        acq,
        F_RANGE,
        K_RANGE,
    )
    dev_f = np.abs(pk.f_of_k[0].numpy() - f_np).max()
    dev_k = np.abs(pk.k_of_f[0].numpy() - k_np).max()
    t_kern = _timeit(lambda: radial_kernel(acq3, quad3), 1)

    print(machine_line(str(dev)))
    print(f"Grid: {acq.nx} x {acq.nt} (paper), FFT {acq.fft_shape}, f {F_RANGE} Hz, k {K_RANGE} rad/m\n")
    print(
        "| implementation | dtype | batch | modes | simulate + twin_peaks (ms/sample) | simulate only (ms/sample) "
        "| samples/s |"
    )
    print("|---|---|---|---|---|---|---|")
    for name, dt, b, nk, t, ts in rows:
        print(f"| {name} | {dt} | {b} | {nk} | {t * 1e3:.3f} | {ts * 1e3:.3f} | {1 / t:.0f} |")
    print(f"| numpy/scipy 2D | float64 | 1 | {quad.n} | {t_np * 1e3:.2f} | | {1 / t_np:.0f} |")
    print(f"| numpy/scipy 3D | float64 | 1 | {quad3.n} | {t_np3 * 1e3:.2f} | | {1 / t_np3:.0f} |")
    print()
    b2 = next(r for r in rows if r[0] == "torch 2D" and r[1] == "float32" and r[2] == args.batch)
    b3 = next(r for r in rows if r[0] == "torch 3D" and r[1] == "float32" and r[2] == args.batch)
    s2 = next(r for r in rows if r[0] == "torch 2D" and r[1] == "float32" and r[2] == 1)
    print(f"- batched float32 2D throughput: {1 / b2[4]:.0f} samples/s (target >= 1000)")
    print(f"- one forward (B=1, float32, 2D): {s2[4] * 1e3:.2f} ms (target <= 10 ms)")
    print(
        f"- 3D / 2D cost (batched float32): {b3[4] / b2[4]:.2f}x (target <= 20x); 3D kernel build {t_kern:.2f} s once"
    )
    print(f"- one float64 forward + backward (what a fit pays per evaluation): {t_grad * 1e3:.1f} ms")
    print(
        f"- torch vs numpy/scipy reference: max |f(k)| difference {dev_f:.2e} Hz, max |k(f)| difference "
        f"{dev_k:.2e} rad/m; speed-up {t_np / s2[4]:.0f}x single, {t_np / b2[4]:.0f}x batched"
    )


if __name__ == "__main__":
    main()
