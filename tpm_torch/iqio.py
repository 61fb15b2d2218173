"""Readers and a writer of beamformed IQ, with the conventions of :mod:`tpm_torch.tracking`.

* **Plain** ``.npz`` / ``.h5`` / ``.mat``: ``iq`` [frames, depth, lines] complex (or ``i`` and
  ``q``), ``z`` (m per depth sample), ``x`` (m per line), ``t`` (s per frame, 0 at the push start;
  or ``prf`` in Hz with ``n_references``, the frames before the push), ``f0`` (Hz, the demodulation
  frequency), ``c`` (m/s; 1540 assumed, with a warning, when absent) and optionally ``focus`` (m),
  ``push_duration`` (s) and ``push_x`` (m). :func:`save_iq` writes it.
* **Verasonics / QIBA**: ``<stamp>_IQreal.bin`` and ``<stamp>_IQimag.bin`` (int32, MATLAB's column
  order [depth, lines, frames]) beside ``<stamp>_parameters.mat`` (v5 or v7.3) holding ``PData``
  (its second element where there are two: ``Size``, and ``PDelta`` / ``Origin`` in wavelengths
  c / (Trans.frequency)), ``Trans.frequency`` (MHz), ``Resource.Parameters.speedOfSound`` (m/s),
  ``TW(1).Parameters(1)`` (the tracking frequency: MHz, or a count of 180 MHz clock cycles per
  half period above 10), ``TX(lastBmodeTransmit + 2).focus`` (the push focus, wavelengths), ``T``
  (ms, 0 at the push) and ``ne`` (frames). The tracking frequency is taken as f0.
* **USTB UFF** (``.uff``, read with ``pyuff-ustb``): a ``beamformed_data`` of a linear scan
  (``scan.x_axis``, ``scan.z_axis`` in m, ``modulation_frequency`` in Hz as f0, ``frame_rate``); the
  speed of sound, the number of frames before the push and the push focus are not in the format
  and are given by the caller.

Every reader checks the shapes against the axes, and the axes' units by their plausible ranges,
and says in one line what it expected; the bytes a file would take in memory are checked against
``max_bytes`` (:data:`MAX_IQ_BYTES`, ``$TPM_MAX_IQ_BYTES``) before anything is read.
"""

from __future__ import annotations

import os
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from .io import _is_hdf5, check_size, read_variables, variable_shapes
from .tracking import IQData

__all__ = ["load_iq", "save_iq", "MAX_IQ_BYTES"]

#: largest IQ array (bytes in memory as complex64) a reader accepts unless told otherwise
MAX_IQ_BYTES = int(float(os.environ.get("TPM_MAX_IQ_BYTES", 4e9)))
_BIN = re.compile(r"^(?P<stamp>.*)_(parameters\.mat|IQreal\.bin|IQimag\.bin)$")


def load_iq(
    path: str | os.PathLike,
    *,
    f0: float | None = None,
    c: float | None = None,
    focus: float | None = None,
    n_references: int | None = None,
    push_duration: float | None = None,
    max_bytes: int | None = None,
) -> IQData:
    """Read beamformed IQ (see the module docstring for the layouts); keyword values replace or
    complete what the file says (SI units: Hz, m/s, m, s)."""
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such file")
    budget = MAX_IQ_BYTES if max_bytes is None else int(max_bytes)
    over = {"f0": f0, "c": c, "focus": focus, "n_references": n_references, "push_duration": push_duration}
    m = _BIN.match(p.name)
    try:
        if m:
            return _read_verasonics(p.parent, m.group("stamp"), over, budget)
        if p.suffix.lower() == ".uff":
            return _read_uff(p, over, budget)
        return _read_plain(p, over, budget)
    except (ValueError, TypeError):
        raise
    except Exception as exc:  # corrupt or unreadable files: one line
        raise ValueError(f"{p}: cannot read IQ ({type(exc).__name__}: {exc})") from exc


def _check_budget(shape: tuple[int, ...], budget: int, where: Path) -> None:
    check_size(where, "the IQ (complex64)", shape, 8, budget, "TPM_MAX_IQ_BYTES")


def _scalar(store: dict, name: str, where: Path, unit: str, given: Any = None, default: Any = None) -> Any:
    if given is not None:
        return given
    if name in store:
        arr = np.asarray(store[name]).reshape(-1)
        if arr.size != 1 or not np.isfinite(arr.astype(float)).all():
            raise ValueError(f"{where}: {name} must be one finite number ({unit}); got {arr.size} values")
        return float(arr[0])
    return default


# ------------------------------------------------------------------------------------ plain


def _plain_header(p: Path) -> dict[str, tuple]:
    """Shapes of the file's variables without reading them."""
    if p.suffix.lower() not in (".npz", ".h5", ".hdf5", ".mat"):
        raise ValueError(
            f"{p}: unsupported IQ file type {p.suffix.lower()!r}; use .npz, .h5, .mat, .uff or Verasonics .bin files"
        )
    return variable_shapes(p)


def _read_plain(p: Path, over: dict, budget: int) -> IQData:
    header = _plain_header(p)
    keys = {k.lower(): k for k in header}
    if "iq" in keys:
        iq_names = [keys["iq"]]
    elif "i" in keys and "q" in keys:
        iq_names = [keys["i"], keys["q"]]
    else:
        raise ValueError(
            f"{p}: no IQ; expected a complex 'iq' [frames, depth, lines] or 'i' and 'q', found {sorted(header)}"
        )
    shape = header[iq_names[0]]
    if len(shape) != 3:
        raise ValueError(f"{p}: {iq_names[0]} has shape {shape}; expected [frames, depth, lines]")
    _check_budget(shape, budget, p)
    meta_names = [
        keys[k]
        for k in ("z", "x", "t", "prf", "n_references", "f0", "c", "focus", "push_duration", "push_x")
        if k in keys
    ]
    raw = read_variables(p, iq_names + meta_names)
    low = {k.lower(): v for k, v in raw.items()}
    if len(iq_names) == 1:
        iq = np.asarray(low["iq"])
        if not np.iscomplexobj(iq):
            raise ValueError(f"{p}: 'iq' is real ({iq.dtype}); expected complex I + jQ (or variables 'i' and 'q')")
    else:
        iq = np.asarray(low["i"], dtype=np.float32) + 1j * np.asarray(low["q"], dtype=np.float32)
    for name in ("z", "x"):
        if name not in low:
            raise ValueError(
                f"{p}: no '{name}' ({'depth of each sample' if name == 'z' else 'lateral position of each line'}, m)"
            )
    f0 = _scalar(low, "f0", p, "Hz", over["f0"])
    if f0 is None:
        raise ValueError(f"{p}: no 'f0' (the demodulation frequency, Hz); give it in the file or as f0=")
    c = _scalar(low, "c", p, "m/s", over["c"])
    if c is None:
        warnings.warn(f"{p}: no speed of sound 'c' in the file; 1540 m/s assumed", stacklevel=3)
        c = 1540.0
    t = _times(low, p, iq.shape[0], over)
    return IQData(
        iq.astype(np.complex64, copy=False),
        np.asarray(low["z"], dtype=float).reshape(-1),
        np.asarray(low["x"], dtype=float).reshape(-1),
        t,
        f0,
        c,
        focus=_scalar(low, "focus", p, "m", over["focus"]),
        push_x=_scalar(low, "push_x", p, "m", None, 0.0),
        push_duration=_scalar(low, "push_duration", p, "s", over["push_duration"]),
        meta={"path": str(p), "layout": "plain"},
    )


def _times(low: dict, p: Path, frames: int, over: dict) -> np.ndarray:
    if "t" in low:
        t = np.asarray(low["t"], dtype=float).reshape(-1)
        if t.size != frames:
            raise ValueError(f"{p}: t has {t.size} frame times for {frames} frames")
        return t
    prf = _scalar(low, "prf", p, "Hz")
    n_ref = over["n_references"] if over["n_references"] is not None else _scalar(low, "n_references", p, "frames")
    if prf is None or n_ref is None:
        raise ValueError(
            f"{p}: no frame times: expected 't' (s, 0 at the push start), or 'prf' (Hz) with 'n_references'"
        )
    return (np.arange(frames) - int(n_ref)) / prf


def save_iq(path: str | os.PathLike, data: IQData) -> Path:
    """Write ``data`` (its first acquisition) in the plain layout (.npz or .h5)."""
    p = Path(path)
    iq = data.iq.reshape(-1, *data.iq.shape[-3:])[0].numpy()
    arrays: dict[str, Any] = {
        "iq": iq,
        "z": data.z,
        "x": data.x,
        "t": data.t,
        "f0": data.f0,
        "c": data.c,
        "push_x": data.push_x,
    }
    for name in ("focus", "push_duration"):
        if getattr(data, name) is not None:
            arrays[name] = getattr(data, name)
    suffix = p.suffix.lower()
    if suffix == ".npz":
        with open(p, "wb") as fh:
            np.savez(fh, **{k: np.asarray(v) for k, v in arrays.items()})
    elif suffix in (".h5", ".hdf5"):
        import h5py

        with h5py.File(p, "w") as f:
            for k, v in arrays.items():
                f.create_dataset(k, data=np.asarray(v))
    else:
        raise ValueError(f"{p}: save_iq writes .npz or .h5; got {suffix!r}")
    return p


# ------------------------------------------------------------------------------------ Verasonics


class _Mat:
    """Fields of a MATLAB struct (array) in a v5 or v7.3 file: ``get("PData", 1, "Size")``."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.h5 = _is_hdf5(path)
        if self.h5:
            import h5py

            self.f = h5py.File(path, "r")
        else:
            from scipy.io import loadmat

            self.raw = loadmat(str(path), squeeze_me=True, struct_as_record=False)

    def close(self) -> None:
        if self.h5:
            self.f.close()

    def has(self, name: str) -> bool:
        return name in (self.f if self.h5 else self.raw)

    def value(self, name: str) -> np.ndarray:
        if self.h5:
            return np.asarray(self.f[name]).T
        return np.asarray(self.raw[name])

    def count(self, name: str) -> int:
        if self.h5:
            grp = self.f[name]
            first = grp[next(iter(grp.keys()))]
            return int(first.size) if first.dtype.kind == "O" else 1
        obj = self.raw[name]
        return int(np.size(obj)) if isinstance(obj, np.ndarray) else 1

    def get(self, name: str, index: int, *fields: str) -> np.ndarray:
        """``name(index + 1).field1.field2...`` as an array (MATLAB's index is 1-based)."""
        if self.h5:
            import h5py

            node = self.f[name]
            for k, fld in enumerate(fields):
                ds = node[fld]
                if isinstance(ds, h5py.Group):  # a nested struct
                    node = ds
                elif ds.dtype.kind == "O":  # a struct array: one reference per element
                    ref = np.asarray(ds).reshape(-1)[index if k == 0 else 0]
                    node = self.f[ref]
                else:
                    node = ds
            return np.asarray(node).T
        obj = self.raw[name]
        if isinstance(obj, np.ndarray):
            obj = obj.reshape(-1)[index]
        for fld in fields:
            obj = getattr(obj, fld)
            if isinstance(obj, np.ndarray) and obj.dtype == object and obj.size >= 1 and fld != fields[-1]:
                obj = obj.reshape(-1)[0]
        return np.asarray(obj)


def _read_verasonics(folder: Path, stamp: str, over: dict, budget: int) -> IQData:
    par = folder / f"{stamp}_parameters.mat"
    re_path, im_path = folder / f"{stamp}_IQreal.bin", folder / f"{stamp}_IQimag.bin"
    for need in (par, re_path, im_path):
        if not need.exists():
            raise ValueError(
                f"{need}: missing (the Verasonics layout needs {par.name}, {re_path.name} and {im_path.name})"
            )
    mat = _Mat(par)
    try:
        for name in ("PData", "Trans", "Resource", "T", "ne"):
            if not mat.has(name):
                raise ValueError(f"{par}: no {name} (the Verasonics parameters need PData, Trans, Resource, T, ne)")
        k = 1 if mat.count("PData") >= 2 else 0
        size = mat.get("PData", k, "Size").reshape(-1).astype(int)
        delta = mat.get("PData", k, "PDelta").reshape(-1).astype(float)
        origin = mat.get("PData", k, "Origin").reshape(-1).astype(float)
        f_trans = float(mat.get("Trans", 0, "frequency").reshape(-1)[0]) * 1e6
        c = (
            over["c"]
            if over["c"] is not None
            else float(mat.get("Resource", 0, "Parameters", "speedOfSound").reshape(-1)[0])
        )
        f_track = f_trans
        if mat.has("TW"):
            raw = float(mat.get("TW", 0, "Parameters").reshape(-1)[0])
            f_track = (180.0 / raw / 2.0) * 1e6 if raw > 10 else raw * 1e6
        f0 = over["f0"] if over["f0"] is not None else f_track
        focus = over["focus"]
        if focus is None and mat.has("TX") and mat.has("lastBmodeTransmit"):
            last = int(np.asarray(mat.value("lastBmodeTransmit")).reshape(-1)[0])
            focus = float(mat.get("TX", last + 1, "focus").reshape(-1)[0]) * c / f_trans
        t = np.asarray(mat.value("T"), dtype=float).reshape(-1) * 1e-3
        ne = int(np.asarray(mat.value("ne")).reshape(-1)[0])
    finally:
        mat.close()
    lam = c / f_trans
    n_z, n_x = int(size[0]), int(size[1])
    _check_budget((ne, n_z, n_x), budget, re_path)
    want = n_z * n_x * ne * 4
    for b in (re_path, im_path):
        if b.stat().st_size < want:
            raise ValueError(
                f"{b}: {b.stat().st_size} bytes, fewer than the {want} of int32 [{n_z} depth, {n_x} lines, "
                f"{ne} frames] that PData.Size and ne give"
            )
    if t.size != ne:
        raise ValueError(f"{par}: T holds {t.size} times for ne = {ne} frames")
    re_ = np.fromfile(re_path, dtype="<i4", count=n_z * n_x * ne).reshape((n_z, n_x, ne), order="F")
    im_ = np.fromfile(im_path, dtype="<i4", count=n_z * n_x * ne).reshape((n_z, n_x, ne), order="F")
    iq = (re_.astype(np.float32) + 1j * im_.astype(np.float32)).transpose(2, 0, 1)
    z = (np.arange(n_z) * delta[2] + origin[2]) * lam
    x = (np.arange(n_x) * delta[0] + origin[0]) * lam
    return IQData(
        np.ascontiguousarray(iq, dtype=np.complex64),
        z,
        x,
        t,
        f0,
        c,
        focus=focus,
        push_duration=over["push_duration"],
        meta={"path": str(par), "layout": "verasonics", "transducer_frequency": f_trans, "tracking_frequency": f_track},
    )


# ------------------------------------------------------------------------------------ UFF


def _read_uff(p: Path, over: dict, budget: int) -> IQData:
    try:
        import pyuff_ustb as pyuff
    except ImportError as exc:
        raise ValueError(f"{p}: reading UFF needs the package pyuff-ustb (pip install pyuff-ustb)") from exc
    import h5py

    with h5py.File(p, "r") as f:
        names = [
            k for k, g in f.items() if g.attrs.get("class", b"") in (b"uff.beamformed_data", "uff.beamformed_data")
        ]
    if not names:
        raise ValueError(f"{p}: no uff.beamformed_data in the file")
    b = pyuff.Uff(str(p)).read(names[0])
    scan = b.scan
    x_axis = np.asarray(scan.x_axis, dtype=float).reshape(-1)
    z_axis = np.asarray(scan.z_axis, dtype=float).reshape(-1)
    data = np.asarray(b.data)
    _check_budget(data.shape, budget, p)
    if data.ndim < 4:
        data = data.reshape(data.shape + (1,) * (4 - data.ndim))
    n_pix, _, _, n_frames = data.shape
    if n_pix != x_axis.size * z_axis.size:
        raise ValueError(f"{p}: {n_pix} pixels for a {z_axis.size} x {x_axis.size} linear scan")
    # USTB orders the pixels of a linear scan depth first (MATLAB's column order of [z, x])
    iq = data[:, 0, 0, :].reshape(x_axis.size, z_axis.size, n_frames).transpose(2, 1, 0)
    f0 = over["f0"] if over["f0"] is not None else b.modulation_frequency
    if f0 is None or not f0:
        raise ValueError(f"{p}: no modulation_frequency in the beamformed data; give f0 (Hz)")
    rate = b.frame_rate
    if not rate:
        raise ValueError(f"{p}: no frame_rate in the beamformed data; frame times cannot be known")
    if over["n_references"] is None:
        raise ValueError(f"{p}: UFF does not say which frames precede the push; give n_references (frames)")
    t = (np.arange(n_frames) - int(over["n_references"])) / float(rate)
    c = over["c"] if over["c"] is not None else 1540.0
    if over["c"] is None:
        warnings.warn(f"{p}: UFF beamformed data carry no speed of sound; 1540 m/s assumed", stacklevel=3)
    return IQData(
        np.ascontiguousarray(iq, dtype=np.complex64),
        z_axis,
        x_axis,
        t,
        float(f0),
        c,
        focus=over["focus"],
        push_duration=over["push_duration"],
        meta={"path": str(p), "layout": "uff", "dataset": names[0]},
    )
