"""The ``tpm`` command line: fit, simulate, landscape, plot, demo (and generate, moduli).

All physical options are in SI units (m, s, Pa, Hz, rad/m). Exit status 0 on success, 2 on bad
input or usage with a one-line ``error: ...`` on stderr (``--debug`` shows the traceback), 3 when a
fit ran but did not converge (its result is still printed). Warnings from the library reach stderr
as one ``warning: ...`` line each (``--quiet`` silences them).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ._args import finite_float
from .track_cli import add_track_parser, add_tracking_args, cmd_track, tracked

__all__ = ["main", "build_parser"]


class CLIError(Exception):
    """A user-facing error (printed as one line, exit status 2)."""


EXIT_OK, EXIT_BAD_INPUT, EXIT_NOT_CONVERGED, EXIT_SOME_FAILED = 0, 2, 3, 4


_float = finite_float


def _smoothing(text: str) -> float | str:
    return "auto" if text.strip().lower() == "auto" else _float(text)


def _positive_float(text: str) -> float:
    v = _float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _sigma_z(text: str):
    if text in ("unknown", "line"):
        return text
    return _positive_float(text)


def _add_push(p: argparse.ArgumentParser, unknown: bool = False) -> None:
    g = p.add_argument_group("push and model geometry (SI units)")
    g.add_argument(
        "--push-duration",
        type=_positive_float,
        default=400e-6,
        metavar="S",
        help="push duration, s",
    )
    g.add_argument(
        "--push-sigma",
        type=_positive_float,
        default=0.3e-3,
        metavar="M",
        help="lateral push std, m",
    )
    if unknown:
        g.add_argument(
            "--push-sigma-z",
            type=_sigma_z,
            default=None,
            metavar="M|line|unknown",
            help="axial push std, m (needed for --dims 3); 'line' for an infinitely long push; 'unknown': "
            "estimated with a 3D fit",
        )
    else:
        g.add_argument(
            "--push-sigma-z",
            type=_positive_float,
            default=None,
            metavar="M",
            help="axial push std, m (needed for --dims 3)",
        )
    g.add_argument("--density", type=_positive_float, default=1000.0, metavar="KG_M3")
    g.add_argument("--dims", type=int, choices=(2, 3), default=2, help="2D line push or 3D finite push")


class _RangeAction(argparse.Action):
    """``--f-range LO HI`` or ``--f-range auto``."""

    def __call__(self, parser, namespace, values, option_string=None):
        if len(values) == 1 and values[0] == "auto":
            setattr(namespace, self.dest, "auto")
            return
        if len(values) != 2:
            parser.error(f"{option_string} expects two numbers (MIN MAX) or 'auto'; got {' '.join(values)!r}")
        try:
            setattr(namespace, self.dest, tuple(_float(v) for v in values))
        except argparse.ArgumentTypeError as exc:
            parser.error(f"{option_string}: {exc}")


def _add_ranges(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--f-range",
        nargs="+",
        action=_RangeAction,
        metavar="FMIN FMAX|auto",
        default="auto",
        help="frequencies (Hz) where k(f) peaks are matched, or 'auto' (default: auto; the paper used 100 500)",
    )
    p.add_argument(
        "--k-range",
        nargs="+",
        action=_RangeAction,
        metavar="KMIN KMAX|auto",
        default="auto",
        help="wavenumbers (rad/m) where f(k) peaks are matched, or 'auto' (default: auto; the paper used 500 1500)",
    )


def _add_processing(p: argparse.ArgumentParser) -> None:
    from .fitting.options import DEFAULT_PROCESSING

    g = p.add_argument_group("f-k processing (the same for measured and simulated data)")
    g.add_argument(
        "--peak-smoothing",
        type=_smoothing,
        default=None,
        metavar="CELLS|auto",
        help="Gaussian smoothing of |V| along each search line, in native resolution cells "
        f"(default {DEFAULT_PROCESSING['peak_smoothing']}: none for a 2D fit, up to 1 cell for a 3D fit, "
        "from the ranges; 0 = raw peaks)",
    )
    g.add_argument(
        "--taper",
        choices=("tukey", "hann", "none"),
        default=None,
        help=f"window along x and t before the FFT (default {DEFAULT_PROCESSING['taper'] or 'none'})",
    )
    g.add_argument(
        "--raw",
        action="store_true",
        help="the method paper's raw processing: no window, raw argmax (same as --taper none --peak-smoothing 0)",
    )


def _processing(args) -> dict:
    """taper and peak_smoothing of the command (defaults, --raw, then the explicit flags)."""
    from .fitting.options import DEFAULT_PROCESSING, RAW_PROCESSING

    out = dict(RAW_PROCESSING if getattr(args, "raw", False) else DEFAULT_PROCESSING)
    if getattr(args, "taper", None) is not None:
        out["taper"] = None if args.taper == "none" else args.taper
    if getattr(args, "peak_smoothing", None) is not None:
        out["peak_smoothing"] = args.peak_smoothing
    return out


def _resolve_ranges(args, datasets: list) -> tuple:
    """(f_range, k_range, how) for commands that need numbers: 'auto' chosen from the data."""
    from .fitting import FitOptions
    from .fitting.problem import problem_ranges

    push = {k: v for k, v in _push_kwargs(args).items() if k != "dims"}  # ranges need no model
    opts = FitOptions(f_range=args.f_range, k_range=args.k_range, **push, **_processing(args))
    acqs = [opts.acquisition(d, 6.0) for d in datasets]
    choice = problem_ranges(datasets, acqs, opts)
    return choice.f_range, choice.k_range, choice.how


def _add_data(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("data")
    g.add_argument("--x-window", nargs=2, type=_float, metavar=("A", "B"), help="keep A <= x <= B, m")
    g.add_argument("--t-window", nargs=2, type=_float, metavar=("A", "B"), help="keep A <= t <= B, s")
    g.add_argument("--x-unit", default="m", help="unit of x in the file (m, mm, ...)")
    g.add_argument("--t-unit", default="s", help="unit of t in the file (s, ms, ...)")
    g.add_argument("--v-unit", default="m/s", help="unit of v in the file (m/s, mm/s, ...)")
    g.add_argument("--mirror", action="store_true", help="mirror data recorded at x < 0")
    g.add_argument("--transpose", action="store_true", help="the file stores v as [nt, nx]")


def _add_grid(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("acquisition grid (SI units; default: the paper's grid)")
    g.add_argument("--x0", type=_positive_float, default=0.25e-3, help="first lateral position, m")
    g.add_argument("--dx", type=_positive_float, default=0.25e-3, help="lateral step, m")
    g.add_argument("--nx", type=int, default=120, help="number of lateral positions")
    g.add_argument("--t0", type=_float, default=0.0, help="first sample time, s")
    g.add_argument("--dt", type=_positive_float, default=0.1e-3, help="time step, s")
    g.add_argument("--nt", type=int, default=150, help="number of time samples")


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (the command's --help gives the usage), exit 2."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"error: {' '.join(message.split())} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="tpm", description="Twin-peak method for shear wave viscoelasticity.")
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("--quiet", action="store_true", help="do not print warnings")
    parser.add_argument("--force", action="store_true", help="replace output files that exist")
    # the same two flags after the command name (SUPPRESS keeps the top-level value otherwise)
    common = _Parser(add_help=False)
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks")
    common.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS, help="do not print warnings")
    common.add_argument("--force", action="store_true", default=argparse.SUPPRESS, help="replace outputs that exist")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser(
        "fit", parents=[common], help="fit rheology parameters to x-t data (several files = one joint fit)"
    )
    p.add_argument("files", nargs="*", help=".npz, .mat or .h5 files with v [nx, nt], x [nx], t [nt]")
    p.add_argument("--iq", metavar="IQFILE", help="track beamformed IQ first (see tpm track) and fit its velocity")
    p.add_argument("--model", default="kv", help="rheology model, or a comma-separated list to select one (lowest BIC)")
    _add_ranges(p)
    _add_push(p, unknown=True)
    _add_data(p)
    add_tracking_args(p)
    p.add_argument("--init", default="auto", choices=("auto", "grid", "learned"))
    _add_processing(p)
    p.add_argument("--max-iter", type=int, default=60, help="L-BFGS iterations per run")
    p.add_argument(
        "--bootstrap",
        type=int,
        default=0,
        metavar="N",
        help="uncertainty from N parametric bootstrap refits (std and a 95 %% interval in the JSON)",
    )
    p.add_argument("--batch", action="store_true", help="fit the files independently (one result each)")
    p.add_argument("--plot", metavar="OUT.png", help="write a figure of the fit")
    p.add_argument("--out", metavar="RESULT.json", help="write the full result as JSON")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")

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
        type=_float,
        metavar=("MULT", "ADD"),
        help="eq. 24 noise levels, e.g. 0.30 0.007",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, metavar="FILE", help="output .npz, .mat or .h5")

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

    p = sub.add_parser("plot", parents=[common], help="figures of a data file: x-t, f-k maps, twin peaks, moduli")
    p.add_argument("file")
    p.add_argument("--result", metavar="RESULT.json", help="a result written by 'tpm fit --out' to overlay")
    p.add_argument("--out", required=True, metavar="OUT.png")
    _add_ranges(p)
    _add_processing(p)
    _add_push(p)
    _add_data(p)

    p = sub.add_parser("demo", parents=[common], help="simulate a noisy phantom, fit it, print a table, write figures")
    p.add_argument("--out", default="tpm-demo", metavar="DIR")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dims", type=int, choices=(2, 3), default=3, help="dims of the phantom's simulation")

    p = sub.add_parser(
        "moduli", parents=[common], help="storage and loss moduli G'(f), G''(f) by TPM or a model-free baseline"
    )
    p.add_argument("file")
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

    add_track_parser(sub, common)

    p = sub.add_parser("predict", parents=[common], help="learned-prior estimates (no fit), one per file")
    p.add_argument("files", nargs="+", help=".npz, .mat or .h5 files with v [nx, nt], x [nx], t [nt]")
    p.add_argument("--model", default="kv")
    p.add_argument("--push-duration", type=_positive_float, default=400e-6, metavar="S", help="push duration, s")
    p.add_argument("--push-sigma", type=_positive_float, default=0.3e-3, metavar="M", help="lateral push std, m")
    p.add_argument(
        "--push-sigma-z",
        type=_sigma_z,
        default="unknown",
        metavar="M|line|unknown",
        help="axial push std in m, 'line' for an infinitely long push, or 'unknown' (default: the "
        "estimate is marginal over the axial lengths the prior was trained on)",
    )
    p.add_argument("--density", type=_positive_float, default=1000.0, metavar="KG_M3")
    p.add_argument(
        "--f-range",
        choices=("auto",),
        help="also report the automatic f range a fit would use (the estimate itself needs no range)",
    )
    p.add_argument("--k-range", choices=("auto",), help="likewise for the k range")
    _add_processing(p)
    _add_data(p)
    p.add_argument("--json", action="store_true", help="print JSON (a list for several files)")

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
    return parser


def _inputs(args) -> list[Path]:
    """Every file the command reads."""
    names = list(getattr(args, "files", None) or [])
    for attr in ("file", "iqfile", "iq", "result"):
        if getattr(args, attr, None):
            names.append(getattr(args, attr))
    return [Path(n) for n in names]


def check_outputs(args, *outputs) -> None:
    """Before any work: no output is one of the inputs, and none exists unless --force."""
    ins = _inputs(args)
    for out in outputs:
        if out is None:
            continue
        out = Path(out)
        for src in ins:
            same = out.resolve() == src.resolve()
            if not same and out.exists() and src.exists():
                same = os.path.samefile(out, src)
            if same:
                raise CLIError(f"the output {out} is the input {src}; write the result to another file")
        if out.exists() and not getattr(args, "force", False):
            raise CLIError(f"{out} exists; pass --force to replace it, or choose another name")


def cmd_moduli(args) -> int:
    from .baselines import moduli, post_fit

    args.files = [args.file]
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


def cmd_predict(args) -> int:
    from .prior import LearnedPrior

    prior = LearnedPrior.load(args.model)
    known = args.push_sigma_z != "unknown"
    sigma_z = args.push_sigma_z if isinstance(args.push_sigma_z, float) else None
    out = []
    for path, data in zip(args.files, _load_all(args)):
        if data.v.ndim != 2:
            raise CLIError(f"{path}: predict takes one acquisition [nx, nt] per file; the file holds {data.v.shape}")
        data.check_signal()
        acq = data.acquisition(
            push_duration=args.push_duration, push_sigma=args.push_sigma, push_sigma_z=sigma_z, density=args.density
        )
        tracked = isinstance(data.meta.get("tracking"), dict)
        est = prior.predict(data.v, acq, push_sigma_z_known=known, tracked=prior.is_tracked(data))
        if tracked and not prior.is_tracked(data):
            warnings.warn(
                f"{path}: tracked velocity: the {prior.model!r} prior has no calibration on tracked data, and its "
                "std is too narrow on a tracker's velocity; use the estimate as a fit's start, not with its std",
                stacklevel=2,
            )
        extra = {}
        if args.f_range or args.k_range:
            from .fitting import FitOptions
            from .fitting.ranges import auto_ranges

            # the ranges of the fit this push implies: 3D for a finite (or unknown) push, else 2D
            finite = args.push_sigma_z != "line"
            like = FitOptions(dims=3 if finite else 2, push_sigma_z=sigma_z or 5e-3, **_processing(args))
            taper = like.range_taper()
            choice = auto_ranges([data.v], acq.replace(taper=taper), bool(args.f_range), bool(args.k_range))
            extra["ranges"] = {
                **({"f": list(choice.f_range)} if args.f_range else {}),
                **({"k": list(choice.k_range)} if args.k_range else {}),
                "how": choice.how,
            }
        out.append(
            {
                "file": str(path),
                "model": prior.model,
                "params": {n: float(est.params[n][0]) for n in prior.names},
                "std": {n: float(est.std[n][0]) for n in prior.names},
                "interval_1sigma": {
                    n: [float(est.interval[n][0][0]), float(est.interval[n][1][0])] for n in prior.names
                },
                "valid": bool(est.valid[0]),
                "reason": "; ".join(est.reasons[0]),
                "calibration": "tracked" if prior.is_tracked(data) else "eq24",
                **extra,
            }
        )
    if args.json:
        from .io import strict_json

        print(strict_json(out if len(out) > 1 else out[0]))
    else:
        from .rheology import get_model

        units = get_model(prior.model).units
        for o in out:
            cells = ", ".join(
                f"{n} {_fmt(n, o['params'][n], units[n])} (+- {_fmt(n, o['std'][n], units[n])})" for n in prior.names
            )
            flag = "valid" if o["valid"] else f"NOT valid: {o['reason']}"
            print(f"{o['file']}: {cells}; {flag}")
            if "ranges" in o:
                rng = ", ".join(
                    f"{a} {o['ranges'][a][0]:.0f}-{o['ranges'][a][1]:.0f}" for a in ("f", "k") if a in o["ranges"]
                )
                print(f"  automatic ranges {rng} ({o['ranges']['how']})")
    return 0


def cmd_generate(args) -> int:
    from .datasets import generate_dataset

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


def _parse_params(items: Sequence[str], what: str = "--param") -> dict[str, float]:
    out = {}
    for it in items:
        if "=" not in it:
            raise CLIError(f"{what} expects NAME=VALUE; got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError as exc:
            raise CLIError(f"{what} {k}: expected a number, got {v!r}") from exc
    return out


def _load_all(args) -> list:
    from .io import load

    return [
        load(
            f,
            x_unit=args.x_unit,
            t_unit=args.t_unit,
            v_unit=args.v_unit,
            x_window=args.x_window,
            t_window=args.t_window,
            mirror_negative=args.mirror,
            transpose=args.transpose,
        )
        for f in args.files
    ]


def _acquisition(data, args, f_range=None, k_range=None):
    """The acquisition of ``data`` with the command's push settings and f-k processing (an automatic
    peak smoothing resolved for the ranges ``f_range``, ``k_range`` as a fit of the command's first
    model resolves it)."""
    from .fitting import FitOptions
    from .rheology import get_model

    proc = _processing(args) if hasattr(args, "raw") else {"taper": None, "peak_smoothing": 0.0}
    opts = FitOptions(**_push_kwargs(args), **proc)
    acq = opts.acquisition(data, 6.0)
    if f_range is None:
        return acq
    first = str(getattr(args, "model", "kv")).split(",")[0].strip()
    return opts.processed(acq, f_range, k_range, len(get_model(first).parameters))


def _push_kwargs(args) -> dict:
    return dict(
        push_duration=args.push_duration,
        push_sigma=args.push_sigma,
        push_sigma_z=args.push_sigma_z,
        dims=args.dims,
        density=args.density,
    )


def cmd_fit(args) -> int:
    from .fitting import fit
    from .io import save_json

    check_outputs(args, args.out, args.plot)
    failed: list[tuple[str, str]] = []
    if args.iq:
        if args.files:
            raise CLIError("give either data files or --iq IQFILE, not both")
        datasets = [tracked(args, args.iq, args.push_duration)[0]]
        args.files = [args.iq]
    elif not args.files:
        raise CLIError("no data: give one or more x-t files, or --iq IQFILE")
    elif args.batch:
        datasets, failed = _load_each(args)
    else:
        datasets = _load_all(args)
    if args.max_iter < 1:
        raise CLIError(f"--max-iter must be >= 1; got {args.max_iter}")
    if args.bootstrap and args.bootstrap < 2:
        raise CLIError(f"--bootstrap needs at least 2 replicas; got {args.bootstrap}")
    boot = {"uncertainty": "bootstrap", "n_boot": args.bootstrap} if args.bootstrap else {}
    kw = dict(
        model=args.model,
        f_range=args.f_range,
        k_range=args.k_range,
        init=args.init,
        max_iter=args.max_iter,
        **_processing(args),
        **boot,
        **_push_kwargs(args),
    )
    if args.batch:
        files, results, failed = _fit_each(args.files, datasets, failed, kw)
        args.files = files
    else:
        results = [fit(datasets if len(datasets) > 1 else datasets[0], **kw)]
    summaries = [_summary(r) for r in results]
    if args.batch:
        summaries = [dict(s, file=f) for f, s in zip(args.files, summaries)] + [
            {"file": f, "error": msg} for f, msg in failed
        ]
    if args.out:
        save_json(
            args.out,
            {
                "results": [r.to_dict(peaks=True) for r in results],
                "files": args.files,
                "failed": [{"file": f, "error": msg} for f, msg in failed],
            }
            if args.batch
            else dict(results[0].to_dict(peaks=True), files=args.files),
        )
    if args.plot:
        from .plots import fit_report

        r = results[0]
        fit_report(r, datasets[0], _acquisition(datasets[0], args).replace(**r.processing), args.plot)
    if args.json:
        print(json.dumps(summaries if args.batch else summaries[0]))
    else:
        for f, r in zip(args.files if args.batch else [", ".join(args.files)], results):
            print(_table(r, f))
    if failed:
        return EXIT_SOME_FAILED
    return EXIT_OK if all(r.success for r in results) else EXIT_NOT_CONVERGED


def _load_each(args) -> tuple[list, list[tuple[str, str]]]:
    """--batch: every file read on its own; (the good ones, [(file, reason)] of the bad ones), each bad
    one reported on stderr by name (one line in all when none could be read)."""
    good, names, failed = [], [], []
    for f in args.files:
        one = argparse.Namespace(**{**vars(args), "files": [f]})
        try:
            d = _load_all(one)[0]
            d.check_signal()
        except (ValueError, OSError) as exc:
            failed.append((f, _named(f, exc)))
            continue
        good.append(d)
        names.append(f)
    if not good:
        raise CLIError("; ".join(msg for _, msg in failed))
    for _, msg in failed:
        print(f"error: {msg}", file=sys.stderr)
    args.files = names
    return good, failed


def _named(f: str, exc: BaseException) -> str:
    """The error as one line that starts with the file's name."""
    msg = _one_line(exc)
    return msg if msg.startswith(str(f)) else f"{f}: {msg}"


def _fit_each(files: list, datasets: list, failed: list, kw: dict):
    """--batch: one batched run; where it refuses, each file alone, so that one bad file costs only
    itself. Poor-fit notes are reported per file; other warnings once. Returns (files, results, failed)."""
    from .fitting import fit, fit_batch

    failed = list(failed)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            results = fit_batch(datasets, **kw)
            pairs = list(zip(files, results))
        except ValueError:
            pairs = []
            for f, d in zip(files, datasets):
                try:
                    pairs.append((f, fit(d, **kw)))
                except ValueError as exc:
                    failed.append((f, _named(f, exc)))
                    print(f"error: {_named(f, exc)}", file=sys.stderr)
    for w in caught:
        if not str(w.message).startswith("poor fit"):
            warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
    for f, r in pairs:
        if r.quality.get("poor"):
            warnings.warn(f"{f}: poor fit (objective {r.fun:.3g}): " + "; ".join(r.quality["notes"]), stacklevel=2)
    if not pairs:
        raise CLIError(f"--batch: none of the {len(files) + len(failed)} files could be fitted (reasons above)")
    return [f for f, _ in pairs], [r for _, r in pairs], failed


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _summary(r) -> dict:
    out = {
        "model": r.model,
        "params": r.params,
        "objective": r.fun,
        "converged": bool(r.success),
        "n_iter": r.nit,
        "time_s": r.time_s,
        "init": r.init,
        "ranges": r.ranges,
        "quality": {"poor": bool(r.quality.get("poor", False)), "notes": list(r.quality.get("notes", []))},
    }
    if r.candidates:
        out["candidates"] = r.candidates
    if r.push:
        out["push"] = {k: v for k, v in r.push.items() if k != "grid"}
    if r.bootstrap:
        from .fitting.result import json_safe

        out.update(std=json_safe(r.std), interval95=json_safe(r.interval95), std_curvature=json_safe(r.std_curvature))
    return out


def _fmt(name: str, value: float, unit: str) -> str:
    if unit == "Pa":
        return f"{value / 1e3:.4g} kPa"
    if unit == "s":
        return f"{value * 1e3:.4g} ms"
    return f"{value:.4g} {unit}".strip()


def _table(r, label: str) -> str:
    from .rheology import get_model

    units = get_model(r.model).units
    lines = [
        f"{label}: model {r.model}, {r.dims}D, objective {r.fun:.4g}, "
        f"{'converged' if r.success else 'NOT converged'} ({r.message}), {r.nit} iterations, {r.time_s:.2f} s"
    ]
    for k, v in r.params.items():
        sd = r.std.get(k)
        iv = r.interval95.get(k)
        cell = f"  {k:6s} = {_fmt(k, v, units[k])}" + (f"  (+- {_fmt(k, sd, units[k])})" if sd else "")
        if iv:
            cell += f", 95 % interval {_fmt(k, iv[0], units[k])} to {_fmt(k, iv[1], units[k])}"
        lines.append(cell)
    if r.ranges:
        f_lo, f_hi = r.ranges["f"]
        k_lo, k_hi = r.ranges["k"]
        lines.append(f"  ranges f {f_lo:.0f}-{f_hi:.0f} Hz, k {k_lo:.0f}-{k_hi:.0f} rad/m ({r.ranges['how']})")
    for c in r.candidates:
        lines.append(f"  candidate {c['model']}: objective {c['objective']:.4g}, BIC {c['criterion']:.1f}")
    if r.push:
        lo, hi = r.push["sigma_z_interval68"]
        lines.append(
            f"  push_sigma_z = {r.push['sigma_z'] * 1e3:.3g} mm, 68 % interval {lo * 1e3:.3g} to {hi * 1e3:.3g} mm "
            "(estimated)"
        )
    return "\n".join(lines)


def cmd_simulate(args) -> int:
    import torch

    from .acquisition import Acquisition
    from .forward import simulate
    from .io import SWEData, save
    from .noise import add_noise
    from .rheology import get_model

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
    from .fitting import landscape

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

        from .plots import plot_landscape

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


def cmd_plot(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from .peaks import TwinPeaks, twin_peaks
    from .plots import plot_candidate_moduli, plot_fk, plot_moduli, plot_twin_peaks, plot_xt

    check_outputs(args, args.out)
    args.files = [args.file]
    data = _load_all(args)[0]
    f_range, k_range, _ = _resolve_ranges(args, [data])
    acq = _acquisition(data, args, f_range, k_range)
    v = torch.as_tensor(data.v if data.v.ndim == 2 else data.v.reshape(-1, acq.nx, acq.nt)[0])
    meas = twin_peaks(v, acq, f_range, k_range)
    fitted, result = None, None
    if args.result:
        try:
            result = json.loads(Path(args.result).read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise CLIError(f"{args.result}: cannot read a fit result ({exc})") from exc
        fp = result.get("fitted_peaks")
        if isinstance(fp, dict):
            fitted = TwinPeaks(*(torch.tensor(fp[n]) for n in ("k", "f_of_k", "f", "k_of_f")))
    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    axes = axes.ravel()
    fmax, kmax = 2 * f_range[1], 2 * k_range[1]
    plot_xt(v, acq, ax=axes[0])
    plot_fk(v, acq, "k", f_max=fmax, k_max=kmax, peaks=meas, ax=axes[1], ranges=(f_range, k_range))
    plot_fk(v, acq, "f", f_max=fmax, k_max=kmax, peaks=meas, ax=axes[2], ranges=(f_range, k_range))
    if fitted is not None and fitted.k.shape == meas.k.shape:
        plot_twin_peaks(meas, fitted, ax=axes[3])
    else:
        plot_twin_peaks(meas, ax=axes[3])
    if result and "params" in result and "model" in result:
        plot_moduli(
            result["model"],
            result["params"],
            (max(1.0, f_range[0]), f_range[1]),
            ax=axes[4],
        )
    else:
        axes[4].axis("off")
    if result and result.get("candidates"):
        plot_candidate_moduli(result["candidates"], (max(1.0, f_range[0]), f_range[1]), result.get("model"), axes[5])
    elif not _plot_bmode(args.file, axes[5]):
        axes[5].axis("off")
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    plt.close(fig)
    print(f"wrote {args.out}")
    return 0


def _plot_bmode(path: str, ax) -> bool:
    """The B-mode a tracked file (tpm track ... --out v.npz) keeps, with its depth strip; False without one."""
    if not str(path).lower().endswith(".npz"):
        return False
    with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:
        if "bmode" not in z.files:
            return False
        bmode, bz, bx, strip = (np.asarray(z[k]) for k in ("bmode", "bmode_z", "bmode_x", "strip"))
    from .plots import plot_bmode

    plot_bmode(bmode, bz, bx, strip, ax=ax)
    return True


DEMO_FILES = ("phantom.npz", "results.json", "fit_2d.png", "fit_3d.png")


def cmd_demo(args) -> int:
    import torch

    from .acquisition import Acquisition
    from .fitting import PAPER_RANGES, RAW_PROCESSING, fit, landscape
    from .forward import simulate
    from .io import SWEData, save, save_json
    from .noise import add_noise
    from .plots import fit_report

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


COMMANDS = {
    "fit": cmd_fit,
    "simulate": cmd_simulate,
    "landscape": cmd_landscape,
    "plot": cmd_plot,
    "demo": cmd_demo,
    "generate": cmd_generate,
    "predict": cmd_predict,
    "moduli": cmd_moduli,
    "track": cmd_track,
}


def _warning_printer(seen: set[str]):
    """``warnings.showwarning`` replacement: one ``warning: ...`` line on stderr per distinct message."""

    def show(message, category, filename, lineno, file=None, line=None) -> None:
        text = " ".join(str(message).split())
        if text in seen:
            return
        seen.add(text)
        print(f"warning: {text}", file=sys.stderr)

    return show


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the command is, so that it stops as on Ctrl-C (workers stopped,
    temporary files removed, a generation left resumable)."""


def _terminate_as_interrupt() -> None:
    import signal
    import threading

    if threading.current_thread() is not threading.main_thread():
        return

    def handler(signum, frame):
        raise Terminated()

    signal.signal(signal.SIGTERM, handler)


def main(argv: Sequence[str] | None = None) -> int:
    from .memory import retain_unless_disabled

    parser = build_parser()
    args = parser.parse_args(argv)
    # batched simulations and fits reuse freed memory instead of faulting in fresh pages
    # (TPM_TORCH_RETAIN_MEMORY=0 keeps the allocator's defaults; forked workers inherit it)
    retain_unless_disabled()
    handler = COMMANDS[args.command]
    _terminate_as_interrupt()
    try:
        with warnings.catch_warnings():
            if args.quiet:
                warnings.simplefilter("ignore")
            else:
                warnings.simplefilter("always", UserWarning)
                warnings.simplefilter("always", RuntimeWarning)
                warnings.showwarning = _warning_printer(set())
            return int(handler(args) or 0)
    except MemoryError as exc:
        if args.debug:
            raise
        print(f"error: out of memory ({_one_line(exc)}): the input or a size option is too large", file=sys.stderr)
        return EXIT_BAD_INPUT
    except (CLIError, ValueError, TypeError, KeyError, OSError, RuntimeError) as exc:
        if args.debug:
            raise
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Terminated:
        print("error: terminated (SIGTERM)", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a defect, not bad input: still one line, never a traceback
        if args.debug:
            raise
        msg = " ".join(str(exc).split())
        print(
            f"error: internal error ({type(exc).__name__}: {msg}); rerun with --debug for the traceback",
            file=sys.stderr,
        )
        return 1


if __name__ == "__main__":
    raise SystemExit(main())
