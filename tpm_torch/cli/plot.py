"""``tpm plot``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .common import (
    CLIError,
    _acquisition,
    _add_data,
    _add_processing,
    _add_push,
    _add_ranges,
    _load_all,
    _resolve_ranges,
    check_outputs,
)


def register(sub, common) -> None:
    """Add the ``tpm plot`` parser to ``sub`` (its handler: :func:`cmd_plot`)."""
    p = sub.add_parser("plot", parents=[common], help="figures of a data file: x-t, f-k maps, twin peaks, moduli")
    p.add_argument("files", nargs=1, metavar="file", help=".npz, .mat or .h5 file with v [nx, nt], x [nx], t [nt]")
    p.add_argument("--result", metavar="RESULT.json", help="a result written by 'tpm fit --out' to overlay")
    p.add_argument("--out", required=True, metavar="OUT.png")
    _add_ranges(p)
    _add_processing(p)
    _add_push(p)
    _add_data(p)
    p.set_defaults(handler=cmd_plot)


def cmd_plot(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from ..peaks import TwinPeaks, twin_peaks
    from ..plots import plot_candidate_moduli, plot_fk, plot_moduli, plot_twin_peaks, plot_xt

    check_outputs(args, args.out)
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
    elif not _plot_bmode(args.files[0], axes[5]):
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
    from ..plots import plot_bmode

    plot_bmode(bmode, bz, bx, strip, ax=ax)
    return True
