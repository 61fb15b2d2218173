import json

import numpy as np
import pytest
from conftest import kv

from tpm_torch import simulate
from tpm_torch.baselines import Moduli, amuse, fw2dft, moduli, phase_velocity, post_fit
from tpm_torch.cli import main


@pytest.fixture(scope="module")
def kv_data(paper_acq):
    return simulate("kv", kv(2000.0, 5e-4), paper_acq)[0].numpy()


def _truth(f):
    w = 2 * np.pi * f
    return np.full_like(f, 2000.0), 2000.0 * w * 5e-4


def test_phase_velocity_dispersion(paper_acq, kv_data):
    m = phase_velocity(kv_data, paper_acq, (150, 500))
    gs, gl = _truth(m.f)
    # 2D-FT peak speeds of a Kelvin-Voigt medium, then a dispersion fit: close to the truth
    assert np.allclose(m.storage, gs, rtol=0.05) and np.allclose(m.loss, gl, rtol=0.08)
    c_kv = np.sqrt(2 * (2000.0**2 + (2 * np.pi * m.f * 1.0) ** 2) / (1000 * (2000 + np.hypot(2000.0, 2 * np.pi * m.f))))
    assert np.all(np.abs(m.extra["phase_velocity"] / c_kv - 1) < 0.05)


@pytest.mark.parametrize("method", [amuse, fw2dft])
def test_model_free_moduli_near_truth_mid_band(paper_acq, kv_data, method):
    m = method(kv_data, paper_acq, (250, 450))
    gs, gl = _truth(m.f)
    assert np.nanmedian(np.abs(m.storage / gs - 1)) < 0.15
    assert np.nanmedian(np.abs(m.loss / gl - 1)) < 0.15
    assert np.all(m.extra["attenuation"][np.isfinite(m.extra["attenuation"])] > 0)


def test_amuse_attenuation_of_a_synthetic_decaying_wave(paper_acq):
    """A 1D decaying wave e^{-alpha x} cos(w t - k0 x) / sqrt(x): AMUSE recovers k0 and alpha."""
    x = paper_acq.x_array()[:, None]
    t = paper_acq.t_array()[None, :]
    k0, alpha = 900.0, 60.0
    v = np.exp(-alpha * x) * np.cos(2 * np.pi * 300 * t - k0 * x) / np.sqrt(x) * np.exp(-t / 4e-3)
    m = amuse(v, paper_acq, (295, 305))
    i = np.argmin(np.abs(m.f - 300))
    assert 2 * np.pi * 300 / m.extra["phase_velocity"][i] == pytest.approx(k0, rel=0.02)
    mf = fw2dft(v, paper_acq, (295, 305))
    assert 2 * np.pi * 300 / mf.extra["phase_velocity"][i] == pytest.approx(k0, rel=0.02)
    assert mf.extra["attenuation"][i] == pytest.approx(alpha, rel=0.15)


def test_post_fit_recovers_model():
    f = np.linspace(100, 500, 30)
    w = 2 * np.pi * f
    m = Moduli("synthetic", f, np.full_like(f, 3000.0), 3000.0 * w * 4e-4)
    p = post_fit(m, "kv")
    assert p["G0"] == pytest.approx(3000.0, rel=1e-4) and p["tau"] == pytest.approx(4e-4, rel=1e-4)
    mag = 2000.0 * (w / (2 * np.pi * 200)) ** 0.3
    sp = Moduli("s", f, mag * np.cos(0.15 * np.pi), mag * np.sin(0.15 * np.pi))
    q = post_fit(sp, "springpot")
    assert q["G0"] == pytest.approx(2000.0, rel=1e-3) and q["alpha"] == pytest.approx(0.3, rel=1e-3)


def test_tpm_moduli_and_dispatch(paper_acq, kv_data):
    m = moduli("tpm", kv_data, paper_acq, (100, 500), (500, 1500))
    gs, gl = _truth(m.f)
    assert np.allclose(m.storage, gs, rtol=5e-3) and np.allclose(m.loss, gl, rtol=1e-2)
    with pytest.raises(ValueError, match="unknown method"):
        moduli("magic", kv_data, paper_acq, (100, 500))


def test_cli_moduli_json(tmp_path, capsys):
    f = tmp_path / "d.npz"
    assert main(["simulate", "--param", "G0=2000", "--param", "tau=5e-4", "--out", str(f)]) == 0
    capsys.readouterr()
    assert main(["moduli", str(f), "--method", "amuse", "--f-range", "200", "400", "--post-fit", "kv", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["method"] == "amuse" and len(out["f"]) == len(out["storage"]) == len(out["loss"])
    assert out["post_fit"]["params"]["G0"] == pytest.approx(2000.0, rel=0.2)


def test_k_profiles_apply_the_taper(paper_acq, kv_data):
    from scipy.signal import windows

    from tpm_torch.baselines import _k_profiles

    tap = paper_acq.replace(taper="hann")
    _, _, with_taper = _k_profiles(kv_data, tap, (150, 400), sqrt_r=False)
    w = windows.hann(paper_acq.nx, sym=True)[:, None] * windows.hann(paper_acq.nt, sym=True)[None, :]
    _, _, by_hand = _k_profiles(kv_data * w, paper_acq, (150, 400), sqrt_r=False)
    np.testing.assert_allclose(with_taper, by_hand, rtol=1e-9, atol=1e-12 * by_hand.max())
    _, _, plain = _k_profiles(kv_data, paper_acq, (150, 400), sqrt_r=False)
    assert not np.allclose(plain, with_taper)


def test_tpm_moduli_keep_the_spectrum_settings(paper_acq, kv_data):
    from tpm_torch import SWEData, fit

    acq = paper_acq.replace(pad_factor=2.0, taper="tukey", peak_smoothing=0.5)
    m = moduli("tpm", kv_data, acq, (100, 500), (500, 1500))
    r = fit(
        SWEData(kv_data, acq.x_array(), acq.t_array()),
        "kv",
        (100, 500),
        (500, 1500),
        pad_factor=2.0,
        taper="tukey",
        peak_smoothing=0.5,
        uncertainty="none",
    )
    assert m.extra["params"] == pytest.approx(r.params, rel=1e-9)
    # the f bins of the moduli are those of the acquisition's own padding
    nft = acq.fft_shape[1]
    assert m.f[1] - m.f[0] == pytest.approx(1 / (nft * acq.dt))
