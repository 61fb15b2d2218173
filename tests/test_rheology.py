import math

import pytest
import torch

from tpm_torch import Acquisition, available_models, get_model, register, simulate
from tpm_torch.rheology import Parameter, RheologyModel

W = torch.tensor([2 * math.pi * 50.0, 2 * math.pi * 400.0], dtype=torch.float64)


def _p(**kw):
    return {k: torch.tensor(v, dtype=torch.float64) for k, v in kw.items()}


def test_registry():
    assert set(available_models()) >= {"kv", "springpot", "fkv", "zener", "maxwell"}
    with pytest.raises(ValueError, match="unknown rheology model"):
        get_model("burgers")


def test_kelvin_voigt():
    g = get_model("kv").complex_modulus(W, _p(G0=2000.0, tau=5e-4))
    torch.testing.assert_close(g.real, torch.full_like(W, 2000.0))
    torch.testing.assert_close(g.imag, 2000.0 * W * 5e-4)


def test_springpot():
    m = get_model("springpot")
    g = m.complex_modulus(W, _p(G0=2000.0, alpha=0.4))
    mag = 2000.0 * (W / m.omega0) ** 0.4
    torch.testing.assert_close(g.real, mag * math.cos(0.2 * math.pi))
    torch.testing.assert_close(g.imag, mag * math.sin(0.2 * math.pi))
    assert get_model("springpot").omega0 == pytest.approx(2 * math.pi * 200)


def test_zener_limits():
    m = get_model("zener")
    p = _p(G0=3000.0, Ginf=1000.0, beta=300.0)
    lo = m.complex_modulus(torch.tensor([1e-3], dtype=torch.float64), p)
    hi = m.complex_modulus(torch.tensor([1e9], dtype=torch.float64), p)
    assert lo.real.item() == pytest.approx(1000.0, rel=1e-6) and hi.real.item() == pytest.approx(3000.0, rel=1e-6)
    # loss peak at omega = beta
    w = torch.logspace(0, 5, 2001, dtype=torch.float64)
    wpk = w[torch.argmax(m.complex_modulus(w, p).imag)]
    assert wpk.item() == pytest.approx(300.0, rel=0.01)


def test_maxwell_and_fkv():
    g = get_model("maxwell").complex_modulus(W, _p(G0=2000.0, tau=1e-3))
    wt = W * 1e-3
    torch.testing.assert_close(g.real, 2000.0 * wt**2 / (1 + wt**2))
    torch.testing.assert_close(g.imag, 2000.0 * wt / (1 + wt**2))
    g = get_model("fkv").complex_modulus(W, _p(G0=2000.0, tau=5e-4, alpha=1.0))
    torch.testing.assert_close(g, get_model("kv").complex_modulus(W, _p(G0=2000.0, tau=5e-4)))


def test_complex_frequency_accepted():
    wc = W.to(torch.complex128) - 30j
    for name, p in [
        ("kv", _p(G0=2e3, tau=5e-4)),
        ("springpot", _p(G0=2e3, alpha=0.3)),
        ("zener", _p(G0=3e3, Ginf=2e3, beta=500.0)),
    ]:
        g = get_model(name).complex_modulus(wc, p)
        assert g.dtype == torch.complex128 and torch.isfinite(g).all()


@pytest.mark.parametrize("name", ["kv", "springpot", "fkv", "zener", "maxwell"])
def test_unconstrained_round_trip(name):
    m = get_model(name)
    b = m.bounds()
    vals = {}
    for prm in m.parameters:
        lo, hi = b[prm.name]
        mid = math.sqrt(lo * hi) if prm.log else 0.5 * (lo + hi)
        vals[prm.name] = torch.tensor([lo * 1.01 if not prm.log else lo * 1.5, mid], dtype=torch.float64)
    u = m.to_unconstrained(vals)
    back = m.from_unconstrained(u)
    for k in vals:
        torch.testing.assert_close(back[k], vals[k], rtol=1e-7, atol=0)
    # anything maps inside the bounds
    anything = m.from_unconstrained(
        torch.tensor([[-40.0] * len(m.parameters), [40.0] * len(m.parameters)], dtype=torch.float64)
    )
    for k, (lo, hi) in b.items():
        assert torch.all(anything[k] >= lo * (1 - 1e-9)) and torch.all(anything[k] <= hi * (1 + 1e-9))


def test_user_model_by_subclassing(paper_acq):
    @register
    class ScaledKV(RheologyModel):
        name = "scaled_kv_test"
        parameters = (Parameter("G0", "Pa", 100.0, 5e4), Parameter("eta", "Pa s", 1e-3, 10.0))

        def complex_modulus(self, omega, params):
            iw = 1j * (omega if omega.is_complex() else omega.to(torch.complex128))
            return params["G0"] + iw * params["eta"]

    assert "scaled_kv_test" in available_models()
    acq = Acquisition.from_grid(1e-3, 0.5e-3, 30, 0.0, 0.2e-3, 60)
    v1 = simulate(
        "scaled_kv_test",
        {
            "G0": torch.tensor([2000.0], dtype=torch.float64),
            "eta": torch.tensor([1.0], dtype=torch.float64),
        },
        acq,
    )
    v2 = simulate(
        "kv",
        {
            "G0": torch.tensor([2000.0], dtype=torch.float64),
            "tau": torch.tensor([5e-4], dtype=torch.float64),
        },
        acq,
    )
    assert ((v1 - v2).norm() / v2.norm()).item() < 1e-3


def test_empty_parameter_batch_is_refused_clearly(paper_acq):
    from tpm_torch import simulate

    with pytest.raises(ValueError, match=r"empty.*B >= 1"):
        get_model("springpot").check_params({"G0": torch.tensor([]), "alpha": torch.tensor([])})
    with pytest.raises(ValueError, match="empty"):
        simulate("kv", {"G0": [], "tau": []}, paper_acq)


def test_fractional_power_equals_torch_pow_including_zero_base():
    """The spring-pot and fractional KV power, exp(a log z), against torch.pow; 0 ** 0 = 1, 0 ** a = 0."""
    from tpm_torch.rheology import _power

    gen = torch.Generator().manual_seed(0)
    z = torch.complex(torch.randn(7, 50, generator=gen), torch.randn(7, 50, generator=gen)).to(torch.complex128)
    z[0, 0] = 0
    a = torch.rand(7, 1, generator=gen, dtype=torch.float64)
    a[0] = 0.0
    a[1] = 0.5
    ref = torch.pow(z, a)
    out = _power(z, a)
    assert torch.allclose(out[z != 0], ref[z != 0], rtol=1e-13, atol=0.0)
    # torch.pow gives nan for a complex 0 ** 0; the modulus of a spring-pot with alpha 0 at omega 0 is G0
    assert out[0, 0] == 1 and _power(z[:2], a[1:3])[0, 0] == 0
