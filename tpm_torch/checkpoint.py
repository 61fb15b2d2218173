"""Prior checkpoints: ``<stem>.safetensors`` (weights and input normalisation) and ``<stem>.json``
(architecture, parameter box, training protocol, feature grid, calibration, dataset, metrics, format
version and the SHA-256 of the weights). Nothing in them executes code; the JSON is checked against
the limits below before a network is built or a weight is read."""

from __future__ import annotations

import hashlib
import json
import math
import os
from pathlib import Path
from typing import Any

from .network import PriorEnsemble, PriorNet, build_net

__all__ = [
    "CHECKPOINT_FORMAT",
    "MAX_WEIGHTS_BYTES",
    "TRACKED_COVARIATES",
    "checkpoint_dirs",
    "regular_file",
    "read_checkpoint_config",
    "load_checkpoint_net",
    "save_checkpoint",
]

#: Version of the checkpoint layout (JSON fields and weight names) this release reads and writes.
CHECKPOINT_FORMAT = 4

#: the covariates of the sigma on tracked velocity (``calibration.tracked.covariates``)
TRACKED_COVARIATES = (
    "1",
    "ln(dt / 0.1 ms)",
    "ln(x length / 25 mm)",
    "ln(t length / 15 ms)",
    "ln(push_sigma_z / 5 mm), 0 for a line push or an unknown length",
    "box-space estimate of the parameter",
)


def checkpoint_dirs() -> list[Path]:
    """Where checkpoints are looked up: $TPM_CHECKPOINTS, the installed ``tpm_torch/checkpoints``
    (what ``pip install .`` carries), then the repository's top-level ``checkpoints/``."""
    dirs = []
    env = os.environ.get("TPM_CHECKPOINTS")
    if env:
        dirs.append(Path(env))
    installed = Path(__file__).resolve().parent / "checkpoints"
    repo = Path(__file__).resolve().parent.parent / "checkpoints"
    for d in (installed, repo):
        if d not in dirs:
            dirs.append(d)
    return dirs


#: limits a checkpoint's JSON must keep before anything is built or read
MAX_WEIGHTS_BYTES = 512 * 2**20
_ARCH_LIMITS = {"n_features": 100_000, "n_params": 16, "width": 8192, "layers": 16, "members": 64}


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(2**20), b""):  # in blocks: memory stays flat
            h.update(block)
    return h.hexdigest()


def _check_architecture(stem: Path, arch: Any) -> None:
    """The architecture record within limits (checked before the network is built)."""
    if not isinstance(arch, dict):
        raise ValueError(f"{stem}.json: architecture must be an object; got {arch!r}")
    hidden = arch.get("hidden", [])
    lim = _ARCH_LIMITS
    ok = (
        isinstance(hidden, list)
        and len(hidden) <= lim["layers"]
        and all(isinstance(h, int) and 1 <= h <= lim["width"] for h in hidden)
        and isinstance(arch.get("n_features"), int)
        and 1 <= arch["n_features"] <= lim["n_features"]
        and isinstance(arch.get("n_params"), int)
        and 1 <= arch["n_params"] <= lim["n_params"]
        and isinstance(arch.get("members", 1), int)
        and 1 <= arch.get("members", 1) <= lim["members"]
    )
    if not ok:
        raise ValueError(
            f"{stem}.json: architecture {arch!r} outside what a prior can be (hidden: at most {lim['layers']} "
            f"layers of 1-{lim['width']}; n_features 1-{lim['n_features']}; n_params 1-{lim['n_params']}; members "
            f"1-{lim['members']})"
        )


def _check_calibration(stem: Path, config: dict) -> None:
    n = len(config["parameter_names"])
    cal = config.get("calibration", {})
    if not isinstance(cal, dict):
        raise ValueError(f"{stem}.json: calibration must be an object")
    tracked = cal.get("tracked")
    if tracked is not None:
        if not (isinstance(tracked, dict) and tracked.get("covariates") == list(TRACKED_COVARIATES)):
            raise ValueError(
                f"{stem}.json: calibration tracked must name the covariates {list(TRACKED_COVARIATES)}; "
                f"got {tracked.get('covariates') if isinstance(tracked, dict) else tracked!r}"
            )
        for key in ("mean_coef", "coef"):
            coef = tracked.get(key)
            good = isinstance(coef, list) and len(coef) == n
            good = good and all(
                isinstance(row, list)
                and len(row) == len(TRACKED_COVARIATES)
                and all(
                    isinstance(c, (int, float)) and not isinstance(c, bool) and math.isfinite(c) and abs(c) < 50
                    for c in row
                )
                for row in coef
            )
            if not good:
                raise ValueError(
                    f"{stem}.json: calibration tracked {key} must be {n} rows of {len(TRACKED_COVARIATES)} "
                    "finite numbers"
                )
    for key in ("sigma_scale", "sigma_scale_unknown_push"):
        if key not in cal:
            continue
        val = cal[key]
        good = isinstance(val, list) and len(val) == n
        good = good and all(isinstance(v, (int, float)) and math.isfinite(v) and 0 < v < 1e3 for v in val)
        if not good:
            raise ValueError(f"{stem}.json: calibration {key} must be {n} finite positive factors; got {val!r}")


def regular_file(path: Path) -> bool:
    """True for a regular file; False where nothing is; ValueError for what is there but cannot be
    a checkpoint file (a directory, a FIFO, a broken or looping link)."""
    if not os.path.lexists(path):
        return False
    try:
        if path.is_file():
            return True
    except OSError as exc:  # a symlink loop
        raise ValueError(f"{path}: not a readable checkpoint file ({exc.strerror or exc})") from exc
    raise ValueError(f"{path}: not a regular file (a directory, device, FIFO or broken link); expected a checkpoint")


def read_checkpoint_config(stem: str | os.PathLike) -> dict[str, Any]:
    """The JSON of a checkpoint, checked for the fields and format version this release reads."""
    stem = Path(stem)
    try:
        config = json.loads(stem.with_suffix(".json").read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{stem}.json: unreadable prior checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(config, dict):
        raise ValueError(f"{stem}.json: unreadable prior checkpoint (not a JSON object)")
    fmt = config.get("format")
    if fmt != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{stem}.json: checkpoint format {fmt!r}, this tpm-torch reads format {CHECKPOINT_FORMAT} "
            "(retrain it, or use the tpm-torch version that wrote it)"
        )
    needed = ("model", "parameter_names", "prior", "architecture", "weights_sha256")
    missing = [k for k in needed if k not in config]
    if missing:
        raise ValueError(f"{stem}.json: unreadable prior checkpoint (missing {', '.join(missing)})")
    if not (isinstance(config["parameter_names"], list) and 1 <= len(config["parameter_names"]) <= 16):
        raise ValueError(f"{stem}.json: parameter_names must be a list of 1-16 names")
    _check_architecture(stem, config["architecture"])
    _check_calibration(stem, config)
    return config


def load_checkpoint_net(stem: str | os.PathLike, config: dict[str, Any]) -> PriorNet | PriorEnsemble:
    """The network of a checkpoint: SHA-256 checked, safetensors weights, strict state dict."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    stem = Path(stem)
    weights = stem.with_suffix(".safetensors")
    _check_architecture(stem, config["architecture"])
    try:
        size = weights.stat().st_size
    except OSError as exc:
        raise ValueError(f"{weights}: unreadable prior weights ({exc})") from exc
    if size > MAX_WEIGHTS_BYTES:
        raise ValueError(f"{weights}: {size / 2**20:.0f} MiB, above the {MAX_WEIGHTS_BYTES >> 20} MiB a prior can take")
    try:
        digest = _sha256(weights)
    except OSError as exc:
        raise ValueError(f"{weights}: unreadable prior weights ({exc})") from exc
    if digest != config["weights_sha256"]:
        raise ValueError(
            f"{weights}: SHA-256 {digest[:12]}... does not match {config['weights_sha256'][:12]}... recorded in "
            f"{stem.name}.json (the weights were altered, truncated or belong to another checkpoint)"
        )
    arch = config["architecture"]
    try:
        net = build_net(arch)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{stem}.json: bad architecture {arch!r} ({exc})") from exc
    try:
        state = load_file(str(weights))
        net.load_state_dict(state, strict=True)
    except (SafetensorError, RuntimeError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{weights}: weights do not fit the architecture {arch} in its JSON ({first})") from exc
    return net


def save_checkpoint(
    net: PriorNet | PriorEnsemble, config: dict[str, Any], stem: str | os.PathLike
) -> tuple[Path, Path]:
    """Write ``stem.safetensors`` (weights and normalisation buffers) and ``stem.json`` (with their SHA-256)."""
    from safetensors.torch import save_file

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    weights = stem.with_suffix(".safetensors")
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    save_file(state, str(weights))
    weights.chmod(0o644)  # safetensors writes owner-only; a shipped checkpoint is world-readable
    cfg = dict(config)
    cfg.update(format=CHECKPOINT_FORMAT, architecture=net.config(), weights_sha256=_sha256(weights))
    stem.with_suffix(".json").write_text(json.dumps(cfg, indent=2))
    return weights, stem.with_suffix(".json")
