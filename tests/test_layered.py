"""Two half-spaces (tpm_torch.forward.layered) against the homogeneous model and the FD solver."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, simulate
from tpm_torch.forward.layered import two_layer_velocity
from tpm_torch.heterogeneous import Medium, simulate_medium

F64 = torch.float64


def _p(**kw) -> dict:
    return {k: torch.tensor([v], dtype=F64) for k, v in kw.items()}


@pytest.mark.parametrize(
    "model, params",
    [("kv", {"G0": 2000.0, "tau": 0.5e-3}), ("springpot", {"G0": 3000.0, "alpha": 0.2})],
)
def test_one_medium_on_both_sides_is_the_homogeneous_model(model, params):
    # the plane-wave sum with T = 1 is the Sommerfeld integral of H0(2): the field of simulate(dims=2)
    paper = Acquisition.paper()
    acq = paper.replace(x=paper.x[7:])  # lines from 2 mm, as maps keep them
    got = two_layer_velocity(model, params, params, 10e-3, acq)[0]
    ref = simulate(model, {k: torch.tensor([v], dtype=F64) for k, v in params.items()}, acq)[0]
    assert float((got - ref).norm() / ref.norm()) < 1e-4  # 4e-5: the band limit at Nyquist


@pytest.fixture(scope="module")
def solver_pair():
    acq = Acquisition.from_grid(3e-3, 0.5e-3, 20, 0.0, 0.2e-3, 50)
    stiffer = ((2000.0, 0.5e-3), (6000.0, 0.3e-3))
    softer = ((4000.0, 0.3e-3), (1500.0, 1e-3))
    media = [Medium.two_regions(6e-3, near, far) for near, far in (stiffer, softer)]
    return acq, (stiffer, softer), simulate_medium(media, acq)


@pytest.mark.parametrize("case", [0, 1])
def test_two_half_spaces_match_the_finite_difference_solver(solver_pair, case):
    # independent routes: the solver's field (second order, its own grid) and the exact plane-wave
    # sum agree on both sides of the interface (incident + reflected before it, transmitted beyond)
    acq, pairs, fields = solver_pair
    (g1, t1), (g2, t2) = pairs[case]
    got = two_layer_velocity("kv", {"G0": g2, "tau": t2}, {"G0": g1, "tau": t1}, 6e-3, acq)[0]
    ref = fields[case]
    x = np.asarray(acq.x)
    for side in (x < 6e-3, x > 6e-3):
        assert float((got - ref)[side].norm() / ref[side].norm()) < 1.5e-2
    # the far medium alone (the homogeneous model) is far off: the path matters
    alone = simulate("kv", _p(G0=g2, tau=t2), acq)[0]
    assert float((alone - ref)[x > 6e-3].norm() / ref[x > 6e-3].norm()) > 0.3


def test_displacement_is_continuous_across_the_interface():
    acq = Acquisition.from_grid(11.999e-3, 0.002e-3, 4, 0.0, 0.1e-3, 120)
    v = two_layer_velocity("kv", {"G0": 6000.0, "tau": 0.3e-3}, {"G0": 2000.0, "tau": 0.5e-3}, 12e-3, acq)[0]
    jump = (v[1] - v[0]).norm() / v[0].norm()  # 11.999 mm against 12.001 mm: 2 um apart
    assert float(jump) < 2e-3


def test_more_nodes_change_nothing():
    acq = Acquisition.from_grid(14e-3, 0.25e-3, 12, 0.0, 0.1e-3, 200)
    args = ("kv", {"G0": 6000.0, "tau": 0.3e-3}, {"G0": 2000.0, "tau": 0.5e-3}, 12e-3, acq)
    a, b = two_layer_velocity(*args)[0], two_layer_velocity(*args, nodes=(192, 128))[0]
    assert float((a - b).norm() / b.norm()) < 1e-6  # 2e-8 with the default (24, 16)


def test_the_band_limit_changes_nothing(monkeypatch):
    import tpm_torch.forward.layered as layered

    acq = Acquisition.from_grid(14e-3, 0.25e-3, 12, 0.0, 0.1e-3, 200)
    args = ("kv", {"G0": 6000.0, "tau": 0.3e-3}, {"G0": 2000.0, "tau": 0.5e-3}, 12e-3, acq)
    a = two_layer_velocity(*args)[0]
    monkeypatch.setattr(layered, "BAND_FLOOR", 0.0)
    b = two_layer_velocity(*args)[0]
    assert float((a - b).norm() / b.norm()) < 1e-9


def test_gradients_match_central_differences():
    acq = Acquisition.from_grid(14e-3, 0.5e-3, 6, 0.0, 0.2e-3, 60)
    g0 = torch.tensor([6000.0], dtype=F64, requires_grad=True)
    d = torch.tensor([12e-3], dtype=F64, requires_grad=True)
    w = torch.linspace(-1, 1, 6 * 60, dtype=F64).reshape(6, 60)

    def f(g, dd):
        return (w * two_layer_velocity("kv", {"G0": g, "tau": 0.3e-3}, {"G0": 2000.0, "tau": 0.5e-3}, dd, acq)[0]).sum()

    f(g0, d).backward()
    with torch.no_grad():
        for var, grad, h in ((g0, g0.grad, 1e-2), (d, d.grad, 1e-8)):
            e = torch.zeros_like(var) + h
            num = (f(g0 + e, d) - f(g0 - e, d)) / (2 * h) if var is g0 else (f(g0, d + e) - f(g0, d - e)) / (2 * h)
            assert float(grad) == pytest.approx(float(num), rel=1e-5)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"interface": 0.0}, "interface"),
        ({"interface": float("nan")}, "interface"),
        ({"acq": Acquisition.paper().replace(x=Acquisition.paper().x[5:], push_sigma_z=2e-3)}, "2D line push"),
        ({"far": {"G0": 6000.0}}, "tau"),
        ({"acq": Acquisition.paper()}, "beyond the push"),
    ],
)
def test_bad_input_is_refused(kw, match):
    lines = Acquisition.paper().replace(x=Acquisition.paper().x[7:])
    args = {"far": {"G0": 6000.0, "tau": 0.3e-3}, "interface": 12e-3, "acq": lines} | kw
    with pytest.raises((ValueError, KeyError), match=match):
        two_layer_velocity("kv", args["far"], {"G0": 2000.0, "tau": 0.5e-3}, args["interface"], args["acq"])
