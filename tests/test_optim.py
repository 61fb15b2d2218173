"""Every way the batched L-BFGS and the fit's verification can end, each with its status and message."""

import inspect
import math

import numpy as np
import pytest
import torch

from tpm_torch import SWEData, add_noise, fit, landscape, simulate
from tpm_torch.fitting.refine import assess, verify
from tpm_torch.optim import STATUS, batched_lbfgs

D = torch.float64


def _quadratic(x, rows):
    return (x**2).sum(-1), 2 * x


def test_convex_problem_converges_on_the_gradient():
    res = batched_lbfgs(_quadratic, torch.tensor([[3.0, -2.0]], dtype=D), gtol=1e-9)
    assert int(res.status[0]) == 0 and bool(res.converged[0])
    assert res.messages[0] == STATUS[0]
    torch.testing.assert_close(res.x, torch.zeros(1, 2, dtype=D), atol=1e-9, rtol=0)


def test_wrong_sign_gradient_is_a_failed_line_search_not_convergence():
    def wrong(x, rows):
        return (x**2).sum(-1), -2 * x

    x0 = torch.tensor([[3.0, -2.0]], dtype=D)
    res = batched_lbfgs(wrong, x0)
    assert int(res.status[0]) == 5, res.messages
    assert not bool(res.converged[0])
    assert "line search" in res.messages[0]
    torch.testing.assert_close(res.x, x0)  # no step was accepted: every trial went uphill


def test_nan_objective_mid_run_is_reported_non_finite():
    calls = {"n": 0}

    def closure(x, rows):
        calls["n"] += 1
        f, g = _quadratic(x - 5.0, rows)
        if calls["n"] > 3:
            return torch.full_like(f, math.nan), torch.full_like(g, math.nan)
        return f, g

    res = batched_lbfgs(closure, torch.zeros(1, 2, dtype=D))
    assert int(res.status[0]) == 4 and not bool(res.converged[0])
    assert "not finite" in res.messages[0]
    assert torch.isfinite(res.fun).all()  # the last finite point is kept


def test_nan_at_the_start_is_reported_non_finite():
    res = batched_lbfgs(lambda x, r: (x.sum(-1) * math.nan, x * math.nan), torch.zeros(2, 2, dtype=D))
    assert res.status.tolist() == [4, 4] and int(res.nit.max()) == 0


def test_flat_objective_stops_at_once_with_zero_gradient():
    res = batched_lbfgs(lambda x, r: (torch.ones(x.shape[0], dtype=D), torch.zeros_like(x)), torch.ones(1, 2, dtype=D))
    assert int(res.status[0]) == 0 and int(res.nit[0]) == 0


def test_iteration_limit():
    def rosenbrock(x, rows):
        a, b = x[:, 0], x[:, 1]
        f = (1 - a) ** 2 + 100 * (b - a * a) ** 2
        g = torch.stack([-2 * (1 - a) - 400 * a * (b - a * a), 200 * (b - a * a)], -1)
        return f, g

    res = batched_lbfgs(rosenbrock, torch.tensor([[-1.2, 1.0]], dtype=D), max_iter=3)
    assert int(res.status[0]) == 2 and int(res.nit[0]) == 3 and not bool(res.converged[0])
    full = batched_lbfgs(rosenbrock, torch.tensor([[-1.2, 1.0]], dtype=D), max_iter=200, gtol=1e-8)
    assert bool(full.converged[0])
    torch.testing.assert_close(full.x, torch.ones(1, 2, dtype=D), atol=1e-5, rtol=0)


def test_documented_options_exist():
    params = set(inspect.signature(batched_lbfgs).parameters)
    doc = batched_lbfgs.__doc__ + " ".join(STATUS.values())
    for word in ("gtol", "ftol", "max_iter", "max_ls", "max_step", "history"):
        assert word in params and word in doc
    assert "ftol_ls" not in doc


class _FlatObjective:
    """Stand-in for the fit's Objective whose loss is the same everywhere."""

    def __init__(self, n, value=0.25):
        from tpm_torch.rheology import get_model

        self.model = get_model("kv")
        self.bounds = self.model.bounds()
        self.n, self.value = n, value

    def expanded(self, copies):
        return _FlatObjective(self.n * copies, self.value)

    def loss(self, u, rows):
        return torch.full((rows.numel(),), self.value, dtype=D)


def test_verification_flags_a_flat_objective_and_assess_refuses_it():
    obj = _FlatObjective(2)
    u = torch.zeros(2, 2, dtype=D)
    ver = verify(obj, u, torch.full((2,), 0.25, dtype=D))
    assert ver.flat.all() and not ver.passed.any() and ver.moves.sum() == 0
    ok, word, msg = assess(**_end(1, passed=False, flat=True, fun=0.5))
    assert (ok, word) == (False, "flat") and "flat" in msg


def _end(lbfgs_status, **kw):
    """An end point's checks: verified, finite, inside the bounds, unless told otherwise."""
    base = dict(max_iter=60, passed=True, flat=False, finite=True, fun=0.01, on_bound=[], moves=0, step=0.01)
    return dict(base, lbfgs_status=lbfgs_status, **kw)


@pytest.mark.parametrize(
    "end, word",
    [
        (_end(1), "converged"),
        (_end(5, moves=1), "converged"),  # stalled at a kink, verified
        (_end(5, passed=False, moves=4), "not_verified"),  # stalled off a minimum
        (_end(2), "max_iter"),
        (_end(4, passed=False, finite=False), "non_finite"),
        (_end(1, fun=math.nan), "non_finite"),
        (_end(1, finite=False), "non_finite"),
        (_end(0, on_bound=["G0"]), "on_bound"),
    ],
)
def test_assess_every_outcome(end, word):
    verdict = assess(**end)
    assert verdict.status == word and verdict.success == (word == "converged"), verdict.message
    with pytest.raises(TypeError):
        assess(*end.values())  # keyword-only: nine flags by position were unreadable


@pytest.fixture(scope="module")
def kv_data(paper_acq):
    v = simulate("kv", {"G0": torch.tensor([2000.0], dtype=D), "tau": torch.tensor([5e-4], dtype=D)}, paper_acq)[0]
    return SWEData(v.numpy(), paper_acq.x_array(), paper_acq.t_array())


def test_fit_success_is_a_verified_minimum(kv_data):
    r = fit(kv_data, "kv", init="grid", uncertainty="none")
    assert r.success and r.status == "converged" and r.verification["passed"]
    assert r.verification["lowest_neighbour"] >= r.fun
    assert r.verification["neighbours"] == 4


def test_verification_repeats_with_landscape(paper_acq):
    """The compass check of a noisy fit, repeated independently on a landscape grid at +-1 %."""
    v = simulate("kv", {"G0": torch.tensor([3000.0], dtype=D), "tau": torch.tensor([4e-4], dtype=D)}, paper_acq)
    v = add_noise(v, 0.30, 0.007, generator=torch.Generator().manual_seed(5))[0]
    d = SWEData(v.numpy(), paper_acq.x_array(), paper_acq.t_array())
    r = fit(d, "kv", init="grid", uncertainty="none")
    assert r.success and 1e-3 < r.fun < 0.1
    s = np.exp([-0.01, 0.0, 0.01])
    grid = {"G0": r.params["G0"] * s, "tau": r.params["tau"] * s}
    land = landscape(d, "kv", grid, r.f_range, r.k_range, max_wave_speed=r.verification["max_wave_speed"])
    obj = land["objective"]
    assert obj[1, 1] == pytest.approx(r.fun, rel=1e-9)
    axis = np.array([obj[0, 1], obj[2, 1], obj[1, 0], obj[1, 2]])
    assert axis.min() == pytest.approx(r.verification["lowest_neighbour"], rel=1e-9)
    assert (axis > r.fun).all()


@pytest.mark.filterwarnings("ignore:poor fit")
def test_fit_iteration_limit_is_not_success(kv_data):
    r = fit(kv_data, "kv", init={"G0": 900.0, "tau": 2e-3}, max_iter=1, polish=False, uncertainty="none")
    assert not r.success and r.status == "max_iter" and "max_iter=1" in r.message


def test_fit_on_a_bound_is_not_success(kv_data):
    r = fit(kv_data, "kv", init="grid", bounds={"G0": (2500.0, 4000.0)}, uncertainty="none")
    assert not r.success and r.status == "on_bound" and r.on_bound == ["G0"]


def test_fit_of_pure_noise_says_how_poor_it_is(paper_acq):
    rng = np.random.default_rng(3)
    d = SWEData(rng.standard_normal((paper_acq.nx, paper_acq.nt)), paper_acq.x_array(), paper_acq.t_array())
    with pytest.warns(UserWarning, match="poor fit"):
        r = fit(d, "kv", init="grid", uncertainty="none")
    q = r.quality
    assert q["poor"] and q["objective"] > 0.3 and max(q["jumps"].values()) > 0.2 and q["outward_fraction"] < 0.6
    assert "poor match" in r.message and len(q["notes"]) == 3
    assert r.to_dict()["quality"]["poor"] is True


# ------------------------------------------------------- standard problems (More, Garbow, Hillstrom)


def _autograd(fn):
    def closure(x, rows):
        x = x.detach().requires_grad_(True)
        f = fn(x)
        (g,) = torch.autograd.grad(f.sum(), x)
        return f.detach(), g

    return closure


def _rosenbrock(x):
    return 100 * (x[:, 1] - x[:, 0] ** 2) ** 2 + (1 - x[:, 0]) ** 2


def _wood(x):
    a, b, c, d = x.unbind(-1)
    return (
        100 * (b - a**2) ** 2
        + (1 - a) ** 2
        + 90 * (d - c**2) ** 2
        + (1 - c) ** 2
        + 10.1 * ((b - 1) ** 2 + (d - 1) ** 2)
        + 19.8 * (b - 1) * (d - 1)
    )


def _beale(x):
    a, b = x.unbind(-1)
    return (1.5 - a + a * b) ** 2 + (2.25 - a + a * b**2) ** 2 + (2.625 - a + a * b**3) ** 2


def _ill_quadratic(cond):
    scales = torch.logspace(0, math.log10(cond), 6, dtype=D)
    return lambda x: 0.5 * (scales * (x - 1) ** 2).sum(-1)


CASES = [
    ("rosenbrock", _rosenbrock, [-1.2, 1.0], [1.0, 1.0]),
    ("rosenbrock + 1e8", lambda x: _rosenbrock(x) + 1e8, [-1.2, 1.0], [1.0, 1.0]),
    ("wood", _wood, [-3.0, -1.0, -3.0, -1.0], [1.0] * 4),
    ("beale", _beale, [1.0, 1.0], [3.0, 0.5]),
    ("quadratic, condition 1e6", _ill_quadratic(1e6), [0.0] * 6, [1.0] * 6),
    ("quadratic, condition 1e8", _ill_quadratic(1e8), [0.0] * 6, [1.0] * 6),
]


@pytest.mark.parametrize("line_search", ["armijo", "wolfe"])
@pytest.mark.parametrize("name,fn,x0,xstar", CASES, ids=[c[0] for c in CASES])
def test_standard_problems_end_converged_at_the_minimiser(name, fn, x0, xstar, line_search):
    """Each run says converged only at the minimiser: not at Wood's saddle (f 7.88, one negative
    Hessian eigenvalue), not after a few iterations of an offset objective, and a run that reaches
    the minimiser is not called a failed line search."""
    res = batched_lbfgs(_autograd(fn), torch.tensor([x0], dtype=D), max_iter=2000, line_search=line_search)
    assert bool(res.converged[0]), res.messages[0]
    torch.testing.assert_close(res.x[0], torch.tensor(xstar, dtype=D), atol=1e-4, rtol=0)


def test_armijo_evaluates_no_point_twice():
    seen = []

    def closure(x, rows):
        seen.extend(tuple(r) for r in x.tolist())
        return _autograd(_rosenbrock)(x, rows)

    res = batched_lbfgs(closure, torch.tensor([[-1.2, 1.0]], dtype=D), max_iter=500)
    assert bool(res.converged[0])
    assert len(seen) == len(set(seen)) == int(res.nfev[0])


def test_a_step_cut_by_max_step_is_extended():
    # the minimiser is 40 away; the first trial of every search is cut to 0.5
    shift = lambda x: ((x - 40.0) ** 2).sum(-1)  # noqa: E731
    res = batched_lbfgs(
        _autograd(shift), torch.zeros(1, 2, dtype=D), max_step=0.5, h0=0.5 * torch.eye(2, dtype=D)[None]
    )
    assert bool(res.converged[0])
    torch.testing.assert_close(res.x[0], torch.full((2,), 40.0, dtype=D))
    assert int(res.nit[0]) <= 3  # without the extension: 80 steps of 0.5


def test_step_floor_options_are_checked():
    with pytest.raises(ValueError, match="xtol"):
        batched_lbfgs(_quadratic, torch.ones(1, 2, dtype=D), xtol=-1.0)
    with pytest.raises(ValueError, match="ftol_iters"):
        batched_lbfgs(_quadratic, torch.ones(1, 2, dtype=D), ftol_iters=0)
