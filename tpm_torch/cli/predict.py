"""``tpm predict``."""

from __future__ import annotations

import warnings

from .common import CLIError, _add_data, _add_processing, _add_push, _fmt, _load_all, _processing


def register(sub, common) -> None:
    """Add the ``tpm predict`` parser to ``sub`` (its handler: :func:`cmd_predict`)."""
    p = sub.add_parser("predict", parents=[common], help="learned-prior estimates (no fit), one per file")
    p.add_argument("files", nargs="+", help=".npz, .mat or .h5 files with v [nx, nt], x [nx], t [nt]")
    p.add_argument("--model", default="kv")
    _add_push(p, unknown=True, sigma_z_default="unknown", dims=False)
    p.add_argument(
        "--f-range",
        choices=("auto",),
        help="also report the automatic f range a fit would use (the estimate itself needs no range)",
    )
    p.add_argument("--k-range", choices=("auto",), help="likewise for the k range")
    _add_processing(p)
    _add_data(p)
    p.add_argument("--json", action="store_true", help="print JSON (a list for several files)")
    p.set_defaults(handler=cmd_predict)


def cmd_predict(args) -> int:
    from ..prior import LearnedPrior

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
        calibrated = prior.is_tracked(data)
        est = prior.predict(data.v, acq, push_sigma_z_known=known, tracked=calibrated)
        odd = prior.tracking_warning(data)
        if odd:
            warnings.warn(f"{path}: {odd}", stacklevel=2)
        if isinstance(data.meta.get("tracking"), dict) and not calibrated:
            warnings.warn(
                f"{path}: tracked velocity: the {prior.model!r} prior has no calibration on tracked data, and its "
                "std is too narrow on a tracker's velocity; use the estimate as a fit's start, not with its std",
                stacklevel=2,
            )
        extra = {}
        if args.f_range or args.k_range:
            from ..fitting import FitOptions
            from ..fitting.ranges import auto_ranges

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
                "calibration": "tracked" if calibrated else "eq24",
                **extra,
            }
        )
    if args.json:
        from ..io import strict_json

        print(strict_json(out if len(out) > 1 else out[0]))
    else:
        from ..rheology import get_model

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
