"""``tpm landscape``."""

from __future__ import annotations

import json

import numpy as np

from .common import (
    CLIError,
    _add_data,
    _add_processing,
    _add_push,
    _add_ranges,
    _load_all,
    _parse_params,
    _processing,
    _push_kwargs,
    check_outputs,
)


def register(sub, common) -> None:
    """Add the ``tpm landscape`` parser to ``sub`` (its handler: :func:`cmd_landscape`)."""
    p = sub.add_parser("landscape", parents=[common], help="objective (eq. 23) on a 2D parameter grid")
    p.add_argument("files", nargs="+")
    p.add_argument("--model", default="kv")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=LO:HI:N", help="an axis, given twice")
    p.add_argument("--fixed", action="append", default=[], metavar="NAME=VALUE")
    _add_ranges(p)
    _add_processing(p)
    _add_push(p)
    _add_data(p)
    p.add_argument("--out", metavar="FILE.npz", help="write the grid and objective")
    p.add_argument("--plot", metavar="OUT.png")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_landscape)


def _parse_axis(text: str) -> tuple[str, np.ndarray]:
    try:
        name, spec = text.split("=", 1)
        lo, hi, n = spec.split(":")
        lo_f, hi_f, n_i = float(lo), float(hi), int(n)
    except ValueError as exc:
        raise CLIError(f"--grid expects NAME=LO:HI:N (e.g. G0=1000:3000:31); got {text!r}") from exc
    if not (hi_f > lo_f) or n_i < 2:
        raise CLIError(f"--grid {name}: need LO < HI and N >= 2; got {text!r}")
    return name.strip(), np.linspace(lo_f, hi_f, n_i)


def cmd_landscape(args) -> int:
    from ..fitting import landscape

    if len(args.grid) != 2:
        raise CLIError("landscape needs exactly two --grid NAME=LO:HI:N axes")
    check_outputs(args, args.out, args.plot)
    grid = dict(_parse_axis(g) for g in args.grid)
    datasets = _load_all(args)
    land = landscape(
        datasets,
        args.model,
        grid,
        args.f_range,
        args.k_range,
        fixed=_parse_params(args.fixed, "--fixed"),
        **_push_kwargs(args),
        **_processing(args),
    )
    if args.out:
        np.savez(
            args.out,
            a=land["a"],
            b=land["b"],
            objective=land["objective"],
            names=np.array(land["names"]),
        )
    if args.plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from ..plots import plot_landscape

        ax = plot_landscape(land, args.model)
        ax.figure.savefig(args.plot, dpi=110)
        plt.close(ax.figure)
    i, j = np.unravel_index(np.argmin(land["objective"]), land["objective"].shape)
    best = {land["names"][0]: float(land["a"][i]), land["names"][1]: float(land["b"][j])}
    if args.json:
        print(
            json.dumps(
                {
                    "model": args.model,
                    "names": list(land["names"]),
                    "a": land["a"].tolist(),
                    "b": land["b"].tolist(),
                    "objective": land["objective"].tolist(),
                    "best": best,
                    "best_objective": float(land["objective"][i, j]),
                }
            )
        )
    else:
        print(f"grid minimum {best} objective {land['objective'][i, j]:.4g}")
    return 0
