"""Local maps: window geometry, recovery on uniform media, a heterogeneous medium, the CLI."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import torch

import tpm_torch as tpm
from tpm_torch.cli import main
from tpm_torch.heterogeneous import Medium, simulate_medium
from tpm_torch.maps import MapOptions, local_map, phase_velocity_map, window_ranges, window_starts

G0, TAU = 2000.0, 0.5e-3


@pytest.fixture(scope="module")
def line():
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 73, 0.1e-3, 0.1e-3, 150)
    p = {"G0": torch.tensor([G0], dtype=torch.float64), "tau": torch.tensor([TAU], dtype=torch.float64)}
    v = tpm.simulate("kv", p, acq)[0].numpy()
    return tpm.SWEData(v, np.asarray(acq.x), np.asarray(acq.t))


def test_window_geometry():
    n, starts = window_starts(101, 0.25e-3, 6e-3, 1.5e-3)
    assert n == 25 and starts == list(range(0, 77, 6))
    with pytest.raises(ValueError, match="at least 8"):
        window_starts(101, 0.5e-3, 2e-3, 1e-3)
    with pytest.raises(ValueError, match="wider than the data"):
        window_starts(20, 0.25e-3, 6e-3, 1e-3)


def test_refined_map_of_a_uniform_medium_recovers_it_in_every_window(line):
    m = tpm.map(line)
    assert m.method == "refined" and m.x.size == 9
    np.testing.assert_allclose(m.x, 5e-3 + 1.5e-3 * np.arange(9), atol=1e-12)
    assert m.valid.all() and all(r is None for r in m.reason)
    np.testing.assert_allclose(m.params["G0"], G0, rtol=5e-3)
    np.testing.assert_allclose(m.params["tau"], TAU, rtol=5e-3)
    assert np.all(m.std["G0"] < 0.01 * G0)  # noise-free: the curvature std is tiny
    q = m.quality
    assert np.all(q["f_lo"] < q["f_hi"]) and np.all(q["k_lo"] < q["k_hi"]) and np.all(q["objective"] < 1e-3)


def test_prior_only_map_says_where_the_prior_is_outside_its_domain(line):
    with pytest.warns(UserWarning, match=r"local map: \d+ of 9 windows not valid \(prior: first x"):
        m = local_map(line, prior_only=True)
    assert m.method == "prior"
    first_x = m.x - 3e-3
    inside = first_x <= 12e-3 * 1.02
    assert m.valid[inside].all() and not m.valid[~inside].any()
    assert all("prior: first x" in r for r, ok in zip(m.reason, m.valid) if not ok)
    np.testing.assert_allclose(m.params["G0"][inside], G0, rtol=0.1)
    np.testing.assert_allclose(m.params["tau"][inside], TAU, rtol=0.2)


def test_a_volume_gives_rows_per_depth_and_nested_json(line):
    vol = tpm.SWEData(np.stack([line.v, 2.0 * line.v]), line.x, line.t, {"z": [0.02, 0.021]})
    m = local_map(vol, window=8e-3, step=4e-3, prior_only=True)
    assert m.params["G0"].shape == (2, m.x.size) and m.valid.shape == (2, m.x.size)
    np.testing.assert_allclose(m.params["G0"][0], m.params["G0"][1], rtol=1e-5)  # the scale does not matter
    d = json.loads(json.dumps(m.to_dict()))
    assert d["z"] == [0.02, 0.021] and len(d["params"]["G0"]) == 2 and len(d["reason"][0]) == m.x.size
    # the image of a volume: the change the map finds, where valid windows reach it, a dashed line
    import dataclasses

    import matplotlib

    matplotlib.use("Agg")
    from tpm_torch.plots import plot_map

    reached = np.where(m.x > 8e-3, 9e-3, np.nan)[None].repeat(2, 0)
    fig = plot_map(dataclasses.replace(m, quality={**m.quality, "change_reached": reached}))
    assert "dashed: the change the map finds (9.0 mm)" in fig.axes[0].get_title()
    assert m.valid[reached == 9e-3].any() and "dashed" not in plot_map(m).axes[0].get_title()


def test_bad_input_is_refused(line):
    with pytest.raises(ValueError, match="z must hold one depth"):
        local_map(tpm.SWEData(np.stack([line.v] * 2), line.x, line.t), z=[0.02], prior_only=True)
    with pytest.raises(TypeError, match="chosen per window"):
        local_map(line, f_range=(100, 500))
    with pytest.raises(ValueError, match="window"):
        MapOptions(window=-1.0)
    with pytest.raises(ValueError, match="identically zero"):
        local_map(tpm.SWEData(np.zeros_like(line.v), line.x, line.t))
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 25, 0.0, 0.1e-3, 150, dk=50.0)
    assert window_ranges(torch.zeros(25, 150), acq)[2] == "no signal in the window"


def test_phase_velocity_map_reads_the_kelvin_voigt_phase_speed(line):
    pv = phase_velocity_map(line, 100.0)
    # a plane KV wave at 100 Hz: rho c^2 = 2 |G*|^2 / (G' + |G*|) = 1.073 G0 at omega tau = 0.314
    w = 2 * np.pi * 100.0
    mod = G0 * np.sqrt(1 + (w * TAU) ** 2)
    plane = 2 * mod**2 / (G0 + mod)
    near = pv["x"] < 10e-3
    # each short window is biased by its truncation (-9 % to +4 % here); their mean is not
    assert np.mean(pv["G"][near]) == pytest.approx(plane, rel=0.06)
    np.testing.assert_allclose(pv["G"][near], plane, rtol=0.12)


def test_a_two_region_medium_reads_stiffer_beyond_the_interface():
    # an independent route: the heterogeneous solver's field, 2 -> 4.5 kPa at 10 mm
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 73, 0.1e-3, 0.1e-3, 120)
    medium = Medium.two_regions(10e-3, (2000.0, 0.5e-3), (4500.0, 0.4e-3))
    v = simulate_medium(medium, acq)[0].numpy()
    d = tpm.SWEData(v, np.asarray(acq.x), np.asarray(acq.t))
    m = local_map(d, window=5e-3)
    near, far = m.x < 6.5e-3, (m.x > 13e-3) & m.valid
    assert near.sum() == 2 and far.sum() >= 2
    np.testing.assert_allclose(m.params["G0"][near], 2000.0, rtol=0.05)
    np.testing.assert_allclose(m.params["tau"][near], 0.5e-3, rtol=0.1)
    assert np.median(m.params["G0"][far]) > 1.4 * np.median(m.params["G0"][near])
    # the first window's record holds the interface's reflection: the default ends it before the
    # reflection arrives and refits it, closer to the near medium than on the whole record
    whole = local_map(d, window=5e-3, map_options=MapOptions(change_gate=0))
    assert m.quality["gate"][0] > 0 and m.quality["t_end"][0] < acq.t[-1] - 1e-3
    assert whole.quality["gate"].max() == 0
    for name, truth in (("G0", 2000.0), ("tau", 0.5e-3)):
        e_map, e_whole = abs(m.params[name][0] / truth - 1), abs(whole.params[name][0] / truth - 1)
        assert e_map < 0.6 * e_whole, (name, e_map, e_whole)
    gated = m.quality["gate"] > 0
    np.testing.assert_array_equal(m.params["G0"][~gated], whole.params["G0"][~gated])  # the others as they were


def test_cli_map_says_which_records_end_before_a_reflection(tmp_path, capsys):
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 73, 0.1e-3, 0.1e-3, 120)
    v = simulate_medium(Medium.two_regions(10e-3, (2000.0, 0.5e-3), (4500.0, 0.4e-3)), acq)[0].numpy()
    f = tmp_path / "v.npz"
    tpm.save(f, tpm.SWEData(v, np.asarray(acq.x), np.asarray(acq.t)))
    assert main(["map", str(f), "--window", "0.005", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "records end before a reflection arrives (gate, W / c) at window centres 4.5 mm (" in out
    assert main(["map", str(f), "--window", "0.005", "--quiet", "--change-gate", "0", "--gate", "3"]) == 0
    assert "every record ends 3 W / c after the wave's peak passes the window's far edge" in capsys.readouterr().out


@pytest.mark.slow
def test_benchmark_two_region_medium_far_from_the_interface():
    # the benchmark's medium (2 -> 6 kPa at 12 mm, 20 ms), noise-free: windows more than W from
    # the interface read each region within the errors docs/benchmarks/maps.md states
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 101, 0.1e-3, 0.1e-3, 200)
    medium = Medium.two_regions(12e-3, (2000.0, 0.5e-3), (6000.0, 0.3e-3))
    v = simulate_medium(medium, acq)[0].numpy()
    m = local_map(tpm.SWEData(v, np.asarray(acq.x), np.asarray(acq.t)))
    truth = medium.profile(m.x)
    away = np.abs(m.x - 12e-3) > m.window
    err = np.abs(m.params["G0"][away] / truth["G0"][away] - 1)
    assert m.valid[away].all() and err.mean() < 0.1 and err.max() < 0.15


def test_plot_map_draws_the_truth_where_it_is_given(line):
    # truth at the window centres: steps between them; with its own x: drawn on that grid, so a
    # step of the medium shows where it lies, not halfway between two centres
    import matplotlib

    matplotlib.use("Agg")
    from tpm_torch.plots import plot_map

    m = local_map(line, prior_only=True)
    medium = Medium.two_regions(8e-3, (G0, TAU), (3 * G0, TAU / 2))

    def truth_line(fig):
        ax = fig.axes[0]
        (ln,) = [ln for ln in ax.get_lines() if ln.get_label() == "truth"]
        return ln

    at_centres = truth_line(plot_map(m, truth=medium.profile(m.x)))
    assert at_centres.get_drawstyle() == "steps-mid"
    np.testing.assert_allclose(at_centres.get_xdata(), m.x * 1e3)
    xs = np.linspace(m.x[0], m.x[-1], 401)
    fine = truth_line(plot_map(m, truth={"x": xs, **medium.profile(xs)}))
    assert fine.get_drawstyle() == "default"
    xd, yd = np.asarray(fine.get_xdata()), np.asarray(fine.get_ydata())
    np.testing.assert_allclose(xd, xs * 1e3)
    # the G0 axis shows kPa: the step from 2 to 6 kPa sits at 8 mm within the grid's spacing
    step = xd[np.flatnonzero(np.diff(yd) != 0)]
    assert step.size == 1 and abs(step[0] - 8.0) <= 1.01 * (xs[1] - xs[0]) * 1e3
    np.testing.assert_allclose(yd[[0, -1]], [G0 / 1e3, 3 * G0 / 1e3])
    # a std wider than the estimate does not take a positive parameter's axis below 0
    import dataclasses

    wide = dataclasses.replace(m, std={**m.std, "tau": m.std["tau"] + 3 * m.params["tau"]})
    lo, hi = plot_map(wide).axes[1].get_ylim()
    assert lo == 0.0 and hi > (wide.params["tau"] + wide.std["tau"]).max() * 1e3  # ms
    # the valid windows that reach a change the map found: squares, and the change a dashed line
    marked = m.x > 10e-3
    at = {**m.quality, "change_reached": np.where(marked, 11e-3, np.nan)}
    ax = plot_map(dataclasses.replace(m, quality=at)).axes[0]
    (change,) = [ln for ln in ax.get_lines() if ln.get_label().startswith("change the map finds (11.0 mm)")]
    np.testing.assert_allclose(change.get_xdata(), [11.0, 11.0])
    squares = [c for c in ax.containers if c.get_label() == "valid, reaching the change"]
    circles = [c for c in ax.containers if c.get_label() == "valid"]
    np.testing.assert_allclose(squares[0].lines[0].get_xdata(), m.x[marked & m.valid] * 1e3)
    np.testing.assert_allclose(circles[0].lines[0].get_xdata(), m.x[~marked & m.valid] * 1e3)
    assert not [c for c in plot_map(m).axes[0].containers if c.get_label() == "valid, reaching the change"]


def test_cli_map_json_out_and_plot(line, tmp_path, capsys):
    f = tmp_path / "v.npz"
    tpm.save(f, line)
    out, png = tmp_path / "map.npz", tmp_path / "map.png"
    assert main(["map", str(f), "--json", "--out", str(out), "--plot", str(png), "--window", "0.006"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert {"x", "params", "std", "valid", "reason", "window"} <= set(d)
    assert d["window"] == 0.006 and len(d["x"]) == len(d["params"]["G0"]) == len(d["std"]["tau"]) == len(d["valid"])
    assert all(r is None for r in d["reason"]) and all(d["valid"])
    saved = np.load(out)
    np.testing.assert_allclose(saved["G0"], d["params"]["G0"])
    np.testing.assert_allclose(saved["G0_std_noise"], d["std_noise"]["G0"])
    assert png.stat().st_size > 10_000
    assert main(["map", str(f), "--prior-only"]) == 0
    cap = capsys.readouterr()
    assert "(prior)" in cap.out and "warning: local map:" in cap.err  # invalid windows reach stderr


def test_cli_map_refuses_what_it_cannot_map(line, tmp_path, capsys):
    vol = tmp_path / "vol.npz"
    tpm.save(vol, tpm.SWEData(np.stack([line.v] * 2), line.x, line.t))
    assert main(["map", str(vol), "--prior-only"]) == 2
    assert "without its depths" in capsys.readouterr().err
    f = tmp_path / "v.npz"
    tpm.save(f, line)
    assert main(["map", str(f), "--depths", "0.01", "0.02", "2"]) == 2
    assert "--iq" in capsys.readouterr().err
    assert main(["map", str(f), "--window", "0.001"]) == 2
    assert "at least 8" in capsys.readouterr().err


def test_cli_map_of_tracked_iq_by_depth_strips(tmp_path, capsys):
    from tpm_torch.iqio import save_iq
    from tpm_torch.iqsim import simulate_iq

    acq = tpm.Acquisition.from_grid(2e-3, 0.3e-3, 40, 0.0, 0.1e-3, 100, push_sigma_z=5e-3)
    data, _ = simulate_iq("kv", {"G0": 2000.0, "tau": 5e-4}, acq, depth=(18e-3, 22e-3), seed=3)
    iq = save_iq(tmp_path / "iq.npz", data)
    png = tmp_path / "map.png"
    argv = ["map", str(iq), "--iq", "--depths", "0.019", "0.021", "2", "--prior-only", "--json", "--plot", str(png)]
    assert main(argv + ["--push-sigma-z", "5e-3", "--dims", "3"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["z"] == pytest.approx([0.0195, 0.0205]) and len(d["valid"]) == 2
    assert png.stat().st_size > 10_000


def test_without_a_checkpoint_the_map_refines_from_the_grid(line, monkeypatch):
    from tpm_torch.prior import LearnedPrior

    monkeypatch.setattr(LearnedPrior, "available", classmethod(lambda cls, model: False))
    m = local_map(line, window=8e-3, step=4e-3)
    assert m.method == "refined" and m.prior == {} and m.valid.all()
    np.testing.assert_allclose(m.params["G0"], G0, rtol=5e-3)
    with pytest.raises(ValueError, match="a prior-only map needs one"):
        local_map(line, prior_only=True)


def test_cli_map_refuses_an_output_it_cannot_write_before_any_work(line, tmp_path, capsys):
    f = tmp_path / "v.npz"
    tpm.save(f, line)
    assert main(["map", str(f), "--out", str(tmp_path / "map.txt")]) == 2
    assert "--out writes .npz" in capsys.readouterr().err and not (tmp_path / "map.txt").exists()


def test_windows_dominated_by_an_incoming_wave_are_flagged_and_mirrored_data_refused(line):
    """A window whose band carries more energy towards the push than away is not fitted (its reason
    says why) instead of stopping the whole map; most windows so are mirrored data, refused."""
    from tpm_torch.fitting import FitOptions
    from tpm_torch.map_windows import check_outward

    n = 25
    out = tpm.SWEData(line.v[:n], line.x[:n], line.t)
    # the same lines read from the far end: the wave travels towards the push
    inward = tpm.SWEData(line.v[n - 1 :: -1].copy(), line.x[:n], line.t)
    band = ((50.0, 250.0), (400.0, 1500.0))
    opts = FitOptions(dk=50.0)
    items, ranges, reasons = [out, inward, out], [band, band, band], [[], [], []]
    # three depth strips of one window position: one transform for all of them
    check_outward(items, ranges, reasons, opts, nz=3, nw=1)
    assert ranges[0] == band and ranges[2] == band and not reasons[0]
    assert ranges[1] is None and "incoming wave dominates" in reasons[1][0]
    share = float(reasons[1][0].split("outward share ")[1].split()[0])
    assert share < 0.25  # 1 - 0.83, the share of the same lines the right way round
    # each strip's share on its own band, as the fit's check reads it alone
    from tpm_torch.peaks import outward_fraction, outward_fractions

    acq = opts.acquisition(out)
    bands = [(50.0, 250.0), (80.0, 120.0), (100.0, 400.0)]
    both = torch.from_numpy(np.stack([out.v, inward.v, out.v]))
    alone = [float(outward_fraction(torch.from_numpy(d.v), acq, b)) for d, b in zip([out, inward, out], bands)]
    np.testing.assert_allclose(outward_fractions(both, acq, bands).numpy(), alone, rtol=1e-12)
    assert alone[0] != alone[2]  # the bands differ, and so do the shares
    with pytest.raises(ValueError, match="2 of 3 windows .* mirrored"):
        check_outward([inward, inward, out], [band] * 3, [[], [], []], opts, nz=1, nw=3)
    # the fit's own guard, and its switch for data known to travel outwards
    with pytest.raises(ValueError, match="towards the push"):
        tpm.fit(inward, f_range=band[0], k_range=band[1], dk=50.0)
    r = tpm.fit(inward, f_range=band[0], k_range=band[1], dk=50.0, check_direction=False, max_iter=2)
    assert np.isfinite(r.fun)
    with pytest.raises(ValueError, match="check_direction must be True or False"):
        FitOptions(check_direction="no")


def test_noise_floor_pools_the_residual_variance_of_the_neighbourhood():
    from tpm_torch.maps import noise_floor

    # windows at 0, 1, 2 and 10 mm (one line), then one at 0.5 mm whose fit is not pooled, one not fitted
    x = np.array([0.0, 1.0, 2.0, 10.0, 0.5, 1.0]) * 1e-3
    f = np.array([0.01, 0.02, 0.01, 0.05, 0.3, np.nan])
    cells = np.array([4.0, 4.0, 6.0, 4.0, 4.0, np.nan])
    pooled = np.array([True, True, True, True, False, False])
    got = noise_floor(f, cells, 2, pooled, x=x, z=np.zeros(6), radius=1.5e-3)
    # window 0 pools 0 and 1: (1e-4 + 4e-4) / (2 + 2) against its own 1e-4 / 2
    # window 1 pools 0, 1 and 2: 6e-4 / 8 is below its own 4e-4 / 2, so its std is kept
    # window 2 pools 1 and 2: 5e-4 / 6 against its own 1e-4 / 4
    expected = [np.sqrt(1.25e-4 / 5e-5), 1.0, np.sqrt((5e-4 / 6) / 2.5e-5), 1.0, 1.0]
    np.testing.assert_allclose(got[:5], expected, rtol=1e-12)
    assert np.isnan(got[5])
    # the same windows at depths 2 mm apart pool nothing but themselves
    alone = noise_floor(f, cells, 2, pooled, x=x, z=np.arange(6) * 2e-3, radius=1.5e-3)
    np.testing.assert_allclose(alone[:5], 1.0)


def test_map_std_is_the_curvature_std_raised_to_the_pooled_noise_level(line):
    from tpm_torch.maps import noise_floor

    noisy = tpm.SWEData(
        tpm.add_noise(torch.from_numpy(line.v), 0.3, 0.007, generator=torch.Generator().manual_seed(3)).numpy(),
        line.x,
        line.t,
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # windows flagged for their std say so in their reason
        own = local_map(noisy, map_options=MapOptions(noise_pool=0.0, edge_span=0.0))
        m = local_map(noisy)
    q = m.quality
    assert np.all(own.quality["std_floor"][np.isfinite(own.quality["std_floor"])] == 1.0)
    fitted = np.isfinite(q["objective"])
    ok = np.array([r is None or "std of" in r for r in m.reason]) & fitted
    floor = noise_floor(
        q["objective"], q["independent_cells"], 2, ok, x=m.x, z=np.zeros(m.x.size), radius=1.5 * m.window
    )
    np.testing.assert_allclose(q["std_floor"][fitted], floor[fitted], rtol=1e-12)
    assert np.all(floor[fitted] >= 1.0) and np.any(floor[fitted] > 1.2)
    for n in ("G0", "tau"):
        np.testing.assert_allclose(m.params[n], own.params[n], rtol=0)  # the estimates do not move
        np.testing.assert_allclose(m.std_noise[n][fitted], own.std[n][fitted] * floor[fitted], rtol=1e-12)

    # the reported std then covers the errors: no window of this noisy draw beyond 3 std, where
    # each window's own variance left two of them beyond 3.5
    def worst(r):
        return max(
            float(np.max(np.abs(r.params[n][r.valid] / t - 1) * t / r.std[n][r.valid]))
            for n, t in (("G0", G0), ("tau", TAU))
        )

    assert worst(own) > 3.5 and worst(m) < 3.0


def test_maps_leave_the_polish_off_unless_asked(line, monkeypatch):
    import tpm_torch.map_fit as fit_mod

    seen = []
    real = fit_mod.fit_batch

    def spy(items, model, options):
        seen.append(options.polish)
        return real(items, model, options=options)

    monkeypatch.setattr(fit_mod, "fit_batch", spy)
    local_map(line, window=8e-3, step=4e-3)
    local_map(line, window=8e-3, step=4e-3, map_options=MapOptions(polish=True))
    assert seen == [False, True]
    with pytest.raises(TypeError, match=r"\['polish'\] are chosen per window by the map"):
        local_map(line, polish=True)


def test_cli_map_noise_pool(line, tmp_path, capsys):
    noisy = tpm.add_noise(torch.from_numpy(line.v), 0.3, 0.007, generator=torch.Generator().manual_seed(3)).numpy()
    f = tmp_path / "v.npz"
    tpm.save(f, tpm.SWEData(noisy, line.x, line.t))
    got = {}
    for pool in ("0", "1.5"):
        assert main(["map", str(f), "--json", "--noise-pool", pool]) == 0
        got[pool] = json.loads(capsys.readouterr().out)
    assert all(v in (None, 1.0) for v in got["0"]["quality"]["std_floor"])
    assert max(v for v in got["1.5"]["quality"]["std_floor"] if v is not None) > 1.2
    assert got["0"]["params"] == got["1.5"]["params"]
    assert main(["map", str(f), "--json", "--noise-pool", "0", "--edge-span", "0"]) == 0
    bare = json.loads(capsys.readouterr().out)
    assert bare["std"] == bare["std_noise"] and bare["std"] != got["0"]["std"]
    assert main(["map", str(f), "--noise-pool", "-1"]) == 2
    assert "noise_pool must be a finite number of window widths >= 0; got -1.0" in capsys.readouterr().err


def test_edge_term_is_half_the_variation_across_a_window_beyond_its_noise():
    from tpm_torch.maps import edge_term

    # a step from 2 to 6 between the third and the fourth window, windows 1.5 mm apart, span 6 mm
    x = np.arange(7) * 1.5e-3
    values = np.array([2.0, 2.0, 2.0, 6.0, 6.0, 6.0, 6.0])
    std = np.full(7, 0.1)
    usable = np.ones(7, bool)
    got = edge_term(values, std, usable, x=x, z=np.zeros(7), span=6e-3)
    # windows within 3 mm see the step (range 4) unless they lie two windows past it
    np.testing.assert_allclose(got, [0.0, 1.9, 1.9, 1.9, 1.9, 0.0, 0.0], rtol=1e-12)
    # variation within twice the noise std adds nothing; unusable windows are not read
    assert np.all(edge_term(values, np.full(7, 2.0), usable, x=x, z=np.zeros(7), span=6e-3) == 0.0)
    only_low = usable & (values < 3)
    assert np.all(edge_term(values, std, only_low, x=x, z=np.zeros(7), span=6e-3) == 0.0)
    # strips at other depths do not count
    assert np.all(edge_term(values, std, usable, x=x, z=np.arange(7.0), span=6e-3) == 0.0)


def test_path_refits_take_the_variation_on_their_side_of_the_change():
    from tpm_torch.map_uncertainty import edge_term, path_edge_terms

    # the step of the test above; two half-spaces refitted the windows but the third (centred by
    # the interface at 4 mm, its uniform fit 4)
    x = np.arange(7) * 1.5e-3
    values = np.array([2.0, 2.0, 4.0, 6.0, 6.0, 6.0, 6.0])
    std, usable, z, none = np.full(7, 0.1), np.ones(7, bool), np.zeros(7), np.full(7, np.nan)
    interface = np.where(np.arange(7) == 2, np.nan, 4e-3)
    got = path_edge_terms(values, std, usable, none, none, interface, x=x, z=z, span=6e-3)
    # before it: the windows of its side and the unrefitted one (range 2); beyond it: its fellow
    # refits alone; the unrefitted window the whole range (4)
    np.testing.assert_allclose(got, [0.9, 0.9, 1.9, 0.0, 0.0, 0.0, 0.0], rtol=1e-12)
    # no refit: the plain variation term
    plain = edge_term(values, std, usable, x=x, z=z, span=6e-3)
    np.testing.assert_array_equal(path_edge_terms(values, std, usable, none, none, none, x=x, z=z, span=6e-3), plain)
    # a disc of radius 2 mm about 6 mm refitted every window: inside (4.5, 6, 7.5 mm) its fellows
    # alone, outside those and the windows clear of it
    disc = np.array([2.0, 2.0, 2.0, 6.0, 6.0, 6.0, 2.0])
    centre, radius = np.full(7, 6e-3), np.full(7, 2e-3)
    got = path_edge_terms(disc, std, usable, centre, radius, none, x=x, z=z, span=6e-3)
    np.testing.assert_allclose(got, [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], atol=1e-12)


def test_a_refined_map_adds_its_variation_to_the_noise_std():
    from tpm_torch.maps import edge_term

    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 73, 0.1e-3, 0.1e-3, 120)
    medium = Medium.two_regions(10e-3, (2000.0, 0.5e-3), (4500.0, 0.4e-3))
    v = simulate_medium(medium, acq)[0].numpy()
    d = tpm.SWEData(v, np.asarray(acq.x), np.asarray(acq.t))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = local_map(d, window=5e-3)
        off = local_map(d, window=5e-3, map_options=MapOptions(edge_span=0.0))
    for n in ("G0", "tau"):
        np.testing.assert_allclose(m.params[n], off.params[n], rtol=0)
        np.testing.assert_allclose(m.std_noise[n], off.std[n], rtol=0)
        usable = np.array([r is None or r.startswith("std of") for r in off.reason]) & np.isfinite(off.params[n])
        term = edge_term(m.params[n], m.std_noise[n], usable, x=m.x, z=np.zeros(m.x.size), span=m.window)
        np.testing.assert_allclose(m.std[n], np.hypot(m.std_noise[n], term), rtol=1e-12)
    # noise-free, the windows around the interface carry the step, more than any window beyond W of it
    step = np.abs(m.x - 10e-3) <= 0.5 * m.window
    away = np.abs(m.x - 10e-3) > m.window
    assert np.all(m.std["G0"][step] > 0.25 * 2000.0) and m.std["G0"][step].min() > m.std["G0"][away].max()
    assert json.loads(json.dumps(m.to_dict()))["std_noise"]["G0"][0] == pytest.approx(m.std_noise["G0"][0])


def test_map_fits_simulate_up_to_twice_the_fastest_prior_speed(line, monkeypatch):
    import tpm_torch.map_fit as fit_mod

    limits = []
    real = fit_mod.fit_batch

    def spy(items, model, options):
        limits.append((len(items), options.max_wave_speed))
        assert options.gtol == MapOptions().gtol == 1e-4
        return real(items, model, options=options)

    monkeypatch.setattr(fit_mod, "fit_batch", spy)
    m = local_map(line)
    prior_g0 = m.prior["params"]["G0"][m.prior["valid"]]
    assert limits == [(9, pytest.approx(2 * np.sqrt(prior_g0.max() / 1000.0), rel=1e-12))]
    assert limits[0][1] < 0.5 * np.sqrt(5e4 / 1000.0)  # far below the speed of the bounds
    limits.clear()
    full = local_map(line, map_options=MapOptions(speed_margin=0))
    assert limits == [(9, None)]
    # twice the medium's speed keeps the fits' wrap-around far below their accuracy
    for n in ("G0", "tau"):
        np.testing.assert_allclose(m.params[n], full.params[n], rtol=1e-3)
    limits.clear()
    # a limit no fit clears (the prior's own speed): every window is fitted again without it,
    # which gives the unlimited map bit for bit (a fit does not depend on its batch)
    tight = local_map(line, map_options=MapOptions(speed_margin=1.0))
    assert [n for n, _ in limits] == [9, 9] and limits[1][1] is None
    for n in ("G0", "tau"):
        np.testing.assert_array_equal(tight.params[n], full.params[n])
        np.testing.assert_array_equal(tight.std[n], full.std[n])
    limits.clear()
    # a limit the caller sets is the fits' own
    local_map(line, max_wave_speed=8.0)
    assert limits == [(9, 8.0)]
    with pytest.raises(ValueError, match="speed_margin must be 0"):
        MapOptions(speed_margin=0.5)
    with pytest.raises(TypeError, match=r"\['gtol'\] are chosen per window by the map"):
        local_map(line, gtol=1e-6)


def test_a_window_faster_than_the_map_limit_is_refitted_with_room_for_its_own_speed(monkeypatch):
    import tpm_torch.map_fit as fit_mod

    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 49, 0.1e-3, 0.1e-3, 150)
    p = {"G0": torch.tensor([2e4], dtype=torch.float64), "tau": torch.tensor([0.3e-3], dtype=torch.float64)}
    stiff = tpm.SWEData(tpm.simulate("kv", p, acq)[0].numpy(), np.asarray(acq.x), np.asarray(acq.t))
    calls = []
    real = fit_mod.fit_batch

    def spy(items, model, options):
        out = real(items, model, options=options)
        calls.append((options.max_wave_speed, [np.sqrt(r.params["G0"] / 1000.0) for r in out]))
        return out

    monkeypatch.setattr(fit_mod, "fit_batch", spy)
    # a limit far below the medium's 4.5 m/s (as from a prior that reads it too soft)
    monkeypatch.setattr(fit_mod, "speed_limit", lambda *a: 1.0)
    m = local_map(stiff, window=6e-3, step=3e-3)
    assert len(calls) == 2 and calls[0][0] == 1.0
    # twice the fastest first-pass speed, above the 7.2 m/s the bounds give
    assert calls[1][0] == pytest.approx(2 * max(calls[0][1]), rel=1e-12) and calls[1][0] > 7.3
    np.testing.assert_allclose(m.params["G0"], 2e4, rtol=5e-3)
    np.testing.assert_allclose(m.params["tau"], 0.3e-3, rtol=1e-2)


def test_the_gate_ends_each_record_gate_widths_after_the_far_edge_peak(line):
    from scipy.signal import hilbert

    from tpm_torch.maps import record_ends

    x, t = np.asarray(line.x), np.asarray(line.t)
    n, starts = window_starts(x.size, 0.25e-3, 6e-3, 1.5e-3)
    assert record_ends(line.v[None], x, t, starts, n, 6e-3, 0.0) == [t.size] * len(starts)
    ends = record_ends(line.v[None], x, t, starts, n, 6e-3, 2.0)
    for s, e in zip(starts, ends):
        far = s + n - 1
        peak = t[np.argmax(np.abs(hilbert(line.v[far])))]  # the far edge's own envelope peak
        # the peak time the gate read off the robust line, within a sample and a half of that one
        read = t[e - 1] / (1 + 2.0 * 6e-3 / x[far])
        assert e == t.size or abs(read - peak) <= 1.5 * (t[1] - t[0])
    assert ends[0] < t.size and ends == sorted(ends)  # the record grows with the distance
    # one gate per position: those positions' ends, the whole record where 0
    mixed = [2.0 if i % 2 else 0.0 for i in range(len(starts))]
    got = record_ends(line.v[None], x, t, starts, n, 6e-3, mixed)
    assert got == [e if i % 2 else t.size for i, e in enumerate(ends)]
    with pytest.raises(ValueError, match="gate gives 1 values for"):
        record_ends(line.v[None], x, t, starts, n, 6e-3, [2.0])
    # eq. 24 noise moves the robust peak line, so each record's length, by less than 10 % (5 draws: 8 %)
    for seed in range(5, 10):
        g = torch.Generator().manual_seed(seed)
        noisy = tpm.add_noise(torch.from_numpy(line.v), 0.3, 0.007, generator=g).numpy()
        got = np.array(record_ends(noisy[None], x, t, starts, n, 6e-3, 2.0))
        assert np.abs(got / np.array(ends) - 1).max() < 0.1


def test_a_gated_map_keeps_a_uniform_medium_and_drops_a_late_reflection():
    p = {"G0": torch.tensor([G0], dtype=torch.float64), "tau": torch.tensor([TAU], dtype=torch.float64)}
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 25, 0.1e-3, 0.1e-3, 200)
    incident = tpm.simulate("kv", p, acq)[0].numpy()
    # a flat interface at 12 mm as its image source: the reflected wave on the line at x travelled 24 mm - x
    image = tpm.simulate("kv", p, acq.replace(x=tuple(24e-3 - np.asarray(acq.x)[::-1])))[0].numpy()[::-1]
    gated = MapOptions(gate=3.0)
    clean = tpm.SWEData(incident, np.asarray(acq.x), np.asarray(acq.t))
    m = local_map(clean, map_options=gated)
    assert m.quality["t_end"][0] < acq.t[-1]
    np.testing.assert_allclose(m.params["G0"], G0, rtol=5e-3)  # the model sees the same record
    np.testing.assert_allclose(m.params["tau"], TAU, rtol=5e-3)
    echo = tpm.SWEData(incident - 0.27 * image, np.asarray(acq.x), np.asarray(acq.t))
    whole, cut = local_map(echo), local_map(echo, map_options=gated)
    assert whole.quality["t_end"][0] == pytest.approx(acq.t[-1])
    for name, truth in (("G0", G0), ("tau", TAU)):
        e_whole = abs(whole.params[name][0] / truth - 1)
        e_cut = abs(cut.params[name][0] / truth - 1)
        assert e_cut < 0.5 * e_whole and e_whole > 0.05, (name, e_whole, e_cut)


def _prior(g0: list[float], rel: list[float], valid: list[bool]) -> dict:
    g = np.asarray(g0, dtype=float)
    return {"params": {"G0": g}, "std": {"G0": g * np.asarray(rel)}, "valid": np.asarray(valid)}


def test_changes_ahead_reads_a_significant_change_of_the_prior_beyond_each_position():
    from tpm_torch.maps import changes_ahead

    flat = _prior([2000, 2040, 1980, 2100, 1950, 2030], [0.03] * 6, [True] * 6)
    assert not changes_ahead(flat, 1, 6, 0.25).any()
    step = _prior([2000, 2040, 1980, 4000, 6000, 6100], [0.03] * 6, [True] * 6)
    np.testing.assert_array_equal(changes_ahead(step, 1, 6, 0.25), [True, True, True, True, False, False])
    # 40 % above, but within 3 std of the positions' combined std (0.12 and 0.12): not a change
    assert not changes_ahead(_prior([2000, 2800], [0.12, 0.12], [True, True]), 1, 2, 0.25).any()
    # a position without a valid prior has none, and an invalid later one is not read
    got = changes_ahead(_prior([2000, 2000, 6000, 2000], [0.03] * 4, [True, False, False, True]), 1, 4, 0.25)
    assert not got.any()
    # depth strips: the median of the valid strips at each position, its std over sqrt(strips)
    two = _prior([2000, 2000, 6000, 2100, 2000, 2100], [0.03] * 6, [True, True, False, True, True, True])
    np.testing.assert_array_equal(changes_ahead(two, 2, 3, 0.25), [False, False, False])
    assert not changes_ahead(None, 1, 3, 0.25).any()


def test_change_positions_find_where_the_prior_crosses_halfway_to_the_level_ahead():
    from tpm_torch.maps import change_positions

    centres = 5e-3 + 1.5e-3 * np.arange(6)
    step = _prior([2000, 2000, 2000, 4000, 8000, 8000], [0.03] * 6, [True] * 6)
    ahead = np.array([True, True, True, True, False, False])
    got = change_positions(step, 1, 6, centres, ahead)
    # halfway in log G0 from 2000 to 8000 is 4000, reached at the fourth centre (9.5 mm); from
    # 4000, halfway to 8000 is sqrt(2) * 4000, 0.5 of the way from 9.5 mm to 11 mm
    np.testing.assert_allclose(got[:3], 9.5e-3, rtol=1e-12)
    np.testing.assert_allclose(got[3], 10.25e-3, rtol=1e-12)
    assert np.isnan(got[4:]).all()
    # a softer region ahead, read the same way; an invalid later position is skipped
    soft = _prior([2000, 2000, 1000, 500, 500], [0.03] * 5, [True, True, False, True, True])
    got = change_positions(soft, 1, 5, centres[:5], np.array([True, False, False, False, False]))
    np.testing.assert_allclose(got[0], 6.5e-3 + 0.5 * 3e-3, rtol=1e-12)  # log 1000 halfway, 6.5 -> 9.5 mm
    assert np.isnan(change_positions(None, 1, 3, centres[:3], np.ones(3, bool))).all()


def test_uniform_before_asks_for_a_uniform_medium_from_the_push_to_the_window():
    from tpm_torch.maps import uniform_before

    prof = _prior([2000, 2100, 1950, 4000, 8000, 2000], [0.03] * 6, [True] * 6)
    # the reflection timing needs the speed from the push; past the first change it is not the window's
    np.testing.assert_array_equal(uniform_before(prof, 1, 6, 0.25), [True, True, True, False, False, False])
    skip = _prior([2000, 9000, 2100, 2050], [0.03] * 4, [True, False, True, False])
    np.testing.assert_array_equal(uniform_before(skip, 1, 4, 0.25), [True, False, True, False])
    assert not uniform_before(None, 1, 3, 0.25).any()


def test_reflection_gates_end_the_record_when_the_reflection_reaches_the_far_edge():
    from tpm_torch.maps import reflection_gates

    far = np.array([8e-3, 9.5e-3, 11e-3, 12.5e-3])
    change = np.full(4, 12e-3)
    # 2 D / W: D = 4, 2.5, 1 mm beyond the far edge (W 6 mm), and the change inside the last window;
    # a gate under one window transit (W / c) is not set
    np.testing.assert_allclose(reflection_gates(change, far, 6e-3), [8 / 6, 0.0, 0.0, 0.0], rtol=1e-12)
    np.testing.assert_allclose(reflection_gates(change, far, 2e-3), [4.0, 2.5, 1.0, 0.0], rtol=1e-12)
    # less the reflection's rise; nor under the rise itself, which the incident pulse's trailing
    # half lasts; no rise measured (NaN): not gated
    lead = np.array([1.2, 1.2, 0.5, 0.5])
    np.testing.assert_allclose(reflection_gates(change, far, 2e-3, lead), [2.8, 1.3, 0.0, 0.0], rtol=1e-12)
    lead = np.array([np.nan, 1.4, 0.5, 0.5])
    np.testing.assert_allclose(reflection_gates(change, far, 2e-3, lead), [0.0, 0.0, 0.0, 0.0], atol=0)
    assert (reflection_gates(np.full(4, np.nan), far, 6e-3) == 0).all()


def test_pulse_leads_measure_the_rise_of_a_gaussian_envelope():
    from tpm_torch.maps import pulse_leads

    # a 300 Hz carrier under a Gaussian envelope of std s travelling at 2 m/s: the envelope rises
    # from half its peak to its peak in s sqrt(2 ln 2); in W / c with c = 2 m/s and W = 6 mm
    x = 2e-3 + 0.25e-3 * np.arange(41)
    t = 1e-4 * np.arange(400)
    s, c = 1.5e-3, 2.0
    arrival = x[:, None] / c
    v = np.exp(-0.5 * ((t[None] - arrival - 2e-3) / s) ** 2) * np.cos(2 * np.pi * 300 * (t[None] - arrival))
    got = pulse_leads(v[None], x, t, [0, 8, 16], 25, 6e-3)
    for g, s0 in zip(got, (0, 8, 16)):
        x_far = x[s0 + 24]
        c_eff = x_far / (x_far / c + 2e-3)  # the far edge's distance over its peak time
        assert g == pytest.approx(s * np.sqrt(2 * np.log(2)) * c_eff / 6e-3, rel=0.08)


def test_the_change_gate_cuts_the_records_before_a_change_and_keeps_a_uniform_medium(line):
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 73, 0.1e-3, 0.1e-3, 200)
    x, t = np.asarray(acq.x), np.asarray(acq.t)

    def sim(g0: float, tau: float, a) -> np.ndarray:
        p = {"G0": torch.tensor([g0], dtype=torch.float64), "tau": torch.tensor([tau], dtype=torch.float64)}
        return tpm.simulate("kv", p, a)[0].numpy()

    # before 12 mm the 2 kPa wave with its reflection from an interface at 12 mm (image source),
    # beyond it a 6 kPa medium's wave: the prior's profile rises ahead of the first windows
    image = sim(G0, TAU, acq.replace(x=tuple(24e-3 - x[::-1])))[::-1]
    v = np.where(x[:, None] < 12e-3, sim(G0, TAU, acq) - 0.27 * image, 0.5 * sim(6000.0, 3e-4, acq))
    d = tpm.SWEData(v, x, t)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        whole = local_map(d, map_options=MapOptions(change_gate=0))
        cut = local_map(d, map_options=MapOptions(change_gate=3.0))
    assert whole.quality["gate"].max() == 0.0 and whole.quality["t_end"][0] == pytest.approx(t[-1])
    assert cut.quality["gate"][0] == 3.0 and cut.quality["t_end"][0] < t[-1] - 2e-3
    assert (cut.quality["gate"][cut.x > 12e-3] == 0).all()
    for name, truth in (("G0", G0), ("tau", TAU)):
        e_whole, e_cut = abs(whole.params[name][0] / truth - 1), abs(cut.params[name][0] / truth - 1)
        assert e_whole > 0.05 and e_cut < 0.6 * e_whole, (name, e_whole, e_cut)
    # no change in a uniform medium: no gate, the default map bit for bit
    plain, auto = local_map(line), local_map(line, map_options=MapOptions(change_gate=3.0))
    assert auto.quality["gate"].max() == 0.0
    for name in ("G0", "tau"):
        np.testing.assert_array_equal(auto.params[name], plain.params[name])
        np.testing.assert_array_equal(auto.std[name], plain.std[name])


def test_cli_map_gate(line, tmp_path, capsys):
    f = tmp_path / "v.npz"
    tpm.save(f, line)
    assert main(["map", str(f), "--json", "--gate", "2", "--prior-only"]) == 0
    ends = json.loads(capsys.readouterr().out)["quality"]["t_end"]
    assert ends[0] < line.t[-1] - 1e-3 and ends[-1] == pytest.approx(line.t[-1])
    assert main(["map", str(f), "--gate", "-1"]) == 2
    assert "gate must be a finite number of window widths >= 0; got -1.0" in capsys.readouterr().err
    assert main(["map", str(f), "--json", "--change-gate", "3", "--prior-only"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["quality"]["gate"] == [0.0] * len(ends)
    assert "change_gate 3 has no effect on a prior-only map" in out.err
    assert main(["map", str(f), "--change-gate", "nan"]) == 2
    assert "change_gate must be a finite number of window widths >= 0; got nan" in capsys.readouterr().err
    assert main(["map", str(f), "--json", "--change-gate", "reflection", "--prior-only"]) == 0
    out = capsys.readouterr()
    assert json.loads(out.out)["quality"]["gate"] == [0.0] * len(ends) and "change_gate" not in out.err
    with pytest.raises(SystemExit) as exc:
        main(["map", str(f), "--change-gate", "mirror"])
    assert exc.value.code == 2
    assert "expected 'reflection' or a number of window widths; got 'mirror'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="change_gate must be 'reflection' or a finite number"):
        MapOptions(change_gate="reflect")


def test_changed_run_is_the_medium_beyond_the_change_until_it_returns():
    from tpm_torch.map_path import changed_run

    first = np.arange(10) * 1e-3 + 2e-3  # first lines 2..11 mm
    step = np.log([2000, 2000, 2000, 2300, 2400, 4500, 5000, 5500, 5800, 6000.0])
    # beyond the change at 5 mm: from the first window more than 25 % from the near medium, to the end
    assert changed_run(step, first, 5e-3, 2, 0.25) == [5, 6, 7, 8, 9]
    # a window short of the change (a uniform model reads it low) is passed over, not a stop
    step[5] = np.log(2300.0)
    assert changed_run(step, first, 5e-3, 2, 0.25) == [6, 7, 8, 9]
    # an inclusion: the medium returns, and the run stops at the first window back
    inclusion = np.log([2000, 2000, 2000, 2300, 2400, 5000, 5500, 2400, 2100, 2000.0])
    assert changed_run(inclusion, first, 5e-3, 2, 0.25) == [5, 6]
    # a softer medium ahead counts the other way; a NaN is passed over
    soft = np.log([4000, 4000, 4000, 3500, 3400, 1600, np.nan, 1500, 1500, 1500.0])
    assert changed_run(soft, first, 5e-3, 2, 0.25) == [5, 7, 8, 9]


@pytest.fixture(scope="module")
def half_spaces():
    # the FD solver's field (an independent route), 2 -> 4.5 kPa at 10 mm, lines 2-24 mm, 15 ms
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 89, 0.1e-3, 0.1e-3, 150)
    v = simulate_medium(Medium.two_regions(10e-3, (2000.0, 0.5e-3), (4500.0, 0.4e-3)), acq)[0].numpy()
    return tpm.SWEData(v, np.asarray(acq.x), np.asarray(acq.t))


def test_the_layered_path_reads_the_far_medium_of_two_half_spaces(half_spaces):
    # the windows refitted through the path the map finds read the medium at their centre closer
    # than the uniform model: those beyond the change the far medium, those before it (their
    # record holds its reflection, some their lines cross it) the near one
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = local_map(half_spaces, window=5e-3)
        lay = local_map(half_spaces, window=5e-3, map_options=MapOptions(path="layered"))
    refit = np.isfinite(lay.quality["interface"])
    assert np.isnan(m.quality["interface"]).all()
    d = lay.quality["interface"][refit]
    np.testing.assert_allclose(d, d[0])
    assert abs(d[0] - 10e-3) < 0.8e-3  # 10.6 mm
    truth = Medium.two_regions(10e-3, (2000.0, 0.5e-3), (4500.0, 0.4e-3)).profile(lay.x)
    beyond, before = refit & (lay.x > d[0]), refit & (lay.x < d[0])
    assert beyond.sum() >= 6 and before.sum() >= 4
    # measured: beyond 0.5 / 6.1 % at most (the uniform model 6.6-25 / 8.5-84 %), before 5.3 / 3.0 %
    # (the uniform model up to 25 / 13 %)
    for sel, tols in ((beyond, (0.01, 0.07)), (before, (0.06, 0.04))):
        for name, tol in zip(("G0", "tau"), tols):
            e_lay = np.abs(lay.params[name][sel] / truth[name][sel] - 1)
            e_uni = np.abs(m.params[name][sel] / truth[name][sel] - 1)
            assert e_lay.max() < tol and e_lay.mean() < 0.5 * e_uni.mean(), (name, e_lay, e_uni)
    assert lay.valid[refit].all()
    # the windows centred by the interface keep their uniform fit and its mark
    np.testing.assert_array_equal(np.isfinite(lay.quality["change_reached"]), ~refit)
    assert (np.abs(lay.x[~refit] - d[0]) < 1.5e-3).all()
    # the windows not refitted are the default map's, bit for bit
    np.testing.assert_array_equal(lay.params["G0"][~refit], m.params["G0"][~refit])
    with pytest.raises(ValueError, match="path must be"):
        MapOptions(path="curved")


def _reach_warnings(record) -> list[str]:
    return [str(w.message) for w in record if "reach a change of the medium" in str(w.message)]


def test_windows_that_reach_a_change_of_the_medium_are_marked_where_the_uniform_model_holds_them(half_spaces, line):
    # 2 -> 4.5 kPa at 10 mm (the FD solver's field): the change the map locates, every window whose
    # lines reach it marked, and among them every window off the medium at its centre by > 25 %
    truth = Medium.two_regions(10e-3, (2000.0, 0.5e-3), (4500.0, 0.4e-3))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        m = local_map(half_spaces, window=5e-3)
        lay = local_map(half_spaces, window=5e-3, map_options=MapOptions(path="layered"))
    said = _reach_warnings(record)
    reached = m.quality["change_reached"]
    marked = np.isfinite(reached)
    x_c = float(np.nanmedian(reached))
    assert abs(x_c - 10e-3) < 2e-3  # 11.6 mm: where the profile crosses halfway
    n, starts = window_starts(half_spaces.x.size, 0.25e-3, 5e-3, m.step)
    last = half_spaces.x[np.array(starts) + n - 1]
    np.testing.assert_array_equal(marked, last >= x_c)
    np.testing.assert_array_equal(reached[marked], x_c)
    assert said[0].startswith(f"local map: {int((marked & m.valid).sum())} valid windows reach a change")
    t = truth.profile(m.x)
    off = np.maximum(*(np.abs(m.params[k] / t[k] - 1) for k in ("G0", "tau")))
    assert (off > 0.25).sum() >= 5 and marked[off > 0.25].all(), (off, marked)  # 25-84 %; unmarked 22 % at most
    # the layered path's refits model the change: they are not marked, the other windows that reach it are
    refit = np.isfinite(lay.quality["interface"])
    assert refit.any() and np.isnan(lay.quality["change_reached"][refit]).all()
    np.testing.assert_array_equal(np.isfinite(lay.quality["change_reached"]), marked & ~refit)
    assert len(said) == 2 and said[1].startswith(f"local map: {int((marked & ~refit & lay.valid).sum())} valid")
    with warnings.catch_warnings(record=True) as record:  # no refined profile: nothing marked
        warnings.simplefilter("always")
        quick = local_map(half_spaces, window=5e-3, prior_only=True)
    assert np.isnan(quick.quality["change_reached"]).all() and not _reach_warnings(record)
    # a uniform medium: no change, nothing marked, no such warning
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        u = local_map(line)
    assert np.isnan(u.quality["change_reached"]).all() and not _reach_warnings(record)


def test_cli_map_path_layered_names_the_refitted_windows(half_spaces, tmp_path, capsys):
    f = tmp_path / "v.npz"
    tpm.save(f, half_spaces)
    assert main(["map", str(f), "--window", "0.005", "--path", "layered"]) == 0
    out = capsys.readouterr()
    assert "windows refitted by two half-spaces (interface at" in out.out
    # the windows across the change, which the path leaves to the uniform model, on stdout and stderr
    assert "windows whose lines reach a change of the medium at 11.6 mm" in out.out
    assert "valid windows reach a change of the medium at x = 11.6 mm" in out.err
    with pytest.raises(SystemExit) as exc:  # a usage error: argparse's one line on stderr, status 2
        main(["map", str(f), "--path", "curved"])
    assert exc.value.code == 2 and "invalid choice: 'curved'" in capsys.readouterr().err


def test_a_path_is_refused_where_its_model_is_not_the_maps(line, tmp_path, capsys):
    # the paths' models are 2D line pushes: a finite push, known or to be estimated, is refused, not
    # mapped by the uniform model alone; a prior-only map says that it refits nothing
    for path in ("layered", "inclusion", "auto"):
        for push in ({"push_sigma_z": 1e-3, "dims": 3}, {"push_sigma_z": "unknown"}):
            with pytest.raises(ValueError, match=f"path '{path}' models a 2D line push; got a finite push"):
                local_map(line, map_options=MapOptions(path=path), **push)
    with pytest.warns(UserWarning, match="path 'layered' has no effect on a prior-only map"):
        m = local_map(line, map_options=MapOptions(path="layered", prior_only=True))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the prior's windows outside its domain, said in test_prior_only_...
        plain = local_map(line, prior_only=True)
    np.testing.assert_array_equal(m.params["G0"], plain.params["G0"])
    f = tmp_path / "v.npz"
    tpm.save(f, line)
    assert main(["map", str(f), "--path", "layered", "--push-sigma-z", "0.001", "--dims", "3"]) != 0
    err = capsys.readouterr().err
    assert "models a 2D line push" in err and "Traceback" not in err


def test_a_returning_run_is_a_disc_and_a_lasting_one_is_not():
    from tpm_torch.map_inclusion import returning_run

    logs = np.log([2000, 2000, 2000, 1700, 1400, 1300, np.nan, 1450, 1900, 2000.0])
    assert returning_run(logs, 2, 0.25) == ([4, 5, 7], 8)  # 1700 is within 25 %; the NaN is passed over
    assert returning_run(np.log([2000, 2000, 2000, 5000, 6000, 6000.0]), 2, 0.25) is None  # it lasts
    assert returning_run(np.log([2000, 2000, 2000, 5000, 1000, 2000.0]), 2, 0.25) is None  # both sides
    assert returning_run(np.log([2000, 2000, 2000, 2100, 1900.0]), 2, 0.25) is None  # no departure


@pytest.fixture(scope="module")
def soft_disc():
    # the FD solver's field (an independent route): a 1 kPa, 0.8 ms disc of radius 2.5 mm centred
    # 11 mm from the push in 2 kPa / 0.5 ms; lines 2-22 mm, 15 ms
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 81, 0.1e-3, 0.1e-3, 150)
    medium = Medium.inclusion(11e-3, 2.5e-3, (1000.0, 0.8e-3), (2000.0, 0.5e-3))
    v = simulate_medium(medium, acq)[0].numpy()
    return tpm.SWEData(v, np.asarray(acq.x), np.asarray(acq.t))


def test_the_inclusion_path_finds_the_disc_and_reads_its_medium(soft_disc, half_spaces):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = local_map(soft_disc, window=5e-3)
        inc = local_map(soft_disc, window=5e-3, map_options=MapOptions(path="inclusion"))
    q = inc.quality
    refit = np.isfinite(q["disc_centre"])
    assert refit.sum() >= 2 and np.isnan(m.quality["disc_centre"]).all()
    i = np.flatnonzero(refit)[0]
    c, a = q["disc_centre"][i], q["disc_radius"][i]
    np.testing.assert_allclose([c, a], [11e-3, 2.5e-3], atol=0.05e-3)
    np.testing.assert_allclose([q["disc_G0"][i], q["disc_tau"][i]], [1000.0, 0.8e-3], rtol=0.02)
    # every window of the strip but those centred at the fitted edge (they may lie on either side):
    # inside the disc, and outside it before (the wave it reflects) and beyond (its shadow)
    at_edge = np.abs(np.abs(inc.x - c) - a) < 0.5e-3
    np.testing.assert_array_equal(refit, ~at_edge)
    inside = refit & (np.abs(inc.x - c) < a)
    outside = refit & ~inside
    assert inside.sum() >= 2 and (outside & (inc.x < c)).sum() >= 2 and (outside & (inc.x > c)).sum() >= 2
    # inside, the disc's medium; outside, the background at the window's centre
    for sel, truth, tols in ((inside, (1000.0, 0.8e-3), (0.02, 0.03)), (outside, (2000.0, 0.5e-3), (0.01, 0.01))):
        for name, t, tol in zip(("G0", "tau"), truth, tols):
            e_inc = np.abs(inc.params[name][sel] / t - 1)
            e_uni = np.abs(m.params[name][sel] / t - 1)
            assert e_inc.max() < tol and e_inc.mean() < 0.5 * e_uni.mean(), (name, e_inc, e_uni)
    assert inc.valid[refit].all()
    assert np.all(inc.std["G0"][refit] < 0.2 * inc.params["G0"][refit])
    np.testing.assert_array_equal(inc.params["G0"][~refit], m.params["G0"][~refit])
    # the profile figure draws the fitted disc: its medium across its extent
    from tpm_torch.plots import plot_map

    fig = plot_map(inc)
    line_ = next(ln for ln in fig.axes[0].get_lines() if ln.get_label() == "fitted disc")
    ends = (q["disc_centre"][i] + np.array([-1, 1]) * q["disc_radius"][i]) * 1e3  # mm
    np.testing.assert_allclose(line_.get_xdata(), ends)
    np.testing.assert_allclose(line_.get_ydata(), q["disc_G0"][i] / 1e3)  # kPa
    # a change that lasts (two half-spaces) is not a disc: nothing is refitted, the map is the default's
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        two = local_map(half_spaces, window=5e-3, map_options=MapOptions(path="inclusion"))
        ref = local_map(half_spaces, window=5e-3)
    assert np.isnan(two.quality["disc_centre"]).all()
    np.testing.assert_array_equal(two.params["tau"], ref.params["tau"])
    np.testing.assert_array_equal(two.std["tau"], ref.std["tau"])


@pytest.fixture(scope="module")
def narrow_stiff_disc():
    # the FD solver's field: a 6 kPa, 0.3 ms disc of radius 2.5 mm (narrower than a 6 mm window)
    # centred 11 mm from the push in 2 kPa / 0.5 ms; lines 2-22 mm, 15 ms
    acq = tpm.Acquisition.from_grid(2e-3, 0.25e-3, 81, 0.1e-3, 0.1e-3, 150)
    v = simulate_medium(Medium.inclusion(11e-3, 2.5e-3, (6000.0, 0.3e-3), (2000.0, 0.5e-3)), acq)[0].numpy()
    return tpm.SWEData(v, np.asarray(acq.x), np.asarray(acq.t))


def test_a_window_inside_a_narrow_disc_takes_the_discs_medium_where_its_own_is_not_determined(narrow_stiff_disc):
    # under eq. 24 noise the windows inside the disc see too little of it to tell their own tau,
    # and take the medium stage 1 fits from all the disc's lines
    noisy = tpm.add_noise(torch.as_tensor(narrow_stiff_disc.v), 0.30, 0.007, generator=torch.Generator().manual_seed(2))
    data = tpm.SWEData(noisy.numpy(), narrow_stiff_disc.x, narrow_stiff_disc.t)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        uni = local_map(data, window=6e-3)
        held = local_map(data, window=6e-3, map_options=MapOptions(path="inclusion"))
        own = local_map(data, window=6e-3, map_options=MapOptions(path="inclusion", max_rel_std=100.0))
    q = held.quality
    inside = np.isfinite(q["disc_centre"]) & (np.abs(held.x - q["disc_centre"]) < q["disc_radius"])
    assert inside.sum() >= 2
    # held exactly where the window's own refit leaves a std above max_rel_std (0.5) of its estimate
    undetermined = inside & np.any([own.std_noise[n] > 0.5 * own.params[n] for n in ("G0", "tau")], 0)
    assert undetermined.any()
    np.testing.assert_array_equal(q["disc_held"] == 1, undetermined)
    assert np.all(q["disc_held"][np.isfinite(q["disc_centre"]) & ~undetermined] == 0)
    assert np.isnan(q["disc_held"][np.isnan(q["disc_centre"])]).all()
    h = undetermined
    for n in ("G0", "tau"):
        np.testing.assert_array_equal(held.params[n][h], q[f"disc_{n}"][h])
        np.testing.assert_array_equal(held.std_noise[n][h], q[f"disc_{n}_std"][h])
        np.testing.assert_array_equal(held.params[n][~inside], own.params[n][~inside])
    # the disc's G0 against the truth, closer than the uniform model's; tau within 3 std
    e_held, e_uni = np.abs(held.params["G0"][h] / 6000.0 - 1), np.abs(uni.params["G0"][h] / 6000.0 - 1)
    assert e_held.max() < 0.1 and e_held.mean() < 0.5 * e_uni.mean(), (e_held, e_uni)
    assert np.all(np.abs(held.params["tau"][h] - 0.3e-3) < 3 * held.std_noise["tau"][h])
    assert held.valid[h].all()
    # the CLI's summary names the windows that took the disc's medium
    from tpm_torch.cli.map import _table

    took = ", ".join(f"{x * 1e3:.1f}" for x in held.x[h])
    assert f"; windows at {took} mm report the disc's medium (too narrow for them" in _table(held)
    assert "report the disc's medium" not in _table(own)


def test_the_inclusion_path_reads_the_background_through_the_discs_field(narrow_stiff_disc):
    # the stiff disc reflects a wave back towards the push that biases the uniform fits of the
    # windows before it; stage 1 fits the background with the disc, so the disc comes out right
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        uni = local_map(narrow_stiff_disc, window=6e-3)
        inc = local_map(narrow_stiff_disc, window=6e-3, map_options=MapOptions(path="inclusion"))
    q = inc.quality
    i = np.flatnonzero(np.isfinite(q["disc_centre"]))[0]
    np.testing.assert_allclose([q["disc_centre"][i], q["disc_radius"][i]], [11e-3, 2.5e-3], atol=0.05e-3)
    np.testing.assert_allclose([q["disc_G0"][i], q["disc_tau"][i]], [6000.0, 0.3e-3], rtol=0.02)
    # the first window (lines 2-8 mm, clear of the disc from 8.5 mm): the uniform model reads the
    # reflection as stiffness; refitted with the disc, it reads the background
    assert inc.x[0] < q["disc_centre"][i] - q["disc_radius"][i] - 3e-3 and np.isfinite(q["disc_centre"][0])
    assert abs(uni.params["G0"][0] / 2000.0 - 1) > 0.04
    np.testing.assert_allclose([inc.params["G0"][0], inc.params["tau"][0]], [2000.0, 0.5e-3], rtol=0.01)


def test_a_disc_fitted_against_the_push_is_no_disc(narrow_stiff_disc):
    # the spring-pot's disc fit on this field runs to the push's clearance (centre - radius = 4
    # push_sigma), where the std's steps would leave the discs the field admits: the strip keeps
    # its uniform fits instead of the map failing
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = local_map(narrow_stiff_disc, "springpot", window=6e-3, map_options=MapOptions(path="auto"))
        plain = local_map(narrow_stiff_disc, "springpot", window=6e-3)
    q = m.quality
    found = np.isfinite(q["disc_centre"])
    clear = 4 * tpm.FitOptions().acquisition(narrow_stiff_disc).push_sigma
    assert np.all(q["disc_centre"][found] - q["disc_radius"][found] > clear)
    untouched = ~found & np.isnan(q["interface"])
    assert untouched.any()
    np.testing.assert_array_equal(m.params["G0"][untouched], plain.params["G0"][untouched])


@pytest.mark.slow
def test_the_auto_path_takes_the_disc_where_it_finds_one_and_two_half_spaces_elsewhere(soft_disc, half_spaces):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for data, path in ((soft_disc, "inclusion"), (half_spaces, "layered")):
            auto = local_map(data, window=5e-3, map_options=MapOptions(path="auto"))
            one = local_map(data, window=5e-3, map_options=MapOptions(path=path))
            for n in ("G0", "tau"):
                np.testing.assert_array_equal(auto.params[n], one.params[n])
                np.testing.assert_array_equal(auto.std[n], one.std[n])
            for k in ("interface", "disc_centre"):
                np.testing.assert_array_equal(auto.quality[k], one.quality[k])
            refit = np.isfinite(auto.quality["disc_centre" if path == "inclusion" else "interface"])
            assert refit.sum() >= 2


def test_cli_map_path_inclusion_names_the_disc(soft_disc, tmp_path, capsys):
    f = tmp_path / "v.npz"
    tpm.save(f, soft_disc)
    assert main(["map", str(f), "--window", "0.005", "--quiet", "--path", "inclusion"]) == 0
    out = capsys.readouterr().out
    assert "disc fitted by its exact field: centre 1" in out and "windows refitted by it at" in out
