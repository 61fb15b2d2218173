"""Synthetic twin-peak datasets at scale: seeded generation into HDF5 shards (the reader,
:class:`TwinPeakDataset`, lives in :mod:`tpm_torch.twin_peak_dataset` and is re-exported here).

Generation works in *groups* of ``group_size`` samples that share one acquisition (so they are
simulated in one batch); each group draws its acquisition and push from the
:class:`tpm_torch.protocol.Protocol`, and each sample its parameters from the model's box
(:data:`tpm_torch.protocol.PRIORS`) and its noise levels. Group ``g`` uses the random streams
``SeedSequence([seed, g])``, and every shard is computed with one CPU thread, so the same seed gives
identical shards whatever the number of workers or ranks.

Layout of ``DIR``: ``manifest.json`` (schema, seeds, versions, prior, protocol, feature grid, shard
list with SHA-256) and ``shard_00000.h5`` ... written atomically (temporary file, then rename);
an interrupted run resumes by skipping complete shards.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .acquisition import Acquisition
from .forward import Simulator, wavenumber_grid
from .noise import add_noise, add_tracking_noise
from .protocol import (
    DEFAULT_GRID,
    DEFAULT_PROTOCOL,
    DESCRIPTOR_NAMES,
    PRIORS,
    FeatureGrid,
    Protocol,
    descriptors,
    draw_parameters,
    prior_features,
)
from .rheology import get_model
from .twin_peak_dataset import SCHEMA_VERSION, TwinPeakDataset

__all__ = ["generate_dataset", "TwinPeakDataset", "draw_group", "Group", "SCHEMA_VERSION"]


#: upper limits: a group is simulated in one batch, a shard is held in memory, the manifest lists every shard
MAX_SAMPLES = 10**9
MAX_SHARD = 2**20
MAX_GROUP = 1024


@dataclass
class Group:
    """One simulated group: a shared acquisition, per-sample parameters, noise levels and features."""

    acquisition: Acquisition
    line_push: bool
    params: dict[str, np.ndarray]
    noise: np.ndarray
    features: np.ndarray
    descriptors: np.ndarray
    xt: np.ndarray | None = None


def _draw_setup(model: str, seed: int, index: int, group_size: int, protocol: Protocol):
    """The first draws of group ``index``: its random streams, acquisition (``max_wave_speed``
    raised to 1.05 times the fastest sample's wave speed), push kind and parameters."""
    ss = np.random.SeedSequence([int(seed), int(index)])
    rng = np.random.default_rng(ss)
    acq, line = protocol.draw(rng)
    params = draw_parameters(model, group_size, rng)
    g = get_model(model).elastic_modulus({k: torch.as_tensor(v) for k, v in params.items()})
    c = float(np.sqrt(float(g.max()) / protocol.density))
    return ss, rng, acq.replace(max_wave_speed=max(acq.max_wave_speed, 1.05 * c)), line, params


def _group_cost(model: str, seed: int, index: int, group_size: int, protocol: Protocol) -> float:
    """Relative compute of group ``index``: modes x (samples + positions) (explains 93 % of the
    variance of measured group times for the fractional Kelvin-Voigt model)."""
    _, _, acq, line, _ = _draw_setup(model, seed, index, group_size, protocol)
    return float(wavenumber_grid(acq, 2 if line else 3).n * (acq.nt + acq.nx))


def draw_group(
    model: str,
    seed: int,
    index: int,
    group_size: int,
    protocol: Protocol = DEFAULT_PROTOCOL,
    grid: FeatureGrid = DEFAULT_GRID,
    device: str | torch.device = "cpu",
    keep_xt: bool = False,
) -> Group:
    """Simulate group ``index`` of the dataset with base seed ``seed`` (deterministic).

    The acquisition comes from ``protocol`` (a finite push is simulated with the 3D model, a line
    push with the 2D one), the parameters from :data:`tpm_torch.protocol.PRIORS`, the noise levels
    per sample; the features are :func:`tpm_torch.protocol.prior_features` of the noisy data.
    """
    ss, rng, acq, line, params = _draw_setup(model, seed, index, group_size, protocol)
    noise = protocol.draw_noise(rng, group_size)
    mdl = get_model(model)
    sim = Simulator(acq, mdl, 2 if line else 3, "auto", torch.float32, device)
    p = {k: torch.as_tensor(v, dtype=torch.float32, device=device) for k, v in params.items()}
    gen = torch.Generator(device=device).manual_seed(int(ss.generate_state(1)[0]))
    with torch.no_grad():
        v = sim(p)
        v = add_noise(
            v, torch.as_tensor(noise[:, 0], device=device), torch.as_tensor(noise[:, 1], device=device), generator=gen
        )
        if noise.shape[1] > 2:
            v = add_tracking_noise(
                v,
                torch.as_tensor(noise[:, 2], device=device),
                acq.dt,
                torch.as_tensor(noise[:, 3], device=device),
                generator=gen,
            )
        feats = prior_features(v, acq, grid)
    desc = np.repeat(descriptors(acq, True)[None], group_size, 0)
    xt = v.cpu().numpy() if keep_xt else None
    return Group(acq, line, params, noise, feats.float().cpu().numpy(), desc, xt)


# --------------------------------------------------------------------------------------------
# shards


@dataclass
class _Job:
    model: str
    seed: int
    shard: int
    groups_per_shard: int
    group_size: int
    n_total: int
    out: str
    protocol: Protocol = field(default_factory=Protocol)
    grid: FeatureGrid = DEFAULT_GRID
    device: str = "cpu"
    keep_xt: bool = False


def _shard_groups(job: _Job) -> range:
    """The group indices of a shard."""
    first = job.shard * job.groups_per_shard
    return range(first, min(first + job.groups_per_shard, math.ceil(job.n_total / job.group_size)))


def _shard_cost(job: _Job) -> float:
    return sum(_group_cost(job.model, job.seed, g, job.group_size, job.protocol) for g in _shard_groups(job))


def _shard_config(job: _Job) -> str:
    """SHA-256 of all that decides a shard's content (the sample count aside: n may grow)."""
    cfg = {
        "schema": SCHEMA_VERSION,
        "model": job.model,
        "seed": int(job.seed),
        "shard": int(job.shard),
        "groups_per_shard": int(job.groups_per_shard),
        "group_size": int(job.group_size),
        "protocol": job.protocol.as_dict(),
        "feature_grid": job.grid.as_dict(),
        "keep_xt": bool(job.keep_xt),
    }
    return hashlib.sha256(json.dumps(cfg, sort_keys=True, default=list).encode()).hexdigest()


def _adopt(path: Path, job: _Job, expected: int) -> tuple[dict[str, Any] | None, str]:
    """An existing shard file of this job (its owner was checked, :func:`_check_owner`, before the
    run began, under the directory's lock): (its info, "") when it is whole; (None, why) when it is
    unfinished or damaged (it is then made again)."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
            if int(attrs.get("complete", 0)) != 1:
                return None, "unfinished"
            why = _damage(f, job, expected)
    except OSError as exc:
        return None, f"unreadable ({exc})"
    if why:
        return None, why
    return _shard_info(path), ""


def _check_owner(path: Path, job: _Job) -> None:
    """Refuse a readable shard file that another configuration wrote (unreadable and torn files
    are this run's to remake)."""
    import h5py

    if not path.exists():
        return
    try:
        with h5py.File(path, "r") as f:
            attrs = dict(f.attrs)
    except OSError:
        return
    if attrs.get("config") == _shard_config(job):
        return
    theirs = {k: _plain(attrs.get(k)) for k in ("model", "seed", "shard", "group_size")}
    ours = {"model": job.model, "seed": job.seed, "shard": job.shard, "group_size": job.group_size}
    diff = [f"{k} {theirs[k]} (this run: {ours[k]})" for k in ours if theirs[k] != ours[k]]
    raise ValueError(
        f"{path} belongs to another dataset ("
        + (", ".join(diff) or "another protocol, feature grid or version")
        + "); move it away or generate into another directory"
    )


def _plain(a: Any) -> Any:
    return a.item() if isinstance(a, np.generic) else a


def _damage(f, job: _Job, expected: int) -> str:
    """Why a finished shard's content is not what its job writes ("" when it is)."""
    names = get_model(job.model).names
    if int(f.attrs.get("n", -1)) != expected:
        return f"{int(f.attrs.get('n', -1))} samples, {expected} expected"
    for key in ("params", "features", "descriptors", "noise", "group"):
        if key not in f or f[key].shape[0] != expected:
            return f"dataset {key!r} missing or not {expected} rows"
    params = np.asarray(f["params"])
    if params.shape[1:] != (len(names),) or not np.isfinite(params).all():
        return "parameters not finite"
    for i, n in enumerate(names):
        lo, hi, _ = PRIORS[job.model][n]
        if n != "Ginf" and not ((params[:, i] >= lo * (1 - 1e-6)) & (params[:, i] <= hi * (1 + 1e-6))).all():
            return f"{n} outside its prior box"
    groups = np.asarray(f["group"])
    first = job.shard * job.groups_per_shard
    if groups.size and (groups.min() < first or groups.max() >= first + job.groups_per_shard):
        return "group indices of another shard"
    if not np.isfinite(np.asarray(f["features"])).all():
        return "features not finite"
    return ""


def _write_shard(job: _Job) -> dict[str, Any]:
    import h5py

    path = Path(job.out) / f"shard_{job.shard:05d}.h5"
    expected = min(job.n_total, (job.shard + 1) * job.groups_per_shard * job.group_size) - (
        job.shard * job.groups_per_shard * job.group_size
    )
    remade = ""
    if path.exists():
        info, remade = _adopt(path, job, expected)
        if info is not None:
            return info
    if job.device == "cpu":
        torch.set_num_threads(1)  # identical arithmetic whatever the number of workers
    groups = []
    for g in _shard_groups(job):
        start = g * job.group_size
        grp = draw_group(job.model, job.seed, g, job.group_size, job.protocol, job.grid, job.device, job.keep_xt)
        take = min(job.group_size, job.n_total - start)
        groups.append((g, take, grp))
    names = get_model(job.model).names
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".h5.tmp")  # unique per writer
    os.close(fd)
    with h5py.File(tmp, "w") as f:
        f.attrs.update(
            schema=SCHEMA_VERSION,
            model=job.model,
            seed=job.seed,
            shard=job.shard,
            group_size=job.group_size,
            parameter_names=json.dumps(names),
            config=_shard_config(job),
        )
        cat = lambda key: np.concatenate([key(grp)[:take] for _, take, grp in groups])  # noqa: E731
        f.create_dataset("params", data=np.stack([cat(lambda gr, n=n: gr.params[n]) for n in names], -1))
        f.create_dataset("features", data=cat(lambda gr: gr.features).astype(np.float32))
        f.create_dataset("descriptors", data=cat(lambda gr: gr.descriptors))
        f.create_dataset("noise", data=cat(lambda gr: gr.noise))
        f.create_dataset("group", data=np.concatenate([np.full(take, g) for g, take, _ in groups]))
        if job.keep_xt:
            xt = f.create_group("xt")
            for g, take, grp in groups:
                ds = xt.create_dataset(f"g{g:07d}", data=grp.xt[:take].astype(np.float32), compression="gzip")
                ds.attrs["acquisition"] = json.dumps(grp.acquisition.describe())
        f.attrs["n"] = int(sum(take for _, take, _ in groups))
        f.attrs["complete"] = 1
    os.replace(tmp, path)
    info = _shard_info(path)
    if remade and info is not None:
        info["remade"] = remade
    return info


def _shard_info(path: Path) -> dict[str, Any] | None:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            if int(f.attrs.get("complete", 0)) != 1:
                return None
            n = int(f.attrs["n"])
    except OSError:
        return None
    return {"file": path.name, "n": n, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def _versions() -> dict[str, str]:
    import h5py

    from ._version import __version__

    return {
        "tpm_torch": __version__,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "h5py": h5py.__version__,
        "python": sys.version.split()[0],
    }


def generate_dataset(
    out: str | os.PathLike,
    model: str = "kv",
    n: int = 10000,
    seed: int = 0,
    shard_size: int = 8192,
    group_size: int = 64,
    workers: int | None = None,
    device: str = "cpu",
    keep_xt: bool = False,
    protocol: Protocol = DEFAULT_PROTOCOL,
    grid: FeatureGrid = DEFAULT_GRID,
    progress: bool = True,
    log: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Generate ``n`` samples into ``out`` (resumable, deterministic). Returns the manifest.

    Parameters
    ----------
    shard_size : int
        Samples per shard (rounded up to a multiple of ``group_size``).
    group_size : int
        Samples sharing one acquisition (one batched simulation).
    workers : int
        Processes per rank (default: the CPU cores divided by the number of ranks); each computes
        whole shards with one thread.

    Under ``torchrun`` (``WORLD_SIZE`` > 1, or an initialised ``torch.distributed`` group), rank r
    computes the shards s with s % world_size == r into the shared directory ``out``; rank 0 writes
    the manifest. The files are those one process would write, byte for byte.
    device : str
        ``"cpu"`` or ``"cuda"`` (CUDA runs in this process).
    keep_xt : bool
        Also store the noisy x-t data (float32, gzip), one dataset per group.
    """
    if model not in PRIORS:
        raise ValueError(f"no prior box for model {model!r}; available: {sorted(PRIORS)}")
    if n < 1 or group_size < 1 or shard_size < 1:
        raise ValueError(f"n, shard_size and group_size must be >= 1; got {n}, {shard_size}, {group_size}")
    for name, value, top in (
        ("n", n, MAX_SAMPLES),
        ("shard_size", shard_size, MAX_SHARD),
        ("group_size", group_size, MAX_GROUP),
    ):
        if value > top:
            raise ValueError(f"{name} must be at most {top}; got {value} (memory and the manifest grow with it)")
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    gps = max(1, math.ceil(shard_size / group_size))
    shard_size = gps * group_size
    n_shards = math.ceil(n / shard_size)
    manifest = {
        "schema": SCHEMA_VERSION,
        "model": model,
        "parameter_names": list(get_model(model).names),
        "n": int(n),
        "seed": int(seed),
        "shard_size": shard_size,
        "group_size": group_size,
        "n_shards": n_shards,
        "prior": {k: list(v) for k, v in PRIORS[model].items()},
        "protocol": protocol.as_dict(),
        "feature_grid": grid.as_dict(),
        "descriptors": list(DESCRIPTOR_NAMES),
        "keep_xt": keep_xt,
        "versions": _versions(),
    }
    rank, world, dist, owned = _distributed()
    with _lock(root, rank):
        if dist is not None and device.startswith("cuda") and ":" not in device:
            device = f"cuda:{int(os.environ.get('LOCAL_RANK', rank))}"
        mpath = root / "manifest.json"
        if mpath.exists():
            old = json.loads(mpath.read_text())
            same = {
                k: old.get(k)
                # n may change: complete shards depend only on the seed and the group indices
                for k in ("schema", "model", "seed", "shard_size", "group_size", "protocol", "feature_grid", "keep_xt")
            }
            if same["feature_grid"] is not None:
                same["feature_grid"] = FeatureGrid.from_dict(same["feature_grid"]).as_dict()
            new = json.loads(json.dumps({k: manifest[k] for k in same}))  # tuples compare as JSON lists
            if same != new:
                diff = [k for k in same if same[k] != new[k]]
                raise ValueError(f"{root} holds a different dataset (differs in {diff}); use another directory")
            old_v, new_v = old.get("versions") or {}, manifest["versions"]
            moved = [
                f"{k} {old_v.get(k)} (this run: {new_v[k]})" for k in ("tpm_torch", "torch") if old_v.get(k) != new_v[k]
            ]
            if moved:
                raise ValueError(
                    f"{root} was generated with other versions ({', '.join(moved)}): new shards would not match its "
                    "shards bit for bit; finish it with those versions or use another directory"
                )
        jobs = [
            _Job(model, seed, s, gps, group_size, n, str(root), protocol, grid, device, keep_xt)
            for s in range(n_shards)
            if s % world == rank
        ]
        for j in jobs:  # before the manifest is written: a refused run leaves the directory as it was
            _check_owner(Path(j.out) / f"shard_{j.shard:05d}.h5", j)
        # temporary files that a killed run left behind (this process holds the lock: none is being written)
        for tmp in root.glob(".shard_*.h5.tmp"):
            if tmp.name[7:12].isdigit() and int(tmp.name[7:12]) % world == rank:
                tmp.unlink(missing_ok=True)
        if rank == 0:
            for tmp in root.glob(".manifest.*.json.tmp"):
                tmp.unlink(missing_ok=True)
        if rank == 0:
            _write_json(mpath, manifest)
        # under torchrun every rank computes the shards s with s % world == rank (shards depend only on
        # the seed and their index, so the files equal those of one process bit for bit)
        workers = workers or (os.cpu_count() or 1) // world or 1
        t0 = time.perf_counter()
        bar = _progress(len(jobs), progress and rank == 0)
        infos: list[dict | None] = [None] * n_shards
        if device != "cpu" or workers == 1 or len(jobs) <= 1:
            threads = torch.get_num_threads()
            try:
                for j in jobs:
                    infos[j.shard] = _write_shard(j)
                    bar(1)
            finally:
                torch.set_num_threads(threads)
        else:
            import multiprocessing as mp

            # fork: no re-import of the caller's script; each worker computes with one thread
            # (as DataLoader workers do), which keeps intra-op thread pools out of forked children
            ctx = mp.get_context("fork") if "fork" in mp.get_all_start_methods() else mp.get_context("spawn")
            # the costliest shards first (shards differ several-fold in grid size): the last worker
            # to finish then waits least for the others
            jobs = sorted(jobs, key=lambda j: -_shard_cost(j))
            with ctx.Pool(min(workers, len(jobs)), initializer=_worker_init) as pool:
                for info in pool.imap_unordered(_write_shard, jobs):
                    infos[int(info["file"][6:11])] = info
                    bar(1)
        bar(0, close=True)
        if dist is not None:
            gathered: list = [None] * world
            dist.all_gather_object(gathered, infos)
            infos = [next((part[i] for part in gathered if part[i] is not None), None) for i in range(n_shards)]
        for info in infos:
            if info is not None and info.pop("remade", None):
                warnings.warn(f"{root / info['file']} was incomplete or damaged; it was made again", stacklevel=3)
        manifest["shards"] = infos
        manifest["generation_time_s"] = round(time.perf_counter() - t0, 2)
        if rank == 0:
            _write_json(mpath, manifest)
        if dist is not None:
            dist.barrier()
            if owned:
                # a group left to interpreter shutdown can abort the process there (gloo's worker
                # threads still hold tensors when Python is torn down: SIGABRT, seen in 1 of 18 runs here)
                dist.destroy_process_group()
        if log:
            log(f"wrote {n} samples in {n_shards} shards to {root} in {manifest['generation_time_s']} s")
        return manifest


def _worker_init() -> None:
    """A pool worker: one thread; SIGTERM ends it at once (the parent turns its own into an
    interrupt and stops the pool)."""
    import signal

    torch.set_num_threads(1)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _distributed():
    """(rank, world size, torch.distributed, whether the group was started here) under torchrun
    (a gloo group is started from its environment variables when none exists), else
    (0, 1, None, False)."""
    import torch.distributed as dist

    if not dist.is_available():
        return 0, 1, None, False
    owned = False
    if not dist.is_initialized():
        if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
            return 0, 1, None, False
        dist.init_process_group(backend="gloo")
        owned = True
    if dist.get_world_size() <= 1:
        if owned:
            dist.destroy_process_group()
        return 0, 1, None, False
    return dist.get_rank(), dist.get_world_size(), dist, owned


def _write_json(path: Path, obj: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".json.tmp")
    with os.fdopen(fd, "w") as fh:
        fh.write(json.dumps(obj, indent=2))
    os.replace(tmp, path)


@contextlib.contextmanager
def _lock(root: Path, rank: int) -> Any:
    """An exclusive lock on the dataset directory for this process (rank r > 0 of a torchrun group
    locks its own file: the ranks of one run share the directory). Refuses when another process
    holds it; the system drops the lock when the process ends, however it ends."""
    try:
        import fcntl
    except ImportError:  # no POSIX locks (Windows): unique temporary files still keep shards whole
        yield None
        return
    path = root / (".generate.lock" if rank == 0 else f".generate.rank{rank}.lock")
    fh = open(path, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise ValueError(
            f"{root}: another generation is writing into this directory (it holds {path.name}); wait for it to "
            "finish or use another directory"
        ) from None
    try:
        yield fh
    finally:
        fh.close()


def _progress(total: int, enabled: bool):
    if not enabled:
        return lambda k, close=False: None
    try:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="shard", file=sys.stderr)

        def step(k, close=False):
            bar.update(k)
            if close:
                bar.close()

        return step
    except ImportError:
        done = [0]

        def step(k, close=False):
            done[0] += k
            if k:
                print(f"\r{done[0]}/{total} shards", end="", file=sys.stderr)
            if close:
                print(file=sys.stderr)

        return step
