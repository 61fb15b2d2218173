"""Beyond the paper: automatic ranges, model selection and bootstrap uncertainty."""

import json
import math

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, SWEData, add_noise, fit, fit_batch, simulate
from tpm_torch.fitting.quality import assess_quality, from_zero_fraction
from tpm_torch.fitting.ranges import F_LO_PERIODS, K_LO_PERIODS, MIN_BINS, auto_ranges
from tpm_torch.fitting.select import criterion, independent_residuals
from tpm_torch.peaks import TwinPeaks

D = torch.float64


def _noisy(acq, model="kv", seed=0, noise=(0.30, 0.007), dims=2, **params):
    p = {k: torch.tensor([v], dtype=D) for k, v in params.items()}
    v = simulate(model, p, acq, dims=dims)
    if noise:
        v = add_noise(v, *noise, generator=torch.Generator().manual_seed(seed))
    return SWEData(v[0].numpy(), acq.x_array(), acq.t_array())


def test_auto_ranges_narrow_with_viscosity_and_stay_inside_the_limits(paper_acq):
    low = auto_ranges([_noisy(paper_acq, G0=2000.0, tau=1e-4).v], paper_acq)
    high = auto_ranges([_noisy(paper_acq, G0=2000.0, tau=1e-3).v], paper_acq)
    assert high.f_range[1] < low.f_range[1] and high.k_range[1] < low.k_range[1]
    for r in (low, high):
        assert r.f_range[0] >= F_LO_PERIODS / (paper_acq.nt * paper_acq.dt) - 1e-9
        assert r.k_range[0] >= K_LO_PERIODS * 2 * np.pi / (paper_acq.nx * paper_acq.dx) - 1e-9
        assert r.f_range[1] <= 0.45 * paper_acq.f_nyquist
        assert r.k_range[1] <= 0.6 * paper_acq.k_nyquist
        assert "reliable in a row" in r.how
    # viscous noisy data: the band sits where the paper chose it by hand (100-200 Hz, 300-800 rad/m)
    assert high.f_range[1] < 400 and high.k_range[1] < 1200


def test_auto_ranges_of_pure_noise_say_so(paper_acq):
    rng = np.random.default_rng(1)
    r = auto_ranges([rng.standard_normal((paper_acq.nx, paper_acq.nt))], paper_acq)
    assert "no run" in r.how or "reliable in a row" in r.how
    if "reliable in a row" in r.how:  # a chance run of a few bins at most
        assert int(r.how.split("f: ")[1].split(" of")[0]) < 3 * MIN_BINS


def test_auto_ranges_use_the_repeatability_of_replicates(paper_acq):
    reps = [_noisy(paper_acq, seed=s, G0=2500.0, tau=5e-4).v for s in range(3)]
    r = auto_ranges(reps, paper_acq)
    assert r.how.startswith("replicates") and "repeatable over 3" in r.how


def test_auto_ranges_skip_lines_that_fall_from_zero():
    # a 6 ms window and a 0.94 m/s wave: below about 1000 rad/m the f(k) lines' frequencies lie
    # under the window's resolution (1 / 6 ms), |V| along f falls from f = 0 on each of those lines,
    # and their "peak" sits on bin 1 for any medium, moved only by the noise
    acq = Acquisition.from_grid(0.543e-3, 0.303e-3, 157, 0.0, 0.0512e-3, 119, push_sigma=0.791e-3, push_duration=405e-6)
    data = [_noisy(acq, seed=s, G0=884.6, tau=5.9e-5) for s in (25, 0, 1, 2)]
    smooth = {"taper": "tukey", "peak_smoothing": 1.0}  # the processing these errors were measured with
    res = fit_batch(data, "kv", push_sigma=0.791e-3, push_duration=405e-6, init="grid", uncertainty="none", **smooth)
    for r in res:
        df = float(r.measured.f[1] - r.measured.f[0])
        assert from_zero_fraction(r.measured.f_of_k, df) == 0.0 and r.k_range[0] > 1000.0
        assert r.quality["from_zero"]["f_of_k"] == 0.0
    # with those lines in the k range (from 162 rad/m) the mean errors were 3.9 % (G0) and 20.5 % (tau)
    assert np.mean([abs(r.params["G0"] / 884.6 - 1) for r in res]) < 0.02
    assert np.mean([abs(r.params["tau"] / 5.9e-5 - 1) for r in res]) < 0.15


def test_quality_flags_peaks_of_lines_that_fall_from_zero():
    # the 3-point refinement puts a maximum on bin 1 that is not above bin 0 at 0.5 or 1 bin exactly
    bins = torch.tensor([0.5, 1.0, 1.2, 3.7], dtype=D)
    assert from_zero_fraction(bins * 40.0, 40.0) == 0.5
    axis = torch.arange(1, 5, dtype=D) * 40.0
    clean = TwinPeaks(axis, bins[2:].repeat(2) * 40.0, axis, torch.full((4,), 3.3, dtype=D) * 40.0)
    half = TwinPeaks(axis, bins * 40.0, axis, torch.full((4,), 0.5, dtype=D) * 40.0)
    flat = TwinPeaks(axis, torch.tensor([0.5, 1.0, 0.5, 3.7], dtype=D) * 40.0, axis, half.k_of_f)
    assert not assess_quality([clean], [clean], 0.01, [0.9])["poor"]
    # one curve without peaks leaves the other to determine the fit: not flagged
    q = assess_quality([half], [half], 0.0, [0.9])
    assert not q["poor"] and q["from_zero"] == {"f_of_k": 0.5, "k_of_f": 1.0}
    q = assess_quality([flat], [flat], 0.0, [0.9])
    assert q["poor"] and q["from_zero"] == {"f_of_k": 0.75, "k_of_f": 1.0}
    assert any("fall from zero" in n for n in q["notes"])


def test_undetermined_parameters_have_no_finite_uncertainty():
    # a 5.8 ms window from 1.37 ms and a 4 m/s viscous medium: every line of both searches falls
    # from zero, the objective is flat, and the curvature says nothing about either parameter
    acq = Acquisition.from_grid(4.7e-3, 0.38e-3, 119, 1.37e-3, 0.064e-3, 91, push_sigma=0.97e-3, push_duration=107e-6)
    d = _noisy(acq, noise=None, G0=15635.0, tau=1.87e-3)
    # one cell of smoothing flattens every line's peak here (the raw lines keep theirs and determine both)
    smooth = {"taper": "tukey", "peak_smoothing": 1.0}
    with pytest.warns(UserWarning, match="fall from zero"):
        r = fit(d, "kv", push_sigma=0.97e-3, push_duration=107e-6, init="grid", **smooth)
    assert not r.success and r.status == "flat"
    assert all(math.isinf(s) for s in r.std.values())
    assert all(iv[0] == 0.0 and math.isinf(iv[1]) for iv in r.interval95.values())
    out = json.loads(json.dumps(r.to_dict(), allow_nan=False))
    assert out["std"] == {"G0": None, "tau": None} and out["interval95"]["G0"] == [0.0, None]


def test_fit_with_auto_ranges_reports_them(paper_acq, tmp_path, capsys):
    d = _noisy(paper_acq, G0=3000.0, tau=6e-4, seed=3)
    r = fit(d, "kv", f_range="auto", k_range="auto", init="grid", uncertainty="none")
    assert r.ranges["how"].startswith("one acquisition") and r.f_range == tuple(r.ranges["f"])
    assert abs(r.params["G0"] / 3000.0 - 1) < 0.15
    # only one of the two automatic: the other is kept as given
    r2 = fit(d, "kv", f_range="auto", k_range=(500.0, 1500.0), init="grid", uncertainty="none")
    assert r2.k_range == (500.0, 1500.0) and "(k_range given)" in r2.ranges["how"]
    # peaks reported on the problem's own bins
    assert float(r2.measured.k[0]) >= 500.0 - 1e-9 and float(r2.measured.k[-1]) <= 1500.0 + 1e-9
    from tpm_torch import save
    from tpm_torch.cli import main

    f = save(tmp_path / "d.npz", d)
    capsys.readouterr()
    rc = main(["fit", str(f), "--f-range", "auto", "--k-range", "auto", "--init", "grid", "--json", "--quiet"])
    out = json.loads(capsys.readouterr().out)
    assert rc in (0, 3) and set(out["ranges"]) == {"f", "k", "how"}
    assert main(["plot", str(f), "--f-range", "auto", "--k-range", "auto", "--out", str(tmp_path / "p.png")]) == 0


def test_independent_residuals_count_native_cells(paper_acq):
    d = _noisy(paper_acq, noise=None, G0=2000.0, tau=5e-4)
    r = fit(d, "kv", init="grid", uncertainty="none")
    nfx, nft = paper_acq.fft_shape
    n = independent_residuals(r.measured, [(nfx, nft, paper_acq.nx, paper_acq.nt)])
    expected = r.measured.f.numel() * paper_acq.nt / nft + r.measured.k.numel() * paper_acq.nx / nfx
    assert n == pytest.approx(expected) and n < r.measured.f.numel() + r.measured.k.numel()
    assert criterion(r, n) < criterion(type(r)(**{**r.__dict__, "fun": r.fun * 2}), n)


@pytest.mark.parametrize("truth_model, params", [("kv", {"G0": 2500.0, "tau": 6e-4}),
                                                 ("springpot", {"G0": 2500.0, "alpha": 0.6})])  # fmt: skip
def test_model_selection_picks_the_generating_model(paper_acq, truth_model, params):
    picked = []
    for seed in range(5):
        d = _noisy(paper_acq, truth_model, seed=seed, noise=(0.1, 0.003), **params)
        r = fit(d, ["kv", "springpot"], f_range="auto", k_range="auto", init="grid", uncertainty="none")
        picked.append(r.model)
        crit = {c["model"]: c["criterion"] for c in r.candidates}
        assert set(crit) == {"kv", "springpot"} and crit[r.model] == min(crit.values())
        assert "selected by BIC" in r.message
    # one noise draw in five may tip a close call; more than one is a broken criterion
    assert picked.count(truth_model) >= 4, picked
    assert json.loads(json.dumps(r.to_dict()))["candidates"][0]["model"] == "kv"


def test_bootstrap_recovers_the_noise_and_brackets_the_estimate(paper_acq):
    d = _noisy(paper_acq, G0=2500.0, tau=4e-4, seed=5)
    r = fit(d, "kv", init="grid", uncertainty="bootstrap", n_boot=8, seed=1)
    noise = r.bootstrap["datasets"][0]
    assert noise["multiplicative"] == pytest.approx(0.30, abs=0.06)
    assert noise["additive"] == pytest.approx(0.007, abs=0.003)
    for n, (lo, hi) in r.interval95.items():
        assert lo < r.params[n] < hi and r.std[n] > 0 and r.std_curvature[n] > 0
    assert r.uncertainty.startswith("bootstrap: 8 redraws")
    # reproducible with the seed
    r2 = fit(d, "kv", init="grid", uncertainty="bootstrap", n_boot=8, seed=1)
    assert r2.std == r.std


def test_bootstrap_replicas_follow_the_fitted_noise_and_keep_each_fits_start_and_ranges(paper_acq):
    """The replicas the driver refits: n_boot per problem, problem-major, each started at its fit's
    estimate with its fit's ranges, and drawn from the fitted eq. 24 noise (the levels found again in
    a replica by the independent maximum-likelihood fit of :func:`noise_levels`)."""
    import dataclasses

    from tpm_torch.fitting import FitOptions
    from tpm_torch.fitting.bootstrap import noise_levels, replicas
    from tpm_torch.rheology import get_model

    d1 = _noisy(paper_acq, G0=2500.0, tau=4e-4, seed=5)
    d2 = _noisy(paper_acq, G0=5000.0, tau=2e-4, seed=6, noise=(0.20, 0.01))
    fits = fit_batch([d1, d2], f_range=(100, 500), k_range=(500, 1500))
    opts = FitOptions(uncertainty="bootstrap", n_boot=3, seed=2)
    params = [r.params for r in fits]
    reps = replicas(
        params, [(r.f_range, r.k_range) for r in fits], problems=[[d1], [d2]], model=get_model("kv"), options=opts
    )
    assert len(reps.problems) == 6 and reps.n_boot == 3
    assert reps.options.init == [params[0]] * 3 + [params[1]] * 3
    assert reps.options.f_range == [(100.0, 500.0)] * 6 and reps.options.uncertainty == "none"
    assert reps.options.check_direction is False  # replicas travel outwards by construction
    for i, (want_m, want_a) in enumerate(((0.30, 0.007), (0.20, 0.01))):
        fitted = reps.noise[i][0]
        assert fitted["multiplicative"] == pytest.approx(want_m, rel=0.25)
        assert fitted["additive"] == pytest.approx(want_a, rel=0.25)
        sim = simulate("kv", {k: torch.tensor([v], dtype=D) for k, v in params[i].items()}, paper_acq)[0].numpy()
        found = np.array([noise_levels(reps.problems[3 * i + b][0].v, sim)[2:] for b in range(3)])
        assert found[:, 0].mean() == pytest.approx(fitted["multiplicative"], rel=0.10)
        assert found[:, 1].mean() == pytest.approx(fitted["additive"], rel=0.10)
    assert reps.options_for(slice(2, 4)).init == [params[0], params[1]]
    # the driver builds each result once: a result is not changed afterwards
    with pytest.raises(dataclasses.FrozenInstanceError):
        fits[0].success = True


def test_per_problem_starts_and_ranges_in_fit_batch(paper_acq):
    from tpm_torch import fit_batch

    acq = Acquisition.paper()
    d1, d2 = _noisy(acq, noise=None, G0=2000.0, tau=5e-4), _noisy(acq, noise=None, G0=5000.0, tau=2e-4)
    rs = fit_batch(
        [d1, d2],
        "kv",
        f_range=[(100.0, 500.0), (150.0, 600.0)],
        k_range=[(500.0, 1500.0), (400.0, 1200.0)],
        init=[{"G0": 1800.0, "tau": 6e-4}, {"G0": 5500.0, "tau": 1.5e-4}],
        uncertainty="none",
    )
    assert rs[0].f_range == (100.0, 500.0) and rs[1].k_range == (400.0, 1200.0)
    assert rs[1].init["params"]["G0"] == pytest.approx(5500.0)
    assert rs[0].params["G0"] == pytest.approx(2000.0, rel=5e-3) and rs[1].params["G0"] == pytest.approx(
        5000.0, rel=5e-3
    )
    # each equals its single fit with the same settings
    single = fit(d2, "kv", (150.0, 600.0), (400.0, 1200.0), init={"G0": 5500.0, "tau": 1.5e-4}, uncertainty="none")
    assert single.params["G0"] == pytest.approx(rs[1].params["G0"], rel=1e-9)


def test_defaults_are_automatic_ranges_and_the_robust_processing(paper_acq):
    from tpm_torch.fitting import DEFAULT_PROCESSING, PAPER_RANGES, RAW_PROCESSING, FitOptions

    opts = FitOptions()
    assert (opts.f_range, opts.k_range) == ("auto", "auto")
    assert (opts.taper, opts.peak_smoothing) == (DEFAULT_PROCESSING["taper"], DEFAULT_PROCESSING["peak_smoothing"])
    d = _noisy(paper_acq, noise=None, G0=2000.0, tau=5e-4)
    r = fit(d, "kv", init="grid", uncertainty="none")
    assert r.ranges["how"].startswith("one acquisition") and r.params["G0"] == pytest.approx(2000.0, rel=5e-3)
    # the paper's processing is one option away and gives the same noise-free answer on its ranges
    raw = fit(d, "kv", *PAPER_RANGES, init="grid", uncertainty="none", **RAW_PROCESSING)
    assert raw.ranges["how"] == "given" and raw.params["tau"] == pytest.approx(5e-4, rel=5e-3)


def test_noise_levels_are_the_maximum_likelihood_of_eq24(paper_acq):
    from tpm_torch.fitting.bootstrap import noise_levels

    p = {"G0": torch.tensor([2500.0], dtype=D), "tau": torch.tensor([4e-4], dtype=D)}
    clean = simulate("kv", p, paper_acq)[0]
    est = []
    for s in range(6):
        v = add_noise(clean[None], 0.30, 0.007, generator=torch.Generator().manual_seed(s))[0]
        a, m, am, aa = noise_levels(v.numpy(), 1.7 * clean.numpy())  # the scale is found, not assumed
        assert a == pytest.approx(1 / 1.7, rel=0.03)
        est.append((am, aa))
    am, aa = np.mean(est, axis=0)
    assert am == pytest.approx(0.30, rel=0.05) and aa == pytest.approx(0.007, rel=0.05)


def test_candidate_moduli_plot_draws_every_model():
    import matplotlib

    matplotlib.use("Agg")
    from tpm_torch.plots import plot_candidate_moduli

    cands = [
        {"model": "kv", "params": {"G0": 2000.0, "tau": 5e-4}, "criterion": -10.0},
        {"model": "springpot", "params": {"G0": 2000.0, "alpha": 0.4}, "criterion": -5.0},
    ]
    ax = plot_candidate_moduli(cands, (50.0, 500.0), selected="kv")
    assert len(ax.lines) == 4
    kv_storage = ax.lines[0].get_ydata()
    # Kelvin-Voigt storage modulus is G0 at every frequency, loss grows as omega tau
    assert np.allclose(kv_storage, 2.0) and ax.lines[1].get_ydata()[-1] == pytest.approx(2.0 * 2 * np.pi * 500 * 5e-4)
    assert ax.lines[0].get_linewidth() > ax.lines[2].get_linewidth()
