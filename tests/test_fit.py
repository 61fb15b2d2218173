import json

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, SWEData, fit, fit_batch, landscape, simulate
from tpm_torch.optim import batched_lbfgs

F_RANGE, K_RANGE = (100.0, 500.0), (500.0, 1500.0)


def _data(acq, model="kv", dims=2, **params):
    p = {k: torch.tensor([v], dtype=torch.float64) for k, v in params.items()}
    # represented up to 8 m/s (the fit's simulator stops at 7.2): the stiff viscous case has phase
    # speeds above 6 m/s inside the band, which the default representation would truncate
    v = simulate(model, p, acq.replace(max_wave_speed=8.0), dims=dims)[0]
    return SWEData(v.numpy(), acq.x_array(), acq.t_array())


@pytest.mark.parametrize("G0, tau", [(2000.0, 5e-4), (1000.0, 1e-4), (8000.0, 1e-3)])
def test_inverse_crime_kv(paper_acq, G0, tau):
    r = fit(_data(paper_acq, G0=G0, tau=tau), "kv", F_RANGE, K_RANGE, init="grid")
    assert r.success, r.message
    assert r.params["G0"] == pytest.approx(G0, rel=5e-3), r.params
    assert r.params["tau"] == pytest.approx(tau, rel=5e-3), r.params
    assert r.fun < 5e-3
    assert r.nit > 0 and r.nfev >= r.nit
    assert r.init["method"] == "grid"
    assert set(r.std) == {"G0", "tau"} and all(np.isfinite(list(r.std.values())))


def test_inverse_crime_springpot(paper_acq):
    r = fit(
        _data(paper_acq, "springpot", G0=2000.0, alpha=0.4),
        "springpot",
        F_RANGE,
        K_RANGE,
        init="grid",
    )
    assert r.success, r.message
    assert r.params["G0"] == pytest.approx(2000.0, rel=5e-3)
    assert r.params["alpha"] == pytest.approx(0.4, rel=5e-3)


def test_explicit_init_and_result_fields(paper_acq):
    r = fit(
        _data(paper_acq, G0=3000.0, tau=3e-4),
        "kv",
        F_RANGE,
        K_RANGE,
        init={"G0": 2500.0, "tau": 5e-4},
    )
    assert r.init["method"] == "explicit"
    assert r.init["params"]["G0"] == pytest.approx(2500.0)
    assert r.params["G0"] == pytest.approx(3000.0, rel=5e-3)
    d = r.to_dict(peaks=True)
    json.dumps(d)
    assert {"model", "params", "objective", "converged", "n_iter", "time_s", "init"} <= set(d)
    assert r["fun"] == r.fun and "params" in r.keys()
    assert r.measured.f_of_k.shape == r.fitted.f_of_k.shape


def test_joint_fit_of_two_windows(paper_acq):
    a2 = Acquisition.from_grid(2e-3, 0.3e-3, 60, 0.0, 0.12e-3, 110)
    d1, d2 = _data(paper_acq, G0=2500.0, tau=4e-4), _data(a2, G0=2500.0, tau=4e-4)
    r = fit([d1, d2], "kv", F_RANGE, K_RANGE, init="grid")
    assert r.success
    assert isinstance(r.measured, list) and len(r.measured) == 2
    assert r.params["G0"] == pytest.approx(2500.0, rel=5e-3)
    assert r.params["tau"] == pytest.approx(4e-4, rel=1e-2)


def test_batched_fits_are_independent(paper_acq):
    truths = [(1500.0, 2e-4), (2500.0, 6e-4), (5000.0, 1e-4), (900.0, 1.2e-3)]
    G0 = torch.tensor([t[0] for t in truths], dtype=torch.float64)
    tau = torch.tensor([t[1] for t in truths], dtype=torch.float64)
    v = simulate("kv", {"G0": G0, "tau": tau}, paper_acq)
    data = SWEData(v.numpy(), paper_acq.x_array(), paper_acq.t_array())
    rs = fit_batch(data, "kv", F_RANGE, K_RANGE, init="grid")
    assert len(rs) == 4
    for (g, t), r in zip(truths, rs):
        assert r.params["G0"] == pytest.approx(g, rel=5e-3), (g, t, r.params)
        assert r.params["tau"] == pytest.approx(t, rel=1e-2), (g, t, r.params)
    single = fit(
        SWEData(v[1].numpy(), paper_acq.x_array(), paper_acq.t_array()),
        "kv",
        F_RANGE,
        K_RANGE,
        init="grid",
    )
    assert single.params["G0"] == pytest.approx(rs[1].params["G0"], rel=1e-6)
    assert single.nit == rs[1].nit


def test_dims3_fit_of_3d_data(paper_acq):
    acq = paper_acq.replace(push_sigma_z=5e-3)
    d = _data(acq, dims=3, G0=2000.0, tau=5e-4)
    r3 = fit(d, "kv", F_RANGE, K_RANGE, push_sigma_z=5e-3, dims=3, init="grid")
    assert r3.params["G0"] == pytest.approx(2000.0, rel=5e-3)
    assert r3.params["tau"] == pytest.approx(5e-4, rel=1e-2)
    r2 = fit(d, "kv", F_RANGE, K_RANGE, dims=2, init="grid")
    # the 2D model on 3D data is close (paper Table 1) but not exact
    assert abs(r2.params["G0"] / 2000.0 - 1) < 0.05
    assert abs(r2.params["G0"] / 2000.0 - 1) > abs(r3.params["G0"] / 2000.0 - 1)


def test_landscape_minimum_at_truth(paper_acq):
    d = _data(paper_acq, G0=2000.0, tau=5e-4)
    land = landscape(
        d,
        "kv",
        {"G0": np.linspace(1600, 2400, 9), "tau": np.linspace(3e-4, 7e-4, 9)},
        F_RANGE,
        K_RANGE,
    )
    i, j = np.unravel_index(np.argmin(land["objective"]), land["objective"].shape)
    assert land["a"][i] == pytest.approx(2000.0) and land["b"][j] == pytest.approx(5e-4)
    assert land["objective"][i, j] < 1e-3
    assert land["objective"].shape == (9, 9)


def test_bound_hit_is_reported(paper_acq):
    d = _data(paper_acq, G0=2000.0, tau=5e-4)
    r = fit(d, "kv", F_RANGE, K_RANGE, init="grid", bounds={"G0": (2500.0, 4000.0)})
    assert not r.success
    assert "bound" in r.message and r.on_bound == ["G0"]


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(model="nope"), "unknown rheology model"),
        (dict(f_range=(500, 100)), "min < max"),
        (dict(k_range=(500, 50000)), "Nyquist"),
        (dict(init="magic"), "init must be"),
        (dict(bounds={"G0": (10.0, 1.0)}), "lower < upper"),
        (dict(bounds={"eta": (1.0, 2.0)}), "unknown parameter"),
        (dict(dims=3), "push_sigma_z"),
    ],
)
def test_bad_fit_input(paper_acq, kwargs, match):
    d = _data(paper_acq, G0=2000.0, tau=5e-4)
    with pytest.raises((ValueError, TypeError), match=match):
        fit(d, **kwargs)


def test_fit_rejects_non_data():
    with pytest.raises(TypeError, match="SWEData"):
        fit(np.zeros((10, 10)))


def test_batched_lbfgs_rows_do_not_interact():
    """Quadratics of very different scales: each row converges in its own few iterations."""
    scales = torch.tensor([1e-3, 1.0, 1e3], dtype=torch.float64)

    def closure(x, rows):
        s = scales[rows][:, None]
        f = (s * (x - 1.0) ** 2 * torch.tensor([1.0, 10.0], dtype=torch.float64)).sum(-1)
        g = 2 * s * (x - 1.0) * torch.tensor([1.0, 10.0], dtype=torch.float64)
        return f, g

    res = batched_lbfgs(closure, torch.zeros(3, 2, dtype=torch.float64), gtol=1e-12)
    torch.testing.assert_close(res.x, torch.ones(3, 2, dtype=torch.float64))
    res1 = batched_lbfgs(lambda x, r: closure(x, r + 2), torch.zeros(1, 2, dtype=torch.float64), gtol=1e-12)
    assert int(res.nit[2]) == int(res1.nit[0])


def test_zero_data_is_refused(paper_acq):
    d = SWEData(np.zeros((paper_acq.nx, paper_acq.nt)), paper_acq.x_array(), paper_acq.t_array())
    with pytest.raises(ValueError, match="identically zero"):
        fit(d)


def test_landscape_of_a_stiff_medium_has_no_wrap_around(paper_acq):
    """G0 45 kPa (6.7 m/s, above the default max_wave_speed): the landscape raises the limit to its grid."""
    truth = (45000.0, 2e-4)
    # data from a finer quadrature (10 m/s margin): an independent route to the same v
    d = _data(paper_acq.replace(max_wave_speed=10.0), G0=truth[0], tau=truth[1])
    grid = {"G0": np.array([40000.0, 45000.0, 50000.0]), "tau": np.array([1.5e-4, 2e-4, 2.5e-4])}
    # one cell of smoothing: the bowl's floor stays below the wrapped field's (raw peaks move by
    # the quadratures' difference too)
    smooth = {"taper": "tukey", "peak_smoothing": 1.0}
    land = landscape(d, "kv", grid, (100, 500), (150, 600), **smooth)
    assert land["objective"][1, 1] < 5e-3, land["objective"]
    assert land["objective"][1, 1] == land["objective"].min()
    # a limit forced below the grid's speeds is the user's choice: wrap-around, and not silently
    with pytest.warns(UserWarning, match="max_wave_speed"):
        forced = landscape(d, "kv", grid, (100, 500), (150, 600), max_wave_speed=6.0, **smooth)
    # 5.1e-3 against 2.7e-4 (the endpoint series takes up part of the wrapped field)
    assert forced["objective"][1, 1] > 10 * land["objective"][1, 1]


def test_data_travelling_towards_the_push_are_refused(paper_acq):
    d = _data(paper_acq, G0=2000.0, tau=5e-4)
    flipped = SWEData(d.v[::-1].copy(), d.x, d.t)
    with pytest.raises(ValueError, match="towards the push"):
        fit(flipped, "kv", F_RANGE, K_RANGE, init="grid")


def test_options_are_validated_once():
    from tpm_torch import FitOptions

    with pytest.raises(TypeError, match="unknown fit option"):
        FitOptions.build(n_start=3)
    with pytest.raises(ValueError, match="uncertainty"):
        FitOptions(uncertainty="guess")
    with pytest.raises(ValueError, match="taper"):
        FitOptions(taper="blackman")
    o = FitOptions(uncertainty=False, bounds={"G0": [1e3, 1e4]})
    assert o.uncertainty == "none" and o.bounds == {"G0": (1e3, 1e4)}
    assert o.replace(dims=3, push_sigma_z=5e-3).dims == 3


def test_constant_data_are_refused(paper_acq):
    d = SWEData(np.full((paper_acq.nx, paper_acq.nt), 0.01), paper_acq.x_array(), paper_acq.t_array())
    with pytest.raises(ValueError, match="constant"):
        fit(d)


def test_fit_sizes_have_upper_limits_and_bootstrap_chunks_change_nothing(monkeypatch):
    import tpm_torch.fitting.bootstrap as boot
    from tpm_torch import add_noise
    from tpm_torch.fitting import FitOptions

    with pytest.raises(ValueError, match="n_starts must be None or an integer in 1-256"):
        FitOptions(n_starts=10**6)
    acq = Acquisition.from_grid(0.5e-3, 0.5e-3, 30, 0.0, 0.2e-3, 50)
    v = add_noise(simulate("kv", {"G0": 3000.0, "tau": 4e-4}, acq), generator=torch.Generator().manual_seed(1))
    data = SWEData(v[0].numpy(), acq.x_array(), acq.t_array())
    kw = dict(dims=2, uncertainty="bootstrap", n_boot=5, f_range=(100, 500), k_range=(400, 2000))
    whole = fit(data, **kw)
    monkeypatch.setattr(boot, "BOOT_CHUNK", 2)
    chunked = fit(data, **kw)
    for n in ("G0", "tau"):
        assert chunked.std[n] == pytest.approx(whole.std[n], rel=1e-9)


def test_an_acquisition_too_large_to_transform_is_refused_before_memory_runs_out():
    n = 1100
    data = SWEData(np.random.default_rng(0).normal(size=(n, n)), 1e-4 + 1e-5 * np.arange(n), 5e-6 * np.arange(n))
    with pytest.raises(ValueError, match=r"f-k transform of this acquisition \(1100 x 1100 samples\)"):
        fit(data, dims=2, init="grid")


def test_a_looser_gradient_tolerance_stops_sooner_near_the_same_minimum(paper_acq):
    from tpm_torch import add_noise
    from tpm_torch.fitting import FitOptions

    d = _data(paper_acq, G0=2000.0, tau=5e-4)
    v = add_noise(torch.from_numpy(d.v), 0.3, 0.007, generator=torch.Generator().manual_seed(6)).numpy()
    noisy = SWEData(v, d.x, d.t)
    tight = fit(noisy, "kv", F_RANGE, K_RANGE, init={"G0": 3000.0, "tau": 3e-4}, n_starts=1)
    loose = fit(noisy, "kv", F_RANGE, K_RANGE, init={"G0": 3000.0, "tau": 3e-4}, n_starts=1, gtol=1e-4)
    assert tight.success and loose.success
    assert loose.nfev < tight.nfev
    for n in ("G0", "tau"):
        # well inside the std the noise gives (several % here)
        assert loose.params[n] == pytest.approx(tight.params[n], rel=1e-3)
        assert abs(loose.params[n] - tight.params[n]) < 0.05 * tight.std[n]
    with pytest.raises(ValueError, match="gtol must be finite and > 0"):
        FitOptions(gtol=0.0)
