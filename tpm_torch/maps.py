"""Local viscoelastic maps: the twin-peak method on windows stepped across the image.

Each window of ``window`` (W, m) of consecutive lines, stepped by ``step`` along x (and, for a
velocity volume v[nz, nx, nt], at every depth strip), is an acquisition of its own: it starts at its
own distance from the push, keeps the whole record in time (or the part before a reflection
comes back over it: below), and is processed like any acquisition (the measured and the simulated
window alike). The model of each window is a uniform medium: the
estimate is the medium that, uniform, would give that window's twin peaks.

* **Record.** Each window keeps the whole record, or with ``gate`` > 0 the record up to
  ``gate`` W / c after the wave's peak passes its far edge (c = the far edge's distance from the
  push over that peak's time): a reflection from an interface a distance D beyond the window
  reaches the far edge 2 D / c after the incident peak, so the gate drops the late part of the
  reflections from nearby interfaces. The simulated window has the same record, so a uniform
  medium's noise-free estimate does not move; the gate trades the tail's information for it
  (``docs/benchmarks/maps.md`` measures both sides). By default (``change_gate="reflection"``)
  the refined map then reads its own G0 profile: where the medium changes ahead of a window
  position that sits in a medium uniform from the push (:func:`changes_ahead`,
  :func:`uniform_before`, :func:`change_positions`), that change's reflection reaches
  the window's far edge 2 D / c after the incident peak, its leading half earlier by the pulse's
  rise (:func:`pulse_leads`); a position whose record holds it, with at least W / c after the
  peak before it arrives, is gated there (:func:`reflection_gates`) and refitted. Where the map
  shows no change, nothing is refitted and the map is the ``gate`` map bit for bit. A number
  ``change_gate`` instead gates, before the fit, every position that the learned prior's G0
  profile shows a change ahead of, by that many W / c.
* **Spectrum.** Short windows are zero-padded along x to a wavenumber step of ``dk`` (rad/m)
  before the f-k transform, so their peaks are read on a fine grid whatever W is.
* **Ranges.** From the window's own outward-wave spectrum: ``f_range`` is the band where the ridge
  (the largest |V| over k at each f) stays above ``level`` of its peak, and ``k_range`` the
  wavenumbers the window's k(f) line reads across that band. Incoming waves (reflections from
  interfaces beyond the window, travelling towards the push) sit in the other quadrant of the f-k
  plane and are not read.
* **Estimates.** The learned prior (instant) for every window; then, unless ``prior_only``, a
  batched TPM refinement of all windows together (:func:`tpm_torch.fit_batch`), each started from
  the prior where it is valid and otherwise from the nearest window whose prior is. The std of a
  refined window is its fit's curvature std, raised where it falls below the noise level its
  neighbours' fits pool (:func:`noise_floor`, ``noise_pool``), with the map's own variation across
  the window added in quadrature (:func:`edge_term`, ``edge_span``): the noise part alone is
  ``std_noise``.
* **Cost.** The fits simulate waves up to twice the fastest prior estimate (``speed_margin``),
  not up to the modulus' upper bound; a window that fits faster than that allows is fitted again
  with room for its own speed. L-BFGS stops at a gradient of ``gtol`` = 1e-4 (the fit's: 1e-7).
* **Validity.** A window is valid only if each of its checks passes; otherwise ``reason`` says
  which failed: no usable band, a band that carries more energy towards the push than away (an
  incoming wave dominates; not fitted), a prior outside its domain (prior-only maps), a fit that
  is not a verified minimum or fits poorly, or a relative std above ``max_rel_std``.
* **Changes of the medium.** Where the map's own profile shows the medium uniform from the push up
  to a change (:func:`tpm_torch.map_path.near_change`), a window whose lines reach that change
  (lie across or beyond it) is not in a medium uniform from the push, which its model assumes: a
  window across it averages two media, and one beyond it saw a wave that crossed it, whose path a
  uniform model ascribes to the window's own medium. Its G0 and tau can then be off by more than
  their std, which no check of the window's own fit can see. Where no path refit took such a
  window, ``quality["change_reached"]`` holds the change's x (m; NaN elsewhere), and a warning
  says how many valid windows it marks; validity is not changed by it (a prior-only map, which
  has no refined profile, marks none). On the benchmark's media
  the valid windows it leaves unmarked meet the calibration target (``docs/maps.md``).

Defaults: W = 6 mm and a step of W / 4 (1.5 mm); the resolution is set by W (the measured 10-90 %
width of a step in G0 is in ``docs/benchmarks/maps.md``).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from .acquisition import positive
from .fitting import FitOptions
from .io import SWEData
from .map_fit import prior_estimates, prior_starts, refine_windows
from .map_inclusion import check_path, keep_path_fits, path_fits
from .map_path import near_change
from .map_phase import phase_velocity_map
from .map_record import (
    change_positions,
    changes_ahead,
    envelope,
    pulse_leads,
    record_ends,
    reflection_gates,
    uniform_before,
    uniform_changes,
)
from .map_result import MapResult
from .map_uncertainty import edge_term, noise_floor, path_edge_terms
from .map_windows import DEFAULT_WINDOW, batch_ranges, check_outward, window_ranges, window_starts
from .rheology import get_model

__all__ = [
    "MapOptions",
    "MapResult",
    "edge_term",
    "local_map",
    "noise_floor",
    "phase_velocity_map",
    "pulse_leads",
    "change_positions",
    "changes_ahead",
    "record_ends",
    "reflection_gates",
    "uniform_before",
    "window_starts",
    "window_ranges",
]


@dataclass(frozen=True)
class MapOptions:
    """Settings of a local map (SI units).

    Attributes
    ----------
    window : float
        Window width W, m (default 6 mm).
    step : float or None
        Step between window starts, m; ``None``: W / 4.
    prior_only : bool
        The learned prior's estimates only (no refinement).
    dk : float
        Wavenumber step of each window's zero-padded f-k transform, rad/m.
    level : float
        The ranges' threshold: the share of the ridge's peak |V| that bounds ``f_range``.
    max_rel_std : float
        A window whose std exceeds this share of its estimate (any parameter) is not valid.
    noise_pool : float
        Half-width, in window widths W, of the neighbourhood (along x, and in depth for a volume)
        whose fits pool their residual variance: a window's curvature std is never below what that
        pooled variance gives (see :func:`noise_floor`); 0 keeps each window's own.
    polish : bool
        The fit's compass polish (:class:`tpm_torch.FitOptions`) for every window. Off by default:
        on the benchmark's media it never moved a window (``docs/benchmarks/maps.md``).
    edge_span : float
        Span, in window widths W, of the map's own profile (along x, per depth strip) whose
        variation a refined window's std takes in (:func:`edge_term`); 0 leaves the noise std alone.
    speed_margin : float
        The fits' simulator represents waves up to this factor times the fastest valid prior
        estimate (sqrt(G0 / density)) instead of the speed of the modulus' upper bound, so each
        simulation sums fewer wavenumbers. A window whose fit comes out faster than the limit over
        :data:`tpm_torch.map_fit.SPEED_HEADROOM` is fitted again with the bounds' limit (or
        ``speed_margin`` times its own speed where that is higher: a stiff medium). 0: the bounds'
        limit for every window (also where ``FitOptions.max_wave_speed`` is set or no prior is
        valid).
    gate : float
        0 (default): every window keeps the whole record (but for ``change_gate``). Otherwise
        each window position's record ends ``gate`` W / c after the wave's peak passes its far
        edge, c = that edge's distance from the push over the peak's time (:func:`record_ends`).
        The gate table of
        ``docs/benchmarks/maps.md`` gives what it gains beside an interface and what it costs in
        uniform media.
    change_gate : float or "reflection"
        The gate of the window positions that have a change of the medium ahead of them, from
        which reflections come back over them: where a G0 profile, beyond a position, differs from
        that position's by more than ``change_level`` and by more than 3 of their combined std
        (:func:`changes_ahead`). ``"reflection"`` (default): the profile is the refined map's own
        (its verified fits, the median over the depth strips), and only positions that it shows
        in a medium uniform from the push to them are gated (:func:`uniform_before`). The change
        lies where the profile crosses halfway to the level ahead that differs most
        (:func:`change_positions`), D beyond the window's far edge; the record ends when the
        change's reflection reaches that edge, 2 D / c after the incident peak less the pulse's
        rise (:func:`pulse_leads`): a gate of 2 D / W less the rise, in W / c. Positions where
        that is shorter than the rise or than 1 (the reflection overlaps the incident wave) keep
        ``gate`` (:func:`reflection_gates`); the gated ones are fitted again on their gated
        records. A number: that gate (in the units of ``gate``), before the fit, at every position
        that the learned prior's profile shows a change ahead of. 0: ``gate`` everywhere. A
        prior-only map is not gated by it (a warning says so where a number is given).
    change_level : float
        The relative change of G0 (the refined map's, or the prior's for a numeric
        ``change_gate``) that counts as a change of the medium (0.25: 25 %).
    path : {"uniform", "layered", "inclusion", "auto"}
        The model of the windows beyond a change. ``"uniform"`` (default): every window is an
        acquisition in a medium uniform from the push. ``"layered"``: where the refined map shows
        the medium uniform from the push up to a change (the positions :func:`uniform_before`
        passes, with a change ahead, located by :func:`change_positions`), each depth strip's
        windows up to any second change are refitted by two half-spaces
        (:func:`tpm_torch.map_path.layered_refit`): the near medium and the interface from the
        windows before the change (their reflection modelled), then each window's own medium on
        its centre's side of the interface, the other side held, its std taking in the path's. A
        refit is kept where it matches the window's peaks at least as well as the uniform model
        (eq. 23); a window centred within twice the interface's std of it or a line pitch, or
        across it with a refit whose std exceeds ``max_rel_std``, keeps its uniform fit. 2D
        pushes only; ``quality["interface"]`` holds the interface of each refitted window (NaN
        elsewhere). ``"inclusion"``: where a strip's refined profile departs from the medium
        uniform from the push and returns within the line, the disc's centre, radius and medium
        are fitted with the background by the inclusion's exact field
        (:func:`tpm_torch.map_inclusion.inclusion_refit`, on the windows around the disc and those
        before the change), then each window centred inside the disc its own medium, its std
        taking in the background's and the geometry's, and each other window of the strip its own
        background, the disc held
        (a window centred within twice the std of the fitted edge keeps its uniform fit; a window
        inside whose own refit leaves a parameter's std above ``max_rel_std`` takes the disc's
        medium, ``quality["disc_held"]`` 1 there, 0 at the other disc refits); kept
        where eq. 23 is no larger than the uniform model's. 2D pushes only; ``quality["disc_centre"]``,
        ``quality["disc_radius"]`` (m) and ``quality["disc_G0"]``, ``quality["disc_tau"]`` (each
        of the model's parameters: the disc's medium of the joint fit), each with its ``_std``,
        hold the disc of each refitted window (NaN elsewhere). ``"auto"``: each depth strip where
        the inclusion path finds a disc takes its refits, the others the layered path's. Every
        path but ``"uniform"`` needs a 2D line push and a model with G0 (``ValueError`` otherwise);
        on a prior-only map it has no effect (a warning says so).
    gtol : float
        The window fits' L-BFGS gradient tolerance (:class:`tpm_torch.FitOptions`; the fit's own
        default is 1e-7). The speed table of ``docs/benchmarks/maps.md`` gives the time the map's
        two limits save and the largest difference they make to its estimates and std.
    """

    window: float = DEFAULT_WINDOW
    step: float | None = None
    prior_only: bool = False
    dk: float = 50.0
    level: float = 0.5
    max_rel_std: float = 0.5
    noise_pool: float = 1.5
    polish: bool = False
    edge_span: float = 1.0
    speed_margin: float = 2.0
    gtol: float = 1e-4
    gate: float = 0.0
    change_gate: float | str = "reflection"
    change_level: float = 0.25
    path: str = "uniform"

    def __post_init__(self) -> None:
        positive(self.window, "window", "m", upper=0.2)
        if self.step is not None:
            positive(self.step, "step", "m", upper=0.2)
        positive(self.dk, "dk", "rad/m", upper=1e5)
        if not (0 < self.level < 1):
            raise ValueError(f"level must be a share in (0, 1) of the ridge's peak; got {self.level!r}")
        positive(self.max_rel_std, "max_rel_std", "(a share of the estimate)", upper=100.0)
        positive(self.gtol, "gtol", "(a gradient of the squared objective)", upper=1.0)
        positive(self.change_level, "change_level", "(a relative change of G0)", upper=100.0)
        if isinstance(self.change_gate, str) and self.change_gate != "reflection":
            raise ValueError(
                f"change_gate must be 'reflection' or a finite number of window widths >= 0; got {self.change_gate!r}"
            )
        for name in ("noise_pool", "edge_span", "gate", "change_gate"):
            value = getattr(self, name)
            if name == "change_gate" and value == "reflection":
                continue
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number of window widths >= 0; got {value!r}")
        if self.path not in ("uniform", "layered", "inclusion", "auto"):
            raise ValueError(f"path must be 'uniform', 'layered', 'inclusion' or 'auto'; got {self.path!r}")
        m = self.speed_margin
        if not (isinstance(m, (int, float)) and math.isfinite(m) and (m == 0 or m >= 1)):
            raise ValueError(f"speed_margin must be 0 (the limit of the bounds) or a factor >= 1; got {m!r}")


def local_map(
    data: SWEData,
    model: str = "kv",
    *,
    window: float | None = None,
    step: float | None = None,
    prior_only: bool | None = None,
    map_options: MapOptions | None = None,
    options: FitOptions | None = None,
    z: Sequence[float] | None = None,
    **settings: Any,
) -> MapResult:
    """G0 and tau (or any model's parameters) per window across the image.

    Parameters
    ----------
    data : SWEData
        v [nx, nt] (one line) or v [nz, nx, nt] (depth strips; their depths in ``z`` or in
        ``data.meta["z"]``, m).
    model : str
        Rheology model of every window (``"kv"``: G0 Pa, tau s).
    window, step, prior_only
        Override the fields of ``map_options`` (:class:`MapOptions`).
    options : FitOptions, optional
        The push and the fit's settings (``push_duration``, ``push_sigma``, ``push_sigma_z``,
        ``dims``, ...); keyword arguments override single fields. The ranges, the start and the
        padding are chosen per window.
    """
    t_start = time.perf_counter()
    mo = map_options or MapOptions()
    over = {k: v for k, v in (("window", window), ("step", step), ("prior_only", prior_only)) if v is not None}
    if over:
        mo = MapOptions(**{**mo.__dict__, **over})
    if not isinstance(data, SWEData):
        raise TypeError(f"data must be a tpm_torch.SWEData; got {type(data).__name__}")
    data.check_signal()
    fixed = sorted({"f_range", "k_range", "init", "dk", "nfft_x", "polish", "gtol"} & set(settings))
    if fixed:
        raise TypeError(f"{fixed} are chosen per window by the map; set MapOptions (dk, level, polish, gtol) instead")
    opts = FitOptions.build(options, **settings).replace(dk=mo.dk, n_starts=1, polish=mo.polish, gtol=mo.gtol)
    rheo = get_model(model)
    names = rheo.names
    check_path(mo.path, opts, rheo, mo.prior_only)
    v_all = np.asarray(data.v)
    if v_all.ndim == 2:
        v_all, depths = v_all[None], None
    elif v_all.ndim == 3:
        depths = np.asarray(z if z is not None else data.meta.get("z", np.arange(v_all.shape[0])), dtype=float)
        if depths.shape != (v_all.shape[0],):
            raise ValueError(f"z must hold one depth (m) per strip: {v_all.shape[0]}; got shape {depths.shape}")
    else:
        raise ValueError(f"v must be [nx, nt] (a line) or [nz, nx, nt] (depth strips); got {v_all.shape}")
    dx = float(data.x[1] - data.x[0])
    step_m = mo.step if mo.step is not None else mo.window / 4
    n_lines, starts = window_starts(data.x.size, dx, mo.window, step_m)
    nz, nw = v_all.shape[0], len(starts)
    centres = np.array([data.x[s : s + n_lines].mean() for s in starts])

    # every (depth, window) is one problem, on its position's record (the depth strips share it)
    gates = np.full(nw, float(mo.gate))
    ends = record_ends(v_all, data.x, data.t, starts, n_lines, mo.window, gates)

    def windows() -> list[SWEData]:
        return [
            SWEData(v_all[iz, s : s + n_lines, :e], data.x[s : s + n_lines], data.t[:e], dict(data.meta))
            for iz in range(nz)
            for s, e in zip(starts, ends)
        ]

    items = windows()
    reasons: list[list[str]] = [[] for _ in items]
    prior = prior_estimates(rheo.name, items, opts)
    by_reflection = mo.change_gate == "reflection"
    if not by_reflection and mo.change_gate > 0:
        if mo.prior_only:
            warnings.warn(
                f"local map: change_gate {mo.change_gate:g} has no effect on a prior-only map (the prior's "
                "profile that finds the changes is the map); gate applies to both",
                stacklevel=2,
            )
        else:
            ahead = changes_ahead(prior, nz, nw, mo.change_level)
            if ahead.any():
                gates = np.where(ahead, float(mo.change_gate), gates)
                ends = record_ends(v_all, data.x, data.t, starts, n_lines, mo.window, gates)
                items = windows()

    B = len(items)
    ranges: list[tuple | None] = [None] * B
    est = {n: np.full(B, np.nan) for n in names}
    std = {n: np.full(B, np.nan) for n in names}
    objective = np.full(B, np.nan)
    cells = np.full(B, np.nan)
    pooled = np.zeros(B, dtype=bool)
    floor = np.full(B, np.nan)
    xs = np.tile(centres, nz)
    zs = np.zeros(B) if depths is None else np.repeat(depths, nw)

    def fit_positions(positions: Sequence[int], init: list[dict] | None) -> None:
        """Ranges, direction check and the batched refinement of every strip at ``positions``."""
        rows = [iz * nw + iw for iz in range(nz) for iw in positions]
        for i in rows:
            reasons[i], ranges[i], pooled[i] = [], None, False
            objective[i] = cells[i] = math.nan
            for n in names:
                est[n][i] = std[n][i] = math.nan
        # one f-k transform per window position serves every depth strip; the ranges are read on
        # half the fit's padding in k (a band's limits need no finer grid), at half the cost
        for iw in positions:
            s = starts[iw]
            acq = opts.acquisition(items[iw], index=0).replace(dk=2 * mo.dk)
            v_w = torch.from_numpy(np.ascontiguousarray(v_all[:, s : s + n_lines, : ends[iw]]))
            got = batch_ranges(v_w, acq, mo.level, min_k_span=2 * mo.dk)
            for iz, (fr, kr, why) in enumerate(got):
                i = iz * nw + iw
                ranges[i] = (fr, kr) if why is None else None
                if why is not None:
                    reasons[i].append(why)
        check_outward(items, ranges, reasons, opts, nz, nw, positions=None if len(positions) == nw else positions)
        todo = [i for i in rows if ranges[i] is not None]
        if not todo:
            return
        results = refine_windows(
            [items[i] for i in todo],
            [ranges[i] for i in todo],
            [init[i] for i in todo] if init is not None else "grid",
            rheo,
            opts,
            prior=prior,
            margin=mo.speed_margin,
        )
        for i, r in zip(todo, results):
            for n in names:
                est[n][i], std[n][i] = r.params[n], r.std.get(n, math.nan)
            objective[i] = r.fun
            cells[i] = r.quality.get("independent_cells", math.nan)
            if not r.success:
                reasons[i].append(f"fit {r.status}")
            elif r.quality.get("poor"):
                reasons[i].append("poor fit: " + "; ".join(r.quality.get("notes", [])))
            else:
                pooled[i] = True

    marks = keep_path_fits([], est, std, objective, cells, names, B)  # the path's quality arrays, none kept
    reach_at = np.full(nw, np.nan)  # the change of the medium each window position reaches, m
    refit = np.zeros(B, dtype=bool)  # the windows a path refit took

    if mo.prior_only:
        if prior is None:
            raise ValueError(f"no learned prior for model {rheo.name!r}: a prior-only map needs one")
        for n in names:
            est[n], std[n] = prior["params"][n].copy(), prior["std"][n].copy()
        for i in range(B):
            if not prior["valid"][i]:
                reasons[i].append("prior: " + "; ".join(prior["reasons"][i] or ["not valid"]))
        method = "prior"
    else:
        method = "refined"
        first_starts = prior_starts(prior, names, nz, nw)
        fit_positions(range(nw), first_starts)
        # the refined map's own G0 profile (its arrays, which the refits below update in place)
        profile = {"params": {"G0": est["G0"]}, "std": {"G0": std["G0"]}, "valid": pooled} if "G0" in names else None
        if by_reflection and "G0" in names:
            # the map's own profile says where the medium changes ahead of each position; the
            # positions whose record holds that change's reflection are gated before it and refitted
            ahead, at = uniform_changes(profile, nz, nw, centres, mo.change_level)
            if ahead.any():
                far_edges = np.array([data.x[s + n_lines - 1] for s in starts])
                env = envelope(v_all)  # the pulses' rise and the gated records' ends read one envelope
                lead = pulse_leads(v_all, data.x, data.t, starts, n_lines, mo.window, env=env)
                timed = reflection_gates(at, far_edges, mo.window, lead)
                changed = np.where(ahead & (timed > 0), timed, gates)
                redo = [int(iw) for iw in np.flatnonzero(changed != gates)]
                if redo:
                    gates = changed
                    ends = record_ends(v_all, data.x, data.t, starts, n_lines, mo.window, gates, env=env)
                    items = windows()
                    # each refit starts from its first fit where that was verified, else as that fit did
                    init = [
                        {n: float(est[n][i]) for n in names}
                        if pooled[i]
                        else (first_starts[i] if first_starts is not None else {n: float(est[n][i]) for n in names})
                        for i in range(B)
                    ]
                    if first_starts is None and not all(np.isfinite(list(d.values())).all() for d in init):
                        init = None
                    fit_positions(redo, init)
        change = near_change(profile, (nz, nw), centres, mo.change_level) if profile is not None else None
        if change is not None:
            # the window positions whose lines reach the change the map shows ahead of its uniform
            # near medium (read before a path refits anything)
            last_lines = np.array([data.x[s + n_lines - 1] for s in starts])
            reach_at = np.where(last_lines >= change[1], change[1], np.nan)
        if mo.path != "uniform":
            where = {
                "x": data.x,
                "starts": starts,
                "n_lines": n_lines,
                "centres": centres,
                "shape": (nz, nw),
                "rheo": rheo,
                "opts": opts,
                "window": mo.window,
                "level": mo.change_level,
            }
            fits = path_fits(mo.path, items, ranges, est, profile, held_above=mo.max_rel_std, **where)
            marks = keep_path_fits(fits, est, std, objective, cells, names, B)
        refit = np.isfinite(marks["interface"]) | np.isfinite(marks["disc_centre"])
        if opts.uncertainty == "curvature" and np.isfinite(objective).any():
            # the uniform model's windows pool the residual variance among themselves, and so do the
            # layered path's refits before its interface (the near medium's windows, whose path
            # term is small); the other refits keep their own std (their curvature and the path's:
            # docs/benchmarks/maps.md, the paths' spread / reported std)
            radius = mo.noise_pool * mo.window
            face = marks["interface"]
            before = np.isfinite(face) & (xs < np.where(np.isfinite(face), face, 0.0))
            floor = noise_floor(objective, cells, len(names), pooled & ~refit, x=xs, z=zs, radius=radius)
            near = noise_floor(objective, cells, len(names), pooled & before, x=xs, z=zs, radius=radius)
            floor = np.where(before, near, np.where(refit, 1.0, floor))
            for n in names:
                std[n] = std[n] * np.where(np.isfinite(floor), floor, 1.0)
    std_noise = std
    if method == "refined" and mo.edge_span > 0:
        span = mo.edge_span * mo.window
        paths = marks["disc_centre"], marks["disc_radius"], marks["interface"]
        std = {
            n: np.hypot(s, path_edge_terms(est[n], s, pooled, *paths, x=xs, z=zs, span=span))
            for n, s in std_noise.items()
        }
    for i in range(B):
        for n in names:
            e, s = est[n][i], std[n][i]
            if np.isfinite(e) and not (np.isfinite(s) and s <= mo.max_rel_std * abs(e)):
                reasons[i].append(f"std of {n} {s / abs(e) * 100:.0f} % of the estimate (> {mo.max_rel_std:.0%})")
    valid = np.array([not r for r in reasons])
    if not valid.all():
        first = next(r for r in reasons if r)
        warnings.warn(
            f"local map: {int((~valid).sum())} of {valid.size} windows not valid ({'; '.join(first)}; "
            "each window's reason is in the result)",
            stacklevel=2,
        )
    reached = np.where(refit, np.nan, np.tile(reach_at, nz))
    marked = valid & np.isfinite(reached)
    if marked.any():
        warnings.warn(
            f"local map: {int(marked.sum())} valid windows reach a change of the medium at x = "
            f"{np.nanmedian(reached) * 1e3:.1f} mm (their lines lie across or beyond it), where a uniform "
            "medium from the push does not hold: their G0 and tau can be off by more than their std "
            "(quality['change_reached']; MapOptions(path='auto') refits the windows beyond it)",
            stacklevel=2,
        )
    shape = (nw,) if depths is None else (nz, nw)

    def grid(a: np.ndarray) -> np.ndarray:
        return a.reshape(shape)

    reason_flat = ["; ".join(r) if r else None for r in reasons]
    reason = reason_flat if depths is None else [reason_flat[i * nw : (i + 1) * nw] for i in range(nz)]
    quality = {
        "f_lo": np.array([r[0][0] if r else np.nan for r in ranges]),
        "f_hi": np.array([r[0][1] if r else np.nan for r in ranges]),
        "k_lo": np.array([r[1][0] if r else np.nan for r in ranges]),
        "k_hi": np.array([r[1][1] if r else np.nan for r in ranges]),
        "objective": objective,
        "independent_cells": cells,
        "std_floor": floor,
        "n_lines": np.full(B, float(n_lines)),
        "t_end": np.tile([float(data.t[e - 1]) for e in ends], nz),
        "gate": np.tile(gates, nz),
        "change_reached": reached,
        **marks,
    }
    prior_out = {}
    if prior is not None:
        prior_out = {
            "params": {n: grid(prior["params"][n]) for n in names},
            "std": {n: grid(prior["std"][n]) for n in names},
            "valid": grid(prior["valid"]),
        }
    return MapResult(
        x=centres,
        z=depths,
        params={n: grid(a) for n, a in est.items()},
        std={n: grid(a) for n, a in std.items()},
        std_noise={n: grid(a) for n, a in std_noise.items()},
        valid=grid(valid),
        reason=reason,
        window=mo.window,
        step=step_m,
        method=method,
        model=rheo.name,
        quality={n: grid(a) for n, a in quality.items()},
        prior=prior_out,
        time_s=time.perf_counter() - t_start,
    )
