"""``tpm map``: local G0 and tau (any model's parameters) across the image."""

from __future__ import annotations

import argparse
import json

import numpy as np

from .common import (
    EXIT_OK,
    CLIError,
    _add_data,
    _add_push,
    _load_all,
    _positive_float,
    _push_kwargs,
    check_outputs,
    with_args,
)
from .track import add_tracking_args, tracked


def register(sub, common) -> None:
    """Add the ``tpm map`` parser to ``sub`` (its handler: :func:`cmd_map`)."""
    p = sub.add_parser("map", parents=[common], help="local TPM in windows across the image (G0, tau maps)")
    p.add_argument(
        "file", help="x-t velocity (.npz / .mat / .h5; v [nx, nt] or [nz, nx, nt]), or beamformed IQ with --iq"
    )
    p.add_argument(
        "--iq",
        dest="from_iq",
        action="store_true",
        help="FILE is beamformed IQ: track it first (per strip with --depths)",
    )
    p.add_argument("--model", default="kv", help="rheology model of every window")
    p.add_argument("--window", type=_positive_float, default=None, metavar="M", help="window width W, m (6 mm)")
    p.add_argument("--step", type=_positive_float, default=None, metavar="M", help="step between windows, m (W/4)")
    p.add_argument(
        "--depths",
        nargs=3,
        metavar=("A", "B", "N"),
        help="with --iq: N depth strips tiling A-B (m), one map row each",
    )
    p.add_argument("--prior-only", action="store_true", help="the learned prior's estimates only (instant, no fit)")
    p.add_argument(
        "--noise-pool",
        type=float,
        default=None,
        metavar="W",
        help="half-width, in window widths, of the neighbourhood whose pooled residual variance floors each "
        "window's std (1.5; 0: each window's own)",
    )
    p.add_argument(
        "--edge-span",
        type=float,
        default=None,
        metavar="W",
        help="span, in window widths, of the map's own profile whose variation each refined window's std takes in "
        "(1; 0: the noise std alone)",
    )
    p.add_argument(
        "--gate",
        type=float,
        default=None,
        metavar="W",
        help="end each window's record this many W / c after the wave's peak passes its far edge (c: the mean "
        "speed from the push), dropping late reflections from interfaces beyond it (0: the whole record)",
    )
    p.add_argument(
        "--change-gate",
        type=_change_gate,
        default=None,
        metavar="W|reflection",
        help="the gate of the window positions that the learned prior's G0 profile shows a change of the medium "
        "ahead of (reflections come back from it): 'reflection' (the default) ends each record when the "
        "change's reflection reaches the window, a number gates them as --gate, 0: --gate everywhere",
    )
    p.add_argument(
        "--path",
        choices=("uniform", "layered", "inclusion", "auto"),
        default=None,
        help="the model of the windows beyond a change: 'uniform' (the default: every window uniform from the "
        "push), 'layered' (the windows of a strip with a change ahead refitted by two half-spaces, each "
        "for the medium on its side of the interface the map finds) or 'inclusion' (where the medium changes "
        "and returns, a disc and the background fitted by its exact field and the strip's windows refitted) "
        "or 'auto' (each depth strip the inclusion path where it finds a disc, else the layered path); a 2D "
        "push only",
    )
    _add_push(p, unknown=True)
    _add_data(p)
    add_tracking_args(p)
    p.add_argument(
        "--out", metavar="MAP.npz", help="write the map (x, z, params, std, std_noise, valid, reason) as .npz"
    )
    p.add_argument("--plot", metavar="MAP.png", help="write the figure: profiles for a line, images for a volume")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object on stdout")
    p.set_defaults(handler=cmd_map)


def _depth_strips(text: list[str]) -> list[tuple[float, float]]:
    try:
        a, b, n = float(text[0]), float(text[1]), int(text[2])
    except ValueError as exc:
        raise CLIError(f"--depths expects A B N (m, m, a count); got {' '.join(text)!r}") from exc
    if not (0 <= a < b <= 0.5) or n < 1 or n > 200:
        raise CLIError(f"--depths needs 0 <= A < B <= 0.5 m and 1 <= N <= 200; got {a:g} {b:g} {n}")
    edges = np.linspace(a, b, n + 1)
    return [(float(edges[i]), float(edges[i + 1])) for i in range(n)]


def _volume(args):
    """(SWEData of the velocity line or volume, B-mode dict or None)."""
    from ..io import SWEData

    if not args.from_iq:
        if args.depths:
            raise CLIError("--depths tracks depth strips of beamformed IQ: give it with --iq")
        data = _load_all(with_args(args, files=[args.file]))[0]
        return data, None
    strips = _depth_strips(args.depths) if args.depths else [None]
    lines, iq = [], None
    for s in strips:
        one = with_args(args, depth=s if s is not None else args.depth)
        d, iq = tracked(one, args.file, args.push_duration)
        lines.append(d)
    bmode = {"image": iq.bmode(), "z": np.asarray(iq.z), "x": np.asarray(iq.x)}
    if len(lines) == 1:
        return lines[0], bmode
    z = [0.5 * (a + b) for a, b in strips]
    meta = dict(lines[0].meta, z=z)
    return SWEData(np.stack([d.v for d in lines]), lines[0].x, lines[0].t, meta), bmode


def _change_gate(text: str) -> float | str:
    """--change-gate: 'reflection' or a number (MapOptions checks its range)."""
    if text.strip().lower() == "reflection":
        return "reflection"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'reflection' or a number of window widths; got {text!r}") from None


def cmd_map(args) -> int:
    from ..maps import MapOptions, local_map

    check_outputs(args, args.out, args.plot)
    if args.out and not str(args.out).endswith(".npz"):
        raise CLIError(f"--out writes .npz; got {args.out}")
    data, bmode = _volume(args)
    if data.v.ndim == 3 and "z" not in data.meta:
        raise CLIError(
            f"{args.file}: v {data.v.shape} is a volume [nz, nx, nt] without its depths (meta 'z', m); "
            "track beamformed IQ with --iq --depths A B N, or store z in the file's meta"
        )
    if data.v.ndim > 3:
        raise CLIError(f"{args.file}: v must be [nx, nt] or [nz, nx, nt]; got {data.v.shape}")
    given = (
        ("window", args.window),
        ("step", args.step),
        ("noise_pool", args.noise_pool),
        ("edge_span", args.edge_span),
        ("gate", args.gate),
        ("change_gate", args.change_gate),
        ("path", args.path),
    )
    try:
        mo = MapOptions(**{k: v for k, v in given if v is not None})
    except ValueError as exc:
        raise CLIError(str(exc)) from exc
    result = local_map(data, args.model, map_options=mo, prior_only=args.prior_only, **_push_kwargs(args))
    if args.out:
        _save_map(args.out, result)
    if args.plot:
        from ..plots import plot_map

        plot_map(result, args.plot, bmode=bmode if data.v.ndim == 3 else None)
    if args.json:
        print(json.dumps(result.to_dict()))
    else:
        print(_table(result))
    return EXIT_OK


def _save_map(path: str, result) -> None:
    arrays = {"x": result.x, "valid": result.valid, "window": np.array(result.window), "step": np.array(result.step)}
    if result.z is not None:
        arrays["z"] = result.z
    for n in result.params:
        arrays[n], arrays[f"{n}_std"] = result.params[n], result.std[n]
        if n in result.std_noise:
            arrays[f"{n}_std_noise"] = result.std_noise[n]
    if "change_reached" in result.quality:
        arrays["change_reached"] = np.asarray(result.quality["change_reached"], dtype=float)
    reasons = result.reason if result.z is not None else [result.reason]
    arrays["reason"] = np.array([[r or "" for r in row] for row in reasons], dtype=str)
    np.savez(path, **arrays)


def _marked(result, key: str) -> tuple[np.ndarray, str]:
    """(the quality array ``key``, the window centres (mm) where any strip holds a finite value, as
    text; empty where none does)."""
    a = np.asarray(result.quality.get(key, []), dtype=float)
    if not (a.size and np.isfinite(a).any()):
        return a, ""
    flat = a.reshape(-1, a.shape[-1]) if a.ndim > 1 else a[None]
    return a, ", ".join(f"{x * 1e3:.1f}" for x, f in zip(result.x, np.isfinite(flat).any(0)) if f)


def _table(result) -> str:
    names = list(result.params)
    w, s = result.window * 1e3, result.step * 1e3
    rows = [f"local {result.model} map ({result.method}), window {w:.3g} mm, step {s:.3g} mm"]
    gate = np.asarray(result.quality.get("gate", []), dtype=float)
    gate = gate if gate.ndim < 2 else gate[0]  # one gate per window position, shared by the strips
    if gate.size and np.nanmax(gate) > 0:
        if np.all(gate == gate[0]):
            rows.append(f"every record ends {gate[0]:.3g} W / c after the wave's peak passes the window's far edge")
        else:
            where = ", ".join(f"{x * 1e3:.1f} mm ({g:.2f})" for x, g in zip(result.x, gate) if g > 0)
            rows.append(f"records end before a reflection arrives (gate, W / c) at window centres {where}")
    face, where = _marked(result, "interface")
    if where:
        rows.append(
            f"windows refitted by two half-spaces (interface at {np.nanmedian(face) * 1e3:.2f} mm) at window "
            f"centres {where} mm"
        )
    centre, where = _marked(result, "disc_centre")
    if where:
        flat = centre.reshape(-1, centre.shape[-1]) if centre.ndim > 1 else centre[None]
        q = result.quality

        def disc(n: str, scale: float = 1.0) -> str:
            i = np.flatnonzero(np.isfinite(np.ravel(q[f"disc_{n}"])))[0]
            return f"{np.ravel(q[f'disc_{n}'])[i] * scale:.4g} +- {np.ravel(q[f'disc_{n}_std'])[i] * scale:.2g}"

        medium = ", ".join(f"{n} {disc(n)}" for n in names)
        held = np.asarray(q.get("disc_held", np.zeros_like(centre)), dtype=float) == 1
        held_flat = held.reshape(flat.shape).any(0)
        took = ", ".join(f"{x * 1e3:.1f}" for x, h in zip(result.x, held_flat) if h)
        if took:
            took = f"; windows at {took} mm report the disc's medium (too narrow for them to read their own)"
        rows.append(
            f"disc fitted by its exact field: centre {disc('centre', 1e3)} mm, radius {disc('radius', 1e3)} mm, "
            f"{medium}; windows refitted by it at window centres {where} mm{took}"
        )
    reached, where = _marked(result, "change_reached")
    if where:
        rows.append(
            f"windows whose lines reach a change of the medium at {np.nanmedian(reached) * 1e3:.1f} mm (a uniform "
            f"medium from the push does not hold there; --path auto refits those beyond it): window centres {where} mm"
        )
    if result.z is not None:
        v = np.asarray(result.valid)
        rows.append(f"{v.shape[0]} depth strips x {v.shape[1]} windows; {int(v.sum())} valid")
        for n in names:
            a = np.asarray(result.params[n])[v]
            if a.size:
                rows.append(f"  {n}: median {np.median(a):.4g}, range {a.min():.4g}-{a.max():.4g} (valid windows)")
        return "\n".join(rows)
    rows.append("  x (mm)  " + "  ".join(f"{n:>18s}" for n in names) + "  valid")
    for i, x in enumerate(result.x):
        cells = [f"{result.params[n][i]:10.4g} +- {result.std[n][i]:<6.2g}" for n in names]
        rows.append(
            f"  {x * 1e3:6.2f}  " + "  ".join(cells) + ("  yes" if result.valid[i] else f"  no: {result.reason[i]}")
        )
    return "\n".join(rows)
