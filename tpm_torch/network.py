"""The prior's network: a plain ``nn.Module`` (:class:`PriorNet`, or an ensemble of them) from
twin-peak features and acquisition descriptors to a Gaussian in the unconstrained prior box."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from torch import Tensor, nn

from .protocol import N_DESCRIPTOR_INPUTS, descriptor_inputs

__all__ = ["PriorNet", "PriorEnsemble", "build_net", "to_box", "from_box", "LOGVAR_MIN"]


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
