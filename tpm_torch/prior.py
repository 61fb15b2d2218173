"""Learned prior: a small network that maps twin-peak features to a parameter estimate and its spread.

The network (:class:`PriorNet`, a plain ``nn.Module``) reads the features of
:func:`tpm_torch.protocol.prior_features` (the peaks over the whole band an acquisition shows, at
fixed physical frequencies and wavenumbers, with their levels) and the acquisition
:func:`tpm_torch.protocol.descriptors`, and returns, per parameter, a mean and a log-variance in the
unconstrained space of the prior box (the logit of the position inside the box, on a log scale
for log-uniform parameters); it is trained by Gaussian negative log-likelihood. After training,
one scale per parameter multiplies the predicted sigma so that one sigma covers 68.3 % of a
held-out split (``calibration`` in the checkpoint JSON). A checkpoint may hold an ensemble
(:class:`PriorEnsemble`): networks trained alike from different seeds whose Gaussians are merged
into one (mixture mean and variance) before that calibration.

Checkpoints: ``<model>.safetensors`` (weights and input normalisation) and ``<model>.json``
(architecture, parameter box, training protocol = the validity domain, feature grid, calibration,
dataset, metrics, format version, SHA-256 of the weights).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .acquisition import Acquisition
from .protocol import (
    DESCRIPTOR_NAMES,
    N_DESCRIPTOR_INPUTS,
    FeatureGrid,
    Protocol,
    descriptor_inputs,
    descriptors,
    prior_features,
)

__all__ = [
    "PriorNet",
    "PriorEnsemble",
    "build_net",
    "LearnedPrior",
    "PriorEstimate",
    "checkpoint_dirs",
    "to_box",
    "from_box",
    "save_checkpoint",
    "CHECKPOINT_FORMAT",
]

#: Version of the checkpoint layout (JSON fields and weight names) this release reads and writes.
CHECKPOINT_FORMAT = 4
#: an estimate whose box logit is beyond this (within 1 % of an end of the box) is at its edge
_EDGE_LOGIT = math.log(99.0)
#: acquisitions per prediction batch in :meth:`LearnedPrior.predict_data`
_PREDICT_BATCH = 2048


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


#: log-variance floor of networks whose architecture record does not name one (trained with it)
LOGVAR_MIN = -9.0


class PriorNet(nn.Module):
    """MLP: [features, descriptor inputs] -> (mean [B, P], log-variance [B, P]) in the box space.

    Parameters
    ----------
    n_features : int
        Length of the feature vector (``FeatureGrid.n_features``).
    n_params : int
        Number of model parameters.
    hidden : sequence of int
        Hidden layer widths.
    logvar_min : float
        Floor of the log-variance (a box-space sigma of exp(logvar_min / 2)); below it the output
        has no gradient, so it must lie under the smallest spread the data allow.
    """

    def __init__(
        self, n_features: int, n_params: int, hidden: Sequence[int] = (384, 384, 192), logvar_min: float = LOGVAR_MIN
    ) -> None:
        super().__init__()
        self.n_features, self.n_params, self.hidden = int(n_features), int(n_params), tuple(int(h) for h in hidden)
        self.logvar_min = float(logvar_min)
        n_in = self.n_features + N_DESCRIPTOR_INPUTS
        layers: list[nn.Module] = []
        for h in self.hidden:
            layers += [nn.Linear(n_in, h), nn.SiLU()]
            n_in = h
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(n_in, 2 * self.n_params)
        self.register_buffer("in_mean", torch.zeros(self.n_features + N_DESCRIPTOR_INPUTS))
        self.register_buffer("in_std", torch.ones(self.n_features + N_DESCRIPTOR_INPUTS))

    def set_normalisation(self, x: Tensor) -> None:
        """Store input mean/std from a sample of inputs [N, n_in] (std floored at 1e-3)."""
        self.in_mean.copy_(x.mean(0))
        self.in_std.copy_(x.std(0).clamp_min(1e-3))

    def inputs(self, features: Tensor, desc: Tensor) -> Tensor:
        return torch.cat([features.to(torch.float32), descriptor_inputs(desc)], dim=-1)

    def forward(self, features: Tensor, desc: Tensor) -> tuple[Tensor, Tensor]:
        x = (self.inputs(features, desc) - self.in_mean) / self.in_std
        out = self.head(self.body(x))
        mean, logvar = out[..., : self.n_params], out[..., self.n_params :]
        return mean, logvar.clamp(self.logvar_min, 5.0)

    def config(self) -> dict[str, Any]:
        return {
            "n_features": self.n_features,
            "n_params": self.n_params,
            "hidden": list(self.hidden),
            "logvar_min": self.logvar_min,
        }


class PriorEnsemble(nn.Module):
    """Several :class:`PriorNet` trained alike from different seeds, read as one Gaussian.

    The mean is the members' average and the variance the mixture's: the members' mean variance
    plus the spread of their means, so disagreement between members widens the interval where the
    training data leave the mapping uncertain.

    Parameters
    ----------
    n_features, n_params, hidden, logvar_min
        As :class:`PriorNet`, shared by every member.
    members : int
        Number of networks (>= 2).
    """

    def __init__(
        self,
        n_features: int,
        n_params: int,
        hidden: Sequence[int] = (384, 384, 192),
        members: int = 2,
        logvar_min: float = LOGVAR_MIN,
    ) -> None:
        super().__init__()
        if int(members) < 2:
            raise ValueError(f"an ensemble needs members >= 2; got {members}")
        self.members = nn.ModuleList(PriorNet(n_features, n_params, hidden, logvar_min) for _ in range(int(members)))

    @classmethod
    def of(cls, nets: Sequence[PriorNet]) -> PriorEnsemble:
        """The ensemble holding copies of the weights of ``nets`` (same architecture)."""
        first = nets[0]
        ens = cls(first.n_features, first.n_params, first.hidden, len(nets), first.logvar_min)
        for dst, src in zip(ens.members, nets):
            dst.load_state_dict(src.state_dict())
        return ens

    def forward(self, features: Tensor, desc: Tensor) -> tuple[Tensor, Tensor]:
        outs = [m(features, desc) for m in self.members]
        means = torch.stack([o[0] for o in outs])
        var = torch.stack([torch.exp(o[1]) for o in outs]).mean(0) + means.var(0, unbiased=False)
        return means.mean(0), torch.log(var)

    def config(self) -> dict[str, Any]:
        return {**self.members[0].config(), "members": len(self.members)}


def build_net(arch: Mapping[str, Any]) -> PriorNet | PriorEnsemble:
    """The (untrained) network an ``architecture`` record describes: an ensemble when it names
    ``members`` > 1."""
    arch = dict(arch)
    members = int(arch.pop("members", 1))
    return PriorEnsemble(**arch, members=members) if members > 1 else PriorNet(**arch)


@dataclass
class PriorEstimate:
    """The prior's answer for a batch of acquisitions (SI units).

    Attributes
    ----------
    params, std : dict of Tensor [B]
        Estimate (the box-space mean mapped back) and one-sigma spread (delta method).
    interval : dict of (Tensor [B], Tensor [B])
        The calibrated one-sigma interval (mean -/+ sigma in the box space, mapped back).
    valid : Tensor [B] bool
        Inside the training domain and away from the edges of the box.
    reasons : list of list of str
        Why each invalid estimate is invalid (empty for valid ones).
    u_mean, u_sigma : Tensor [B, P]
        Mean and calibrated sigma in the box space (a Gaussian there).
    """

    params: dict[str, Tensor]
    std: dict[str, Tensor]
    interval: dict[str, tuple[Tensor, Tensor]]
    valid: Tensor
    reasons: list[list[str]] = field(default_factory=list)
    u_mean: Tensor | None = None
    u_sigma: Tensor | None = None


#: the covariates of the sigma on tracked velocity (``calibration.tracked.covariates``)
TRACKED_COVARIATES = (
    "1",
    "ln(dt / 0.1 ms)",
    "ln(x length / 25 mm)",
    "ln(t length / 15 ms)",
    "ln(push_sigma_z / 5 mm), 0 for a line push or an unknown length",
    "box-space estimate of the parameter",
)


def tracked_covariates(desc: Tensor, u_mean: Tensor) -> Tensor:
    """[B, P, C] covariates (:data:`TRACKED_COVARIATES`) from descriptors [B, 10] and the
    box-space estimate [B, P]: the log-sigma on tracked data is linear in them."""
    desc = torch.as_tensor(desc, dtype=torch.float64)

    def col(name: str) -> Tensor:
        return desc[:, DESCRIPTOR_NAMES.index(name)]

    inv = col("inv_push_sigma_z")
    sz = torch.where(inv > 0, -torch.log(inv.clamp_min(1e-300) * 5e-3), torch.zeros_like(inv))
    shared = torch.stack(
        [
            torch.ones_like(inv),
            torch.log(col("dt") / 1e-4),
            torch.log(col("x_length") / 25e-3),
            torch.log(col("t_length") / 15e-3),
            sz,
        ],
        -1,
    )  # [B, 5]
    p = u_mean.shape[1]
    return torch.cat([shared[:, None, :].expand(-1, p, -1), u_mean.to(torch.float64)[:, :, None]], -1)


class LearnedPrior:
    """A trained :class:`PriorNet` with its domain and calibration.

    ``LearnedPrior.load("kv")`` reads ``kv.safetensors`` and ``kv.json`` from the checkpoint
    directories (loaded checkpoints are cached); :meth:`predict` maps x-t data to estimates, and
    flags the ones outside the training domain with the reason.
    """

    _cache: dict[tuple, LearnedPrior] = {}

    def __init__(self, net: PriorNet | PriorEnsemble, config: dict[str, Any]) -> None:
        self.net = net.eval()
        self.config = config
        self.model = config["model"]
        self.names = list(config["parameter_names"])
        self.prior = {k: tuple(v) for k, v in config["prior"].items()}
        self.grid = FeatureGrid.from_dict(config["feature_grid"])
        self.protocol = Protocol.from_dict(config["protocol"])
        cal = config.get("calibration", {})
        scale = cal.get("sigma_scale", [1.0] * len(self.names))
        self.sigma_scale = torch.tensor(scale, dtype=torch.float64)
        self.sigma_scale_unknown = torch.tensor(cal.get("sigma_scale_unknown_push", scale), dtype=torch.float64)
        tracked = cal.get("tracked")
        #: ([P, C] coefficients of the box-space bias, [P, C] of the log-sigma) on tracked velocity;
        #: None: not calibrated on such data
        self.tracked_calibration = (
            None
            if tracked is None
            else (
                torch.tensor(tracked["mean_coef"], dtype=torch.float64),
                torch.tensor(tracked["coef"], dtype=torch.float64),
            )
        )

    # -------------------------------------------------------------- files
    @staticmethod
    def find(model: str) -> Path | None:
        for d in checkpoint_dirs():
            if _regular(d / f"{model}.safetensors") and _regular(d / f"{model}.json"):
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
        with safetensors only: loading never unpickles or runs code. A checkpoint loaded once is
        reused while its files are unchanged.
        """
        stem = Path(model_or_path)
        by_name = None
        if not (_regular(stem.with_suffix(".json")) and _regular(stem.with_suffix(".safetensors"))):
            found = cls.find(str(model_or_path))
            if found is None:
                raise ValueError(
                    f"no learned prior checkpoint {model_or_path!r} (looked in {[str(d) for d in checkpoint_dirs()]})"
                )
            stem, by_name = found, str(model_or_path)
        files = (stem.with_suffix(".json"), stem.with_suffix(".safetensors"))
        key = (str(stem.resolve()), by_name, *(f.stat().st_mtime_ns for f in files), *(f.stat().st_size for f in files))
        hit = cls._cache.get(key)
        if hit is not None:
            return hit
        config = read_checkpoint_config(stem)
        missing = [k for k in ("protocol", "feature_grid") if k not in config]
        if missing:  # a prior needs the domain it was trained on
            raise ValueError(f"{stem}.json: unreadable prior checkpoint (missing {', '.join(missing)})")
        if by_name is not None and config.get("model") != by_name:
            raise ValueError(f"{stem}.json is a prior for model {config.get('model')!r}, not {by_name!r}")
        prior = cls(load_checkpoint_net(stem, config), config)
        cls._cache[key] = prior
        return prior

    def save(self, stem: str | os.PathLike) -> None:
        save_checkpoint(self.net, self.config, stem)

    # -------------------------------------------------------------- inference
    @torch.no_grad()
    def predict_features(self, features: Tensor, desc: Tensor, tracked: bool = False) -> PriorEstimate:
        """The estimate from features [B, F] and descriptors [B, 10] (no domain check of the grid).

        ``tracked=True`` applies the calibration on tracked velocity (``calibration.tracked``, in
        the box space, with the covariates of :func:`tracked_covariates`): the estimate less the
        tracker's bias ``mean_coef . covariates``, and sigma = sigma_net exp(coef . covariates);
        ``ValueError`` where the checkpoint has none.
        """
        desc = torch.as_tensor(desc)
        mean, logvar = self.net(features, desc)
        mean = mean.to(torch.float64)
        sigma_net = torch.exp(0.5 * logvar.to(torch.float64))
        if tracked:
            if self.tracked_calibration is None:
                raise ValueError(
                    f"learned prior {self.model!r} has no calibration on tracked velocity (calibration.tracked "
                    "in its JSON; training/calibrate_tracked.py makes one)"
                )
            bias, coef = self.tracked_calibration
            cov = tracked_covariates(desc, mean)  # [B, P, C], of the network's own estimate
            mean = mean - (cov * bias).sum(-1)
            sigma = sigma_net * torch.exp((cov * coef).sum(-1))
        else:
            # the calibration of rows whose axial push length is unknown (descriptor 9 is 0) is their own
            told = desc[:, 9:10].to(torch.float64) > 0.5
            sigma = sigma_net * torch.where(told, self.sigma_scale, self.sigma_scale_unknown)
        est = from_box(mean, self.prior, self.names)
        lo, hi = from_box(mean - sigma, self.prior, self.names), from_box(mean + sigma, self.prior, self.names)
        std = {}
        for i, n in enumerate(self.names):
            plo, phi, log = self.prior[n]
            s = torch.sigmoid(mean[:, i])
            # delta method through the logit and the box
            std[n] = sigma[:, i] * s * (1 - s) * ((math.log(phi) - math.log(plo)) * est[n] if log else (phi - plo))
        edge = mean.abs() > _EDGE_LOGIT
        edge_rows = edge.cpu().numpy()
        reasons = [
            [f"{n} estimate at the edge of the training box" for j, n in enumerate(self.names) if row[j]]
            for row in edge_rows.tolist()
        ]
        valid = ~edge.any(-1)
        interval = {n: (lo[n], hi[n]) for n in self.names}
        return PriorEstimate(est, std, interval, valid, reasons, mean, sigma)

    def predict(
        self,
        v: Tensor | np.ndarray,
        acquisition: Acquisition,
        push_sigma_z_known: bool = True,
        warn: bool = True,
        tracked: bool = False,
    ) -> PriorEstimate:
        """Estimates for x-t data v [..., nx, nt] on ``acquisition`` (a batch on one grid).

        The push is the acquisition's: ``push_sigma_z`` in m, or ``None`` for an infinitely long
        push; with ``push_sigma_z_known=False`` the axial length is treated as unknown and the
        estimate is marginal over the lengths of the training protocol. The features use the
        prior's own fixed processing whatever the fit uses. An acquisition outside the training
        domain gives ``valid = False`` with the reasons (and a warning unless ``warn=False``).
        ``tracked=True`` marks velocity from a tracker (:func:`tpm_torch.tracking.track`): the std
        then uses the checkpoint's calibration on tracked data (see :meth:`predict_features`).
        """
        acq = acquisition
        v = torch.as_tensor(np.asarray(v) if not isinstance(v, Tensor) else v, dtype=torch.float32)
        v = v.reshape(-1, acq.nx, acq.nt)
        feats = prior_features(v, acq, self.grid)
        desc = torch.as_tensor(descriptors(acq, push_sigma_z_known), dtype=torch.float64)[None].expand(v.shape[0], -1)
        out = self.predict_features(feats, desc, tracked=tracked)
        domain = self.protocol.check(acq, push_sigma_z_known)
        if domain:
            out.valid = torch.zeros_like(out.valid)
            out.reasons = [domain + r for r in out.reasons]
        if warn and not bool(out.valid.all()):
            first = next(r for r in out.reasons if r)
            warnings.warn(f"learned prior {self.model!r}: estimate not valid ({'; '.join(first)})", stacklevel=2)
        return out

    def tracking_mismatch(self, data) -> list[str]:
        """The tracking settings of ``data`` (``meta["tracking"]``) that differ from those the
        calibration on tracked data was made with (``calibration.tracked.tracking``), as text."""
        made = (self.config.get("calibration", {}).get("tracked") or {}).get("tracking") or {}
        used = (getattr(data, "meta", None) or {}).get("tracking") or {}
        return [f"{k} {used.get(k)!r} (calibrated with {v!r})" for k, v in made.items() if k in used and used[k] != v]

    def tracking_warning(self, data) -> str | None:
        """The warning for ``data`` tracked with other settings than this checkpoint's
        calibration on tracked data was made with; None where it was not."""
        odd = self.tracking_mismatch(data) if self.is_tracked(data) else []
        if not odd:
            return None
        return (
            f"learned prior {self.model!r}: tracked with other settings than its calibration on tracked data "
            f"({'; '.join(odd)}): its std may not hold"
        )

    def is_tracked(self, data) -> bool:
        """Whether ``data`` (SWEData) is a tracker's output and this checkpoint is calibrated on such data."""
        meta = getattr(data, "meta", None) or {}
        return isinstance(meta.get("tracking"), dict) and self.tracked_calibration is not None

    def predict_data(
        self, datasets, push: Mapping[str, Any] | Sequence[Mapping[str, Any]], push_sigma_z_known: bool = True
    ) -> PriorEstimate:
        """Estimates for a list of SWEData with the push ``push`` (push_duration, push_sigma,
        push_sigma_z, density, SI; or a list, one per dataset): one :class:`PriorEstimate` for all
        of them, in order. A dataset whose ``meta`` holds ``"tracking"`` (a tracker's output) gets
        the calibration on tracked data where the checkpoint has one."""
        # one batch per acquisition (a pipeline's datasets mostly share one grid), of at most
        # _PREDICT_BATCH acquisitions (bounds the memory of the spectra)
        groups: dict[Any, tuple[Acquisition, list[int]]] = {}
        for i, d in enumerate(datasets):
            acq = d.acquisition(**(push if isinstance(push, Mapping) else push[i]))
            tracked = self.is_tracked(d)
            groups.setdefault((acq.key(), tracked), (acq, tracked, []))[2].append(i)
        parts, order = [], []
        for acq, tracked, members in groups.values():
            for lo in range(0, len(members), _PREDICT_BATCH):
                idx = members[lo : lo + _PREDICT_BATCH]
                v = np.stack([np.asarray(datasets[i].v) for i in idx])
                parts.append(self.predict(v, acq, push_sigma_z_known=push_sigma_z_known, warn=False, tracked=tracked))
                order += idx
        back = torch.argsort(torch.tensor(order))

        def cat(ts: list[Tensor]) -> Tensor:
            return torch.cat(ts)[back]

        reasons = [r for p in parts for r in p.reasons]
        out = PriorEstimate(
            params={n: cat([p.params[n] for p in parts]) for n in self.names},
            std={n: cat([p.std[n] for p in parts]) for n in self.names},
            interval={n: tuple(cat([p.interval[n][j] for p in parts]) for j in (0, 1)) for n in self.names},
            valid=cat([p.valid for p in parts]),
            reasons=[reasons[int(j)] for j in back],
            u_mean=cat([p.u_mean for p in parts]),
            u_sigma=cat([p.u_sigma for p in parts]),
        )
        odd = next((w for d in datasets if (w := self.tracking_warning(d))), None)
        if odd:
            warnings.warn(odd, stacklevel=2)
        bad = [r for r in out.reasons if r]
        if bad:
            warnings.warn(
                f"learned prior {self.model!r}: {len(bad)} of {len(out.reasons)} estimates not valid "
                f"({'; '.join(bad[0])}); those fits start from the grid",
                stacklevel=2,
            )
        return out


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


def _regular(path: Path) -> bool:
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
