"""``tpm fit``."""

from __future__ import annotations

import json
import sys
import warnings

from .common import (
    EXIT_NOT_CONVERGED,
    EXIT_OK,
    EXIT_SOME_FAILED,
    CLIError,
    _acquisition,
    _add_data,
    _add_processing,
    _add_push,
    _add_ranges,
    _load_all,
    _load_each,
    _named,
    _processing,
    _push_kwargs,
    _summary,
    _table,
    check_outputs,
)
from .track import add_tracking_args, tracked


def register(sub, common) -> None:
    """Add the ``tpm fit`` parser to ``sub`` (its handler: :func:`cmd_fit`)."""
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
    p.set_defaults(handler=cmd_fit)


def cmd_fit(args) -> int:
    from ..fitting import fit
    from ..io import save_json

    check_outputs(args, args.out, args.plot)
    failed: list[tuple[str, str]] = []
    if args.iq:
        if args.files:
            raise CLIError("give either data files or --iq IQFILE, not both")
        datasets = [tracked(args, args.iq, args.push_duration)[0]]
        files = [args.iq]
    elif not args.files:
        raise CLIError("no data: give one or more x-t files, or --iq IQFILE")
    elif args.batch:
        datasets, files, failed = _load_each(args)
    else:
        datasets, files = _load_all(args), list(args.files)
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
        files, results, failed = _fit_each(files, datasets, failed, kw)
    else:
        results = [fit(datasets if len(datasets) > 1 else datasets[0], **kw)]
    summaries = [_summary(r) for r in results]
    if args.batch:
        summaries = [dict(s, file=f) for f, s in zip(files, summaries)] + [
            {"file": f, "error": msg} for f, msg in failed
        ]
    if args.out:
        save_json(
            args.out,
            {
                "results": [r.to_dict(peaks=True) for r in results],
                "files": files,
                "failed": [{"file": f, "error": msg} for f, msg in failed],
            }
            if args.batch
            else dict(results[0].to_dict(peaks=True), files=files),
        )
    if args.plot:
        from ..plots import fit_report

        r = results[0]
        fit_report(r, datasets[0], _acquisition(datasets[0], args).replace(**r.processing), args.plot)
    if args.json:
        print(json.dumps(summaries if args.batch else summaries[0]))
    else:
        for f, r in zip(files if args.batch else [", ".join(files)], results):
            print(_table(r, f))
    if failed:
        return EXIT_SOME_FAILED
    return EXIT_OK if all(r.success for r in results) else EXIT_NOT_CONVERGED


def _fit_each(files: list, datasets: list, failed: list, kw: dict):
    """--batch: one batched run; where it refuses, each file alone, so that one bad file costs only
    itself. Poor-fit notes are reported per file; other warnings once. Returns (files, results, failed)."""
    from ..fitting import fit, fit_batch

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
