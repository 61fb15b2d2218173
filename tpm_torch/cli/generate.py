"""``tpm generate``."""

from __future__ import annotations

import os

from .common import CLIError


def register(sub, common) -> None:
    """Add the ``tpm generate`` parser to ``sub`` (its handler: :func:`cmd_generate`)."""
    p = sub.add_parser(
        "generate", parents=[common], help="synthetic twin-peak dataset (HDF5 shards, resumable, deterministic)"
    )
    p.add_argument("--model", default="kv")
    p.add_argument(
        "--samples", "--n", dest="n", type=int, required=True, metavar="N", help="number of samples (alias --n)"
    )
    p.add_argument("--out", required=True, metavar="DIR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shard-size", type=int, default=8192)
    p.add_argument("--group-size", type=int, default=64, help="samples sharing one acquisition")
    p.add_argument("--workers", type=int, default=None, help="processes (default: CPU cores)")
    p.add_argument("--device", default="cpu", help="cpu or cuda")
    p.add_argument("--keep-xt", action="store_true", help="also store the x-t data")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(handler=cmd_generate)


def cmd_generate(args) -> int:
    from ..datasets import generate_dataset

    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise CLIError("--device cuda requested but no CUDA device is available")
    m = generate_dataset(
        args.out,
        model=args.model,
        n=args.n,
        seed=args.seed,
        shard_size=args.shard_size,
        group_size=args.group_size,
        workers=args.workers,
        device=args.device,
        keep_xt=args.keep_xt,
        progress=not args.no_progress,
    )
    rate = args.n / max(m["generation_time_s"], 1e-9)
    if os.environ.get("RANK", "0") != "0":  # under torchrun, rank 0 reports for all
        return 0
    print(
        f"wrote {args.n} samples ({m['n_shards']} shards) to {args.out} in {m['generation_time_s']:.1f} s "
        f"({rate:.0f} samples/s)"
    )
    return 0
