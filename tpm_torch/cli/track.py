"""``tpm track``, and the tracking options ``tpm fit --iq`` shares with it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .common import finite_float

__all__ = ["register", "add_tracking_args", "tracked", "cmd_track"]


def _cutoff(text: str) -> float | None:
    return None if text.strip().lower() == "none" else finite_float(text)


def add_tracking_args(p: argparse.ArgumentParser) -> None:
    """The tracking flags (SI units: m, Hz, s, m/s)."""
    g = p.add_argument_group("tracking (beamformed IQ to particle velocity; SI units)")
    g.add_argument(
        "--depth",
        nargs=2,
        type=finite_float,
        metavar=("A", "B"),
        help="depth strip, m (default: the push focus +- 0.8 mm)",
    )
    g.add_argument("--estimator", choices=("loupas", "kasai"), default="loupas")
    g.add_argument("--reference", choices=("fixed", "progressive"), default="fixed")
    g.add_argument("--lag", type=int, default=1, help="frames between a progressive estimate's two frames")
    g.add_argument("--kernel", type=finite_float, default=3.0, metavar="WAVELENGTHS", help="axial gate, wavelengths")
    g.add_argument("--lowpass", type=_cutoff, default=1000.0, metavar="HZ|none", help="zero-phase low-pass, Hz")
    g.add_argument("--no-drift", action="store_true", help="keep the drift (a constant velocity per line)")
    g.add_argument(
        "--side", choices=("positive", "negative"), default="positive", help="lines beyond or before the push axis"
    )
    g.add_argument("--f0", type=finite_float, help="demodulation frequency, Hz (replaces the file's)")
    g.add_argument("--c", type=finite_float, help="speed of sound, m/s (replaces the file's)")
    g.add_argument("--focus", type=finite_float, help="push focus depth, m (replaces the file's)")
    g.add_argument("--references", type=int, help="frames before the push (files without frame times)")


def register(sub, common: argparse.ArgumentParser) -> None:
    """Add the ``tpm track`` parser to ``sub`` (its handler: :func:`cmd_track`)."""
    p = sub.add_parser("track", parents=[common], help="particle velocity from beamformed IQ (Loupas / Kasai)")
    p.add_argument("iqfile", help="IQ: .npz / .h5 / .mat (iq, z, x, t, f0, c), Verasonics *_IQreal.bin, or .uff")
    add_tracking_args(p)
    p.add_argument(
        "--push-duration", type=finite_float, metavar="S", help="push duration, s (frames inside it are dropped)"
    )
    p.add_argument("--out", default="v.npz", help="velocity file (.npz keeps the B-mode for tpm plot; .h5, .mat)")
    p.add_argument("--json", action="store_true", help="print the tracking settings and the output's grid")
    p.set_defaults(handler=cmd_track)


def tracked(args, iqfile: str, push_duration: float | None):
    """(SWEData of the tracked velocity, the IQData it came from) for the command's flags."""
    from ..iqio import load_iq
    from ..tracking import track

    iq = load_iq(
        iqfile, f0=args.f0, c=args.c, focus=args.focus, n_references=args.references, push_duration=push_duration
    )
    data = track(
        iq,
        estimator=args.estimator,
        reference=args.reference,
        lag=args.lag,
        kernel_wavelengths=args.kernel,
        depth=tuple(args.depth) if args.depth else None,
        lowpass=args.lowpass,
        drift=not args.no_drift,
        side=args.side,
    )
    if data.v.ndim != 2:
        data.v = data.v.reshape(-1, *data.v.shape[-2:])[0]
    return data, iq


def write_tracked(out: str | Path, data, iq) -> Path:
    """v [lines, samples] (m/s), x and t (SI) in a file ``tpm fit`` reads; .npz also keeps the B-mode."""
    from ..io import save

    out = Path(out)
    meta = {"tracking": data.meta["tracking"], "source": str(iq.meta.get("path", ""))}
    if out.suffix.lower() != ".npz":
        return save(out, data, {"tracking": json.dumps(meta["tracking"], default=float)})
    strip = data.meta["tracking"]["strip"]
    ref = data.meta["tracking"]["reference_frame"]
    with open(out, "wb") as fh:
        np.savez(
            fh,
            v=data.v,
            x=data.x,
            t=data.t,
            meta_json=np.asarray(json.dumps(meta, default=float)),
            bmode=iq.bmode(ref).astype(np.float32),
            bmode_z=iq.z,
            bmode_x=iq.x,
            strip=np.asarray(strip),
        )
    return out


def cmd_track(args) -> int:
    from ..cli import check_outputs

    check_outputs(args, args.out)
    data, iq = tracked(args, args.iqfile, args.push_duration)
    path = write_tracked(args.out, data, iq)
    info = data.meta["tracking"]
    summary = {
        "out": str(path),
        "lines": int(data.x.size),
        "samples": int(data.t.size),
        "x": [float(data.x[0]), float(data.x[-1])],
        "t": [float(data.t[0]), float(data.t[-1])],
        "peak_velocity": float(np.abs(data.v).max()),
        "tracking": info,
    }
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        lo, hi = info["strip"]
        print(
            f"wrote {path}: v [{data.x.size}, {data.t.size}] m/s, x {data.x[0] * 1e3:.3g}-{data.x[-1] * 1e3:.3g} mm, "
            f"t {data.t[0] * 1e3:.3g}-{data.t[-1] * 1e3:.3g} ms; {info['estimator']} ({info['reference']} reference), "
            f"strip {lo * 1e3:.3g}-{hi * 1e3:.3g} mm, {info['tracking_s']:.3f} s"
        )
    return 0
