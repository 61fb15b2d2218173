"""Accuracy figures of the README as assertions (slow: python -m pytest -m slow)."""

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, SWEData, add_noise, fit, fit_batch, simulate

pytestmark = pytest.mark.slow


def _data(acq, n=1, dims=2, noise=None, seed=0, model="kv", **params):
    p = {k: torch.full((n,), float(v), dtype=torch.float64) for k, v in params.items()}
    v = simulate(model, p, acq, dims=dims)
    if noise:
        v = add_noise(v, *noise, generator=torch.Generator().manual_seed(seed))
    return SWEData(v.numpy() if n > 1 else v[0].numpy(), acq.x_array(), acq.t_array())


@pytest.mark.parametrize("tau", [0.1e-3, 0.3e-3, 0.5e-3, 1.0e-3])
def test_3d_data_3d_model_exact(tau):
    acq = Acquisition.paper(push_sigma_z=5e-3)
    fr, kr = ((100, 500), (500, 1500)) if tau <= 0.5e-3 else ((100, 200), (300, 800))
    r = fit(_data(acq, dims=3, G0=2000.0, tau=tau), "kv", fr, kr, dims=3, push_sigma_z=5e-3, init="grid")
    assert abs(r.params["G0"] / 2000 - 1) < 0.01 and abs(r.params["tau"] / tau - 1) < 0.03


def test_near_field_bias_and_3d_fix():
    acq = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40, push_sigma_z=5e-3)
    d = _data(acq, dims=3, G0=2000.0, tau=5e-4)
    raw = {"taper": None, "peak_smoothing": 0.0}  # the paper's processing, as in its near-field study
    r2 = fit(d, "kv", (0, 200), (0, 1200), dims=2, init="grid", **raw)
    r3 = fit(d, "kv", (0, 200), (0, 1200), dims=3, push_sigma_z=5e-3, init="grid", **raw)
    assert 0.08 < r2.params["G0"] / 2000 - 1 < 0.25  # the 2D model is biased by about 15 %
    assert abs(r3.params["G0"] / 2000 - 1) < 0.01 and abs(r3.params["tau"] / 5e-4 - 1) < 0.03
    assert r3.time_s < 10
    # and once with the defaults (automatic ranges and processing): the 3D fit stays exact, the
    # 2D fit keeps its bias (its default processing is the raw one)
    d3 = fit(d, "kv", dims=3, push_sigma_z=5e-3, init="grid")
    assert abs(d3.params["G0"] / 2000 - 1) < 0.01 and abs(d3.params["tau"] / 5e-4 - 1) < 0.03
    d2 = fit(d, "kv", dims=2, init="grid")
    assert d2.processing["peak_smoothing"] == 0.0 and d2.params["G0"] / 2000 - 1 > 0.05


def test_noise_draws_3d_with_the_defaults():
    """The 3D-with-push row of benchmarks/defaults.py: 10 noisy paper-grid draws, 3D data and fit."""
    acq = Acquisition.paper(push_sigma_z=5e-3)
    for tau in (0.3e-3, 0.7e-3):
        data = _data(acq, n=10, dims=3, noise=(0.30, 0.007), seed=int(tau * 1e6) + 5, G0=2000.0, tau=tau)
        rs = fit_batch(data, "kv", dims=3, push_sigma_z=5e-3, uncertainty=False)
        eg = np.mean([abs(r.params["G0"] / 2000 - 1) for r in rs])
        et = np.mean([abs(r.params["tau"] / tau - 1) for r in rs])
        assert eg <= 0.03, f"tau {tau}: mean |G0 error| {eg:.3f}"
        assert et <= 0.07, f"tau {tau}: mean |tau error| {et:.3f}"


@pytest.mark.parametrize("tau", [0.3e-3, 0.5e-3, 1.0e-3])
def test_noise_draws_2d(tau):
    acq = Acquisition.paper()
    fr, kr = ((100, 500), (500, 1500)) if tau <= 0.5e-3 else ((100, 200), (300, 800))
    rs = fit_batch(
        _data(acq, n=10, noise=(0.30, 0.007), seed=int(tau * 1e6), G0=2000.0, tau=tau),
        "kv",
        fr,
        kr,
        init="grid",
        uncertainty=False,
    )
    eg = np.mean([abs(r.params["G0"] / 2000 - 1) for r in rs])
    et = np.mean([abs(r.params["tau"] / tau - 1) for r in rs])
    assert eg <= 0.05, f"mean |G0 error| {eg:.3f}"
    assert et <= 0.12, f"mean |tau error| {et:.3f}"


def test_springpot_3d_data_2d_model():
    acq = Acquisition.paper(push_sigma_z=5e-3)
    r = fit(
        _data(acq, dims=3, model="springpot", G0=2000.0, alpha=0.4), "springpot", (100, 500), (500, 1500), init="grid"
    )
    assert abs(r.params["G0"] / 2000 - 1) < 0.04 and abs(r.params["alpha"] / 0.4 - 1) < 0.04
