"""What the commands share: the error type, exit codes, argument types and groups, loading,
the push and processing settings, output checks and the result summaries."""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path


def finite_float(text: str) -> float:
    """A finite number, or an argparse error that names what came."""
    try:
        v = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from exc
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


EXIT_OK, EXIT_BAD_INPUT, EXIT_NOT_CONVERGED, EXIT_SOME_FAILED = 0, 2, 3, 4


class CLIError(Exception):
    """A user-facing error (printed as one line, exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """Usage errors in one line (the command's --help gives the usage), exit 2."""

    def error(self, message: str):
        self.exit(EXIT_BAD_INPUT, f"error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _smoothing(text: str) -> float | str:
    return "auto" if text.strip().lower() == "auto" else finite_float(text)


def _positive_float(text: str) -> float:
    v = finite_float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _sigma_z(text: str):
    if text in ("unknown", "line"):
        return text
    return _positive_float(text)


def _add_push(p: argparse.ArgumentParser, unknown: bool = False, sigma_z_default=None, dims: bool = True) -> None:
    """The push flags (SI). ``unknown``: --push-sigma-z also takes 'line' and 'unknown';
    ``dims``: with --dims (2D line push or 3D finite push)."""
    g = p.add_argument_group("push and model geometry (SI units)")
    g.add_argument("--push-duration", type=_positive_float, default=400e-6, metavar="S", help="push duration, s")
    g.add_argument("--push-sigma", type=_positive_float, default=0.3e-3, metavar="M", help="lateral push std, m")
    if unknown:
        told = "the estimate is marginal over the axial lengths the prior was trained on"
        g.add_argument(
            "--push-sigma-z",
            type=_sigma_z,
            default=sigma_z_default,
            metavar="M|line|unknown",
            help="axial push std, m; 'line' for an infinitely long push; 'unknown': "
            + (told if sigma_z_default == "unknown" else "estimated with a 3D fit (a length is needed for --dims 3)"),
        )
    else:
        g.add_argument(
            "--push-sigma-z",
            type=_positive_float,
            default=sigma_z_default,
            metavar="M",
            help="axial push std, m (needed for --dims 3)",
        )
    g.add_argument("--density", type=_positive_float, default=1000.0, metavar="KG_M3")
    if dims:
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
            setattr(namespace, self.dest, tuple(finite_float(v) for v in values))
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
    from ..fitting.options import DEFAULT_PROCESSING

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
    from ..fitting.options import DEFAULT_PROCESSING, RAW_PROCESSING

    out = dict(RAW_PROCESSING if getattr(args, "raw", False) else DEFAULT_PROCESSING)
    if getattr(args, "taper", None) is not None:
        out["taper"] = None if args.taper == "none" else args.taper
    if getattr(args, "peak_smoothing", None) is not None:
        out["peak_smoothing"] = args.peak_smoothing
    return out


def _resolve_ranges(args, datasets: list) -> tuple:
    """(f_range, k_range, how) for commands that need numbers: 'auto' chosen from the data."""
    from ..fitting import FitOptions
    from ..fitting.problem import problem_ranges

    push = {k: v for k, v in _push_kwargs(args).items() if k != "dims"}  # ranges need no model
    opts = FitOptions(f_range=args.f_range, k_range=args.k_range, **push, **_processing(args))
    acqs = [opts.acquisition(d) for d in datasets]
    choice = problem_ranges(datasets, acqs, opts)
    return choice.f_range, choice.k_range, choice.how


def _add_data(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("data")
    g.add_argument("--x-window", nargs=2, type=finite_float, metavar=("A", "B"), help="keep A <= x <= B, m")
    g.add_argument("--t-window", nargs=2, type=finite_float, metavar=("A", "B"), help="keep A <= t <= B, s")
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
    g.add_argument("--t0", type=finite_float, default=0.0, help="first sample time, s")
    g.add_argument("--dt", type=_positive_float, default=0.1e-3, help="time step, s")
    g.add_argument("--nt", type=int, default=150, help="number of time samples")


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


def with_args(args: argparse.Namespace, **changes) -> argparse.Namespace:
    """A copy of the parsed arguments with some of them changed (one file, one depth strip)."""
    return argparse.Namespace(**{**vars(args), **changes})


def _load_all(args) -> list:
    from ..io import load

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
    from ..fitting import FitOptions
    from ..rheology import get_model

    opts = FitOptions(**_push_kwargs(args), **_processing(args))
    acq = opts.acquisition(data)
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


def _load_each(args) -> tuple[list, list[str], list[tuple[str, str]]]:
    """--batch: every file read on its own; (the good ones, their names, [(file, reason)] of the bad
    ones), each bad one reported on stderr by name (one line in all when none could be read)."""
    good, names, failed = [], [], []
    for f in args.files:
        one = with_args(args, files=[f])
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
    return good, names, failed


def _named(f: str, exc: BaseException) -> str:
    """The error as one line that starts with the file's name."""
    msg = _one_line(exc)
    return msg if msg.startswith(str(f)) else f"{f}: {msg}"


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__


def _fmt(name: str, value: float, unit: str) -> str:
    if unit == "Pa":
        return f"{value / 1e3:.4g} kPa"
    if unit == "s":
        return f"{value * 1e3:.4g} ms"
    return f"{value:.4g} {unit}".strip()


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
        from ..fitting.result import json_safe

        out.update(std=json_safe(r.std), interval95=json_safe(r.interval95), std_curvature=json_safe(r.std_curvature))
    return out


def _table(r, label: str) -> str:
    from ..rheology import get_model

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
