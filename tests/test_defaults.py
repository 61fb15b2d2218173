"""The fit's default processing, the warning for ranges a window cannot carry, and the unknown push length."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, SWEData, add_noise, fit, simulate, twin_peaks
from tpm_torch.fitting import DEFAULT_PROCESSING, FitOptions
from tpm_torch.fitting.options import auto_smoothing
from tpm_torch.fitting.result import normal_interval
from tpm_torch.rheology import get_model

WIDE = ((100.0, 500.0), (500.0, 1500.0))
NARROW = ((100.0, 200.0), (300.0, 800.0))


def _data(acq, dims=2, noise=None, seed=0, **params):
    p = {k: torch.tensor([v], dtype=torch.float64) for k, v in params.items()}
    v = simulate("kv", p, acq, dims=dims)
    if noise:
        v = add_noise(v, *noise, generator=torch.Generator().manual_seed(seed))
    return SWEData(v[0].numpy(), acq.x_array(), acq.t_array())


def test_auto_smoothing_rule_on_three_windows():
    paper = Acquisition.paper()  # cells 66.67 Hz and 209.4 rad/m
    # half the lower end in cells (1.5 and 2.39; 1.5 and 1.43), at most one cell, in eighths of a cell
    assert auto_smoothing(paper, *WIDE, dims=3) == (0.75, 1.0)
    assert auto_smoothing(paper, *NARROW, dims=3) == (0.75, 0.625)
    # ex vivo window: cells 104.2 Hz and 997 rad/m; ranges from 20 Hz and 100 rad/m: no smoothing
    ex_vivo = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40)
    assert auto_smoothing(ex_vivo, (20.0, 200.0), (100.0, 1200.0), dims=3) == (0.0, 0.0)
    # a 2D fit: none, whatever the ranges
    assert auto_smoothing(paper, *WIDE, dims=2) == (0.0, 0.0)
    assert DEFAULT_PROCESSING == {"taper": None, "peak_smoothing": "auto"}


def test_default_3d_fit_processes_measured_peaks_with_the_rule():
    acq = Acquisition.paper(push_sigma_z=5e-3)
    d = _data(acq, dims=3, noise=(0.3, 0.007), G0=2000.0, tau=5e-4)
    r = fit(d, "kv", *WIDE, dims=3, push_sigma_z=5e-3, uncertainty="none")
    assert r.processing["taper"] is None
    assert (r.processing["peak_smoothing"], r.processing["peak_smoothing_k"]) == (0.75, 1.0)
    # the measured peaks are twin_peaks of the data with that processing, per axis
    want = twin_peaks(torch.as_tensor(d.v), acq.replace(peak_smoothing=0.75, peak_smoothing_k=1.0), *WIDE)
    torch.testing.assert_close(r.measured.f_of_k, want.f_of_k)
    torch.testing.assert_close(r.measured.k_of_f, want.k_of_f)


def test_per_axis_smoothing_reaches_each_search_alone():
    acq = Acquisition.paper()
    v = torch.as_tensor(_data(acq, noise=(0.3, 0.007), G0=2000.0, tau=5e-4).v)
    both = twin_peaks(v, acq.replace(peak_smoothing=1.0), *WIDE)
    raw = twin_peaks(v, acq, *WIDE)
    f_only = twin_peaks(v, acq.replace(peak_smoothing=1.0, peak_smoothing_k=0.0), *WIDE)
    torch.testing.assert_close(f_only.f_of_k, both.f_of_k)  # f(k) smoothed along f
    torch.testing.assert_close(f_only.k_of_f, raw.k_of_f)  # k(f) raw
    assert not torch.equal(both.k_of_f, raw.k_of_f)
    with pytest.raises(ValueError, match="peak_smoothing_k"):
        acq.replace(peak_smoothing_k=-1.0)


def test_a_range_the_window_cannot_carry_warns_once_with_the_fix():
    acq = Acquisition.paper()
    d = _data(acq, G0=2000.0, tau=5e-4)
    with warnings.catch_warnings(record=True) as heard:
        warnings.simplefilter("always")
        fit(d, "kv", *NARROW, uncertainty="none")
    notes = [str(w.message) for w in heard if "native cell" in str(w.message)]
    # f: 1.5 cells wide; k: 2.4 cells wide (both from above one cell)
    assert len(notes) == 2, notes
    assert notes[0].startswith("f_range (100, 200) Hz spans 1.5 native cells") and "f_range='auto'" in notes[0]
    assert notes[1].startswith("k_range (300, 800) rad/m spans 2.4 native cells") and "widen it" in notes[1]
    # the warning points at the caller, not into the package
    assert all(w.filename == __file__ for w in heard if "native cell" in str(w.message))
    with warnings.catch_warnings(record=True) as heard:
        warnings.simplefilter("always")
        fit(d, "kv", (30.0, 500.0), WIDE[1], uncertainty="none")
    below = [str(w.message) for w in heard if "native cell" in str(w.message)]
    assert len(below) == 1 and "starts below one native cell (30 < 66.67 Hz)" in below[0]
    with warnings.catch_warnings(record=True) as heard:
        warnings.simplefilter("always")
        fit(d, "kv", *WIDE, uncertainty="none")
        fit(d, "kv", uncertainty="none")  # automatic ranges are never warned about
    assert not [w for w in heard if "native cell" in str(w.message)]


def test_the_narrow_range_warning_reaches_the_cli_as_one_line(tmp_path, capsys):
    from tpm_torch import save
    from tpm_torch.cli import main

    acq = Acquisition.paper()
    f = save(tmp_path / "d.npz", _data(acq, G0=2000.0, tau=5e-4))
    capsys.readouterr()
    rc = main(["fit", str(f), "--f-range", "100", "200", "--k-range", "500", "1500", "--json"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 0
    lines = [ln for ln in err if "native cell" in ln]
    assert len(lines) == 1 and lines[0].startswith("warning: f_range (100, 200) Hz spans 1.5 native cells")


def test_a_std_far_above_its_estimate_gives_an_unbounded_interval():
    mdl = get_model("kv")
    iv = normal_interval(mdl, {"G0": 2000.0, "tau": 5e-4}, {"G0": 2e6, "tau": 1e-4})
    assert iv["G0"][0] == 0.0 and math.isinf(iv["G0"][1])  # exp(1960) overflowed before
    assert iv["tau"] == pytest.approx([5e-4 * math.exp(-0.392), 5e-4 * math.exp(0.392)])


def test_reversed_arrays_fit_like_their_copies():
    acq = Acquisition.paper()
    d = _data(acq, G0=2000.0, tau=5e-4)
    flipped = np.ascontiguousarray(d.v[:, ::-1])[:, ::-1]  # the same values, negative strides
    assert flipped.strides[1] < 0
    r1 = fit(SWEData(flipped, d.x, d.t), "kv", *WIDE, uncertainty="none")
    r2 = fit(d, "kv", *WIDE, uncertainty="none")
    assert r1.params == r2.params


def test_curvature_std_counts_one_residual_per_native_cell():
    from tpm_torch.fitting.problem import build_objective
    from tpm_torch.fitting.uncertainty import curvature_std, independent_cells

    acq = Acquisition.paper()
    d = _data(acq, noise=(0.3, 0.007), G0=2000.0, tau=5e-4)
    opts = FitOptions(f_range=WIDE[0], k_range=WIDE[1])
    obj, _ = build_objective([[d]], get_model("kv"), opts)
    nfx, nft = acq.fft_shape  # 480 and 600: 4 padded bins per native cell
    n_f, n_k = obj.terms[0].measured.f.numel(), obj.terms[0].measured.k.numel()
    assert float(independent_cells(obj)[0]) == pytest.approx(n_f * 150 / nft + n_k * 120 / nfx)
    assert float(independent_cells(obj)[0]) == pytest.approx((n_f + n_k) / 4, rel=0.02)
    # residuals given for the end point (a fit's fitted peaks) give the std of the simulated ones,
    # and sum to the loss there
    u = obj.model.to_unconstrained({"G0": torch.tensor([2100.0]), "tau": torch.tensor([4.5e-4])}, obj.bounds)
    r = obj.residuals(u.double())
    # the same residuals from peaks simulated already (every row, or the rows asked for)
    sims = {id(t): obj.simulated_peaks(t, u.double()[t.problem]) for t in obj.terms}
    assert torch.equal(obj.residuals(u.double(), sims=sims), r)
    assert torch.equal(obj.residuals(u.double(), rows=torch.tensor([0]), sims=sims), r)
    assert float((r * r).sum()) == pytest.approx(float(obj.value(u.double(), torch.tensor([0]))), rel=1e-12)
    own, given = curvature_std(obj, u.double()), curvature_std(obj, u.double(), r=r)
    assert all(torch.equal(own[n], given[n]) for n in own) and all(bool(torch.isfinite(v).all()) for v in own.values())
    assert not torch.equal(curvature_std(obj, u.double(), r=2 * r)["G0"], own["G0"])


def test_push_sigma_z_line_is_the_line_push():
    acq = Acquisition.paper()
    d = _data(acq, G0=2000.0, tau=5e-4)
    assert FitOptions(push_sigma_z="line").push_sigma_z is None
    a = fit(d, "kv", *WIDE, push_sigma_z="line", uncertainty="none")
    b = fit(d, "kv", *WIDE, uncertainty="none")
    assert a.params == b.params and a.dims == 2
    with pytest.raises(ValueError, match="push_sigma_z must be"):
        FitOptions(push_sigma_z="long")


def test_unknown_push_length_is_estimated_from_noise_free_3d_data():
    sigma_z = 3e-3  # between two lengths of the grid
    acq = Acquisition.paper(push_sigma_z=sigma_z)
    d = _data(acq, dims=3, G0=2000.0, tau=7e-4)
    r = fit(d, "kv", push_sigma_z="unknown")
    assert r.dims == 3 and r.success
    assert abs(r.params["G0"] / 2000.0 - 1) < 0.03 and abs(r.params["tau"] / 7e-4 - 1) < 0.05
    lo, hi = r.push["sigma_z_interval68"]
    assert abs(math.log(r.push["sigma_z"] / sigma_z)) < math.log(1.25) and lo < r.push["sigma_z"] < hi
    assert "push_sigma_z estimated" in r.message and r.to_dict()["push"]["sigma_z"] == r.push["sigma_z"]
    # the reported std includes the length's share: above the curvature std at the estimated length
    known = fit(d, "kv", push_sigma_z=r.push["sigma_z"], dims=3, init={"G0": r.params["G0"], "tau": r.params["tau"]})
    assert r.std["G0"] > known.std["G0"] and r.std["tau"] > known.std["tau"]
    # the 2D fit of the same data is biased (the reason to estimate the length)
    assert abs(fit(d, "kv").params["G0"] / 2000.0 - 1) > 0.05


def test_models_of_three_parameters_stop_at_half_a_cell():
    paper = Acquisition.paper()
    assert auto_smoothing(paper, *WIDE, dims=3, n_params=3) == (0.5, 0.5)
    assert auto_smoothing(paper, (30.0, 500.0), WIDE[1], dims=3, n_params=3) == (0.125, 0.5)
    acq = Acquisition.paper(push_sigma_z=5e-3)
    p = {"G0": torch.tensor([3000.0]), "Ginf": torch.tensor([2000.0]), "beta": torch.tensor([2000.0])}
    v = simulate("zener", p, acq, dims=3)[0].double().numpy()
    r = fit(SWEData(v, acq.x_array(), acq.t_array()), "zener", *WIDE, dims=3, push_sigma_z=5e-3, uncertainty="none")
    assert (r.processing["peak_smoothing"], r.processing["peak_smoothing_k"]) == (0.5, 0.5)


def test_curves_that_miss_each_other_are_a_poor_match():
    from tpm_torch.fitting.quality import POOR_RIDGE, assess_quality, ridge_mismatch
    from tpm_torch.peaks import TwinPeaks

    f = torch.linspace(90.0, 180.0, 10, dtype=torch.float64)
    k = torch.linspace(400.0, 900.0, 12, dtype=torch.float64)
    # one ridge at 1.4 m/s: k(f) = 2 pi f / c, f(k) = c k / 2 pi
    one = TwinPeaks(k, 1.4 * k / (2 * math.pi), f, 2 * math.pi * f / 1.4)
    assert ridge_mismatch(one) == 1.0
    # a k range in the noise, 7x above the wavenumbers where the k(f) peaks are
    far = TwinPeaks(k * 8, torch.rand(12, dtype=torch.float64) * 900 + 50, f, 2 * math.pi * f / 1.4)
    assert ridge_mismatch(far) > POOR_RIDGE
    q = assess_quality([far], [far], 0.01, [0.9])
    assert q["poor"] and any("do not trace one wave's ridge" in n for n in q["notes"])
    assert not assess_quality([one], [one], 0.01, [0.9])["poor"]
