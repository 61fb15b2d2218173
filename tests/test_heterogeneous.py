"""The heterogeneous antiplane solver against the closed forms it must reproduce."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, simulate, twin_peaks
from tpm_torch.heterogeneous import Medium, Region, default_step, interface_coefficients, simulate_medium, solver_grid

PAPER_F, PAPER_K = (100.0, 500.0), (500.0, 1500.0)


@pytest.fixture(scope="module")
def uniform_pair():
    acq = Acquisition.paper()
    v = simulate_medium(Medium.uniform(2000.0, 0.5e-3), acq)[0]
    ref = simulate(
        "kv",
        {"G0": torch.tensor([2000.0], dtype=torch.float64), "tau": torch.tensor([0.5e-3], dtype=torch.float64)},
        acq,
    )[0]
    return acq, v, ref


def test_uniform_medium_matches_the_closed_form_model(uniform_pair):
    acq, v, ref = uniform_pair
    sel = np.asarray(acq.x) >= 1e-3
    err = float((v - ref)[sel].norm() / ref[sel].norm())
    assert err <= 2e-3


def test_uniform_medium_twin_peaks_within_half_a_percent(uniform_pair):
    acq, v, ref = uniform_pair
    a, b = twin_peaks(v, acq, PAPER_F, PAPER_K), twin_peaks(ref, acq, PAPER_F, PAPER_K)
    assert float(((a.f_of_k - b.f_of_k).abs() / b.f_of_k).max()) <= 5e-3
    assert float(((a.k_of_f - b.k_of_f).abs() / b.k_of_f).max()) <= 5e-3


def test_a_stiffer_medium_is_told_apart():
    # the solver's field moves with the medium: 10 % stiffer is ~5 % faster, far beyond its error
    acq = Acquisition.from_grid(1e-3, 0.5e-3, 16, 0.0, 0.2e-3, 40)
    a, b = simulate_medium([Medium.uniform(2000.0, 0.5e-3), Medium.uniform(2200.0, 0.5e-3)], acq)
    assert float((a - b).norm() / a.norm()) > 0.05


def test_plane_wave_reflection_and_transmission_at_a_flat_interface():
    # a plane wave (a push uniform in y) normally incident on 2 -> 6 kPa at x = 12 mm; at one
    # frequency R = (Z1 - Z2) / (Z1 + Z2) and T = 2 Z1 / (Z1 + Z2), Z = sqrt(rho G*)
    near, far = (2000.0, 0.5e-3), (6000.0, 0.3e-3)
    got = interface_coefficients(near, far, [200.0])
    assert got["tail"] < 1e-6  # the record holds the whole pulse
    w = 2 * np.pi * 200.0
    z1, z2 = (np.sqrt(1000 * g0 * (1 + 1j * w * tau)) for g0, tau in (near, far))
    r_closed, t_closed = (z1 - z2) / (z1 + z2), 2 * z1 / (z1 + z2)
    assert abs(got["R"][0] - r_closed) / abs(r_closed) < 1e-2
    assert abs(got["T"][0] - t_closed) / abs(t_closed) < 2e-3


def test_a_batch_of_media_equals_single_runs():
    acq = Acquisition.from_grid(1e-3, 0.5e-3, 12, 0.0, 0.2e-3, 30)
    media = [Medium.uniform(3000.0, 0.4e-3), Medium.inclusion(4e-3, 1.5e-3, (9000.0, 0.2e-3), (3000.0, 0.4e-3))]
    g = solver_grid(acq, media)
    both = simulate_medium(media, acq, grid=g)
    for i, m in enumerate(media):
        assert torch.allclose(both[i], simulate_medium(m, acq, grid=g)[0], rtol=0, atol=1e-20)


def test_medium_sampling_and_profile():
    m = Medium(
        2000.0, 0.5e-3, (Region("halfplane", 6000.0, 0.3e-3, 12e-3), Region("disc", 500.0, 1e-3, 15e-3, 0.0, 1e-3))
    )
    p = m.profile([5e-3, 12e-3, 15e-3, 20e-3])
    assert p["G0"].tolist() == [2000.0, 6000.0, 500.0, 6000.0]
    assert p["tau"].tolist() == [0.5e-3, 0.3e-3, 1e-3, 0.3e-3]
    g, _ = m.sample(np.array([15e-3]), np.array([-0.9e-3]))  # the disc is mirrored about y = 0
    assert g.tolist() == [500.0]


def test_default_step_resolves_the_shortest_wave():
    acq = Acquisition.paper()
    assert default_step(acq, [Medium.uniform(2000.0, 0.5e-3)]) == pytest.approx(0.25e-3)
    # a soft, barely viscous medium carries 1.6 kHz at 1 m/s: a quarter wavelength is < 0.16 mm
    h = default_step(acq, [Medium.uniform(1000.0, 0.1e-3)])
    assert h <= 0.16e-3 and abs(acq.dx / h - round(acq.dx / h)) < 1e-9


def test_a_standard_linear_solid_converges_to_the_zener_model_at_fourth_order():
    """One relaxation mechanism (memory variables on the faces) against the frequency route of the
    ``zener`` model on a 10 mm x 8 ms grid: the error falls > 10x per halving of h (7.2e-2 at 0.25 mm,
    5.4e-3 at 0.125 mm) and the twin peaks agree to 3e-4 and 2e-5 (relative)."""
    acq = Acquisition.from_grid(0.25e-3, 0.25e-3, 40, 0.0, 0.1e-3, 80)
    p = {"G0": 3000.0, "Ginf": 2000.0, "beta": 1000.0}
    m = Medium.zener(p["G0"], p["Ginf"], p["beta"])
    assert m.relaxes and m.max_rate == 1000.0 and m.max_speed == pytest.approx(np.sqrt(3.0))
    ref = simulate("zener", {k: torch.tensor([v], dtype=torch.float64) for k, v in p.items()}, acq)[0]
    sel = np.asarray(acq.x) >= 1e-3
    pr = twin_peaks(ref, acq, PAPER_F, PAPER_K)
    errs, dps = [], []
    for h in (0.25e-3, 0.125e-3):
        v = simulate_medium(m, acq, h=h)[0]
        errs.append(float((v - ref)[sel].norm() / ref[sel].norm()))
        pk = twin_peaks(v, acq, PAPER_F, PAPER_K)
        dps.append(max(float((pk.f_of_k / pr.f_of_k - 1).abs().max()), float((pk.k_of_f / pr.k_of_f - 1).abs().max())))
    assert errs[1] < 6e-3 and errs[0] / errs[1] > 10, errs
    assert dps[0] < 1e-3 and dps[1] < 5e-5, dps
    # without the mechanism the same medium is the relaxed elastic one: far off
    v_el = simulate_medium(Medium(2000.0, 0.0), acq, h=0.25e-3)[0]
    assert float((v_el - ref)[sel].norm() / ref[sel].norm()) > 0.1
    # the default step takes an eighth of the wavelength where a mechanism is present
    assert default_step(acq, [m]) == pytest.approx(0.0625e-3)
    assert default_step(acq, [Medium(2000.0, 0.1e-3)]) == pytest.approx(0.125e-3)


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda acq: Medium.zener(2000.0, 3000.0, 100.0), "G0 > Ginf"),
        (lambda acq: Medium(2000.0, 0.0, G_relax=500.0), "beta > 0"),
        (lambda acq: Region("disc", 1000.0, -1e-3, 0.01, radius=1e-3), "tau"),
        (lambda acq: simulate_medium(Medium.uniform(2000.0, 0.5e-3, density=1100.0), acq), "density"),
        (lambda acq: simulate_medium([], acq), "non-empty"),
        (lambda acq: simulate_medium(Medium.uniform(2000.0, 0.5e-3), "paper"), "Acquisition"),
        (lambda acq: simulate_medium(Medium.uniform(2000.0, 0.5e-3), acq, h=1e-3), "resolve the push"),
        (lambda acq: Medium.uniform(-5.0, 0.5e-3), "G0"),
        (lambda acq: Region("square", 1000.0, 1e-3, 0.01), "shape"),
        (lambda acq: Medium.inclusion(15.0, 3e-3, (6000.0, 0.3e-3), (2000.0, 0.5e-3)), "x0"),
    ],
)
def test_bad_input_is_refused_with_a_clear_error(call, match):
    acq = Acquisition.from_grid(1e-3, 0.5e-3, 8, 0.0, 0.2e-3, 20)
    with pytest.raises((ValueError, TypeError), match=match):
        call(acq)


def test_displacement_field_integrates_the_closed_form_velocity():
    from tpm_torch.heterogeneous import displacement_field

    x = 2e-3 + 0.5e-3 * np.arange(12)
    t = np.concatenate([[-1e-4], 4e-4 + 1e-4 * np.arange(50)])
    u = displacement_field(Medium.uniform(3000.0, 0.4e-3), x, t, np.array([0.0, 1e-3]))
    assert u.shape == (t.size, 2, x.size) and np.array_equal(u[:, 0], u[:, 1]) and np.all(u[0] == 0)
    # the analytic 2D model's velocity on a fine grid, integrated the same way
    fine = Acquisition.from_grid(2e-3, 0.5e-3, 12, 12.5e-6, 12.5e-6, 440)
    p = {"G0": torch.tensor([3000.0], dtype=torch.float64), "tau": torch.tensor([0.4e-3], dtype=torch.float64)}
    v = np.concatenate([np.zeros((12, 1)), simulate("kv", p, fine)[0].numpy()], -1)
    uc = np.concatenate([np.zeros((12, 1)), np.cumsum(0.5 * (v[:, 1:] + v[:, :-1]) * 12.5e-6, -1)], -1)
    ref = np.stack([np.interp(np.clip(t, 0, None), 12.5e-6 * np.arange(441), uc[j]) for j in range(12)], -1)
    assert np.abs(u[:, 0] - ref).max() < 3e-3 * np.abs(ref).max()


def test_simulate_iq_takes_a_field_and_checks_its_shape():
    from tpm_torch.iqsim import simulate_iq

    acq = Acquisition.from_grid(2e-3, 0.5e-3, 8, 0.0, 0.2e-3, 12)

    def flat(x, t, d):
        return np.ones((t.size, d.size, x.size)) * np.clip(t, 0, None)[:, None, None]

    data, truth = simulate_iq("kv", {"G0": 1.0, "tau": 1.0}, acq, field=flat, depth=(19.5e-3, 20.5e-3), seed=0)
    assert data.iq.shape[-1] == 8 and np.allclose(truth.u[-1], 8e-6)  # scaled to the peak displacement
    with pytest.raises(ValueError, match="field must return u"):
        simulate_iq("kv", {}, acq, field=lambda x, t, d: np.zeros((2, 2)), depth=(19.5e-3, 20.5e-3))
