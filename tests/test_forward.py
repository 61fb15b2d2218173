import math
import warnings

import numpy as np
import pytest
import torch
from conftest import kv

from tpm_torch import Acquisition, Simulator, objective, simulate, twin_peaks
from tpm_torch.forward import (
    endpoint_correction,
    get_simulator,
    kv_impulse_response,
    kv_moments,
    push_integrals,
    radial_kernel,
    wavenumber_grid,
)

F_RANGE, K_RANGE = (100.0, 500.0), (500.0, 1500.0)


def _peaks(v, acq):
    return twin_peaks(v, acq, F_RANGE, K_RANGE)


@pytest.mark.parametrize("tau", [0.0, 1e-4, 5e-4, 1e-3])
def test_time_and_frequency_routes_agree(paper_acq, tau):
    """Closed-form modal response vs the plain Fourier route (no closed-form reference inside)."""
    p = kv(2000.0, tau)
    vt = Simulator(paper_acq, "kv", 2, "time", torch.float64)(p)
    vf = Simulator(paper_acq, "kv", 2, "frequency", torch.float64, frequency_reference=False)(p)
    obj = objective(_peaks(vt, paper_acq), _peaks(vf, paper_acq)).item()
    assert obj <= 0.005, f"peak objective between routes {obj:.2e} > 0.005"
    rel = ((vt - vf).norm() / vt.norm()).item()
    assert rel < 0.03, f"relative L2 difference {rel:.3g}"


def test_frequency_route_reference_matches_plain_route_for_springpot(paper_acq):
    p = {
        "G0": torch.tensor([2000.0], dtype=torch.float64),
        "alpha": torch.tensor([0.4], dtype=torch.float64),
    }
    v_ref = Simulator(paper_acq, "springpot", 2, "frequency", torch.float64)(p)
    v_plain = Simulator(paper_acq, "springpot", 2, "frequency", torch.float64, frequency_reference=False)(p)
    obj = objective(_peaks(v_ref, paper_acq), _peaks(v_plain, paper_acq)).item()
    assert obj < 0.005, obj
    rel = ((v_ref - v_plain).norm() / v_ref.norm()).item()
    assert rel < 0.02, rel


def _brute_force_2d(acq, G0, tau, t_idx, box=0.064, n=512):
    """Independent route: periodic 2-D FFT over (kx, ky) of the Gaussian push and KV oscillators."""
    h = box / n
    k1 = 2 * np.pi * np.fft.fftfreq(n, d=h)
    kx, ky = np.meshgrid(k1, k1, indexing="ij")
    k = np.sqrt(kx**2 + ky**2)
    s = acq.push_sigma
    force = 2 * np.pi * s**2 * np.exp(-0.5 * (k * s) ** 2)
    c2, rho, T = G0 / acq.density, acq.density, acq.push_duration
    wn = np.sqrt(c2) * k
    a = 0.5 * c2 * k**2 * tau
    lam = -a[..., None] + np.sqrt((a**2 - wn**2)[..., None] + 0j) * np.array([1, -1])

    def g(t):
        if t <= 0:
            return np.zeros_like(k)
        e = np.exp(lam * t)
        with np.errstate(invalid="ignore", divide="ignore"):
            out = (e[..., 0] - e[..., 1]) / (lam[..., 0] - lam[..., 1])
        out = np.where(np.abs(lam[..., 0] - lam[..., 1]) < 1e-9 * (wn + 1), t * np.exp(-a * t), out)
        out[0, 0] = t
        return out.real

    xs = np.round(acq.x_array() / h).astype(int)
    res = []
    for i in t_idx:
        t = acq.t0 + i * acq.dt
        modal = g(t) - (g(t - T) if t > T else 0.0)
        field = np.fft.ifft2(force / rho * modal).real / h**2
        res.append(field[xs, 0])
    return np.stack(res, -1)


@pytest.mark.parametrize("tau", [0.0, 3e-4])
def test_matches_brute_force_2d_fft(paper_acq, tau):
    acq = paper_acq.replace(x=paper_acq.x[:80])  # x <= 20 mm keeps the periodic box small
    t_idx = [2, 4, 6, 10, 20, 40, 70]
    ref = _brute_force_2d(acq, 2000.0, tau, t_idx)
    v = simulate("kv", kv(2000.0, tau), acq)[0].numpy()[:, t_idx]
    rel = np.linalg.norm(v - ref) / np.linalg.norm(ref)
    # 1.8e-5 and 1.6e-6; 2.8e-4 and 4.7e-4 without the 2D endpoint correction
    assert rel < 4e-5, f"relative difference to the brute-force 2-D FFT: {rel:.3g}"


def test_quadrature_converged(paper_acq):
    p = kv(2000.0, 1e-4)
    sim = Simulator(paper_acq, "kv", 2, "time", torch.float64)
    v1 = sim(p)
    q2 = wavenumber_grid(paper_acq, 2, refine=2.0)
    sim.set_quadrature(q2)
    v2 = sim(p)
    rel = ((v1 - v2).norm() / v2.norm()).item()
    assert rel < 1e-5, rel  # 2.4e-6; 8.2e-4 without the endpoint correction, 6.1e-5 with its first term


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize("model, params", [("kv", {"tau": 6.9e-4}), ("springpot", {"alpha": 0.3})])
def test_2d_quadrature_endpoint_correction(model, params):
    """A long window (22 ms) and a 2.5 m/s medium: the 2D midpoint rule's endpoint error, which
    grows with t, is what the correction's series removes. Against a quadrature 16x finer (dkappa
    34.5 -> 2.2 rad/m) v agrees to 2.1e-7 / 3.0e-7 with the series, 1.1e-3 / 3.4e-4 with its first
    term alone, 6.7e-3 / 4.4e-3 without a correction."""
    acq = Acquisition.from_grid(2.21e-3, 0.154e-3, 94, 0.0, 0.108e-3, 204, push_sigma=0.93e-3, push_duration=464e-6)
    p = {
        "G0": torch.tensor([6316.0], dtype=torch.float64),
        **{k: torch.tensor([v], dtype=torch.float64) for k, v in params.items()},
    }
    ref = simulate(model, p, acq.replace(max_wave_speed=96.0))
    sim = Simulator(acq, model, 2, dtype=torch.float64)
    v = sim(p)
    corr = sim.endpoint_correction(p)
    first = endpoint_correction(acq, sim.quadrature, sim.endpoint_moments(p)[:, :1])
    assert _rel(v, ref) < 2e-6
    assert _rel(v - corr + first, ref) > 2e-4
    assert _rel(v - corr, ref) > 2e-3


_VISCOUS = [
    ("kv", {"tau": 8.4e-4}, 2e-4),
    ("springpot", {"alpha": 0.6}, 5e-6),
    ("maxwell", {"tau": 3e-3}, 5e-6),
    ("zener", {"Ginf": 8000.0, "beta": 1000.0}, 5e-6),
    ("fkv", {"tau": 3e-4, "alpha": 0.5}, 5e-5),
]


@pytest.mark.parametrize("model, params, bound", _VISCOUS)
def test_endpoint_series_for_every_model(model, params, bound):
    """A stiff, viscous medium (G0 15.8 kPa) on a short aperture and a 9 ms window at the fit's wave
    speed limit of 7.2 m/s: v against a quadrature with max_wave_speed 60 agrees to 7.8e-5 (KV),
    6.7e-7 (spring-pot), 8.1e-7 (Maxwell), 7.3e-7 (Zener), 9.8e-6 (fractional KV); with the
    series' first term alone 0.4 - 4.4e-3."""
    acq = Acquisition.from_grid(0.78e-3, 0.314e-3, 41, 0.0, 0.1279e-3, 73, push_sigma=0.633e-3, push_duration=244e-6)
    p = {k: torch.tensor([v], dtype=torch.float64) for k, v in {"G0": 15800.0, **params}.items()}
    ref = simulate(model, p, acq.replace(max_wave_speed=60.0))
    sim = Simulator(acq.replace(max_wave_speed=7.2), model, 2, dtype=torch.float64)
    v = sim(p)
    first = endpoint_correction(sim.acquisition, sim.quadrature, sim.endpoint_moments(p)[:, :1])
    assert _rel(v, ref) < bound
    assert _rel(v - sim.endpoint_correction(p) + first, ref) > 3e-4


def test_endpoint_series_stops_at_its_smallest_term():
    """For a strongly viscous medium (KV, tau 10 ms) the series is asymptotic: its second term is 0.81
    of the first and the later ones grow. Kept while each falls below 0.8 of the one before (here the
    first alone), v is within 2.8e-2 of a quadrature with max_wave_speed 60; without a correction
    6.5e-2, with all six terms 1.3."""
    from tpm_torch.forward import endpoint_series

    acq = Acquisition.from_grid(0.78e-3, 0.314e-3, 41, 0.0, 0.1279e-3, 73, push_sigma=0.633e-3, push_duration=244e-6)
    p = kv(15800.0, 1e-2)
    ref = simulate("kv", p, acq.replace(max_wave_speed=60.0))
    sim = Simulator(acq.replace(max_wave_speed=7.2), "kv", 2, dtype=torch.float64)
    v = sim(p)
    moments = sim.endpoint_moments(p)
    plain = v - sim.endpoint_correction(p)
    series = torch.tensor(endpoint_series(sim.acquisition, sim.quadrature))
    every = -torch.einsum("kcx,bct->bxt", series, moments)
    assert _rel(v, ref) < 3e-2
    assert _rel(plain, ref) > 5e-2
    assert _rel(plain + every, ref) > 0.5


@pytest.mark.parametrize("model, params, bound", _VISCOUS)
def test_modal_moments_are_the_taylor_coefficients_of_the_modal_velocity(model, params, bound):
    """The moments m_2, m_4 (closed form for KV, a Fourier series for the others) against the
    coefficients of a polynomial in kappa^2 through the modal route's m(kappa, t) at kappa = 3, 6,
    9 rad/m: within 7.2e-5 and 5.3e-3 (spring-pot, the largest)."""
    acq = Acquisition.from_grid(0.78e-3, 0.314e-3, 41, 0.0, 0.1279e-3, 73, push_sigma=0.633e-3, push_duration=244e-6)
    p = {k: torch.tensor([v], dtype=torch.float64) for k, v in {"G0": 15800.0, **params}.items()}
    sim = Simulator(acq, model, 2, method="frequency", dtype=torch.float64)
    mom = sim.endpoint_moments(p)[0]
    ks = torch.tensor([3.0, 6.0, 9.0], dtype=torch.float64)
    sim.kappa = ks
    m = sim.modal_velocity(p)[0].T  # [3, nt]
    coef = torch.linalg.solve(torch.stack([ks**2, ks**4, ks**6], 1), m - mom[0])
    assert _rel(coef[0], mom[1]) < 2e-4
    assert _rel(coef[1], mom[2]) < 1.5e-2


def test_kv_moments_from_their_series():
    """kv_moments against m_2c = (-c2)^c (1 + tau d/dt)^c R_2c: the c-fold convolution written out
    for c = 1 (c2 (R_2 + tau R_1)) and the push integrals against a cumulative trapezoid of the ramp."""
    t = np.linspace(-1e-3, 20e-3, 2101)
    T = 4e-4
    r = push_integrals(t, T, 4)
    ramp = np.clip(t, 0.0, T)
    one = np.concatenate([[0.0], np.cumsum(0.5 * (ramp[1:] + ramp[:-1]) * np.diff(t))])
    assert np.abs(r[0] - ramp).max() == 0.0
    assert np.abs(r[1] - one).max() < 1e-6 * np.abs(one).max()
    c2, tau = torch.tensor([4.0, 9.0], dtype=torch.float64), torch.tensor([1e-4, 5e-4], dtype=torch.float64)
    mom = kv_moments(c2, tau, torch.tensor(r), 2)
    expected = -c2[:, None] * (torch.tensor(r[2]) + tau[:, None] * torch.tensor(r[1]))
    assert torch.allclose(mom[:, 1], expected, rtol=1e-13, atol=0.0)


def test_3d_tends_to_2d(paper_acq):
    p = kv(2000.0, 3e-4)
    v2 = simulate("kv", p, paper_acq, dims=2)
    rels = []
    for sz in (2e-3, 10e-3, 100e-3):
        v3 = simulate("kv", p, paper_acq.replace(push_sigma_z=sz), dims=3)
        rels.append(((v3 - v2).norm() / v2.norm()).item())
    assert rels[0] > rels[1] > rels[2], rels
    assert rels[2] < 0.01, rels
    assert rels[0] > 0.1, rels  # a short push is really different


def test_elastic_f_of_k_follows_wave_speed(paper_acq):
    G0 = 4000.0
    v = simulate("kv", kv(G0, 0.0), paper_acq)
    pk = _peaks(v, paper_acq)
    expected = math.sqrt(G0 / 1000.0) * pk.k / (2 * math.pi)
    rel = ((pk.f_of_k[0] - expected) / expected).abs().max().item()
    assert rel < 0.04, f"max relative deviation of f(k) from c k / 2 pi: {rel:.3g}"
    # and k(f) tends to 2 pi f / c likewise
    k_exp = 2 * math.pi * pk.f / math.sqrt(G0 / 1000.0)
    relk = ((pk.k_of_f[0] - k_exp) / k_exp).abs().mean().item()
    assert relk < 0.04, relk


def test_viscosity_separates_peaks(paper_acq):
    """k(f) moves below the elastic line as tau grows (paper eq. 12); f(k) barely moves (eq. 11)."""
    pks = [_peaks(simulate("kv", kv(2000.0, tau), paper_acq), paper_acq) for tau in (0.0, 5e-4, 1e-3)]
    k_mean = [p.k_of_f.mean().item() for p in pks]
    assert k_mean[0] > k_mean[1] > k_mean[2]


def test_gradients_match_finite_differences(paper_acq):
    acq = paper_acq
    meas = _peaks(simulate("kv", kv(2100.0, 4.5e-4), acq), acq)
    theta = torch.tensor([math.log(2000.0), math.log(5e-4)], dtype=torch.float64, requires_grad=True)

    def f(th):
        v = simulate("kv", {"G0": th[:1].exp(), "tau": th[1:].exp()}, acq)
        return objective(meas, _peaks(v, acq), squared=True)[0]

    (g,) = torch.autograd.grad(f(theta), theta)
    h = 1e-4
    fd = []
    for i in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[i] = h
        fd.append(((f(theta.detach() + e) - f(theta.detach() - e)) / (2 * h)).item())
    np.testing.assert_allclose(g.numpy(), fd, rtol=2e-2)


def test_velocity_gradient_matches_finite_differences(paper_acq):
    g0 = torch.tensor([2000.0], dtype=torch.float64, requires_grad=True)
    tau = torch.tensor([3e-4], dtype=torch.float64, requires_grad=True)
    w = torch.randn(
        1,
        paper_acq.nx,
        paper_acq.nt,
        generator=torch.Generator().manual_seed(0),
        dtype=torch.float64,
    )
    val = (simulate("kv", {"G0": g0, "tau": tau}, paper_acq) * w).sum()
    dg, dtau = torch.autograd.grad(val, (g0, tau))
    for var, grad, h in ((0, dg, 1e-2), (1, dtau, 1e-9)):
        p_hi = [2000.0, 3e-4]
        p_lo = [2000.0, 3e-4]
        p_hi[var] += h
        p_lo[var] -= h
        f_hi = (simulate("kv", kv(*p_hi), paper_acq) * w).sum()
        f_lo = (simulate("kv", kv(*p_lo), paper_acq) * w).sum()
        fd = ((f_hi - f_lo) / (2 * h)).item()
        assert grad.item() == pytest.approx(fd, rel=1e-4)


def test_batch_equals_loop(paper_acq):
    G0 = torch.tensor([800.0, 2000.0, 9000.0], dtype=torch.float64)
    tau = torch.tensor([0.0, 5e-4, 2e-3], dtype=torch.float64)
    vb = simulate("kv", {"G0": G0, "tau": tau}, paper_acq)
    for i in range(3):
        vi = simulate("kv", kv(G0[i], tau[i]), paper_acq)
        torch.testing.assert_close(vb[i : i + 1], vi, rtol=1e-12, atol=1e-20)
    sp = {
        "G0": torch.tensor([1500.0, 3000.0], dtype=torch.float64),
        "alpha": torch.tensor([0.2, 0.6], dtype=torch.float64),
    }
    vb = simulate("springpot", sp, paper_acq)
    v1 = simulate("springpot", {k: v[1:] for k, v in sp.items()}, paper_acq)
    torch.testing.assert_close(vb[1:], v1, rtol=1e-10, atol=1e-20)


@pytest.mark.parametrize(
    "model, params",
    [("kv", {"G0": 2000.0, "tau": 5e-4}), ("springpot", {"G0": 2000.0, "alpha": 0.4})],
)
def test_float32_agrees_with_float64(paper_acq, model, params):
    p64 = {k: torch.tensor([v], dtype=torch.float64) for k, v in params.items()}
    p32 = {k: torch.tensor([v], dtype=torch.float32) for k, v in params.items()}
    v64 = simulate(model, p64, paper_acq)
    v32 = simulate(model, p32, paper_acq)
    assert v32.dtype == torch.float32
    rel = ((v32.double() - v64).norm() / v64.norm()).item()
    assert rel < 1e-4, rel
    obj = objective(_peaks(v64, paper_acq), _peaks(v32.double(), paper_acq)).item()
    assert obj < 1e-4, obj


def test_finite_over_parameter_ranges(paper_acq):
    G0 = torch.logspace(2, 5, 7, dtype=torch.float32)
    tau = torch.tensor([0.0, 1e-5, 1e-4, 1e-3, 5e-3], dtype=torch.float32)
    gg, tt = torch.meshgrid(G0, tau, indexing="ij")
    acq = paper_acq.replace(max_wave_speed=10.0)
    gp = gg.reshape(-1).clone().requires_grad_(True)
    v = simulate("kv", {"G0": gp, "tau": tt.reshape(-1)}, acq)
    assert torch.isfinite(v).all()
    (g,) = torch.autograd.grad(v.square().sum(), gp)
    assert torch.isfinite(g).all()
    alpha = torch.linspace(0.05, 0.95, 7, dtype=torch.float64)
    v = simulate("springpot", {"G0": torch.full((7,), 2000.0, dtype=torch.float64), "alpha": alpha}, acq)
    assert torch.isfinite(v).all()
    pk = _peaks(v, acq)
    assert torch.isfinite(pk.f_of_k).all() and torch.isfinite(pk.k_of_f).all()


def test_modal_response_limits():
    kappa = torch.tensor([10.0, 500.0, 2000.0], dtype=torch.float64)
    t = torch.linspace(0, 0.01, 50, dtype=torch.float64)
    c2 = torch.tensor([4.0], dtype=torch.float64)
    # elastic: sin(c k t) / (c k)
    g = kv_impulse_response(kappa, c2, torch.tensor([0.0], dtype=torch.float64), t)[0]
    ref = torch.sin(2.0 * kappa[None] * t[:, None]) / (2.0 * kappa[None])
    torch.testing.assert_close(g, ref)
    # critical damping of the middle mode: c k tau / 2 = 1 -> t exp(-c k t)
    tau_c = torch.tensor([2.0 / (2.0 * 500.0)], dtype=torch.float64)
    g = kv_impulse_response(kappa, c2, tau_c, t)[0, :, 1]
    torch.testing.assert_close(g, t * torch.exp(-1000.0 * t))
    # strongly overdamped: finite, positive, and matches the two-exponential form
    g = kv_impulse_response(kappa, c2, torch.tensor([1.0], dtype=torch.float64), t)[0, :, 2]
    wn2, a = 4.0 * 2000.0**2, 0.5 * 4.0 * 2000.0**2
    s = math.sqrt(a * a - wn2)
    ref = (torch.exp(-(a - s) * t) - torch.exp(-(a + s) * t)) / (2 * s)
    torch.testing.assert_close(g, ref, rtol=1e-6, atol=1e-30)


def test_buffers_and_device_moves(paper_acq):
    sim = Simulator(paper_acq, "kv", 2, "time", torch.float32)
    names = set(dict(sim.named_buffers()))
    assert {"kappa", "kernel_t"} <= names
    sim.twin_peaks(kv(2000.0, 5e-4, torch.float32), (100, 500), (500, 1500))  # caches float32 operators
    sim64 = sim.double()
    v = sim64(kv(2000.0, 5e-4))
    assert v.dtype == torch.float64
    pk = sim64.twin_peaks(kv(2000.0, 5e-4), (100, 500), (500, 1500))
    assert pk.f_of_k.dtype == torch.float64


@pytest.mark.parametrize(
    "model,params", [("kv", {"G0": 2000.0, "tau": 5e-4}), ("springpot", {"G0": 2000.0, "alpha": 0.3})]
)
def test_a_float32_simulator_moved_to_float64_equals_a_native_one(paper_acq, model, params):
    native = Simulator(paper_acq, model, 2, "frequency", torch.float64)
    moved = Simulator(paper_acq, model, 2, "frequency", torch.float32).double()
    for name, buf in native.named_buffers():
        assert dict(moved.named_buffers())[name].dtype == buf.dtype, name  # the complex buffers too
    p = {n: torch.tensor([v], dtype=torch.float64) for n, v in params.items()}
    ref = native(p)
    # the plan is rebuilt in float64, not upcast from float32 (4.6e-6 for the spring-pot before)
    assert float((moved(p) - ref).norm() / ref.norm()) < 1e-12
    back = moved.float()
    assert back.push_integrals.dtype == torch.float64 and back.omega_c.dtype == torch.complex64


def test_a_cached_simulator_is_not_changed_by_one_caller(paper_acq):
    shared = get_simulator(paper_acq, "kv", 2, "auto", torch.float32)
    mine = shared.double()
    assert mine is not shared and mine.kernel_t.dtype == torch.float64
    assert shared.kernel_t.dtype == torch.float32
    v = simulate("kv", kv(2000.0, 5e-4, torch.float32), paper_acq)
    assert v.dtype == torch.float32  # before: float64 once a caller had moved the shared simulator
    with pytest.raises(ValueError, match="shared"):
        shared.set_quadrature(wavenumber_grid(paper_acq, 2, refine=2.0))


def test_unaligned_push_and_late_window():
    """A window that starts after the push, with a push not a multiple of dt."""
    acq = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40, push_duration=0.41e-3)
    ref = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3 - 0.24e-3 * 2, 0.24e-3, 42, push_duration=0.41e-3)
    p = kv(2000.0, 5e-4)
    v = simulate("kv", p, acq)
    v_ref = simulate("kv", p, ref)[..., 2:]
    torch.testing.assert_close(v, v_ref, rtol=1e-9, atol=1e-18)
    vf = Simulator(acq, "kv", 2, "frequency", torch.float64, frequency_reference=False)(p)
    assert ((vf - v).norm() / v.norm()).item() < 0.03


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda a: simulate("kv", {"G0": 2000.0}, a), "missing"),
        (lambda a: simulate("nope", {"G0": 2000.0}, a), "unknown rheology model"),
        (lambda a: simulate("kv", {"G0": -5.0, "tau": 1e-4}, a), "G0"),
        (lambda a: simulate("kv", {"G0": float("nan"), "tau": 1e-4}, a), "NaN"),
        (lambda a: simulate("kv", {"G0": [1.0, 2.0], "tau": [1e-4, 1e-4, 1e-4]}, a), "batch sizes"),
        (lambda a: simulate("kv", {"G0": 2000.0, "tau": 1e-4}, a, dims=3), "push_sigma_z"),
        (lambda a: simulate("kv", {"G0": 2000.0, "tau": 1e-4}, a, dims=4), "dims"),
        (
            lambda a: simulate("springpot", {"G0": 2000.0, "alpha": 0.3}, a, method="time"),
            "Kelvin-Voigt only",
        ),
        (lambda a: simulate("springpot", {"G0": 2000.0, "alpha": 1.3}, a), "alpha"),
        (lambda a: simulate("kv", {"G0": 2000.0, "tau": 1e-4}, "grid"), "Acquisition"),
    ],
)
def test_bad_simulation_input(paper_acq, call, match):
    with pytest.raises((ValueError, TypeError), match=match):
        call(paper_acq)


def test_speed_warning(paper_acq):
    with pytest.warns(UserWarning, match="max_wave_speed"):
        simulate("kv", kv(80e3, 1e-4), paper_acq)


@pytest.mark.parametrize("window", ["paper", "delayed"])
def test_frequency_route_period_converged(paper_acq, window, monkeypatch):
    """The frequency route's period (2.5 t_end, wrap-around damped to 1e-4) against 6 t_end with
    1e-8: random samples of every non-Kelvin-Voigt model, peaks within 2e-8 in eq. 23 terms (largest
    1.2e-8, one spring-pot line) and v within 5e-4 of max |v| (a period of 2 t_end gives 6.6e-3)."""
    from tpm_torch.forward import frequency

    acq = paper_acq
    if window == "delayed":
        acq = Acquisition(x=paper_acq.x, t=tuple(0.5e-3 + 1e-4 * np.arange(250)), push_duration=300e-6)
    rng = np.random.default_rng(3)
    n = 16
    draws = {
        "springpot": {"G0": np.exp(rng.uniform(np.log(200), np.log(3e4), n)), "alpha": rng.uniform(0.0, 0.95, n)},
        "maxwell": {"G0": np.exp(rng.uniform(np.log(300), np.log(2e4), n)), "tau": np.exp(rng.uniform(-10, -2.3, n))},
        "fkv": {
            "G0": np.exp(rng.uniform(np.log(300), np.log(2e4), n)),
            "tau": np.exp(rng.uniform(-14, -6, n)),
            "alpha": rng.uniform(0.05, 0.95, n),
        },
        "zener": {
            "G0": np.exp(rng.uniform(np.log(1e3), np.log(2e4), n)),
            "Ginf": np.exp(rng.uniform(np.log(300), np.log(900), n)),
            "beta": np.exp(rng.uniform(4, 10, n)),
        },
    }

    def run(model, p):
        sim = Simulator(acq, model, 2, "frequency", torch.float64)
        return sim.twin_peaks(p, F_RANGE, K_RANGE), sim(p)

    for model, values in draws.items():
        p = {k: torch.tensor(v, dtype=torch.float64) for k, v in values.items()}
        pk, v = run(model, p)
        with monkeypatch.context() as m:
            m.setattr(frequency, "REFERENCE_PERIOD", (6.0, 1e8))
            pk_long, v_long = run(model, p)
        e23 = objective(pk_long, pk, squared=True)
        dv = (v - v_long).abs().amax((-2, -1)) / v_long.abs().amax((-2, -1))
        assert e23.max() < 2e-8, (model, e23.max())
        assert dv.max() < 5e-4, (model, dv.max())


@pytest.mark.parametrize(
    "model, params",
    [
        ("springpot", {"G0": 2000.0, "alpha": 0.9}),
        ("zener", {"G0": 3000.0, "Ginf": 2000.0, "beta": 500.0}),
        ("fkv", {"G0": 2000.0, "tau": 5e-4, "alpha": 0.6}),
        ("maxwell", {"G0": 2000.0, "tau": 2e-3}),
    ],
)
def test_frequency_route_time_step_converged(paper_acq, model, params):
    p = {k: torch.tensor([v], dtype=torch.float64) for k, v in params.items()}
    v1 = Simulator(paper_acq, model, 2, "frequency", torch.float64)(p)
    v4 = Simulator(paper_acq, model, 2, "frequency", torch.float64, frequency_oversample=4)(p)
    rel = ((v1 - v4).norm() / v4.norm()).item()
    assert rel < 2e-3, rel


def test_fkv_with_alpha_one_is_kelvin_voigt(paper_acq):
    v_fkv = simulate(
        "fkv",
        {
            "G0": torch.tensor([2000.0], dtype=torch.float64),
            "tau": torch.tensor([5e-4], dtype=torch.float64),
            "alpha": torch.tensor([1.0], dtype=torch.float64),
        },
        paper_acq,
    )
    v_kv = simulate("kv", kv(2000.0, 5e-4), paper_acq)
    assert ((v_fkv - v_kv).norm() / v_kv.norm()).item() < 1e-6


def test_cached_kernels_survive_inference_mode(paper_acq):
    acq = paper_acq.replace(push_sigma=0.31e-3)  # a fresh cache entry
    with torch.inference_mode():
        twin_peaks(simulate("kv", kv(2000.0, 5e-4), acq), acq, F_RANGE, K_RANGE)
    g0 = torch.tensor([2000.0], dtype=torch.float64, requires_grad=True)
    pk = twin_peaks(
        simulate("kv", {"G0": g0, "tau": torch.tensor([5e-4], dtype=torch.float64)}, acq), acq, F_RANGE, K_RANGE
    )
    pk.f_of_k.sum().backward()
    assert torch.isfinite(g0.grad).all()


@pytest.mark.gpu
def test_cuda_matches_cpu(paper_acq):
    p = kv(2000.0, 5e-4)
    v_cpu = simulate("kv", p, paper_acq)
    p_gpu = {k: v.cuda() for k, v in p.items()}
    v_gpu = simulate("kv", p_gpu, paper_acq)
    assert v_gpu.device.type == "cuda"
    torch.testing.assert_close(v_gpu.cpu(), v_cpu, rtol=1e-9, atol=1e-18)
    pk = twin_peaks(v_gpu, paper_acq, F_RANGE, K_RANGE)
    torch.testing.assert_close(pk.f_of_k.cpu(), twin_peaks(v_cpu, paper_acq, F_RANGE, K_RANGE).f_of_k)


def test_simulators_are_cached_per_model_settings(paper_acq):
    from tpm_torch.forward import get_simulator
    from tpm_torch.rheology import SpringPot

    a = get_simulator(paper_acq, SpringPot(), 2, "auto", torch.float64)
    b = get_simulator(paper_acq, "springpot", 2, "auto", torch.float64)
    c = get_simulator(paper_acq, SpringPot(omega0=2 * math.pi * 100), 2, "auto", torch.float64)
    assert a is b and a is not c
    p = {"G0": torch.tensor([2000.0], dtype=torch.float64), "alpha": torch.tensor([0.4], dtype=torch.float64)}
    assert not torch.allclose(a(p), c(p))


@pytest.mark.parametrize(
    "model, sample, companions",
    [
        ("kv", {"G0": 2000.0, "tau": 5e-4}, {"G0": [150.0, 48000.0, 3000.0], "tau": [5e-3, 1e-6, 0.0]}),
        ("springpot", {"G0": 2000.0, "alpha": 0.4}, {"G0": [120.0, 45000.0, 900.0], "alpha": [0.98, 0.02, 0.6]}),
        # G' of this sample at the reference frequency is below 1e-6 of the companion's |G*|
        ("springpot", {"G0": 100.0, "alpha": 0.99}, {"G0": [1e8, 3000.0], "alpha": [0.5, 0.3]}),
        (
            "zener",
            {"G0": 3000.0, "Ginf": 1000.0, "beta": 400.0},
            {"G0": [1e5, 200.0], "Ginf": [50.0, 150.0], "beta": [1e6, 10.0]},
        ),
    ],
)
def test_a_sample_does_not_depend_on_its_batch_mates(paper_acq, model, sample, companions):
    """float64: alone and inside a batch of extreme companions agree to 1e-12 relative."""
    acq = paper_acq.replace(max_wave_speed=8.0)
    alone = {k: torch.tensor([v], dtype=torch.float64) for k, v in sample.items()}
    batch = {k: torch.tensor([*companions[k][:1], sample[k], *companions[k][1:]], dtype=torch.float64) for k in sample}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the stiff companions are over max_wave_speed on purpose
        v1 = simulate(model, alone, acq)[0]
        vb = simulate(model, batch, acq)[1]
    scale = v1.abs().max()
    assert float((v1 - vb).abs().max() / scale) < 1e-12
    p1 = twin_peaks(v1, acq, (100, 500), (500, 1500))
    pb = twin_peaks(vb, acq, (100, 500), (500, 1500))
    torch.testing.assert_close(pb.f_of_k, p1.f_of_k, rtol=1e-12, atol=0)
    torch.testing.assert_close(pb.k_of_f, p1.k_of_f, rtol=1e-12, atol=0)


_WINDOWS = {
    "paper": (Acquisition.paper(), (100, 500), (500, 1500)),
    "ex_vivo": (Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40), (20, 200), (100, 1200)),
    "pre_push_samples_taper": (
        Acquisition.from_grid(1e-3, 0.2e-3, 50, -1e-3, 0.13e-3, 90, push_duration=333e-6, taper="hann"),
        (50, 400),
        (300, 2000),
    ),
    "smoothing_padding": (Acquisition.paper(peak_smoothing=0.7, pad_factor=2.5), (100, 500), (500, 1500)),
}


@pytest.mark.parametrize("window", sorted(_WINDOWS))
def test_factorised_modal_velocity_matches_the_closed_form(window):
    """The block factorisation (addition formula and recurrences) against g(t) - g(t - T) evaluated at every
    sample from the closed form, for every damping regime."""
    from tpm_torch.forward import get_simulator, kv_modal_velocity

    acq = _WINDOWS[window][0]
    sim = get_simulator(acq, "kv", 2, "auto", torch.float64)
    c2 = torch.tensor([0.5, 2.0, 8.0, 45.0, 2.0, 2.0], dtype=torch.float64)
    tau = torch.tensor([2e-3, 5e-4, 1e-4, 1e-6, 0.0, 1e-2], dtype=torch.float64)
    t = torch.tensor(acq.t_array())

    def g(tt):
        return kv_impulse_response(sim.kappa, c2, tau, tt.clamp_min(0)) * (tt > 0)[None, :, None]

    ref = g(t) - g(t - acq.push_duration)
    got = kv_modal_velocity(sim.kappa, c2, tau, sim.blocks)
    scale = ref.abs().amax(dim=(1, 2), keepdim=True)
    assert float(((got - ref).abs() / scale).max()) < 1e-12


@pytest.mark.parametrize("window", sorted(_WINDOWS))
def test_factorised_modal_velocity_gradient_matches_the_closed_form(window):
    """The analytic backward of the factors (derivatives from the C and S values, a power series
    near critical damping and t = 0) against autograd through the closed-form g(t) - g(t - T),
    for every damping regime (tau = 0 included)."""
    from tpm_torch.forward import get_simulator, kv_modal_velocity

    acq = _WINDOWS[window][0]
    sim = get_simulator(acq, "kv", 2, "auto", torch.float64)
    c2 = torch.tensor([0.5, 2.0, 8.0, 45.0, 2.0, 2.0], dtype=torch.float64, requires_grad=True)
    tau = torch.tensor([2e-3, 5e-4, 1e-4, 1e-6, 0.0, 1e-2], dtype=torch.float64, requires_grad=True)
    t = torch.tensor(acq.t_array())
    weight = torch.randn(6, acq.nt, sim.kappa.numel(), dtype=torch.float64, generator=torch.Generator().manual_seed(0))

    def g(tt):
        return kv_impulse_response(sim.kappa, c2, tau, tt.clamp_min(0)) * (tt > 0)[None, :, None]

    ref = torch.autograd.grad(((g(t) - g(t - acq.push_duration)) * weight).sum(), (c2, tau))
    got = torch.autograd.grad((kv_modal_velocity(sim.kappa, c2, tau, sim.blocks) * weight).sum(), (c2, tau))
    for r, x in zip(ref, got):
        assert float(((x - r).abs() / r.abs()).max()) < 1e-11


def test_modal_velocity_gradient_at_critical_damping():
    """A medium critically damped at one mode of the quadrature (b = 0 to rounding), where
    sin(q t) / q has a derivative in b that cancels as q -> 0: the gradient of the factorised route
    and of the closed form (both by power series there) equals the mean of the closed form's just
    below and just above critical damping, where the regular forms are well conditioned."""
    from tpm_torch.forward import get_simulator, kv_modal_velocity

    acq = Acquisition.paper()
    sim = get_simulator(acq, "kv", 2, "auto", torch.float64)
    tau_c = 2.0 / (math.sqrt(2.0) * float(sim.kappa[sim.kappa.numel() // 3]))
    t = torch.tensor(acq.t_array())
    weight = torch.randn(1, acq.nt, sim.kappa.numel(), dtype=torch.float64, generator=torch.Generator().manual_seed(1))

    def grads(tau_value, route):
        c2 = torch.tensor([2.0], dtype=torch.float64, requires_grad=True)
        tau = torch.tensor([tau_value], dtype=torch.float64, requires_grad=True)
        if route == "factors":
            m = kv_modal_velocity(sim.kappa, c2, tau, sim.blocks)
        else:
            g = kv_impulse_response(sim.kappa, c2, tau, t.clamp_min(0)) * (t > 0)[None, :, None]
            tt = t - acq.push_duration
            m = g - kv_impulse_response(sim.kappa, c2, tau, tt.clamp_min(0)) * (tt > 0)[None, :, None]
        return np.array([float(x) for x in torch.autograd.grad((m * weight).sum(), (c2, tau))])

    ref = 0.5 * (grads(tau_c * (1 - 1e-5), "closed") + grads(tau_c * (1 + 1e-5), "closed"))
    for route in ("factors", "closed"):
        got = grads(tau_c, route)
        assert np.abs(got / ref - 1).max() < 1e-7, (route, got, ref)


def test_modal_velocity_refuses_second_derivatives(paper_acq):
    """The analytic backward is not itself differentiable: a Hessian raises instead of coming out wrong."""
    from tpm_torch.forward import get_simulator, kv_modal_velocity

    sim = get_simulator(paper_acq, "kv", 2, "auto", torch.float64)
    c2 = torch.tensor([2.0], dtype=torch.float64, requires_grad=True)
    tau = torch.tensor([5e-4], dtype=torch.float64, requires_grad=True)
    (g,) = torch.autograd.grad(kv_modal_velocity(sim.kappa, c2, tau, sim.blocks).square().sum(), c2, create_graph=True)
    with pytest.raises(RuntimeError, match="once_differentiable"):
        g.sum().backward()


def test_modal_response_holds_no_subnormal_numbers():
    """Lightly damped high-kappa modes (the Kelvin-Voigt reference of a spring-pot's frequency route)
    decay through the float32 range along the addition-formula series; subnormal numbers there
    make every later product orders of magnitude slower. Factors and modal blocks hold none, and
    the flush leaves the modal velocity within float32 rounding of the closed form."""
    from tpm_torch.forward import get_simulator, kv_modal_blocks, kv_modal_factors, kv_modal_velocity

    acq = Acquisition.paper()
    sim = get_simulator(acq, "kv", 2, "auto", torch.float32)
    c2 = torch.tensor([8.36, 21.7, 40.6])
    tau = torch.tensor([1.6e-5, 3.2e-5, 9.8e-5])
    factors = kv_modal_factors(sim.kappa, c2, tau, sim.blocks)
    tiny = torch.finfo(torch.float32).tiny
    for f in (*factors, kv_modal_blocks(*factors, sim.blocks)):
        assert int(((f != 0) & (f.abs() < tiny)).sum()) == 0
    t = torch.tensor(acq.t_array(), dtype=torch.float64)
    k64, c64, tau64 = sim.kappa.double(), c2.double(), tau.double()

    def g(tt):
        return kv_impulse_response(k64, c64, tau64, tt.clamp_min(0)) * (tt > 0)[None, :, None]

    ref = g(t) - g(t - acq.push_duration)
    got = kv_modal_velocity(sim.kappa, c2, tau, sim.blocks).double()
    scale = ref.abs().amax(dim=(1, 2), keepdim=True)
    assert float(((got - ref).abs() / scale).max()) < 2e-5


@pytest.mark.parametrize("window", sorted(_WINDOWS))
@pytest.mark.parametrize(
    "model, params",
    [
        ("kv", {"G0": [800.0, 2500.0, 9000.0], "tau": [1.5e-3, 4e-4, 5e-5]}),
        ("springpot", {"G0": [1500.0, 4000.0], "alpha": [0.2, 0.6]}),
    ],
)
def test_fused_twin_peaks_equal_the_peaks_of_v(window, model, params):
    """Simulator.twin_peaks (no v formed) gives the peaks of twin_peaks(simulate(...)) to rounding."""
    from tpm_torch.forward import get_simulator

    acq, fr, kr = _WINDOWS[window]
    sim = get_simulator(acq, model, 2, "auto", torch.float64)
    p = {k: torch.tensor(v, dtype=torch.float64) for k, v in params.items()}
    fused = sim.twin_peaks(p, fr, kr)
    direct = twin_peaks(sim(p), acq, fr, kr)
    torch.testing.assert_close(fused.f_of_k, direct.f_of_k, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(fused.k_of_f, direct.k_of_f, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(fused.k, direct.k)
    # float32 agrees with float64 to well below a bin
    sim32 = get_simulator(acq, model, 2, "auto", torch.float32)
    p32 = {k: v.float() for k, v in p.items()}
    f32 = sim32.twin_peaks(p32, fr, kr)
    df, dk = float(fused.f[1] - fused.f[0]), float(fused.k[1] - fused.k[0])
    assert float((f32.f_of_k.double() - fused.f_of_k).abs().max()) < 2e-3 * df
    assert float((f32.k_of_f.double() - fused.k_of_f).abs().max()) < 2e-3 * dk


def test_fused_3d_peaks_equal_the_peaks_of_v():
    from tpm_torch.forward import get_simulator

    acq = Acquisition.paper(push_sigma_z=5e-3)
    sim = get_simulator(acq, "kv", 3, "auto", torch.float64)
    p = kv([1500.0, 6000.0], [6e-4, 2e-4])
    fused = sim.twin_peaks(p, F_RANGE, K_RANGE)
    direct = twin_peaks(sim(p), acq, F_RANGE, K_RANGE)
    torch.testing.assert_close(fused.f_of_k, direct.f_of_k, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(fused.k_of_f, direct.k_of_f, rtol=1e-9, atol=1e-9)


def test_fused_peak_gradients_match_finite_differences(paper_acq):
    from tpm_torch.forward import get_simulator

    sim = get_simulator(paper_acq, "kv", 2, "auto", torch.float64)
    G0 = torch.tensor([2000.0], dtype=torch.float64, requires_grad=True)
    tau = torch.tensor([5e-4], dtype=torch.float64, requires_grad=True)
    pk = sim.twin_peaks({"G0": G0, "tau": tau}, F_RANGE, K_RANGE)
    w = torch.linspace(0.5, 1.5, pk.f_of_k.shape[-1], dtype=torch.float64)
    (pk.f_of_k * w).sum().backward()

    def val(g0, t):
        with torch.no_grad():
            return float((sim.twin_peaks(kv(g0, t), F_RANGE, K_RANGE).f_of_k * w).sum())

    h = 1e-4
    fd_g = (val(2000.0 * (1 + h), 5e-4) - val(2000.0 * (1 - h), 5e-4)) / (2 * 2000.0 * h)
    fd_t = (val(2000.0, 5e-4 * (1 + h)) - val(2000.0, 5e-4 * (1 - h))) / (2 * 5e-4 * h)
    assert float(G0.grad) == pytest.approx(fd_g, rel=2e-2)
    assert float(tau.grad) == pytest.approx(fd_t, rel=2e-2)


@pytest.mark.parametrize(
    "dims, t0, nt",
    [
        (2, 0.0, 150),  # the paper grid: one zero sample, push-on and push-off blocks, a partial block
        (3, 0.0, 150),
        (2, 0.5e-3, 150),  # a delayed window: push-off blocks only, no zero sample
        (2, -0.3e-3, 144),  # samples before the push: four zeros
    ],
)
def test_batched_fused_peak_gradients_match_finite_differences(dims, t0, nt):
    """The time route's analytic backward through both peak lines (chunks of the batch, the
    product-and-sum form of small chunks and the slice form of large ones), row by row, against
    central differences of the forward (float64, relative step 1e-6)."""
    from tpm_torch.forward import get_simulator
    from tpm_torch.forward.modal import time_chunk

    acq = Acquisition.from_grid(0.25e-3, 0.25e-3, 120, t0, 1e-4, nt, push_sigma_z=5e-3)
    sim = get_simulator(acq, "kv", dims, "auto", torch.float64)
    n = time_chunk(sim.kappa.numel(), sim.blocks) + 3  # a full chunk, then one of 3 rows
    rng = np.random.default_rng(3)
    g0 = torch.tensor(np.exp(rng.uniform(np.log(1e3), np.log(8e3), n)), dtype=torch.float64)
    tau = torch.tensor(np.exp(rng.uniform(np.log(1e-4), np.log(1e-3), n)), dtype=torch.float64)
    w_f = torch.tensor(rng.uniform(0.5, 1.5, (n, 5)), dtype=torch.float64)
    w_k = torch.tensor(rng.uniform(0.5, 1.5, (n, 7)), dtype=torch.float64)
    fr, kr = (150.0, 400.0), (600.0, 1400.0)

    def value(g, t):
        pk = sim.twin_peaks({"G0": g, "tau": t}, fr, kr)
        nf, nk = pk.f_of_k.shape[-1], pk.k_of_f.shape[-1]
        # weights on every bin, varied per row, so both lines of every row carry gradient
        wf = w_f.repeat(1, nf // 5 + 1)[:, :nf]
        wk = w_k.repeat(1, nk // 7 + 1)[:, :nk]
        return (pk.f_of_k * wf).sum(-1) / 300.0 + (pk.k_of_f * wk).sum(-1) / 1000.0

    g_ = g0.clone().requires_grad_()
    t_ = tau.clone().requires_grad_()
    grad_g, grad_t = torch.autograd.grad(value(g_, t_).sum(), (g_, t_))
    h = 1e-6
    with torch.no_grad():
        fd_g = (value(g0 * (1 + h), tau) - value(g0 * (1 - h), tau)) / (2 * h * g0)
        fd_t = (value(g0, tau * (1 + h)) - value(g0, tau * (1 - h))) / (2 * h * tau)
    torch.testing.assert_close(grad_g * g0, fd_g * g0, rtol=1e-5, atol=1e-7 * float((fd_g * g0).abs().max()))
    torch.testing.assert_close(grad_t * tau, fd_t * tau, rtol=1e-5, atol=1e-7 * float((fd_t * tau).abs().max()))


@pytest.mark.parametrize(
    "grid, sz",
    [
        ((0.25e-3, 0.25e-3, 120, 0.0, 0.1e-3, 150), 1.5e-3),
        ((0.25e-3, 0.25e-3, 120, 0.0, 0.1e-3, 150), 5e-3),
        ((0.25e-3, 0.25e-3, 120, 0.0, 0.1e-3, 150), 20e-3),
        ((5e-3, 0.2e-3, 51, 0.0, 0.1e-3, 201), 2e-3),
        ((1e-3, 0.3e-3, 115, 0.0, 0.1e-3, 100), 1.5e-3),  # 35 mm from the push
    ],
)
def test_3d_kernel_node_rule_matches_a_dense_rule(grid, sz):
    """The 3D kernel's Gauss-Legendre rule (nodes by the J0 phase) against 256 nodes."""
    from tpm_torch.forward import gl_nodes

    acq = Acquisition.from_grid(*grid, push_sigma_z=sz)
    quad = wavenumber_grid(acq, 3)
    ref = radial_kernel(acq, quad, n_nodes=256)
    got = radial_kernel(acq, quad)
    assert 16 <= gl_nodes(acq) <= 160
    assert np.abs(got - ref).max() <= 1e-13 * np.abs(ref).max()


@pytest.mark.parametrize("reference", [True, False])
def test_frequency_modal_velocity_is_what_the_radial_sum_reads(reference):
    """The frequency route keeps its closed-form reference and its Fourier part apart inside the forward;
    the dense modal velocity it reports, summed with the radial kernel, is the forward's v."""
    acq = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40)
    sim = Simulator(acq, "springpot", 2, dtype=torch.float64, frequency_reference=reference)
    p = {
        "G0": torch.tensor([2000.0, 8000.0], dtype=torch.float64),
        "alpha": torch.tensor([0.3, 0.7], dtype=torch.float64),
    }
    m = sim.modal_velocity(p)
    assert m.shape == (2, acq.nt, sim.kappa.numel())
    v = sim(p)
    assert (
        float(((m @ sim.kernel_t).transpose(1, 2) + sim.endpoint_correction(p) - v).abs().max() / v.abs().max()) < 1e-12
    )


def test_add_noise_is_eq24_and_the_in_place_path_equals_the_differentiable_one():
    """Eq. 24 with the draws the generator gives, per acquisition max|v|; without autograd the noise
    is written into the draws, which must give the same bits as the differentiable expression."""
    from tpm_torch import add_noise

    v = torch.randn(3, 7, 11, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    am, aa = torch.tensor([0.1, 0.3, 0.0], dtype=torch.float64), torch.tensor([0.007, 0.0, 0.02], dtype=torch.float64)
    gen = torch.Generator().manual_seed(9)
    e1 = torch.randn(v.shape, generator=gen, dtype=torch.float64)
    e2 = torch.randn(v.shape, generator=gen, dtype=torch.float64)
    vmax = v.abs().flatten(1).max(1).values
    expected = v * (1 + am[:, None, None] * e1) + aa[:, None, None] * e2 * vmax[:, None, None]
    plain = add_noise(v, am, aa, generator=torch.Generator().manual_seed(9))
    torch.testing.assert_close(plain, expected, rtol=1e-15, atol=0)
    with_grad = add_noise(v.clone().requires_grad_(True), am, aa, generator=torch.Generator().manual_seed(9))
    assert with_grad.requires_grad and torch.equal(with_grad.detach(), plain)
    assert torch.equal(plain[1], v[1] * (1 + 0.3 * e1[1]))  # additive level 0: multiplicative noise only


@pytest.mark.parametrize(
    "model, params, dims, oversample",
    [
        ("springpot", {"G0": [1500.0, 6000.0], "alpha": [0.25, 0.7]}, 2, 1),
        ("zener", {"G0": [4000.0], "Ginf": [1500.0], "beta": [800.0]}, 3, 1),
        ("maxwell", {"G0": [3000.0], "tau": [4e-3]}, 2, 2),
    ],
)
def test_frequency_route_gradient_matches_finite_differences(model, params, dims, oversample):
    """The frequency route's analytic backward (dS/dg = -num x / (g x - w^2)^2 through the adjoint
    FFT) against central differences of the forward in the log-parameters, float64, with the
    Kelvin-Voigt reference held where it is (the gradient treats it as a constant: it is subtracted
    from the spectrum and added back in closed form)."""
    acq = Acquisition.from_grid(2e-3, 0.25e-3, 24, 0.1e-3, 0.1e-3, 60, push_sigma_z=4e-3 if dims == 3 else None)
    sim = Simulator(acq, model, dims, "frequency", torch.float64, frequency_oversample=oversample)
    w = torch.randn(len(params["G0"]), acq.nx, acq.nt, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    log0 = {k: torch.tensor(v, dtype=torch.float64).log() for k, v in params.items()}
    held = sim._kv_reference({k: v.exp() for k, v in log0.items()})
    sim._kv_reference = lambda _params: held

    def f(logs):
        return (sim({k: v.exp() for k, v in logs.items()}) * w).sum()

    q = {k: v.clone().requires_grad_(True) for k, v in log0.items()}
    grads = torch.autograd.grad(f(q), list(q.values()))
    h = 1e-5
    for (name, base), grad in zip(log0.items(), grads):
        for i in range(base.numel()):
            hi = {k: v.clone() for k, v in log0.items()}
            lo = {k: v.clone() for k, v in log0.items()}
            hi[name][i] += h
            lo[name][i] -= h
            fd = ((f(hi) - f(lo)) / (2 * h)).item()
            assert grad[i].item() == pytest.approx(fd, rel=1e-6), (name, i)


def test_autograd_functions_hold_their_plan_not_the_simulator(paper_acq):
    """The fused peaks' and the frequency route's backward nodes keep a frozen plan of tensors (no
    Simulator, so a graph never runs back into the module), and a gradient through the frequency
    route's plan alone equals the one through the simulator."""
    from tpm_torch.forward.frequency import FrequencyCorrection, FrequencyPlan
    from tpm_torch.forward.fused import KVLinesPlan

    p = kv(2500.0, 3e-4)
    p = {k: v.double().requires_grad_() for k, v in p.items()}
    kv_sim = Simulator(paper_acq, "kv", 2, "time", torch.float64)
    pk = kv_sim.twin_peaks(p, F_RANGE, K_RANGE)
    nodes, stack = [], [pk.f_of_k.grad_fn]
    while stack:
        n = stack.pop()
        if n is None or n in nodes:
            continue
        nodes.append(n)
        stack.extend(f for f, _ in n.next_functions)
    custom = [n for n in nodes if hasattr(n, "plan")]
    assert custom and all(isinstance(n.plan, KVLinesPlan) for n in custom)
    assert not any(hasattr(n, "sim") for n in nodes)

    sp = Simulator(paper_acq, "springpot", 2, "frequency", torch.float64)
    plan = sp.frequency_plan()
    assert isinstance(plan, FrequencyPlan) and plan.omega_c.dtype == torch.complex128
    g0 = torch.tensor([3000.0], dtype=torch.float64, requires_grad=True)
    alpha = torch.tensor([0.2], dtype=torch.float64, requires_grad=True)
    params = {"G0": g0, "alpha": alpha}
    g, coefs, factors = sp._frequency_setup(params)
    from tpm_torch.forward.kelvin_voigt import kv_modal_blocks

    ref = kv_modal_blocks(*factors, sp.blocks)
    m = FrequencyCorrection.apply(g, coefs, ref, plan)
    assert isinstance(m.grad_fn.plan, FrequencyPlan) and not hasattr(m.grad_fn, "sim")
    w = torch.randn(m.shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    grads = torch.autograd.grad((m * w).sum(), (g0, alpha))
    # central differences of the correction's forward in g along each parameter, the reference
    # held where it is (as the analytic gradient holds it)
    from tpm_torch.forward.frequency import SpectrumCoefficients, correction_samples

    c2_ref, tau_ref = sp._kv_reference({k: v.detach() for k, v in params.items()})
    wc = plan.omega_c
    r = c2_ref[:, None] * (1 + 1j * wc * tau_ref[:, None])
    for j, t in enumerate((g0, alpha)):
        h = 1e-6 * float(t.detach())
        vals = []
        for sgn in (1, -1):
            q = {k: v.detach().clone() for k, v in params.items()}
            list(q.values())[j].add_(sgn * h)
            gq = sp.model.complex_modulus(wc, {k: v[:, None] for k, v in q.items()}) / paper_acq.density
            cf = SpectrumCoefficients.of(gq * r, wc * wc * (gq + r), (wc**4).expand_as(gq), plan.num * (r - gq))
            vals.append(float((correction_samples(plan, cf, ref.detach()) * w).sum()))
        fd = (vals[0] - vals[1]) / (2 * h)
        assert float(grads[j]) == pytest.approx(fd, rel=1e-5)
