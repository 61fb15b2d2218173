"""``tpm moduli``."""

from __future__ import annotations

import json

from .common import (
    CLIError,
    _acquisition,
    _add_data,
    _add_processing,
    _add_push,
    _add_ranges,
    _load_all,
    _resolve_ranges,
)


def register(sub, common) -> None:
    """Add the ``tpm moduli`` parser to ``sub`` (its handler: :func:`cmd_moduli`)."""
    p = sub.add_parser(
        "moduli", parents=[common], help="storage and loss moduli G'(f), G''(f) by TPM or a model-free baseline"
    )
    p.add_argument("files", nargs=1, metavar="file", help=".npz, .mat or .h5 file with v [nx, nt], x [nx], t [nt]")
    p.add_argument("--method", default="tpm", choices=("tpm", "amuse", "fw2dft", "phase-velocity"))
    p.add_argument("--model", default="kv", help="rheology model for --method tpm")
    p.add_argument(
        "--post-fit",
        choices=("kv", "springpot", "fkv", "zener", "maxwell"),
        help="also fit this model to the moduli (least squares)",
    )
    _add_ranges(p)
    _add_processing(p)
    _add_push(p)
    _add_data(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_moduli)


def cmd_moduli(args) -> int:
    from ..baselines import moduli, post_fit

    data = _load_all(args)[0]
    if data.v.ndim != 2:
        raise CLIError(f"moduli takes one acquisition [nx, nt]; the file holds {data.v.shape}")
    data.check_signal()
    f_range, k_range, _ = _resolve_ranges(args, [data])
    acq = _acquisition(data, args, f_range, k_range)
    mod = moduli(args.method, data.v, acq, f_range, k_range, model=args.model, dims=args.dims)
    out = mod.as_dict()
    if args.post_fit:
        out["post_fit"] = {"model": args.post_fit, "params": post_fit(mod, args.post_fit)}
    if args.json:
        print(json.dumps(out))
    else:
        print(f"{'f (Hz)':>8} {'G_storage (kPa)':>16} {'G_loss (kPa)':>13}")
        for f, gs, gl in zip(mod.f, mod.storage, mod.loss):
            print(f"{f:8.1f} {gs / 1e3:16.4f} {gl / 1e3:13.4f}")
        if args.post_fit:
            print(f"post-fit {args.post_fit}: {out['post_fit']['params']}")
    return 0
