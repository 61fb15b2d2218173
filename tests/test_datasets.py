import hashlib
import json

import numpy as np
import pytest
import torch

from tpm_torch.datasets import PRIORS, Protocol, TwinPeakDataset, draw_group, generate_dataset
from tpm_torch.features import peak_features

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


def test_reader_and_contents(tmp_path):
    root = tmp_path / "d"
    m = generate_dataset(root, "kv", seed=3, workers=1, keep_xt=True, **SMALL)
    manifest = json.loads((root / "manifest.json").read_text())
    assert manifest["n"] == 96 and manifest["prior"]["G0"] == [500.0, 20000.0, True]
    assert set(manifest["versions"]) >= {"tpm_torch", "torch", "numpy", "h5py"}
    ds = TwinPeakDataset(root)
    assert len(ds) == 96
    item = ds[50]
    assert item["features"].shape == (192,) and item["params"].shape == (2,)
    arr = ds.arrays()
    g0, tau = arr["params"][:, 0], arr["params"][:, 1]
    assert g0.min() >= 500 and g0.max() <= 20000 and tau.min() >= 0.02e-3 and tau.max() <= 2e-3
    # ranges consistent with the grid: below the Nyquist limits of each sample's acquisition
    dx, dt = arr["descriptors"][:, 0], arr["descriptors"][:, 3]
    assert np.all(arr["ranges"][:, 1] <= 0.5 / dt) and np.all(arr["ranges"][:, 3] <= np.pi / dx)
    assert np.all(arr["ranges"][:, 0] < arr["ranges"][:, 1]) and np.all(arr["ranges"][:, 2] < arr["ranges"][:, 3])
    assert (arr["noise"][:, 0] == 0).any() and (arr["noise"][:, 0] > 0).any()
    assert np.isfinite(arr["features"]).all()
    import h5py

    with h5py.File(root / "shard_00000.h5") as f:
        assert len(f["xt"]) == 2 and f["xt"]["g0000000"].shape[0] == 16
    # worker-safe: a DataLoader with workers reads the same items
    loader = torch.utils.data.DataLoader(ds, batch_size=32, num_workers=2)
    feats = torch.cat([b["features"] for b in loader])
    torch.testing.assert_close(feats, torch.as_tensor(arr["features"]))
    assert m["shards"][0]["n"] == 32


def test_group_peaks_match_direct_extraction():
    """Peaks stored for each sample equal a direct extraction on its own x-t data and ranges."""
    from tpm_torch import twin_peaks

    g = draw_group("kv", 0, 4, 8, keep_xt=True)
    for i in (0, 5):
        fr, kr = tuple(g.ranges[i, :2]), tuple(g.ranges[i, 2:])
        pk = twin_peaks(torch.as_tensor(g.xt[i]), g.acquisition, fr, kr)
        ok_k = np.isin(g.peaks["k"], pk.k.numpy())
        ok_f = np.isin(g.peaks["f"], pk.f.numpy())
        np.testing.assert_allclose(g.peaks["f_of_k"][i, ok_k], pk.f_of_k.numpy(), rtol=1e-5)
        np.testing.assert_allclose(g.peaks["k_of_f"][i, ok_f], pk.k_of_f.numpy(), rtol=1e-5)
        assert np.isnan(g.peaks["f_of_k"][i, ~ok_k]).all()


def test_features_resample_and_mask():
    k = torch.tensor([100.0, 200.0, 400.0, 800.0])
    f_of_k = 2 * np.pi / 2.0 * k[None]  # f = c k / (2 pi) with c = 2 m/s... written as f = pi k
    f_of_k = (2.0 * k / (2 * np.pi))[None]
    f = torch.tensor([50.0, 100.0, 200.0])
    k_of_f = (2 * np.pi * f / 2.0)[None]
    feats = peak_features(k, f_of_k, f, k_of_f, torch.tensor([[60.0, 150.0]]), torch.tensor([[150.0, 700.0]]))
    from tpm_torch.features import DEFAULT_GRID as G

    vf, mf = feats[0, : G.n_f], feats[0, G.n_f : 2 * G.n_f]
    vk, mk = feats[0, 2 * G.n_f : 2 * G.n_f + G.n_k], feats[0, 2 * G.n_f + G.n_k :]
    inside_f = (G.f >= 60) & (G.f <= 150)
    inside_k = (G.k >= 150) & (G.k <= 700)
    assert torch.equal(mf.bool(), torch.as_tensor(inside_f)) and torch.equal(mk.bool(), torch.as_tensor(inside_k))
    torch.testing.assert_close(vf[mf.bool()], torch.full((int(inside_f.sum()),), np.log(2.0), dtype=vf.dtype))
    torch.testing.assert_close(vk[mk.bool()], torch.full((int(inside_k.sum()),), np.log(2.0), dtype=vk.dtype))
    assert (vf[~mf.bool()] == 0).all()


def test_protocol_domain_check(paper_acq):
    assert Protocol().contains(paper_acq) == []
    assert "dx" in Protocol().contains(paper_acq.replace(x=np.arange(1, 40) * 1e-3))


def test_bad_generation_input(tmp_path):
    with pytest.raises(ValueError, match="no dataset prior"):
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
        for tmp in run.glob("*.tmp"):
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
    assert start_and_kill(lambda: (run / "shard_00001.h5.tmp").exists())
    assert (run / "shard_00001.h5.tmp").exists() and not (run / "shard_00001.h5").exists()
    no_partial_shard_is_readable()
    # resume
    subprocess.run(cmd(run), check=True, capture_output=True)
    assert not list(run.glob("*.tmp"))
    assert _hashes(ref) == _hashes(run) and len(_hashes(run)) == 3
    m_ref, m_run = (json.loads((d / "manifest.json").read_text()) for d in (ref, run))
    assert m_ref["shards"] == m_run["shards"]
    assert len(TwinPeakDataset(run)) == 768
