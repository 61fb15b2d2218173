"""A cylindrical inclusion (tpm_torch.forward.inclusion) against the homogeneous model and the FD solver."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, simulate
from tpm_torch.forward.inclusion import inclusion_velocity
from tpm_torch.heterogeneous import Medium, simulate_medium

F64 = torch.float64
BACKGROUND = {"G0": 2000.0, "tau": 0.5e-3}


@pytest.mark.parametrize(
    "model, params",
    [("kv", {"G0": 2000.0, "tau": 0.5e-3}), ("springpot", {"G0": 3000.0, "alpha": 0.2})],
)
def test_a_disc_of_the_background_is_the_homogeneous_model(model, params):
    # every order's scattering coefficient vanishes: the field is A H0(2)(k1 x), simulate(dims=2)'s
    paper = Acquisition.paper()
    acq = paper.replace(x=paper.x[7:])  # lines from 2 mm, as maps keep them
    got = inclusion_velocity(model, params, params, 8e-3, 2e-3, acq)[0]
    ref = simulate(model, {k: torch.tensor([v], dtype=F64) for k, v in params.items()}, acq)[0]
    assert float((got - ref).norm() / ref.norm()) < 1e-4  # 2e-5: the band limit at Nyquist


@pytest.fixture(scope="module")
def solver_discs():
    acq = Acquisition.from_grid(3e-3, 0.5e-3, 20, 0.0, 0.2e-3, 50)
    insides = ((6000.0, 0.3e-3), (1000.0, 0.8e-3))
    media = [Medium.inclusion(8e-3, 2e-3, inside, (BACKGROUND["G0"], BACKGROUND["tau"])) for inside in insides]
    return acq, insides, simulate_medium(media, acq)


@pytest.mark.parametrize("case", [0, 1])
def test_the_inclusion_matches_the_finite_difference_solver(solver_discs, case):
    # independent routes: the solver's field (second order on its grid, the disc on its nodes) and
    # the exact series agree before, inside and beyond the disc
    acq, insides, fields = solver_discs
    g, tau = insides[case]
    got = inclusion_velocity("kv", {"G0": g, "tau": tau}, BACKGROUND, 8e-3, 2e-3, acq)[0]
    ref = fields[case]
    x = np.asarray(acq.x)
    for part in (x < 6e-3, np.abs(x - 8e-3) < 2e-3, x > 10e-3):
        assert float((got - ref)[part].norm() / ref[part].norm()) < 1.5e-2
    # the background alone (the homogeneous model) is far off inside and beyond the disc
    alone = simulate("kv", {k: torch.tensor([v], dtype=F64) for k, v in BACKGROUND.items()}, acq)[0]
    assert float((alone - ref)[x > 6e-3].norm() / ref[x > 6e-3].norm()) > 0.1


@pytest.mark.parametrize("inside", [(6000.0, 0.3e-3), (1000.0, 0.8e-3)])
def test_displacement_and_traction_are_continuous_on_the_boundary(inside):
    # u and G* du/drho (Kelvin-Voigt: G0 (v' + tau dv'/dt) for the velocity) meet at rho = a from
    # both sides: one-sided second-order differences on lines h and 2h inside and outside
    g2, t2 = inside
    c, a, h = 8e-3, 2e-3, 2e-6
    acq = Acquisition.from_grid(c + a - 2 * h, h, 5, 0.0, 0.1e-3, 120)
    v = inclusion_velocity("kv", {"G0": g2, "tau": t2}, BACKGROUND, c, a, acq)[0].numpy()
    inner2, inner1, edge, outer1, outer2 = v  # lines at a - 2h, a - h, a (the outside series), a + h, a + 2h
    scale = np.abs(edge).max()
    assert np.abs(inner1 + (inner1 - inner2) - edge).max() < 1e-5 * scale  # u continuous (linear extrapolation)
    d_in = (3 * edge - 4 * inner1 + inner2) / (2 * h)
    d_out = (-3 * edge + 4 * outer1 - outer2) / (2 * h)
    dt = float(acq.t[1] - acq.t[0])

    def traction(g0: float, tau: float, d: np.ndarray) -> np.ndarray:
        return g0 * (d + tau * np.gradient(d, dt))

    t_in, t_out = traction(g2, t2, d_in), traction(BACKGROUND["G0"], BACKGROUND["tau"], d_out)
    assert np.abs(t_in - t_out).max() < 5e-3 * np.abs(t_out).max()
    # and the slope itself jumps by the contrast: the condition is not met by a smooth field
    assert np.abs(d_in - d_out).max() > 0.2 * np.abs(d_out).max()


def test_a_vanishing_disc_scatters_nothing():
    acq = Acquisition.from_grid(3e-3, 1e-3, 10, 0.0, 0.2e-3, 60)
    small = inclusion_velocity("kv", {"G0": 6000.0, "tau": 0.3e-3}, BACKGROUND, 8e-3, 0.02e-3, acq)[0]
    larger = inclusion_velocity("kv", {"G0": 6000.0, "tau": 0.3e-3}, BACKGROUND, 8e-3, 0.2e-3, acq)[0]
    ref = simulate("kv", {k: torch.tensor([v], dtype=F64) for k, v in BACKGROUND.items()}, acq)[0]
    e_small, e_larger = float((small - ref).norm() / ref.norm()), float((larger - ref).norm() / ref.norm())
    assert e_small < 2e-4
    assert 30 < e_larger / e_small < 300  # a 2D scatterer small against the wavelength scatters as its area


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"centre": 1.5e-3}, "push clear of the disc"),
        ({"radius": -1e-3}, "radius > 0"),
        ({"lines": np.array([0.5e-3, 3e-3])}, "beyond the push"),
        ({"acq": Acquisition.paper().replace(x=Acquisition.paper().x[7:], push_sigma_z=2e-3)}, "2D line push"),
    ],
)
def test_bad_input_is_refused(kw, match):
    args = {
        "centre": 8e-3,
        "radius": 2e-3,
        "lines": None,
        "acq": Acquisition.paper().replace(x=Acquisition.paper().x[7:]),
    }
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        inclusion_velocity(
            "kv", BACKGROUND, BACKGROUND, args["centre"], args["radius"], args["acq"], lines=args["lines"]
        )


def test_more_orders_change_nothing(monkeypatch):
    import tpm_torch.forward.inclusion as inc

    acq = Acquisition.from_grid(3e-3, 0.5e-3, 40, 0.0, 0.1e-3, 150)
    args = ("kv", {"G0": 1000.0, "tau": 0.8e-3}, BACKGROUND, 10e-3, 3e-3, acq)
    base = inclusion_velocity(*args)[0]
    monkeypatch.setattr(inc, "EXTRA_ORDERS", 60)
    more = inclusion_velocity(*args)[0]
    assert float((more - base).norm() / base.norm()) < 1e-10


def test_the_interior_orders_match_scipy():
    import scipy.special as sp

    from tpm_torch.forward.inclusion import _bessel_j_orders

    # backward recurrence from scipy's two top orders; near z = 0 (a line at the centre) scipy's own
    z = np.array([0.0, 1e-18, 0.05 - 0.001j, 1 - 0.05j, 10 - 0.5j, 25 - 1j, 0.3 - 0.3j, -90j])
    got = _bessel_j_orders(z, 60)
    ref = sp.jv(np.arange(61)[:, None], z[None])
    assert np.abs(got - ref).max() < 1e-12 * np.abs(ref).max()
    assert np.all(np.abs(got - ref) <= 1e-12 * np.abs(ref) + 1e-300)


def test_the_hankel_orders_match_scipy():
    import scipy.special as sp

    from tpm_torch.forward.inclusion import _hankel_orders

    # forward recurrence: stable for H(2) (its Neumann part grows with the order)
    z = np.array([0.5 - 0.01j, 1 - 0.05j, 10 - 0.5j, 33 - 2j, 0.3 - 0.3j, 5 - 40j])
    got = _hankel_orders(z, 60)
    ref = sp.hankel2(np.arange(61)[:, None], z[None])
    assert np.all(np.abs(got - ref) <= 1e-12 * np.abs(ref))  # 4e-14


def test_the_hankel_series_is_the_sum_over_the_orders():
    from tpm_torch.forward.inclusion import _hankel_orders, _hankel_series, _series

    # one order at a time gives the sum over all orders held together, the terms that overflow
    # (H_n of a small argument at a high order against a zero coefficient) left out alike
    rng = np.random.default_rng(3)
    z = np.array([[0.05 - 0.001j, 2 - 0.1j, 30 - 1j], [0.3 - 0.3j, 8 - 0.2j, 12 - 3j]])
    n_max = 200
    scale = np.arange(1.0, n_max + 2)[:, None] ** -40
    coef = (rng.normal(size=(n_max + 1, 3)) + 1j * rng.normal(size=(n_max + 1, 3))) * scale
    coef[150:] = 0
    sign = np.array([[1.0], [-1.0]])
    with np.errstate(all="ignore"):
        orders = _hankel_orders(z, n_max)
        ref = _series(coef, orders, sign)
        got = _hankel_series(coef, z, sign)
    assert not np.isfinite(orders).all()  # the overflow the masking is for
    assert np.all(np.isfinite(got))
    assert np.array_equal(got, ref)
