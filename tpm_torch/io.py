"""Reading and writing x-t shear wave data and fit results.

Supported files: ``.npz`` (numpy), ``.mat`` (MATLAB v5 through scipy, v7.3 through h5py) and
``.h5`` / ``.hdf5``. Variables: ``v`` [nx, nt] particle velocity (m/s), ``x`` [nx] lateral position (m),
``t`` [nt] time (s). Other variables are ignored. QIBA-style names (``arfidata`` for v, ``lat`` for x)
are accepted; units other than SI are declared explicitly (``x_unit="mm"``), never guessed.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .acquisition import Acquisition, check_units, uniform_grid

__all__ = ["SWEData", "load", "save", "save_json", "mirror", "UNIT_SCALE", "MAX_INPUT_BYTES"]

#: memory budget (bytes, as float64) of an input's v, checked from the file's header
MAX_INPUT_BYTES = int(float(os.environ.get("TPM_MAX_INPUT_BYTES", 2e9)))

UNIT_SCALE = {
    "m": 1.0,
    "cm": 1e-2,
    "mm": 1e-3,
    "um": 1e-6,
    "s": 1.0,
    "ms": 1e-3,
    "us": 1e-6,
    "m/s": 1.0,
    "mm/s": 1e-3,
    "um/s": 1e-6,
}
_ALIASES = {
    "v": ("v", "arfidata", "vel", "velocity", "particle_velocity"),
    "x": ("x", "lat", "lateral", "x_m"),
    "t": ("t", "time", "t_s"),
}


@dataclass
class SWEData:
    """One x-t acquisition: v [nx, nt] (m/s) sampled at x [nx] (m, from the push axis) and t [nt] (s).

    ``v`` may also carry leading batch dimensions [..., nx, nt] (several acquisitions on one grid).
    """

    v: np.ndarray
    x: np.ndarray
    t: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        v = self.v.detach().cpu().numpy() if isinstance(self.v, torch.Tensor) else np.asarray(self.v)
        self.x = np.asarray(self.x.detach().cpu() if isinstance(self.x, torch.Tensor) else self.x, dtype=float).reshape(
            -1
        )
        self.t = np.asarray(self.t.detach().cpu() if isinstance(self.t, torch.Tensor) else self.t, dtype=float).reshape(
            -1
        )
        _check_real(v, "v")
        # contiguous: torch refuses the negative strides of reversed views (scipy.signal.filtfilt's output)
        v = np.ascontiguousarray(v, dtype=np.float64)
        if v.ndim < 2:
            raise ValueError(f"v must have shape [nx, nt]; got {v.shape}")
        if v.shape[-2:] != (self.x.size, self.t.size):
            if v.ndim == 2 and v.shape == (self.t.size, self.x.size):
                raise ValueError(
                    f"v has shape {v.shape} = [nt, nx]; the layout is [nx, nt] = [{self.x.size}, {self.t.size}] "
                    "(transpose it, or pass transpose=True to load)"
                )
            raise ValueError(
                f"v shape {v.shape} does not match x ({self.x.size} points) and t ({self.t.size} samples): "
                "expected [..., nx, nt]"
            )
        if not np.all(np.isfinite(v)):
            raise ValueError(f"v contains {int(np.sum(~np.isfinite(v)))} NaN or inf values")
        x0, dx, nx = uniform_grid(self.x, "x", "m")
        t0, dt, nt = uniform_grid(self.t, "t", "s")
        check_units(x0, dx, nx, t0, dt, nt)
        self.v = v

    def check_signal(self) -> None:
        """Raise ``ValueError`` if any acquisition in ``v`` is constant (zero included): no wave to use."""
        flat = self.v.reshape(-1, self.x.size * self.t.size)
        span = flat.max(axis=1) - flat.min(axis=1)
        if np.any(span == 0):
            i = int(np.argmax(span == 0))
            what = "identically zero" if flat[i, 0] == 0 else f"constant ({flat[i, 0]:.6g} m/s everywhere)"
            where = f" (acquisition {i} of {flat.shape[0]})" if flat.shape[0] > 1 else ""
            raise ValueError(f"v is {what}{where}: there is no shear wave to fit")

    def acquisition(self, **kwargs: Any) -> Acquisition:
        """The :class:`Acquisition` of this grid with push/spectrum options (SI units)."""
        return Acquisition(x=self.x, t=self.t, **kwargs)

    def window(self, x_window: Sequence[float] | None = None, t_window: Sequence[float] | None = None) -> SWEData:
        """Keep x_window[0] <= x <= x_window[1] (m) and t_window[0] <= t <= t_window[1] (s)."""
        xm = _window_mask(self.x, x_window, "x_window", "m")
        tm = _window_mask(self.t, t_window, "t_window", "s")
        return SWEData(self.v[..., xm, :][..., tm], self.x[xm], self.t[tm], dict(self.meta))

    def tensor(self, dtype: torch.dtype = torch.float64) -> torch.Tensor:
        return torch.as_tensor(self.v, dtype=dtype)


def _check_real(a: np.ndarray, name: str) -> None:
    """Refuse booleans, complex numbers, strings and objects: only real numbers are data."""
    if a.dtype.kind not in "fiu":
        kind = {"b": "boolean", "c": "complex", "U": "text", "S": "bytes", "O": "object"}.get(
            a.dtype.kind, str(a.dtype)
        )
        raise ValueError(f"{name} must hold real numbers; got {kind} values (dtype {a.dtype})")


def _window_mask(values: np.ndarray, win: Sequence[float] | None, name: str, unit: str) -> np.ndarray:
    if win is None:
        return np.ones(values.size, dtype=bool)
    lo, hi = (float(w) for w in win)
    if not hi > lo:
        raise ValueError(f"{name} must satisfy min < max; got ({lo:g}, {hi:g}) {unit}")
    tol = 1e-9 * max(abs(lo), abs(hi), 1e-12)
    mask = (values >= lo - tol) & (values <= hi + tol)
    if mask.sum() < 4:
        raise ValueError(
            f"{name} ({lo:g}, {hi:g}) {unit} keeps {int(mask.sum())} samples; the data span "
            f"[{values[0]:g}, {values[-1]:g}] {unit} and at least 4 are needed"
        )
    return mask


def mirror(data: SWEData) -> SWEData:
    """Data recorded at x < 0 (waves travelling towards -x) as outward data at x > 0."""
    if np.all(data.x < 0):
        order = np.argsort(-data.x)
        return SWEData(data.v[..., order, :], -data.x[order], data.t, dict(data.meta))
    raise ValueError("mirror expects data recorded entirely at x < 0 (the other side of the push)")


def _pick(names: Sequence[str], store: Mapping[str, Any], role: str, path: Path):
    for n in _ALIASES[role]:
        for key in names:
            if key.lower() == n:
                return key
    raise ValueError(f"{path}: no variable for {role!r}; looked for {list(_ALIASES[role])}, found {sorted(names)}")


def _is_hdf5(p: Path) -> bool:
    import h5py

    return bool(h5py.is_hdf5(p))


def variable_shapes(path: str | os.PathLike) -> dict[str, tuple[int, ...]]:
    """Shapes of a file's numeric variables, read from its headers only (the zip's ``.npy``
    headers, HDF5 dataset shapes, MATLAB v5 variable headers): nothing is decompressed or read."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".npz":
        import zipfile

        from numpy.lib import format as npformat

        out = {}
        with zipfile.ZipFile(p) as z:
            for info in z.infolist():
                if not info.filename.endswith(".npy"):
                    continue
                with z.open(info) as fh:
                    version = npformat.read_magic(fh)
                    read = npformat.read_array_header_1_0 if version == (1, 0) else npformat.read_array_header_2_0
                    shape, _, _ = read(fh)
                out[info.filename[:-4]] = tuple(int(n) for n in shape)
        return out
    if suffix in (".h5", ".hdf5") or (suffix == ".mat" and _is_hdf5(p)):
        import h5py

        with h5py.File(p, "r") as f:
            # MATLAB v7.3 stores arrays column-major: the shape as MATLAB (and the reader) sees it
            flip = suffix == ".mat"
            return {
                k: tuple(ds.shape[::-1] if flip else ds.shape)
                for k, ds in f.items()
                if isinstance(ds, h5py.Dataset) and (ds.dtype.kind in "fiubc" or ds.dtype.names)
            }
    if suffix == ".mat":
        return _loadmat_isolated(p, None)
    raise ValueError(f"{p}: unsupported file type {suffix!r}; use .npz, .mat, .h5 or .hdf5")


def read_variables(path: str | os.PathLike, names: Sequence[str]) -> dict[str, np.ndarray]:
    """The named variables only (others are never read); HDF5 attributes under ``"__attrs__"``."""
    p = Path(path)
    names = list(names)
    suffix = p.suffix.lower()
    if suffix == ".npz":
        # the file handle is ours: numpy leaves it open when a corrupt archive fails to open
        with open(p, "rb") as fh, np.load(fh, allow_pickle=False) as z:
            return {k: np.asarray(z[k]) for k in names if k in z.files}
    if suffix in (".h5", ".hdf5") or (suffix == ".mat" and _is_hdf5(p)):
        import h5py

        matlab = suffix == ".mat"
        out: dict[str, Any] = {}
        with h5py.File(p, "r") as f:
            for k in names:
                if k not in f:
                    continue
                a = np.asarray(f[k])
                if a.dtype.names and {"real", "imag"} <= set(a.dtype.names):  # MATLAB's complex
                    a = a["real"] + 1j * a["imag"]
                out[k] = a.T if matlab else a
            out["__attrs__"] = dict(f.attrs)
        return out
    if suffix == ".mat":
        return _loadmat_isolated(p, names)
    raise ValueError(f"{p}: unsupported file type {suffix!r}; use .npz, .mat, .h5 or .hdf5")


def _loadmat(path: str, names: list[str] | None) -> tuple[bool, Any]:
    """(True, arrays) or (False, reason) from scipy's MATLAB v5 reader; with ``names`` None, the
    variables' shapes from their headers instead of their values."""
    from scipy.io import loadmat, whosmat

    try:
        if names is None:
            return True, {n: tuple(int(d) for d in shape) for n, shape, _ in whosmat(path)}
        raw = loadmat(path, variable_names=names)
    except NotImplementedError:
        return False, "v7.3"
    except Exception as exc:  # corrupt file: the reason travels back as text
        return False, f"{type(exc).__name__}: {exc}"
    return True, {k: np.asarray(v) for k, v in raw.items() if not k.startswith("__")}


def _loadmat_child(path: str, names: list[str] | None, conn) -> None:
    import faulthandler

    faulthandler.disable()  # a crash here is reported by the parent, in one line
    conn.send(_loadmat(path, names))
    conn.close()


def _loadmat_isolated(path: Path, names: list[str] | None) -> dict[str, Any]:
    """scipy's MATLAB v5 reader in a forked child process.

    Some corrupt files (e.g. an invalid element type code) crash that reader with a segmentation
    fault; in a child process the crash becomes an error message instead of the end of the caller.
    Where ``fork`` is not available the reader runs in this process.
    """
    import multiprocessing as mp
    import warnings

    if "fork" not in mp.get_all_start_methods():
        ok, out = _loadmat(str(path), names)
    else:
        ctx = mp.get_context("fork")
        recv, send = ctx.Pipe(duplex=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # fork of a multi-threaded process
            proc = ctx.Process(target=_loadmat_child, args=(str(path), names, send), daemon=True)
            proc.start()
        send.close()
        try:
            ok, out = recv.recv()
        except EOFError:
            ok, out = None, None
        finally:
            recv.close()
            proc.join()
        if ok is None:
            raise ValueError(
                f"{path}: cannot read file (the MATLAB v5 reader crashed on it, exit code "
                f"{proc.exitcode}; corrupt file or out of memory?)"
            )
    if ok:
        return out
    if out == "v7.3":  # MATLAB v7.3 files are HDF5
        return variable_shapes(path) if names is None else read_variables(path, names)
    raise ValueError(f"{path}: cannot read file ({out})")


def check_size(path: Path, name: str, shape: tuple[int, ...], itemsize: int, budget: int, env: str) -> None:
    """Refuse, before reading, a variable whose declared shape takes more than ``budget`` bytes."""
    n = math.prod(int(d) for d in shape) * itemsize
    if n > budget:
        raise ValueError(
            f"{path}: {name} of shape {tuple(shape)} takes {n / 1e9:.3g} GB in memory, above the limit of "
            f"{budget / 1e9:.3g} GB (raise it with max_bytes= or ${env})"
        )


def load(
    path: str | os.PathLike,
    x_unit: str = "m",
    t_unit: str = "s",
    v_unit: str = "m/s",
    x_window: Sequence[float] | None = None,
    t_window: Sequence[float] | None = None,
    mirror_negative: bool = False,
    transpose: bool = False,
    max_bytes: int | None = None,
) -> SWEData:
    """Read one acquisition.

    Parameters
    ----------
    path : path
        ``.npz``, ``.mat`` (v5 or v7.3) or ``.h5``.
    x_unit, t_unit, v_unit : str
        Units in the file (``"mm"``, ``"ms"``, ``"mm/s"``, ...); values are converted to SI.
    x_window, t_window : (float, float), optional
        Truncation windows in SI (m, s), applied after unit conversion and mirroring.
    mirror_negative : bool
        Data recorded on the other side of the push (x < 0) are mirrored to x > 0.
    transpose : bool
        The file stores v as [nt, nx].
    max_bytes : int, optional
        Memory budget of v as float64, checked from the file's header before anything is read
        (default :data:`MAX_INPUT_BYTES`, ``$TPM_MAX_INPUT_BYTES``, 2 GB). Only v, x and t are read.
    """
    p = Path(path)
    if not p.exists():
        raise ValueError(f"{p}: no such file")
    for unit in (x_unit, t_unit, v_unit):
        if unit not in UNIT_SCALE:
            raise ValueError(f"unknown unit {unit!r}; known: {sorted(UNIT_SCALE)}")
    budget = MAX_INPUT_BYTES if max_bytes is None else int(max_bytes)
    try:
        shapes = variable_shapes(p)
        names = [k for k in shapes if not k.startswith("__")]
        kv, kx, kt = (_pick(names, shapes, r, p) for r in ("v", "x", "t"))
        for role, key in (("v", kv), ("x", kx), ("t", kt)):
            check_size(p, f"{role} (variable {key!r})", shapes[key], 8, budget, "TPM_MAX_INPUT_BYTES")
        extra = [k for k in ("meta_json",) if k in shapes and math.prod(shapes[k]) <= 1]
        raw = read_variables(p, [kv, kx, kt, *extra])
    except ValueError:
        raise
    except MemoryError as exc:
        raise ValueError(f"{p}: out of memory reading the file ({exc}); lower $TPM_MAX_INPUT_BYTES") from exc
    except Exception as exc:  # corrupt or unreadable files
        raise ValueError(f"{p}: cannot read file ({type(exc).__name__}: {exc})") from exc
    attrs = raw.pop("__attrs__", {}) if isinstance(raw.get("__attrs__"), dict) else {}
    if any(k not in raw for k in (kv, kx, kt)):
        raise ValueError(f"{p}: cannot read file (variables {kv!r}, {kx!r}, {kt!r} listed but not readable)")
    for role, key in (("v", kv), ("x", kx), ("t", kt)):
        _check_real(np.asarray(raw[key]), f"{p}: {role} (variable {key!r})")
    v = np.asarray(raw[kv], dtype=float)
    x = np.asarray(raw[kx], dtype=float).reshape(-1) * UNIT_SCALE[x_unit]
    t = np.asarray(raw[kt], dtype=float).reshape(-1) * UNIT_SCALE[t_unit]
    v = v * UNIT_SCALE[v_unit]
    if transpose:
        v = np.swapaxes(v, -1, -2)
    meta = {"path": str(p), "variables": {"v": kv, "x": kx, "t": kt}}
    meta.update({k: _jsonable(a) for k, a in attrs.items()})
    if "meta_json" in raw:  # what tpm_torch.save recorded beside an .npz's arrays
        try:
            meta.update(json.loads(str(raw["meta_json"])))
        except (json.JSONDecodeError, TypeError):
            pass
    for k, val in list(meta.items()):  # records saved as JSON text (the tracking settings) come back as dicts
        if isinstance(val, str) and val[:1] in "{[":
            try:
                meta[k] = json.loads(val)
            except json.JSONDecodeError:
                pass
    if np.all(x < 0):
        if not mirror_negative:
            raise ValueError(
                f"{p}: all x are negative (data from the other side of the push); pass mirror_negative=True "
                "(CLI: --mirror) to use them as outward data"
            )
        order = np.argsort(-x)
        x, v = -x[order], v[..., order, :]
    try:
        data = SWEData(v, x, t, meta)
        if x_window is not None or t_window is not None:
            data = data.window(x_window, t_window)
    except ValueError as exc:  # name the file: batch runs read many
        raise ValueError(f"{p}: {exc}") from exc
    return data


def _jsonable(a: Any) -> Any:
    if isinstance(a, bytes):
        return a.decode(errors="replace")
    if isinstance(a, np.generic):
        return a.item()
    if isinstance(a, np.ndarray):
        return a.tolist()
    return a


def _file_mode(path: Path) -> int:
    """The mode a new file gets under the umask, or the mode of the file being replaced."""
    try:
        return path.stat().st_mode & 0o777
    except OSError:
        mask = os.umask(0)
        os.umask(mask)
        return 0o666 & ~mask


def _atomic_write(path: Path, writer) -> None:
    if path.is_symlink():  # write through the link, as a plain open() would
        path = path.resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=path.suffix + ".tmp")
    os.close(fd)
    try:
        writer(tmp)
        os.chmod(tmp, _file_mode(path))  # mkstemp's 0600 would ignore the umask
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def save(path: str | os.PathLike, data: SWEData, attrs: Mapping[str, Any] | None = None) -> Path:
    """Write an acquisition in a format :func:`load` reads (by suffix: .npz, .mat, .h5)."""
    p = Path(path)
    suffix = p.suffix.lower()
    arrays = {"v": data.v, "x": data.x, "t": data.t}
    attrs = {k: v for k, v in (attrs or {}).items() if v is not None}
    if suffix == ".npz":

        def w(tmp):
            with open(tmp, "wb") as fh:
                np.savez(fh, **arrays, meta_json=np.asarray(json.dumps(attrs, default=float)))
    elif suffix == ".mat":
        from scipy.io import savemat

        def w(tmp):
            savemat(tmp, {k: np.asarray(a) for k, a in arrays.items()})
    elif suffix in (".h5", ".hdf5"):
        import h5py

        def w(tmp):
            with h5py.File(tmp, "w") as f:
                for k, a in arrays.items():
                    f.create_dataset(k, data=a)
                for k, a in attrs.items():
                    f.attrs[k] = json.dumps(a, default=float) if isinstance(a, (dict, list)) else a
    else:
        raise ValueError(f"{p}: unsupported output type {suffix!r}; use .npz, .mat or .h5")
    _atomic_write(p, w)
    return p


def save_json(path: str | os.PathLike, obj: Mapping[str, Any]) -> Path:
    """Write a JSON file atomically (NaN written as null)."""
    p = Path(path)
    text = json.dumps(_clean(obj), indent=2)
    _atomic_write(p, lambda tmp: Path(tmp).write_text(text))
    return p


def strict_json(obj: Any) -> str:
    """JSON text with every NaN or inf written as null (strict JSON has neither)."""
    return json.dumps(_clean(obj))


def _clean(o: Any) -> Any:
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_clean(v) for v in o]
    if isinstance(o, torch.Tensor):
        return _clean(o.detach().cpu().tolist())
    if isinstance(o, np.ndarray):
        return _clean(o.tolist())
    if isinstance(o, np.generic):
        return _clean(o.item())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o
