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

The network lives in :mod:`tpm_torch.network`, the checkpoint files (``<model>.safetensors`` and
``<model>.json``: architecture, parameter box, training protocol = the validity domain, feature grid,
calibration, dataset, metrics, format version, SHA-256 of the weights) in
:mod:`tpm_torch.checkpoint`; both are re-exported here.
"""

from __future__ import annotations

import math
import os
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .acquisition import Acquisition
from .checkpoint import (
    CHECKPOINT_FORMAT,
    TRACKED_COVARIATES,
    checkpoint_dirs,
    load_checkpoint_net,
    read_checkpoint_config,
    regular_file,
    save_checkpoint,
)
from .network import LOGVAR_MIN, PriorEnsemble, PriorNet, build_net, from_box, to_box
from .protocol import (
    DESCRIPTOR_NAMES,
    FeatureGrid,
    Protocol,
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
    "read_checkpoint_config",
    "load_checkpoint_net",
    "CHECKPOINT_FORMAT",
    "TRACKED_COVARIATES",
    "LOGVAR_MIN",
]

#: an estimate whose box logit is beyond this (within 1 % of an end of the box) is at its edge
_EDGE_LOGIT = math.log(99.0)
#: acquisitions per prediction batch in :meth:`LearnedPrior.predict_data`
_PREDICT_BATCH = 2048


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
            if regular_file(d / f"{model}.safetensors") and regular_file(d / f"{model}.json"):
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
        if not (regular_file(stem.with_suffix(".json")) and regular_file(stem.with_suffix(".safetensors"))):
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
