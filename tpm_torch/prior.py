"""Learned prior: a small network that maps twin peaks to an initial parameter estimate.

The network (:class:`PriorNet`, a plain ``nn.Module``) takes the peaks resampled on fixed physical
grids with validity masks (:mod:`tpm_torch.features`) and the acquisition descriptors, and returns
the parameters in the unconstrained space of the prior box (a logit of the position inside the
box, on a log scale for log-uniform parameters) with a log-variance per parameter (trained by
Gaussian negative log-likelihood). Input standardisation is stored as buffers, so a checkpoint is
self-contained: ``checkpoints/<model>.safetensors`` (weights) and ``<model>.json`` (architecture,
model name, prior and protocol domain, dataset size, metrics, version).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .features import FeatureGrid, acquisition_descriptors, peak_features

__all__ = [
    "PriorNet",
    "LearnedPrior",
    "checkpoint_dirs",
    "descriptor_features",
    "to_box",
    "from_box",
    "save_checkpoint",
    "CHECKPOINT_FORMAT",
]

_N_DESCRIPTORS = 8
#: Version of the checkpoint layout (JSON fields and weight names) this release reads and writes.
CHECKPOINT_FORMAT = 2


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


def descriptor_features(desc: Tensor) -> Tensor:
    """Log-scaled acquisition descriptors [B, 8] (dx, x0, x_length, dt, t0, t_length, sigma, T)."""
    d = desc.to(torch.float32)
    logs = torch.log(d.clamp_min(1e-9))
    # t0 can be 0: use it relative to the window length instead of its log
    t0_rel = d[:, 4:5] / d[:, 5:6].clamp_min(1e-9)
    return torch.cat([logs[:, :4], t0_rel, logs[:, 5:]], dim=-1)


def to_box(params: Mapping[str, Tensor], prior: Mapping[str, Sequence], names: Sequence[str]) -> Tensor:
    """Physical parameters -> unconstrained [B, P] (logit of the position in the prior box)."""
    cols = []
    for n in names:
        lo, hi, log = prior[n]
        v = torch.as_tensor(params[n], dtype=torch.float64)
        if log:
            lo, hi, v = math.log(lo), math.log(hi), torch.log(v)
        s = ((v - lo) / (hi - lo)).clamp(1e-6, 1 - 1e-6)
        cols.append(torch.log(s) - torch.log1p(-s))
    return torch.stack(cols, -1)


def from_box(u: Tensor, prior: Mapping[str, Sequence], names: Sequence[str]) -> dict[str, Tensor]:
    """Inverse of :func:`to_box`."""
    out = {}
    for i, n in enumerate(names):
        lo, hi, log = prior[n]
        s = torch.sigmoid(u[..., i].to(torch.float64))
        out[n] = torch.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * s) if log else lo + (hi - lo) * s
    return out


class PriorNet(nn.Module):
    """MLP: [peak features, descriptor features] -> (mean [B, P], log-variance [B, P]).

    Parameters
    ----------
    n_features : int
        Length of the peak feature vector (``FeatureGrid.n_features``).
    n_params : int
        Number of model parameters.
    hidden : sequence of int
        Hidden layer widths.
    """

    def __init__(self, n_features: int, n_params: int, hidden: Sequence[int] = (256, 256, 128)) -> None:
        super().__init__()
        self.n_features, self.n_params, self.hidden = int(n_features), int(n_params), tuple(int(h) for h in hidden)
        n_in = self.n_features + _N_DESCRIPTORS
        layers: list[nn.Module] = []
        for h in self.hidden:
            layers += [nn.Linear(n_in, h), nn.SiLU()]
            n_in = h
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(n_in, 2 * self.n_params)
        self.register_buffer("in_mean", torch.zeros(self.n_features + _N_DESCRIPTORS))
        self.register_buffer("in_std", torch.ones(self.n_features + _N_DESCRIPTORS))

    def set_normalisation(self, x: Tensor) -> None:
        """Store input mean/std from a sample of inputs [N, n_in] (masks keep mean 0, std 1 floors)."""
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(x.std(0).clamp_min(1e-3))

    def inputs(self, features: Tensor, descriptors: Tensor) -> Tensor:
        return torch.cat([features.to(torch.float32), descriptor_features(descriptors)], dim=-1)

    def forward(self, features: Tensor, descriptors: Tensor) -> tuple[Tensor, Tensor]:
        x = (self.inputs(features, descriptors) - self.in_mean) / self.in_std
        out = self.head(self.body(x))
        mean, logvar = out[..., : self.n_params], out[..., self.n_params :]
        return mean, logvar.clamp(-12.0, 6.0)

    def config(self) -> dict[str, Any]:
        return {"n_features": self.n_features, "n_params": self.n_params, "hidden": list(self.hidden)}


class LearnedPrior:
    """A trained :class:`PriorNet` with its domain.

    ``LearnedPrior.load("kv")`` reads ``kv.safetensors`` and ``kv.json`` from the checkpoint
    directories; ``predict`` maps data (or peaks) to parameter estimates and flags inputs outside the
    training domain.
    """

    def __init__(self, net: PriorNet, config: dict[str, Any]) -> None:
        self.net = net.eval()
        self.config = config
        self.model = config["model"]
        self.names = list(config["parameter_names"])
        self.prior = {k: tuple(v) for k, v in config["prior"].items()}
        self.grid = FeatureGrid(**config["feature_grid"])
        from .datasets import Protocol

        self.protocol = Protocol(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in config["protocol"].items()})

    # -------------------------------------------------------------- files
    @staticmethod
    def find(model: str) -> Path | None:
        for d in checkpoint_dirs():
            if (d / f"{model}.safetensors").is_file() and (d / f"{model}.json").is_file():
                return d / model
        return None

    @classmethod
    def available(cls, model: str) -> bool:
        return cls.find(model) is not None

    @classmethod
    def load(cls, model_or_path: str | os.PathLike) -> LearnedPrior:
        """Load by model name (searched in :func:`checkpoint_dirs`) or by path stem.

        The JSON is read first; the weights must match its SHA-256, its format version, its model
        (when loaded by name) and its architecture, else ``ValueError`` says which. Weights are read
        with safetensors only: loading never unpickles or runs code.
        """
        stem = Path(model_or_path)
        by_name = None
        if not (stem.with_suffix(".json").is_file() and stem.with_suffix(".safetensors").is_file()):
            found = cls.find(str(model_or_path))
            if found is None:
                raise ValueError(
                    f"no learned prior checkpoint {model_or_path!r} (looked in {[str(d) for d in checkpoint_dirs()]})"
                )
            stem, by_name = found, str(model_or_path)
        config = read_checkpoint_config(stem)
        if by_name is not None and config.get("model") != by_name:
            raise ValueError(f"{stem}.json is a prior for model {config.get('model')!r}, not {by_name!r}")
        return cls(load_checkpoint_net(stem, config), config)

    def save(self, stem: str | os.PathLike) -> None:
        save_checkpoint(self.net, self.config, stem)

    # -------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_features(self, features: Tensor, descriptors: Tensor) -> tuple[dict[str, Tensor], dict[str, Tensor]]:
        """Estimates and one-sigma spreads (SI) from features [B, F] and descriptors [B, 8]."""
        mean, logvar = self.net(features, descriptors)
        est = from_box(mean, self.prior, self.names)
        sd = torch.exp(0.5 * logvar.to(torch.float64))
        spread = {}
        for i, n in enumerate(self.names):
            lo, hi, log = self.prior[n]
            s = torch.sigmoid(mean[:, i].to(torch.float64))
            # delta method through the logit and the box
            scale = s * (1 - s) * ((math.log(hi) - math.log(lo)) * est[n] if log else (hi - lo))
            spread[n] = sd[:, i] * scale
        return est, spread

    def predict(
        self,
        v: Tensor | np.ndarray,
        acquisition,
        f_range: Sequence[float],
        k_range: Sequence[float],
        return_spread: bool = False,
    ):
        """Estimates from x-t data v [..., nx, nt] on ``acquisition``; returns (params, valid [B]).

        With ``return_spread``, also the one-sigma spread per parameter (SI) from the network's
        log-variance.

        The peaks are taken with the prior's own processing (the acquisition's push, padding 2x,
        no taper), whatever the fit uses. Inputs outside the training domain give a warning and
        ``valid = False``.
        """
        from .datasets import PRIOR_PAD_FACTOR
        from .peaks import twin_peaks

        acq = acquisition.replace(
            pad_factor=PRIOR_PAD_FACTOR, nfft_x=None, nfft_t=None, df=None, dk=None, taper=None, peak_smoothing=0.0
        )
        v = torch.as_tensor(np.asarray(v) if not isinstance(v, Tensor) else v, dtype=torch.float64)
        v = v.reshape(-1, acq.nx, acq.nt)
        pk = twin_peaks(v, acq, f_range, k_range)
        b = v.shape[0]
        fr = torch.tensor([list(map(float, f_range))] * b, dtype=torch.float64)
        kr = torch.tensor([list(map(float, k_range))] * b, dtype=torch.float64)
        feats = peak_features(pk.k, pk.f_of_k, pk.f, pk.k_of_f, fr, kr, self.grid)
        desc = torch.as_tensor(acquisition_descriptors(acq), dtype=torch.float64)[None].expand(b, -1)
        est, spread = self.predict_features(feats, desc)
        problems = self.protocol.contains(acq)
        valid = torch.full((b,), not problems, dtype=torch.bool)
        if problems:
            warnings.warn(
                f"learned prior {self.model!r}: acquisition outside its training domain ({', '.join(problems)}); "
                "its estimate is not used",
                stacklevel=2,
            )
        # estimates pinned to the edge of the prior box mean the data lie outside it
        for n in self.names:
            lo, hi, _ = self.prior[n]
            edge = (
                (est[n] < lo * 1.02) | (est[n] > hi * 0.98)
                if self.prior[n][2]
                else (est[n] < lo + 0.01 * (hi - lo)) | (est[n] > hi - 0.01 * (hi - lo))
            )
            if edge.any():
                warnings.warn(
                    f"learned prior {self.model!r}: {n} estimate at the edge of its training range", stacklevel=2
                )
            valid &= ~edge
        return (est, valid, spread) if return_spread else (est, valid)

    def predict_data(
        self,
        datasets,
        f_range,
        k_range,
        push_duration: float,
        push_sigma: float,
        density: float = 1000.0,
        push_sigma_z: float | None = None,
    ):
        """Estimates for a list of SWEData: (params [B], valid [B], spread [B]) in SI."""
        ests, valids, spreads = [], [], []
        for d in datasets:
            acq = d.acquisition(
                push_duration=push_duration, push_sigma=push_sigma, push_sigma_z=push_sigma_z, density=density
            )
            e, ok, sp = self.predict(d.v, acq, f_range, k_range, return_spread=True)
            ests.append(e)
            valids.append(ok)
            spreads.append(sp)
        params = {n: torch.cat([e[n] for e in ests]) for n in self.names}
        spread = {n: torch.cat([e[n] for e in spreads]) for n in self.names}
        return params, torch.cat(valids), spread


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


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
    missing = [k for k in ("model", "parameter_names", "prior", "architecture", "weights_sha256") if k not in config]
    if missing:
        raise ValueError(f"{stem}.json: unreadable prior checkpoint (missing {missing})")
    return config


def load_checkpoint_net(stem: str | os.PathLike, config: dict[str, Any]) -> PriorNet:
    """The network of a checkpoint: SHA-256 checked, safetensors weights, strict state dict."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    stem = Path(stem)
    weights = stem.with_suffix(".safetensors")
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
        net = PriorNet(**arch)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{stem}.json: bad architecture {arch!r} ({exc})") from exc
    try:
        state = load_file(str(weights))
        net.load_state_dict(state, strict=True)
    except (SafetensorError, RuntimeError, OSError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"{weights}: weights do not fit the architecture {arch} in its JSON ({first})") from exc
    return net


def save_checkpoint(net: PriorNet, config: dict[str, Any], stem: str | os.PathLike) -> tuple[Path, Path]:
    """Write ``stem.safetensors`` (weights and normalisation buffers) and ``stem.json`` (with their SHA-256)."""
    from safetensors.torch import save_file

    stem = Path(stem)
    stem.parent.mkdir(parents=True, exist_ok=True)
    weights = stem.with_suffix(".safetensors")
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    save_file(state, str(weights))
    cfg = dict(config)
    cfg.update(format=CHECKPOINT_FORMAT, architecture=net.config(), weights_sha256=_sha256(weights))
    stem.with_suffix(".json").write_text(json.dumps(cfg, indent=2))
    return weights, stem.with_suffix(".json")
