"""Dataset generation throughput per model (markdown): ``tpm generate`` as a library call.

    python benchmarks/generation.py [--samples 8192] [--workers 2] [--models kv,...] [--default-allocator]

Each model generates ``--samples`` samples of the training protocol (finite pushes with the 3D
model, random grids and windows, eq. 24 noise, prior features) into a temporary directory with
``--workers`` processes, the default shard and group sizes of the training configs scaled down so
that every worker has shards to compute. The time includes simulation, noise, feature extraction
and writing the HDF5 shards; it excludes nothing but the start of the worker pool, which is
warmed by a small run first.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from machine import allocator_line, machine_line

from tpm_torch import retain_freed_memory
from tpm_torch.datasets import generate_dataset

TARGET = 1000.0  # samples/s with 2 workers


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--samples", type=int, default=8192)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--models", default="kv,springpot,zener,fkv,maxwell")
    ap.add_argument("--default-allocator", action="store_true", help="leave glibc's allocator settings as they are")
    args = ap.parse_args()
    # as the tpm command does (the forked workers inherit it)
    retained = False if args.default_allocator else retain_freed_memory()
    print(machine_line())
    print(allocator_line(retained) + "\n")
    print(f"{args.samples} samples per model, {args.workers} worker processes (one thread each), group size 128\n")
    print("| model | forward route | time (s) | samples/s |")
    print("|---|---|---|---|")
    rates = {}
    for model in args.models.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            # warm-up: imports and the worker pool's first start
            generate_dataset(Path(tmp) / "warm", model, n=256, seed=1, shard_size=128, group_size=128,
                             workers=args.workers, progress=False)  # fmt: skip
            t0 = time.perf_counter()
            generate_dataset(Path(tmp) / "ds", model, n=args.samples, seed=7,
                             shard_size=max(128, args.samples // (4 * args.workers)), group_size=128,
                             workers=args.workers, progress=False)  # fmt: skip
            dt = time.perf_counter() - t0
        rates[model] = args.samples / dt
        route = "time (closed form)" if model == "kv" else "frequency"
        print(f"| {model} | {route} | {dt:.1f} | {rates[model]:.0f} |")
    worst = min(rates, key=rates.get)
    verdict = "met" if rates[worst] >= TARGET else "missed"
    print(
        f"\n- slowest model {worst}: {rates[worst]:.0f} samples/s with {args.workers} workers; "
        f"target >= {TARGET:.0f} for every model: {verdict}"
    )


if __name__ == "__main__":
    main()
