import hashlib
import json

import numpy as np
import pytest
import torch

from tpm_torch import Acquisition, simulate
from tpm_torch.datasets import TwinPeakDataset, draw_group, generate_dataset
from tpm_torch.protocol import (
    DEFAULT_GRID,
    PRIORS,
    FeatureGrid,
    Protocol,
    descriptors,
    draw_parameters,
    prior_acquisition,
    prior_features,
)

SMALL = dict(n=96, shard_size=32, group_size=16, progress=False)


def _hashes(root):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.glob("shard_*.h5"))}


def test_deterministic_whatever_the_workers(tmp_path):
    a = generate_dataset(tmp_path / "a", "kv", seed=5, workers=1, **SMALL)
    b = generate_dataset(tmp_path / "b", "kv", seed=5, workers=2, **SMALL)
    assert _hashes(tmp_path / "a") == _hashes(tmp_path / "b")
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    c = generate_dataset(tmp_path / "c", "kv", seed=6, workers=1, **SMALL)
    assert _hashes(tmp_path / "c") != _hashes(tmp_path / "a")
    assert c["n_shards"] == 3


def test_resume_after_interruption(tmp_path):
    root = tmp_path / "r"
    full = generate_dataset(root, "kv", seed=1, workers=1, **SMALL)
    h = _hashes(root)
    (root / "shard_00001.h5").unlink()
    (root / "shard_00002.h5").write_bytes(b"partial")  # a torn write
    again = generate_dataset(root, "kv", seed=1, workers=1, **SMALL)
    assert _hashes(root) == h and again["shards"] == full["shards"]
    with pytest.raises(ValueError, match="different dataset"):
        generate_dataset(root, "kv", seed=2, workers=1, **SMALL)


def test_resume_refuses_what_another_run_made_and_remakes_what_is_damaged(tmp_path):
    import shutil

    import h5py

    a, b = tmp_path / "a", tmp_path / "b"
    generate_dataset(a, "kv", seed=0, workers=1, **SMALL)
    generate_dataset(b, "kv", seed=1, workers=1, **SMALL)
    clean = _hashes(a)
    shutil.copy(b / "shard_00001.h5", a / "shard_00001.h5")  # a shard of seed 1 in the seed-0 dataset
    with pytest.raises(ValueError, match=r"shard_00001.h5 belongs to another dataset \(seed 1 \(this run: 0\)\)"):
        generate_dataset(a, "kv", seed=0, workers=1, **SMALL)
    (a / "shard_00001.h5").unlink()
    (a / "manifest.json").unlink()
    with pytest.raises(ValueError, match="belongs to another dataset"):  # no manifest: the shards still say whose
        generate_dataset(a, "kv", seed=1, workers=1, **SMALL)
    with h5py.File(a / "shard_00002.h5", "r+") as f:  # complete, the right n, every row zero
        f["params"][...] = 0.0
    with pytest.warns(UserWarning, match="shard_00002.h5 was incomplete or damaged"):
        again = generate_dataset(a, "kv", seed=0, workers=1, **SMALL)
    assert _hashes(a) == clean and len(again["shards"]) == 3
    m = json.loads((a / "manifest.json").read_text())
    m["versions"]["tpm_torch"] = "0.0.1"
    (a / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(ValueError, match=r"other versions \(tpm_torch 0.0.1"):
        generate_dataset(a, "kv", seed=0, workers=1, n=200, shard_size=32, group_size=16, progress=False)


def test_a_second_generation_into_the_same_directory_is_refused(tmp_path):
    import fcntl

    root = tmp_path / "d"
    root.mkdir()
    with open(root / ".generate.lock", "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ValueError, match="another generation is writing into this directory"):
            generate_dataset(root, "kv", seed=0, workers=1, **SMALL)
    assert not list(root.glob("shard_*"))
    generate_dataset(root, "kv", seed=0, workers=1, **SMALL)  # released: it runs


def test_two_cli_generations_started_together_leave_one_clean_dataset(tmp_path):
    import subprocess
    import sys

    ref = tmp_path / "ref"
    generate_dataset(ref, "kv", seed=0, workers=1, **SMALL)
    root = tmp_path / "d"
    argv = [sys.executable, "-m", "tpm_torch.cli", "generate", "--samples", "96", "--shard-size", "32"]
    argv += ["--group-size", "16", "--workers", "1", "--no-progress", "--out", str(root)]
    procs = [subprocess.Popen(argv, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    results = [(p.wait(), p.stderr.read()) for p in procs]
    for rc, err in results:
        assert rc == 0 or (rc == 2 and "another generation is writing" in err and err.count("\n") == 1), err
    if any(rc == 2 for rc, _ in results):
        subprocess.run(argv, check=True, capture_output=True)
    assert _hashes(root) == _hashes(ref)
    assert not list(root.glob("*.tmp"))


def test_sigterm_stops_the_workers_in_one_line_and_the_run_resumes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    ref = tmp_path / "ref"
    small = dict(n=2048, shard_size=32, group_size=16, progress=False)
    generate_dataset(ref, "kv", seed=0, workers=2, **small)
    root = tmp_path / "d"
    argv = [sys.executable, "-m", "tpm_torch.cli", "generate", "--samples", "2048", "--shard-size", "32"]
    argv += ["--group-size", "16", "--workers", "2", "--no-progress", "--out", str(root)]
    proc = subprocess.Popen(argv, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 60
    while not list(root.glob("shard_*.h5")) and time.time() < deadline:  # mid-run: the first shards are in
        time.sleep(0.02)
    try:
        proc.send_signal(signal.SIGTERM)
    except ProcessLookupError:  # already gone
        pass
    rc, err = proc.wait(timeout=30), proc.stderr.read()
    if rc == 0:
        pytest.skip("the run finished before the signal")
    assert rc == 143 and err.strip() == "error: terminated (SIGTERM)", err
    time.sleep(1.0)  # no worker left writing
    done = set(_hashes(root))
    time.sleep(1.0)
    assert set(_hashes(root)) == done
    subprocess.run(argv, check=True, capture_output=True)
    assert _hashes(root) == _hashes(ref)


def test_reader_and_contents(tmp_path):
    root = tmp_path / "d"
    m = generate_dataset(root, "kv", seed=3, workers=1, keep_xt=True, **SMALL)
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["n"] == 96 and manifest["prior"]["G0"] == [500.0, 20000.0, True] and manifest["schema"] == 2
    assert set(manifest["versions"]) >= {"tpm_torch", "torch", "numpy", "h5py"}
    ds = TwinPeakDataset(root)
    assert len(ds) == 96
    item = ds[50]
    assert item["features"].shape == (DEFAULT_GRID.n_features,) and item["params"].shape == (2,)
    assert item["descriptors"].shape == (10,)
    arr = ds.arrays()
    g0, tau = arr["params"][:, 0], arr["params"][:, 1]
    assert g0.min() >= 500 and g0.max() <= 20000 and tau.min() >= 0.02e-3 and tau.max() <= 2e-3
    assert (arr["noise"][:, 0] == 0).any() and (arr["noise"][:, 0] > 0).any()
    assert np.isfinite(arr["features"]).all()
    # every stored acquisition lies in the protocol it was drawn from
    proto = Protocol()
    for d in arr["descriptors"][::16]:
        dx, x0, xl, dt, t0, tl = d[:6]
        acq = Acquisition.from_grid(x0, dx, int(round(xl / dx)) + 1, t0, dt, int(round(tl / dt)) + 1,
                                    push_sigma=d[6], push_duration=d[7],
                                    push_sigma_z=None if d[8] == 0 else 1 / d[8])  # fmt: skip
        assert proto.check(acq) == []
    import h5py

    with h5py.File(root / "shard_00000.h5") as f:
        assert len(f["xt"]) == 2 and f["xt"]["g0000000"].shape[0] == 16
    # worker-safe: a DataLoader with workers reads the same items
    loader = torch.utils.data.DataLoader(ds, batch_size=32, num_workers=2)
    feats = torch.cat([b["features"] for b in loader])
    torch.testing.assert_close(feats, torch.as_tensor(arr["features"]))
    assert m["shards"][0]["n"] == 32


def test_group_features_match_direct_extraction():
    """The features stored for each sample equal the prior's features of its own x-t data."""
    g = draw_group("kv", 0, 4, 8, keep_xt=True)
    direct = prior_features(torch.as_tensor(g.xt), g.acquisition)
    np.testing.assert_allclose(g.features, direct.numpy(), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(g.descriptors[0], descriptors(g.acquisition))


@pytest.mark.parametrize("g", [FeatureGrid.from_dict({}), DEFAULT_GRID], ids=["before-min-fft", "default"])
def test_prior_features_read_the_wave_speed(g):
    """An elastic wave: both peak curves give the shear wave speed at the grid points in the band."""
    acq = Acquisition.paper()
    v = simulate("kv", {"G0": torch.tensor([4000.0]), "tau": torch.tensor([0.0])}, acq)
    feats = prior_features(v, acq, g)[0]
    speed_f, mask_f = feats[: g.n_f], feats[2 * g.n_f : 3 * g.n_f]
    o = 3 * g.n_f
    speed_k, mask_k = feats[o : o + g.n_k], feats[o + 2 * g.n_k : o + 3 * g.n_k]
    c = np.log(2.0)  # sqrt(4000 / 1000) m/s
    # mid-band, where the elastic peaks follow c k = 2 pi f within a few per cent
    mid_f = mask_f.bool() & torch.as_tensor((g.f > 150) & (g.f < 600))
    mid_k = mask_k.bool() & torch.as_tensor((g.k > 600) & (g.k < 2500))
    assert mid_f.sum() >= 5 and mid_k.sum() >= 5
    assert float((speed_f[mid_f] - c).abs().max()) < 0.06
    assert float((speed_k[mid_k] - c).abs().max()) < 0.06
    # levels are at most 0 (relative to the largest peak) and masks are 0 or 1
    assert float(feats[g.n_f : 2 * g.n_f].max()) <= 1e-9
    assert set(torch.unique(mask_f).tolist()) <= {0.0, 1.0}


def test_feature_band_follows_the_window():
    """Grid points enter the band from band_periods periods of the window up (in t for f, in x for k)."""
    acq = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40)  # 9.6 ms, 6.3 mm
    for periods in (1.0, 2.0):
        g = FeatureGrid(band_periods=periods)
        v = simulate("kv", {"G0": torch.tensor([3000.0]), "tau": torch.tensor([2e-4])}, acq)
        feats = prior_features(v, acq, g)[0]
        mask_f, mask_k = feats[2 * g.n_f : 3 * g.n_f].bool(), feats[3 * g.n_f + 2 * g.n_k :].bool()
        f_lo, k_lo = periods / (acq.nt * acq.dt), periods * 2 * np.pi / (acq.nx * acq.dx)
        assert g.f[mask_f.numpy()].min() >= f_lo and g.f[~mask_f.numpy() & (g.f > f_lo)].min() > 0.45 / acq.dt
        assert g.k[mask_k.numpy()].min() >= k_lo
        assert (g.k[mask_k.numpy()] < 2 * k_lo).any() or periods == 2.0


def test_feature_grid_from_older_records():
    """Records without the processing fields were written with 2x padding and a two-period band."""
    old = {"f_min": 20.0, "f_max": 3000.0, "n_f": 40, "k_min": 60.0, "k_max": 30000.0, "n_k": 40}
    g = FeatureGrid.from_dict(old)
    assert (g.pad_factor, g.min_fft, g.band_periods) == (2.0, 1, 2.0)
    acq = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40)
    assert prior_acquisition(acq, g).fft_shape == (48, 80)  # 2x padding, as these records were made
    assert prior_acquisition(acq).fft_shape == (256, 256)  # the default: at least 256 bins per axis
    assert prior_acquisition(Acquisition.paper()).fft_shape == (256, 300)
    assert FeatureGrid.from_dict(DEFAULT_GRID.as_dict()) == DEFAULT_GRID


def test_the_tracker_noise_is_drawn_after_the_eq24_levels_and_only_where_asked():
    """Without tracker noise (the default, and every protocol recorded before it) the draws keep
    their stream: the eq. 24 levels of a seed are the same with and without the tracker's columns."""
    from dataclasses import replace

    assert Protocol().p_tracking == 0.0
    assert Protocol.from_dict({k: v for k, v in Protocol().as_dict().items() if "tracking" not in k}) == Protocol()
    a = Protocol().draw_noise(np.random.default_rng(5), 64)
    b = replace(Protocol(), p_tracking=0.35).draw_noise(np.random.default_rng(5), 64)
    assert a.shape == (64, 2) and b.shape == (64, 4)
    np.testing.assert_array_equal(a, b[:, :2])
    on = b[:, 2] > 0
    assert 0.15 < on.mean() < 0.6 and (b[~on, 3] == 0).all()
    assert ((b[on, 2] >= 0.01) & (b[on, 2] <= 0.6)).all() and set(b[on, 3]) <= {0.0, 1000.0}
    group = draw_group("kv", 0, 1, 16, replace(Protocol(), p_tracking=1.0))
    assert group.noise.shape == (16, 4) and np.isfinite(group.features).all()


def test_feature_grid_refuses_bad_values():
    with pytest.raises(ValueError, match="pad_factor"):
        FeatureGrid(pad_factor=0.5)
    with pytest.raises(ValueError, match="min < max"):
        FeatureGrid(f_min=100.0, f_max=50.0)


def test_protocol_domain_check_names_what_is_outside(paper_acq):
    proto = Protocol()
    assert proto.check(paper_acq) == []
    ex_vivo = Acquisition.from_grid(4e-3, 0.3e-3, 21, 0.535e-3, 0.24e-3, 40, push_sigma_z=5e-3)
    in_vivo = Acquisition.from_grid(5e-3, 0.2e-3, 51, 0.0, 0.1e-3, 201, push_sigma_z=5e-3)
    assert proto.check(ex_vivo) == [] and proto.check(in_vivo) == []
    coarse = paper_acq.replace(x=np.arange(1, 40) * 1e-3)
    assert any(r.startswith("dx 1 mm") for r in proto.check(coarse))
    late = Acquisition.from_grid(1e-3, 0.25e-3, 60, 8e-3, 0.1e-3, 100)
    assert any(r.startswith("first t") for r in proto.check(late))
    long_push = paper_acq.replace(push_sigma_z=0.1)
    assert any("push_sigma_z" in r for r in proto.check(long_push))
    assert proto.check(long_push, push_sigma_z_known=False) == []


def test_parameter_boxes_and_zener_order():
    rng = np.random.default_rng(0)
    for model, box in PRIORS.items():
        p = draw_parameters(model, 2000, rng)
        for n, (lo, hi, _) in box.items():
            assert p[n].min() >= lo * (1 - 1e-9) and p[n].max() <= hi * (1 + 1e-9), (model, n)
    z = draw_parameters("zener", 2000, rng)
    assert np.all(z["Ginf"] < z["G0"])  # a physical solid: relaxed modulus below the instantaneous one


def test_bad_generation_input(tmp_path):
    with pytest.raises(ValueError, match="no prior box"):
        generate_dataset(tmp_path, "nope", n=10)
    with pytest.raises(ValueError, match=">= 1"):
        generate_dataset(tmp_path, "kv", n=0)
    with pytest.raises(ValueError, match="manifest"):
        TwinPeakDataset(tmp_path / "missing")
    assert set(PRIORS) >= {"kv", "springpot"}


def test_generation_survives_sigkill_and_resumes_byte_identical(tmp_path):
    """A real ``tpm generate`` process killed mid-computation and mid-write; no partial shard is ever
    readable, and the resumed dataset equals an uninterrupted run byte for byte."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import h5py

    from tpm_torch.datasets import TwinPeakDataset

    def cmd(out):
        return [
            sys.executable, "-m", "tpm_torch", "generate", "--model", "kv", "--n", "768", "--shard-size", "256",
            "--group-size", "64", "--workers", "1", "--seed", "5", "--keep-xt", "--no-progress", "--out", str(out),
        ]  # fmt: skip

    ref, run = tmp_path / "ref", tmp_path / "run"
    subprocess.run(cmd(ref), check=True, capture_output=True)

    def start_and_kill(until):
        proc = subprocess.Popen(cmd(run), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        t_end = time.time() + 120
        while proc.poll() is None and not until() and time.time() < t_end:
            time.sleep(0.001)
        alive = proc.poll() is None
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        return alive

    def no_partial_shard_is_readable():
        with pytest.raises(ValueError, match="incomplete"):
            TwinPeakDataset(run)
        for tmp in run.glob(".*.tmp"):
            try:
                with h5py.File(tmp, "r") as f:
                    assert int(f.attrs.get("complete", 0)) != 1
            except OSError:
                pass  # not even an HDF5 file yet
        for shard in run.glob("shard_*.h5"):
            with h5py.File(shard, "r") as f:  # a shard under its final name is always complete
                assert int(f.attrs["complete"]) == 1

    # 1: killed while computing shard 1 (shard 0 done, no temporary file yet)
    assert start_and_kill(lambda: (run / "shard_00000.h5").exists())
    no_partial_shard_is_readable()
    # 2: killed while shard 1 is being written to its temporary file
    assert start_and_kill(lambda: bool(list(run.glob(".shard_00001.*.h5.tmp"))))
    assert list(run.glob(".shard_00001.*.h5.tmp")) and not (run / "shard_00001.h5").exists()
    no_partial_shard_is_readable()
    # resume
    subprocess.run(cmd(run), check=True, capture_output=True)
    assert not list(run.glob(".shard_*.tmp"))
    assert _hashes(ref) == _hashes(run) and len(_hashes(run)) == 3
    m_ref, m_run = (json.loads((d / "manifest.json").read_text()) for d in (ref, run))
    assert m_ref["shards"] == m_run["shards"]
    assert len(TwinPeakDataset(run)) == 768


def test_manifest_written_before_the_processing_fields(tmp_path):
    """A manifest without pad_factor / min_fft / band_periods is the older processing: resuming it
    with that grid is the same dataset, with the default grid a different one."""
    legacy = FeatureGrid.from_dict({})
    generate_dataset(tmp_path, n=8, seed=1, shard_size=8, group_size=8, workers=1, grid=legacy, progress=False)
    mpath = tmp_path / "manifest.json"
    m = json.loads(mpath.read_text())
    for k in ("pad_factor", "min_fft", "band_periods"):
        del m["feature_grid"][k]
    mpath.write_text(json.dumps(m))
    generate_dataset(tmp_path, n=8, seed=1, shard_size=8, group_size=8, workers=1, grid=legacy, progress=False)
    with pytest.raises(ValueError, match="feature_grid"):
        generate_dataset(tmp_path, n=8, seed=1, shard_size=8, group_size=8, workers=1, progress=False)
