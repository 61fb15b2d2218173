"""``tpm simulate``."""

from __future__ import annotations

import json

from .common import CLIError, _add_grid, _add_push, _parse_params, check_outputs, finite_float


def register(sub, common) -> None:
    """Add the ``tpm simulate`` parser to ``sub`` (its handler: :func:`cmd_simulate`)."""
    p = sub.add_parser("simulate", parents=[common], help="simulate x-t data and write it in the loader's format")
    p.add_argument("--model", default="kv")
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="parameter in SI, repeatable",
    )
    _add_grid(p)
    _add_push(p)
    p.add_argument(
        "--noise",
        nargs=2,
        type=finite_float,
        metavar=("MULT", "ADD"),
        help="eq. 24 noise levels, e.g. 0.30 0.007",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="FILE", help="output .npz, .mat or .h5")
    p.set_defaults(handler=cmd_simulate)


def cmd_simulate(args) -> int:
    import torch

    from ..acquisition import Acquisition
    from ..forward import simulate
    from ..io import SWEData, save
    from ..noise import add_noise
    from ..rheology import get_model

    check_outputs(args, args.out)
    mdl = get_model(args.model)
    params = _parse_params(args.param)
    mdl.check_params(params)
    if args.nx < 4 or args.nt < 4:
        raise CLIError(f"--nx and --nt must be >= 4; got {args.nx}, {args.nt}")
    acq = Acquisition.from_grid(
        args.x0,
        args.dx,
        args.nx,
        args.t0,
        args.dt,
        args.nt,
        push_duration=args.push_duration,
        push_sigma=args.push_sigma,
        push_sigma_z=args.push_sigma_z,
        density=args.density,
    )
    p = {k: torch.tensor([v], dtype=torch.float64) for k, v in params.items()}
    v = simulate(mdl, p, acq, dims=args.dims)
    if args.noise:
        g = torch.Generator().manual_seed(args.seed)
        v = add_noise(v, args.noise[0], args.noise[1], generator=g)
    attrs = {
        "model": mdl.name,
        "params": json.dumps(params),
        "dims": args.dims,
        "seed": args.seed,
        "noise": json.dumps(args.noise),
        "push_duration": args.push_duration,
        "push_sigma": args.push_sigma,
        "push_sigma_z": args.push_sigma_z,
    }
    out = save(args.out, SWEData(v[0].numpy(), acq.x_array(), acq.t_array()), attrs)
    print(f"wrote {out} (v [{acq.nx}, {acq.nt}], {mdl.name} {params}, dims={args.dims})")
    return 0
