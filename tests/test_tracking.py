"""Beamformed IQ to particle velocity: estimators against known shifts, gating, readers, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

import tpm_torch as tpm
from tpm_torch.iqio import load_iq, save_iq
from tpm_torch.iqsim import _image, simulate_iq
from tpm_torch.noise import add_tracking_noise
from tpm_torch.noise import lowpass as _lowpass
from tpm_torch.tracking import IQData, TrackOptions, displacement, track

F0, C = 7.6e6, 1540.0
DT = 1e-4


def _speckle(us: np.ndarray, n_lines=8, depth=(10e-3, 12e-3), downshift=0.0, seed=0):
    """IQ [frames, depth, lines] of speckle whose scatterers all move by us[frame] (m), and its axes."""
    lam = C / F0
    z = np.arange(depth[0], depth[1], lam / 4)
    x = np.arange(n_lines) * 0.3e-3 + 0.3e-3
    fc = F0 * (1 - downshift)
    sigma_z = 0.5 * C * math.sqrt(2 * math.log(2)) / (math.pi * 0.6 * fc)
    sigma_x = 1.5 * lam / 2.355
    gen = torch.Generator().manual_seed(seed)
    n = int(40 * (x[-1] - x[0] + 2e-3) * (z[-1] - z[0] + 1e-3) / (2.355 * sigma_z * 1.5 * lam))
    xs = (x[0] - 1e-3) + (x[-1] - x[0] + 2e-3) * torch.rand(n, generator=gen, dtype=torch.float64)
    zs = (z[0] - 0.5e-3) + (z[-1] - z[0] + 1e-3) * torch.rand(n, generator=gen, dtype=torch.float64)
    amp = torch.randn(n, generator=gen, dtype=torch.float64)
    u = torch.as_tensor(np.repeat(np.asarray(us, dtype=float)[:, None], n, 1))
    iq = _image(u, xs, zs, amp, x, z, F0, fc, C, sigma_x, sigma_z)
    return iq, z, x


def _uniform(n_ref=3, n_after=12, step=0.2e-6, push=4e-4, downshift=0.0):
    """Every scatterer moving away from the probe by ``step`` per frame after the push."""
    t = np.concatenate([-DT * np.arange(n_ref, 0, -1), push + DT * np.arange(n_after)])
    us = np.where(t > 0, 1e-6 + step * np.arange(t.size), 0.0)  # a jump over the push, then steady
    iq, z, x = _speckle(us, downshift=downshift)
    return IQData(iq, z, x, t, F0, C, focus=11e-3, push_duration=push), step / DT


QUIET = {"drift": False, "lowpass": None}


@pytest.mark.parametrize("reference", ["fixed", "progressive"])
@pytest.mark.parametrize("estimator", ["kasai", "loupas"])
def test_a_known_steady_motion_away_from_the_probe_is_read_positive(estimator, reference):
    data, v_true = _uniform()
    out = track(data, estimator=estimator, reference=reference, **QUIET)
    assert out.v.shape == (8, 12 - 2 - 1)  # the two reverberation frames dropped, then frame pairs
    per_line = out.v.mean(1) / v_true
    np.testing.assert_allclose(out.v, np.broadcast_to(out.v.mean(1, keepdims=True), out.v.shape), rtol=1e-3)
    # Kasai's gates read the speckle's local frequency (several % per line, about 0 on average);
    # Loupas' strip-wide autocorrelations cancel it
    assert np.abs(per_line - 1).max() < (0.1 if estimator == "kasai" else 0.02), per_line
    assert abs(per_line.mean() - 1) < (0.03 if estimator == "kasai" else 0.005), per_line
    assert out.t[0] == pytest.approx(4e-4 + 2 * DT + 0.5 * DT)
    assert out.meta["tracking"]["frames_dropped"] == [3, 4]


def test_a_phase_step_reads_as_c_phase_over_4_pi_f0():
    # frames that differ by a pure phase (no envelope moves): u = -c phase / (4 pi f0) exactly
    iq, z, x = _speckle(np.zeros(5))
    phase = np.array([0.0, 0.0, -0.7, -1.4, -2.1])  # the phase a motion away from the probe gives
    iq = iq * torch.as_tensor(np.exp(1j * phase))[:, None, None]
    d = IQData(iq, z, x, np.array([-2, -1, 0, 1, 2]) * DT, F0, C, focus=11e-3)
    u, _ = displacement(d, TrackOptions(estimator="kasai", reverberation_frames=0), slice(10, 30))
    np.testing.assert_allclose(u[:, 0].numpy(), -C * phase / (4 * math.pi * F0), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("lag", [2, 3])
def test_lag_k_estimates_are_scaled_to_one_frame_interval(lag):
    data, v_true = _uniform()
    one = track(data, estimator="kasai", reference="progressive", lag=1, **QUIET)
    k = track(data, estimator="kasai", reference="progressive", lag=lag, **QUIET)
    # unscaled, lag k would read k times as much (Kasai's per-line speckle bias is the same for both)
    np.testing.assert_allclose(k.v, one.v, rtol=2e-3)
    assert abs(k.v.mean() / v_true - 1) < 0.03


def test_loupas_removes_the_bias_of_a_downshifted_centre_frequency():
    data, v_true = _uniform(downshift=0.10)
    kasai = track(data, estimator="kasai", **QUIET)
    loupas = track(data, estimator="loupas", **QUIET)
    ratio_k = float(np.mean(kasai.v) / v_true)
    ratio_l = float(np.mean(loupas.v) / v_true)
    assert ratio_k == pytest.approx(0.90, abs=0.03)  # f_c / f0, with Kasai's speckle bias of a few %
    assert ratio_l == pytest.approx(1.0, abs=0.01)


def test_frames_inside_the_push_and_its_reverberation_are_never_used():
    t = np.concatenate([-DT * np.arange(3, 0, -1), DT * np.arange(16)])  # frames recorded through the push
    us = np.where(t > 0, 1e-6 + 0.2e-6 * np.arange(t.size), 0.0)
    iq, z, x = _speckle(us)
    clean = IQData(iq, z, x, t, F0, C, focus=11e-3, push_duration=4e-4)
    spoiled = iq.clone()
    gen = torch.Generator().manual_seed(5)
    bad = np.nonzero((t >= 0) & (t < 4e-4 + 2 * DT - 1e-12))[0]  # inside the push, then 2 reverberation frames
    spoiled[bad] = torch.randn(spoiled[bad].shape, dtype=torch.complex128, generator=gen)
    a = track(clean, **QUIET)
    b = track(IQData(spoiled, z, x, t, F0, C, focus=11e-3, push_duration=4e-4), **QUIET)
    assert a.meta["tracking"]["frames_dropped"] == [int(i) for i in bad]
    np.testing.assert_allclose(a.v, b.v, rtol=1e-5, atol=1e-9)
    assert a.t[0] > 4e-4 + 2 * DT


def test_a_drift_is_removed_where_no_wave_is_present():
    # the whole medium drifting at 2 mm/s from before the push: no shear wave at all
    t = np.concatenate([-DT * np.arange(6, 0, -1), 4e-4 + DT * np.arange(12)])
    us = 2e-3 * (t - t[0])
    iq, z, x = _speckle(us)
    d = IQData(iq, z, x, t, F0, C, focus=11e-3, push_duration=4e-4)
    kept = track(d, drift=False, lowpass=None)
    removed = track(d, drift=True, lowpass=None)
    np.testing.assert_allclose(kept.v, 2e-3, rtol=2e-2)
    # one drift line for all lines: what is left is the lines' own 2 % scatter in this speckle
    assert np.abs(removed.v).max() < 4e-5 and np.abs(removed.v).mean() < 2e-5
    assert "pre-push frame pairs" in removed.meta["tracking"]["drift_removed"]


def test_the_lowpass_is_zero_phase():
    t = np.arange(400) * DT
    slow = torch.as_tensor(np.sin(2 * np.pi * 150 * t))
    fast = torch.as_tensor(np.sin(2 * np.pi * 3000 * t))
    out = _lowpass(slow + fast, DT, 1000.0, 4)
    inner = slice(50, 350)  # away from the ends
    # |H|^2 of a 4th-order Butterworth: 1 - 3e-7 at 150 Hz, 1.5e-4 at 3 kHz; real, so no delay
    np.testing.assert_allclose(out[inner].numpy(), slow[inner].numpy(), atol=2e-3)


@pytest.fixture(scope="module")
def wave():
    acq = tpm.Acquisition.from_grid(1e-3, 0.3e-3, 24, 0.0, DT, 50, push_sigma_z=5e-3)
    return simulate_iq("kv", {"G0": 2000.0, "tau": 5e-4}, acq, depth=(19e-3, 21e-3), seed=1)


def test_fixed_and_progressive_agree_with_the_truth_on_a_shear_wave(wave):
    data, truth = wave
    runs = {ref: track(data, reference=ref, **QUIET) for ref in ("fixed", "progressive")}
    v_true = truth.velocity(tuple(runs["fixed"].meta["tracking"]["strip"]), runs["fixed"].t)
    for out in runs.values():
        amp = float((out.v * v_true).sum() / (v_true * v_true).sum())
        assert amp == pytest.approx(1.0, abs=0.01)
        assert np.corrcoef(out.v.ravel(), v_true.ravel())[0, 1] > 0.99
    np.testing.assert_allclose(runs["fixed"].v, runs["progressive"].v, atol=0.01 * np.abs(v_true).max())


def test_the_tracked_file_fits_and_plots(wave, tmp_path, capsys):
    from tpm_torch.cli import main

    data, _ = wave
    iq_file = save_iq(tmp_path / "iq.npz", data)
    out = tmp_path / "v.npz"
    assert main(["track", str(iq_file), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["lines"] == 24 and summary["tracking"]["estimator"] == "loupas"
    assert summary["tracking"]["tracking_s"] > 0
    v = tpm.load(out)
    assert v.v.shape == (24, summary["samples"]) and v.t[0] > 0
    assert v.meta["tracking"]["estimator"] == "loupas"  # the settings come back with the data
    assert main(["predict", str(out), "--push-sigma-z", "5e-3", "--json"]) == 0
    cap = capsys.readouterr()
    assert json.loads(cap.out)["calibration"] == "tracked"  # the kv prior's std calibrated on tracked data
    assert "no calibration on tracked data" not in cap.err
    assert main(["fit", str(out), "--dims", "3", "--push-sigma-z", "5e-3", "--json", "--quiet"]) in (0, 3)
    fit_out = json.loads(capsys.readouterr().out)
    rc = main(["fit", "--iq", str(iq_file), "--dims", "3", "--push-sigma-z", "5e-3", "--json", "--quiet"])
    assert rc in (0, 3)
    assert json.loads(capsys.readouterr().out)["params"] == pytest.approx(fit_out["params"], rel=1e-6)
    png = tmp_path / "v.png"
    assert main(["plot", str(out), "--out", str(png), "--quiet"]) == 0
    assert png.stat().st_size > 10000
    assert main(["track", str(tmp_path / "missing.npz")]) == 2
    assert capsys.readouterr().err.strip().startswith("error:")


# ------------------------------------------------------------------------------------ readers


def test_plain_files_round_trip_and_refuse_what_is_missing(wave, tmp_path):
    data, _ = wave
    for suffix in (".npz", ".h5"):
        back = load_iq(save_iq(tmp_path / f"a{suffix}", data))
        assert torch.equal(back.iq, data.iq) and back.f0 == data.f0 and back.focus == data.focus
        np.testing.assert_array_equal(back.t, data.t)
    iq = data.iq.numpy()
    np.savez(tmp_path / "iq_parts.npz", i=iq.real, q=iq.imag, z=data.z, x=data.x, t=data.t, f0=data.f0, c=data.c)
    assert torch.allclose(load_iq(tmp_path / "iq_parts.npz").iq, data.iq)
    np.savez(tmp_path / "no_f0.npz", iq=iq, z=data.z, x=data.x, t=data.t)
    with pytest.raises(ValueError, match="no 'f0'"):
        load_iq(tmp_path / "no_f0.npz")
    np.savez(tmp_path / "bad.npz", iq=iq[:, :, :-1], z=data.z, x=data.x, t=data.t, f0=data.f0)
    with pytest.raises(ValueError, match=r"expected \[\.\.\., frames, depth, lines\]"):
        load_iq(tmp_path / "bad.npz")
    np.savez(tmp_path / "mm.npz", iq=iq, z=data.z * 1e3, x=data.x, t=data.t, f0=data.f0)
    with pytest.raises(ValueError, match="in SI"):
        load_iq(tmp_path / "mm.npz")
    np.savez(tmp_path / "prf.npz", iq=iq, z=data.z, x=data.x, prf=1 / DT, n_references=3, f0=data.f0, c=C)
    assert load_iq(tmp_path / "prf.npz").t[3] == 0.0
    with pytest.raises(ValueError, match="above the limit"):
        load_iq(tmp_path / "a.npz", max_bytes=1000)


def _verasonics_files(tmp_path, data, v73: bool):
    """A Verasonics / QIBA acquisition of ``data`` (int32 IQ, parameters in wavelengths and MHz)."""
    lam = C / F0
    iq = data.iq.numpy()
    scale = 1e4 / np.abs(iq).max()
    re = np.round(iq.real * scale).astype("<i4")
    im = np.round(iq.imag * scale).astype("<i4")
    stamp = tmp_path / "20260101120000"
    # MATLAB's column order [depth, lines, frames]
    re.transpose(1, 2, 0).ravel(order="F").tofile(f"{stamp}_IQreal.bin")
    im.transpose(1, 2, 0).ravel(order="F").tofile(f"{stamp}_IQimag.bin")
    n_f, n_z, n_x = iq.shape
    pdata = [
        {"Size": [10.0, 10.0, 1.0], "PDelta": [1.0, 0.0, 1.0], "Origin": [0.0, 0.0, 0.0]},
        {
            "Size": [float(n_z), float(n_x), 1.0],
            "PDelta": [(data.x[1] - data.x[0]) / lam, 0.0, (data.z[1] - data.z[0]) / lam],
            "Origin": [data.x[0] / lam, 0.0, data.z[0] / lam],
        },
    ]
    params = {
        "Trans": {"frequency": F0 / 1e6},
        "Resource": {"Parameters": {"speedOfSound": C}},
        "TW": {"Parameters": [F0 / 1e6, 0.67, 2.0, 1.0]},
        "T": data.t * 1e3,
        "ne": float(n_f),
        "nrefs": 3.0,
        "lastBmodeTransmit": 1.0,
    }
    tx = [{"focus": 0.0}, {"focus": 0.0}, {"focus": data.focus / lam}]
    par = f"{stamp}_parameters.mat"
    if not v73:
        from scipy.io import savemat

        rec = np.empty((1, 2), dtype=object)
        rec[0, 0], rec[0, 1] = pdata
        txa = np.empty((1, 3), dtype=object)
        for i, d in enumerate(tx):
            txa[0, i] = d
        savemat(par, {**params, "PData": rec, "TX": txa})
    else:
        import h5py

        with h5py.File(par, "w") as f:
            refs = f.create_group("#refs#")

            def struct_array(name, items):
                g = f.create_group(name)
                for fld in items[0]:
                    ds = []
                    for i, it in enumerate(items):
                        r = refs.create_dataset(f"{name}_{fld}_{i}", data=np.asarray(it[fld], dtype=float)[None].T)
                        ds.append(r.ref)
                    g.create_dataset(fld, data=np.asarray(ds, dtype=h5py.ref_dtype)[:, None])

            struct_array("PData", pdata)
            struct_array("TX", tx)
            f.create_group("Trans").create_dataset("frequency", data=np.array([[F0 / 1e6]]))
            f.create_group("Resource").create_group("Parameters").create_dataset("speedOfSound", data=np.array([[C]]))
            f.create_group("TW").create_dataset("Parameters", data=np.array([[F0 / 1e6, 0.67, 2.0, 1.0]]).T)
            for k in ("T", "ne", "nrefs", "lastBmodeTransmit"):
                f.create_dataset(k, data=np.atleast_2d(params[k]).T)
    return stamp, scale


@pytest.mark.parametrize("v73", [False, True])
def test_verasonics_layout_in_wavelengths_and_mhz(wave, tmp_path, v73):
    data, _ = wave
    stamp, scale = _verasonics_files(tmp_path, data, v73)
    back = load_iq(f"{stamp}_IQreal.bin")
    np.testing.assert_allclose(back.z, data.z, rtol=1e-9)
    np.testing.assert_allclose(back.x, data.x, rtol=1e-9)
    np.testing.assert_allclose(back.t, data.t, rtol=1e-9, atol=1e-15)
    assert back.f0 == pytest.approx(F0) and back.c == C and back.focus == pytest.approx(data.focus)
    assert torch.allclose(back.iq / scale, data.iq, atol=1.0 / scale)
    a = track(data, **QUIET)
    b = track(back, **QUIET)
    np.testing.assert_allclose(b.v, a.v, atol=0.01 * np.abs(a.v).max())
    (tmp_path / f"{stamp.name}_IQimag.bin").unlink()
    with pytest.raises(ValueError, match="IQimag.bin: missing"):
        load_iq(f"{stamp}_IQreal.bin")


def test_uff_beamformed_data(wave, tmp_path):
    pyuff = pytest.importorskip("pyuff_ustb")
    data, _ = wave
    n_f, n_z, n_x = data.iq.shape
    scan = pyuff.LinearScan(x_axis=data.x, z_axis=data.z)
    pixels = data.iq.numpy().transpose(2, 1, 0).reshape(n_x * n_z, n_f)  # depth first per line
    b = pyuff.BeamformedData(scan=scan, data=pixels[:, None, None, :], modulation_frequency=F0, frame_rate=1 / DT)
    path = tmp_path / "bf.uff"
    b.write(str(path), "beamformed_data")
    with pytest.raises(ValueError, match="n_references"):
        load_iq(path)
    back = load_iq(path, n_references=3, c=C, focus=data.focus, push_duration=data.push_duration)
    assert torch.allclose(back.iq, data.iq)
    np.testing.assert_allclose(back.t[3:] - back.t[3], data.t[3:] - data.t[3], atol=1e-12)


@pytest.mark.slow
def test_an_independent_simulator_pymust_reads_the_same_shift():
    """MUST's simus (L11-5v, plane wave), rf2iq and delay-and-sum: 300 scatterers moved 2 um."""
    pymust = pytest.importorskip("pymust")
    param = pymust.getparam("L11-5v")
    rng = np.random.default_rng(0)
    xs, zs = rng.uniform(-1.5e-3, 1.5e-3, 300), rng.uniform(9e-3, 11e-3, 300)
    rc = rng.standard_normal(300)
    delays = pymust.txdelay(param, 0)
    xg, zg = np.meshgrid(np.linspace(-1e-3, 1e-3, 8), np.arange(9.5e-3, 10.5e-3, param.c / param.fc / 4))
    frames = []
    for shift in (0.0, 0.0, 2e-6, 2e-6):
        rf = pymust.simus(xs, zs + shift, rc, delays, param)
        rf = rf[0] if isinstance(rf, tuple) else rf
        iq = pymust.rf2iq(rf, param)
        m = pymust.dasmtx(1j * np.array(iq.shape), xg, zg, delays, param)
        frames.append((m @ iq.flatten(order="F")).reshape(xg.shape, order="F"))
    t = np.array([-2, -1, 0, 1]) * DT
    d = IQData(np.stack(frames), zg[:, 0], xg[0] + 2e-3, t, param.fc, param.c)
    opts = dict(reverberation_frames=0)
    rows = slice(0, zg.shape[0])
    u_k = float(displacement(d, TrackOptions(estimator="kasai", **opts), rows)[0][2:].mean())
    u_l = float(displacement(d, TrackOptions(estimator="loupas", **opts), rows)[0][2:].mean())
    assert 1.6e-6 < u_k < 1.95e-6  # the probe's own spectrum: about 10 % low at the nominal frequency
    assert abs(u_l / 2e-6 - 1) < abs(u_k / 2e-6 - 1) and abs(u_l / 2e-6 - 1) < 0.05


def test_line_depth_integrates_to_the_line_push():
    """The 3D field summed over the depth of the line equals sqrt(2 pi) sigma_z times the 2D field."""
    sz = 2e-3
    acq = tpm.Acquisition.from_grid(1e-3, 0.4e-3, 12, 0.0, 0.2e-3, 40, push_sigma_z=sz)
    p = {"G0": torch.tensor([4000.0], dtype=torch.float64), "tau": torch.tensor([3e-4], dtype=torch.float64)}
    v2 = tpm.simulate("kv", p, acq, dims=2)[0].numpy()
    zs = np.linspace(-30e-3, 30e-3, 121)  # beyond the wave's reach in the 8 ms window
    vz = np.stack([tpm.simulate("kv", p, acq.replace(line_depth=float(z)), dims=3)[0].numpy() for z in zs])
    ref = math.sqrt(2 * math.pi) * sz * v2
    err = np.abs(np.trapezoid(vz, zs, axis=0) - ref).max() / np.abs(ref).max()
    assert err < 1e-4, err  # 3.9e-6 measured
    # the field is even in depth and weaker off the focus
    off = tpm.simulate("kv", p, acq.replace(line_depth=3e-3), dims=3)[0].numpy()
    mirror = tpm.simulate("kv", p, acq.replace(line_depth=-3e-3), dims=3)[0].numpy()
    np.testing.assert_allclose(off, mirror, rtol=1e-9, atol=1e-12 * np.abs(off).max())
    assert np.abs(off).max() < np.abs(vz[60]).max()
    with pytest.raises(ValueError, match="line_depth"):
        acq.replace(line_depth=0.5)


def test_the_tracker_noise_model_is_what_the_tracker_leaves():
    """The prior's training noise for tracked data (add_tracking_noise) claims that velocity noise
    is the frame difference of white displacement noise: lag-one correlation -1/2 along t, none
    across lines. The tracker on speckle at 30 dB, against its truth, must show the same."""
    acq = tpm.Acquisition.from_grid(1e-3, 0.3e-3, 24, 0.0, DT, 60, push_sigma_z=5e-3)
    data, truth = simulate_iq("kv", {"G0": 2000.0, "tau": 5e-4}, acq, depth=(19e-3, 21e-3), snr_db=30.0, seed=4)
    out = track(data, lowpass=None)
    r = out.v - truth.velocity(tuple(out.meta["tracking"]["strip"]), out.t)
    lag_t = np.mean([np.corrcoef(line[:-1], line[1:])[0, 1] for line in r])
    lag_x = np.mean([np.corrcoef(r[:-1, j], r[1:, j])[0, 1] for j in range(r.shape[1])])
    assert lag_t == pytest.approx(-0.5, abs=0.1) and abs(lag_x) < 0.15
    # the drift removal adds no per-line offset of its own: one line's few quiet samples would leave
    # one of several % of the peak at this SNR; pooled over the lines, it stays below 1.5 %
    peak = np.abs(truth.velocity(tuple(out.meta["tracking"]["strip"]), out.t)).max()
    assert r.mean(axis=1).std() < 0.015 * peak
    gen = torch.Generator().manual_seed(0)
    v = torch.zeros(1, 200, 60, dtype=torch.float64)
    v[0, 0, 0] = 1.0  # max|v| = 1
    n = (add_tracking_noise(v, 0.1, DT, generator=gen) - v)[0].numpy()
    assert n.std() == pytest.approx(0.1, rel=0.03)
    assert np.mean([np.corrcoef(line[:-1], line[1:])[0, 1] for line in n]) == pytest.approx(-0.5, abs=0.02)


def test_tracking_noise_levels_cutoffs_and_seeds():
    v = torch.zeros(3, 50, 80, dtype=torch.float64)
    v[:, 0, 0] = torch.tensor([1.0, 2.0, 4.0])
    level = torch.tensor([0.05, 0.0, 0.05], dtype=torch.float64)
    cutoff = torch.tensor([0.0, 0.0, 1000.0], dtype=torch.float64)
    a = add_tracking_noise(v, level, DT, cutoff, generator=torch.Generator().manual_seed(3))
    b = add_tracking_noise(v, level, DT, cutoff, generator=torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    assert torch.equal(a[1], v[1])  # level 0: untouched
    n0 = (a[0] - v[0]).std().item()
    assert n0 == pytest.approx(0.05, rel=0.05)  # relative to max|v| = 1
    # the third passed the low-pass (lines without the spike of v): almost nothing left above
    # 3 kHz, where the unfiltered noise keeps most of its power (a spectrum rising as sin^2)
    f = np.fft.rfftfreq(80, DT)
    hi = f > 3000
    hann = np.hanning(80)  # no leakage of the strong low band into the high one
    p0 = np.abs(np.fft.rfft(a[0, 1:].numpy() * hann, axis=-1)) ** 2
    p2 = np.abs(np.fft.rfft(a[2, 1:].numpy() * hann, axis=-1)) ** 2
    assert p0[:, hi].sum() / p0.sum() > 0.6 and p2[:, hi].sum() / p2.sum() < 0.01
    with pytest.raises(ValueError, match=">= 0"):
        add_tracking_noise(v, -0.1, DT)
