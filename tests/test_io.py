import json

import h5py
import numpy as np
import pytest
from scipy.io import savemat

from tpm_torch import SWEData, load, save
from tpm_torch.io import mirror


@pytest.fixture()
def data():
    rng = np.random.default_rng(0)
    x = 1e-3 + 0.2e-3 * np.arange(12)
    t = 1e-4 * np.arange(30)
    return SWEData(rng.normal(size=(12, 30)), x, t)


@pytest.mark.parametrize("suffix", [".npz", ".mat", ".h5"])
def test_round_trip(tmp_path, data, suffix):
    p = save(tmp_path / f"d{suffix}", data, {"model": "kv"})
    back = load(p)
    np.testing.assert_allclose(back.v, data.v)
    np.testing.assert_allclose(back.x, data.x)
    np.testing.assert_allclose(back.t, data.t)


def test_mat_v73_through_h5py(tmp_path, data):
    p = tmp_path / "v73.mat"
    with h5py.File(p, "w") as f:  # MATLAB v7.3 is HDF5 with column-major arrays
        f.create_dataset("v", data=data.v.T)
        f.create_dataset("x", data=data.x[None, :].T)
        f.create_dataset("t", data=data.t[None, :].T)
        f.create_dataset("comment", data=np.arange(3))
    back = load(p)
    np.testing.assert_allclose(back.v, data.v)


def test_qiba_aliases_and_units(tmp_path, data):
    p = tmp_path / "qiba.mat"
    savemat(p, {"arfidata": data.v * 1e3, "lat": data.x * 1e3, "t": data.t * 1e3, "extra": np.ones(3)})
    back = load(p, x_unit="mm", t_unit="ms", v_unit="mm/s")
    np.testing.assert_allclose(back.x, data.x)
    np.testing.assert_allclose(back.t, data.t)
    np.testing.assert_allclose(back.v, data.v)
    assert back.meta["variables"] == {"v": "arfidata", "x": "lat", "t": "t"}
    # without the unit option, mm positions are refused at once as implausible
    with pytest.raises(ValueError, match="did you pass mm"):
        load(p)


def test_windows(tmp_path, data):
    p = save(tmp_path / "d.npz", data)
    w = load(p, x_window=(1.4e-3, 2.6e-3), t_window=(0.5e-3, 2.0e-3))
    assert w.x[0] == pytest.approx(1.4e-3) and w.x[-1] == pytest.approx(2.6e-3)
    assert w.t[0] == pytest.approx(0.5e-3) and w.t[-1] == pytest.approx(2.0e-3)
    np.testing.assert_allclose(w.v, data.v[2:9, 5:21])
    with pytest.raises(ValueError, match="keeps 1 samples"):
        load(p, x_window=(1.0e-3, 1.1e-3))
    with pytest.raises(ValueError, match="min < max"):
        load(p, t_window=(2e-3, 1e-3))


def test_mirror(tmp_path, data):
    neg = SWEData(data.v[::-1].copy(), -data.x[::-1], data.t)
    p = save(tmp_path / "neg.npz", neg)
    with pytest.raises(ValueError, match="mirror"):
        load(p)
    m = load(p, mirror_negative=True)
    np.testing.assert_allclose(m.x, data.x)
    np.testing.assert_allclose(m.v, data.v)
    np.testing.assert_allclose(mirror(neg).v, data.v)


def test_bad_files(tmp_path, data):
    with pytest.raises(ValueError, match="no such file"):
        load(tmp_path / "missing.npz")
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(ValueError, match="cannot read"):
        load(bad)
    (tmp_path / "d.csv").write_text("1,2,3")
    with pytest.raises(ValueError, match="unsupported file type"):
        load(tmp_path / "d.csv")
    np.savez(tmp_path / "nov.npz", x=data.x, t=data.t)
    with pytest.raises(ValueError, match="no variable for 'v'"):
        load(tmp_path / "nov.npz")
    np.savez(tmp_path / "tr.npz", v=data.v.T, x=data.x, t=data.t)
    with pytest.raises(ValueError, match=r"\[nt, nx\]"):
        load(tmp_path / "tr.npz")
    np.testing.assert_allclose(load(tmp_path / "tr.npz", transpose=True).v, data.v)
    v = data.v.copy()
    v[0, 0] = np.nan
    np.savez(tmp_path / "nan.npz", v=v, x=data.x, t=data.t)
    with pytest.raises(ValueError, match="NaN"):
        load(tmp_path / "nan.npz")
    np.savez(tmp_path / "nonuni.npz", v=data.v, x=data.x**1.5, t=data.t)
    with pytest.raises(ValueError, match="uniformly spaced"):
        load(tmp_path / "nonuni.npz")
    with pytest.raises(ValueError, match="unknown unit"):
        load(tmp_path / "tr.npz", x_unit="furlong")


def test_save_json_handles_nan(tmp_path):
    from tpm_torch.io import save_json

    p = save_json(tmp_path / "r.json", {"a": float("nan"), "b": np.arange(3)})
    assert json.loads(p.read_text()) == {"a": None, "b": [0, 1, 2]}


def test_a_mat_file_that_crashes_scipys_reader_is_an_error(tmp_path):
    """An invalid element type code makes scipy's MATLAB v5 reader segfault; here it is one ValueError."""
    import io
    import struct

    buf = io.BytesIO()
    t = 0.25e-3 * np.arange(40)
    savemat(buf, {"v": np.ones((16, 40)), "x": 1e-3 + 0.5e-3 * np.arange(16), "t": t})
    raw = bytearray(buf.getvalue())
    tag = struct.pack("<II", 9, t.size * 8)  # miDOUBLE tag of t's real part
    i = raw.rfind(tag)
    assert i > 0
    raw[i] = 251  # no such MATLAB data type
    bad = tmp_path / "crash.mat"
    bad.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="cannot read file"):
        load(bad)


def test_only_v_x_t_are_read(tmp_path, data):
    """An extra member whose data are cut short would fail to read: load must never touch it."""
    import zipfile

    p = tmp_path / "extra.npz"
    np.savez(p, v=data.v, x=data.x, t=data.t, junk=np.zeros((1000, 1000)))
    cut = tmp_path / "cut.npz"
    with zipfile.ZipFile(p) as src, zipfile.ZipFile(cut, "w") as dst:
        for info in src.infolist():
            body = src.read(info)
            dst.writestr(info, body[:200] if info.filename == "junk.npy" else body)
    with pytest.raises(ValueError):
        np.load(cut)["junk"]
    np.testing.assert_allclose(load(cut).v, data.v)


def test_sizes_are_checked_from_the_header_before_reading(tmp_path, data, monkeypatch):
    import tpm_torch.io as tio

    big = tmp_path / "big.h5"
    with h5py.File(big, "w") as f:  # 12.8 GB declared, a few KB on disk (chunks never written)
        f.create_dataset("v", shape=(40000, 40000), dtype="f8", chunks=(1000, 1000))
        f["x"], f["t"] = np.arange(40000.0), np.arange(40000.0)
    with pytest.raises(
        ValueError, match=r"v \(variable 'v'\) of shape \(40000, 40000\) takes 12.8 GB.*TPM_MAX_INPUT_BYTES"
    ):
        load(big)
    mat = tmp_path / "big.mat"
    savemat(mat, {"v": np.zeros((2000, 2000)), "x": data.x, "t": data.t}, do_compression=True)
    assert mat.stat().st_size < 200_000
    with pytest.raises(ValueError, match="2000, 2000.*32 MB|2000, 2000.*0.032 GB"):
        load(mat, max_bytes=10_000_000)
    monkeypatch.setattr(tio, "MAX_INPUT_BYTES", 1000)
    with pytest.raises(ValueError, match="above the limit of 1e-06 GB"):
        load(save(tmp_path / "d.npz", data))
