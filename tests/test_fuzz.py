"""Property-based fuzzing of the inputs users hand us: SWEData, Acquisition, load and ``tpm fit``.

Every case either works (and then its invariants hold) or raises the documented ``ValueError`` with
a one-line message; the CLI answers 0, 2 or 3 and never prints a traceback. The default suite runs a
few dozen examples per target; the ``slow`` variants run 1000 (CLI: 150).
"""

from __future__ import annotations

import contextlib
import io
import json
import tempfile
import warnings
from pathlib import Path

import h5py
import hypothesis.extra.numpy as hnp
import numpy as np
import pytest
import scipy.io
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from tpm_torch import Acquisition, SWEData, add_noise, load, simulate
from tpm_torch.cli import main

QUICK = settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
MANY = settings(max_examples=1000, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)

# a small valid acquisition: 16 x 40 samples, dx 0.5 mm from 1 mm, dt 0.25 ms from t = 0
X = 1e-3 + 0.5e-3 * np.arange(16)
T = 0.25e-3 * np.arange(40)


def _wave() -> np.ndarray:
    acq = Acquisition(x=X, t=T)
    p = {"G0": torch.tensor([3000.0], dtype=torch.float64), "tau": torch.tensor([3e-4], dtype=torch.float64)}
    v = add_noise(simulate("kv", p, acq), 0.1, 0.003, generator=torch.Generator().manual_seed(0))
    return v[0].numpy()


V = _wave()


def _one_line_value_error(fn):
    """fn() -> result, or None after a ValueError whose message is one non-empty line."""
    try:
        out = fn()
    except ValueError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg, repr(msg)
        event("refused with ValueError")
        return None
    event("accepted")
    return out


# ---------------------------------------------------------------------------------------------- SWEData

_DTYPES = st.sampled_from(["float64", "float32", "float16", "int16", "int64", "uint8", "bool", "complex64"])


@st.composite
def grids(draw, base, unit_scale=(1.0, 1.0, 1.0, 1e3, 1e-3)):
    """A grid near ``base``: as is, rescaled (unit mistakes), perturbed, reversed, with NaN, resized."""
    g = np.asarray(base, dtype=float) * draw(st.sampled_from(unit_scale))
    kinds = ["as_is"] * 4 + ["jitter", "nan", "reverse", "negative", "resize", "resize", "constant"]
    kind = draw(st.sampled_from(kinds))
    if kind == "jitter":
        g = g + draw(st.floats(1e-9, 1.0)) * (g[1] - g[0]) * np.sin(np.arange(g.size))
    elif kind == "nan":
        g = g.copy()
        g[draw(st.integers(0, g.size - 1))] = draw(st.sampled_from([np.nan, np.inf, -np.inf]))
    elif kind == "reverse":
        g = g[::-1].copy()
    elif kind == "negative":
        g = -g
    elif kind == "resize":
        n = draw(st.integers(0, 2 * g.size))
        g = g[0] + (g[1] - g[0]) * np.arange(n)
    elif kind == "constant":
        g = np.full(g.size, g[0])
    return g


@st.composite
def arrays_for(draw, shape):
    dtype = draw(_DTYPES)
    shape = draw(st.sampled_from([shape, shape[::-1], (shape[0],), (), (2, *shape), (shape[0], 0), (1, 1)]))
    elems = None
    if dtype.startswith("float"):
        elems = st.floats(allow_nan=True, allow_infinity=True, width=int(dtype[5:]))
    return draw(hnp.arrays(np.dtype(dtype), shape, elements=elems))


def _check_sewdata(v, x, t):
    d = _one_line_value_error(lambda: SWEData(v, x, t))
    if d is not None:
        assert d.v.dtype == np.float64 and np.all(np.isfinite(d.v))
        assert d.v.shape[-2:] == (d.x.size, d.t.size)
        assert np.all(np.diff(d.x) > 0) and np.all(np.diff(d.t) > 0)


@QUICK
@given(v=arrays_for(V.shape), x=grids(X), t=grids(T))
def test_fuzz_swedata(v, x, t):
    _check_sewdata(v, x, t)


@pytest.mark.slow
@MANY
@given(v=arrays_for(V.shape), x=grids(X), t=grids(T))
def test_fuzz_swedata_many(v, x, t):
    _check_sewdata(v, x, t)


# ---------------------------------------------------------------------------------------------- Acquisition

_NUM = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(1e-5, 5e-3),  # plausible for every push field but density
    st.floats(1.0, 10.0),  # plausible pad factors
    st.sampled_from([0.0, -1e-3, 1e-3, 1e3, 1000.0]),
)


def _check_acquisition(x, t, push):
    a = _one_line_value_error(lambda: Acquisition(x=x, t=t, **push))
    if a is not None:
        assert a.x0 > 0 and a.dx > 0 and a.x_max <= 1.0 and 0 < a.dt <= 0.01 and a.t_max > 0
        b = Acquisition(x=a.x_array() * (1 + 1e-15), t=a.t_array(), **push)
        assert a == b and hash(a) == hash(b)
        nfx, nft = a.fft_shape
        assert nfx >= a.nx and nft >= a.nt


@QUICK
@given(
    x=grids(X),
    t=grids(T),
    push=st.fixed_dictionaries(
        {},
        optional={"push_duration": _NUM, "push_sigma": _NUM, "push_sigma_z": _NUM, "density": _NUM, "pad_factor": _NUM},
    ),
)
def test_fuzz_acquisition(x, t, push):
    _check_acquisition(x, t, push)


@pytest.mark.slow
@MANY
@given(
    x=grids(X),
    t=grids(T),
    push=st.fixed_dictionaries(
        {},
        optional={"push_duration": _NUM, "push_sigma": _NUM, "push_sigma_z": _NUM, "density": _NUM, "pad_factor": _NUM},
    ),
)
def test_fuzz_acquisition_many(x, t, push):
    _check_acquisition(x, t, push)


# ---------------------------------------------------------------------------------------------- files

_DIR = Path(tempfile.mkdtemp(prefix="tpm-fuzz-"))
_FORMATS = (".npz", ".mat", ".h5", ".mat73")


def _write(path: Path, fmt: str, arrays: dict) -> Path:
    if fmt == ".npz":
        np.savez(path, **arrays)
    elif fmt == ".mat":
        scipy.io.savemat(path, arrays)
    else:
        with h5py.File(path, "w") as f:
            for k, a in arrays.items():
                # MATLAB v7.3 stores column-major: write the transpose, as MATLAB would
                f.create_dataset(k, data=np.asarray(a).T if fmt == ".mat73" else a)
    return path


@st.composite
def files(draw):
    """A valid file of the small wave, then one structural or byte-level corruption (or none)."""
    fmt = draw(st.sampled_from(_FORMATS))
    suffix = ".mat" if fmt == ".mat73" else fmt
    arrays = {"v": V, "x": X, "t": T}
    kind = draw(
        st.sampled_from(
            [
                "none",
                "truncate",
                "flip",
                "junk",
                "drop_var",
                "dtype",
                "nan",
                "transpose",
                "mm",
                "empty_v",
                "extra_var",
                "scalar_t",
                "zero",
            ]
        )
    )
    if kind == "drop_var":
        arrays.pop(draw(st.sampled_from(["v", "x", "t"])))
    elif kind == "dtype":
        arrays["v"] = draw(
            st.sampled_from([V > 0, V.astype(np.complex128), V.astype(np.float16), (V * 1e6).astype(int)])
        )
    elif kind == "nan":
        v = V.copy()
        v[draw(st.integers(0, V.shape[0] - 1)), draw(st.integers(0, V.shape[1] - 1))] = np.nan
        arrays["v"] = v
    elif kind == "transpose":
        arrays["v"] = V.T.copy()
    elif kind == "mm":
        arrays["x"] = X * 1e3
    elif kind == "empty_v":
        arrays["v"] = np.zeros((0, 40))
    elif kind == "extra_var":
        arrays["notes"] = np.arange(3.0)
    elif kind == "scalar_t":
        arrays["t"] = np.array(1e-3)
    elif kind == "zero":
        arrays["v"] = np.zeros_like(V)
    if fmt == ".mat73" and any(np.asarray(a).dtype.kind == "c" for a in arrays.values()):
        fmt = ".h5"  # h5py stores complex as a compound type MATLAB does not write; keep the case anyway
        suffix = ".h5"
    path = _DIR / f"case_{draw(st.integers(0, 10**9))}{suffix}"
    _write(path, fmt, arrays)
    raw = path.read_bytes()
    if kind == "truncate":
        path.write_bytes(raw[: draw(st.integers(0, len(raw) - 1))])
    elif kind == "flip":
        b = bytearray(raw)
        for _ in range(draw(st.integers(1, 8))):
            i = draw(st.integers(0, len(b) - 1))
            b[i] ^= draw(st.integers(1, 255))
        path.write_bytes(bytes(b))
    elif kind == "junk":
        path.write_bytes(raw + draw(st.binary(min_size=1, max_size=64)))
    return path


def _check_load(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # numpy's ComplexWarning or a cast warning must not slip through
        d = _one_line_value_error(lambda: load(path))
    if d is not None:
        assert d.v.shape[-2:] == (d.x.size, d.t.size) and np.all(np.isfinite(d.v))
        assert d.x[0] > 0 and d.x[-1] < 1.0


@QUICK
@given(path=files())
def test_fuzz_load(path):
    try:
        _check_load(path)
    finally:
        path.unlink(missing_ok=True)


@pytest.mark.slow
@MANY
@given(path=files())
def test_fuzz_load_many(path):
    try:
        _check_load(path)
    finally:
        path.unlink(missing_ok=True)


# ---------------------------------------------------------------------------------------------- tpm fit


def _check_cli_fit(path, extra):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(["fit", str(path), "--init", "grid", "--max-iter", "8", "--json", *extra])
    text = err.getvalue()
    event(f"exit status {rc}")
    assert "Traceback" not in text
    assert rc in (0, 2, 3), (rc, text)
    if rc == 2:
        lines = [ln for ln in text.splitlines() if not ln.startswith("warning: ")]
        assert len(lines) == 1 and lines[0].startswith("error: "), text
        assert out.getvalue() == ""
    else:
        assert all(ln.startswith("warning: ") for ln in text.splitlines()), text
        obj = json.loads(out.getvalue())
        objs = obj if isinstance(obj, list) else [obj]  # --batch prints a list
        assert all(o["converged"] for o in objs) == (rc == 0)


_CLI_EXTRA = st.sampled_from(
    [
        [],
        ["--f-range", "50", "400"],
        ["--k-range", "200", "2000"],
        ["--f-range", "0", "1e9"],
        ["--x-unit", "mm"],
        ["--t-unit", "ms"],
        ["--x-window", "2e-3", "6e-3"],
        ["--mirror"],
        ["--push-sigma", "3e-4", "--dims", "3"],
        ["--dims", "3", "--push-sigma-z", "4e-3"],
        ["--model", "springpot"],
        ["--peak-smoothing", "0.5"],
        ["--batch"],
    ]
)


@settings(max_examples=15, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(path=files(), extra=_CLI_EXTRA)
def test_fuzz_cli_fit(path, extra):
    try:
        _check_cli_fit(path, extra)
    finally:
        path.unlink(missing_ok=True)


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(path=files(), extra=_CLI_EXTRA)
def test_fuzz_cli_fit_many(path, extra):
    try:
        _check_cli_fit(path, extra)
    finally:
        path.unlink(missing_ok=True)
