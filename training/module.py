"""LightningModule wrapping the plain PriorNet (Gaussian negative log-likelihood)."""

from __future__ import annotations

import lightning as L
import torch

from tpm_torch.prior import LOGVAR_MIN, PriorNet, from_box
from tpm_torch.protocol import hide_push_sigma_z


class PriorModule(L.LightningModule):
    """Trains :class:`tpm_torch.prior.PriorNet`; hyper-parameters are primitives only.

    A share ``p_unknown_push`` of the training samples hide their axial push length, so the network
    also learns the estimate marginal over the protocol's lengths. Validation logs ``val_nll`` (told
    and hidden weighted as in training), ``val_nll_told``, ``val_nll_unknown`` and the per-parameter
    median relative error (physical units) as ``val_med_rel_<name>``.
    """

    def __init__(
        self,
        n_features: int,
        n_params: int,
        names: list[str],
        prior: dict,
        hidden: list[int] = (384, 384, 192),
        lr: float = 2e-3,
        weight_decay: float = 1e-4,
        max_epochs: int = 30,
        p_unknown_push: float = 0.3,
        logvar_min: float = LOGVAR_MIN,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.net = PriorNet(n_features, n_params, hidden, logvar_min)
        self.prior = {k: tuple(v) for k, v in prior.items()}
        self._val: list[tuple[torch.Tensor, torch.Tensor]] = []

    def forward(self, features, descriptors):
        return self.net(features, descriptors)

    @staticmethod
    def nll(mean, logvar, target):
        return (0.5 * (logvar + (target - mean) ** 2 * torch.exp(-logvar))).mean()

    def training_step(self, batch, batch_idx):
        feats, desc, target, _ = batch
        # a share of the samples do not tell their axial push length, so the network also learns
        # the estimate marginal over the push lengths of the protocol ("unknown")
        hide = torch.rand(desc.shape[0], device=desc.device) < self.hparams.p_unknown_push
        mean, logvar = self(feats, hide_push_sigma_z(desc, hide))
        loss = self.nll(mean, logvar, target)
        self.log("train_nll", loss, prog_bar=True, on_step=False, on_epoch=True)
        return loss

    def validation_step(self, batch, batch_idx):
        feats, desc, target, phys = batch
        mean, logvar = self(feats, desc)
        told = self.nll(mean, logvar, target)
        unknown = self.nll(*self(feats, hide_push_sigma_z(desc)), target)
        p = self.hparams.p_unknown_push
        # sync_dist: under DDP the logged value is the mean over ranks, as one process would see.
        # val_nll weighs the told and unknown push lengths as training does
        self.log("val_nll", (1 - p) * told + p * unknown, prog_bar=True, on_epoch=True, sync_dist=True)
        self.log("val_nll_told", told, on_epoch=True, sync_dist=True)
        self.log("val_nll_unknown", unknown, on_epoch=True, sync_dist=True)
        self._val.append((mean.detach().cpu(), phys.detach().cpu()))

    def on_validation_epoch_end(self):
        if not self._val:
            return
        mean = torch.cat([m for m, _ in self._val])
        phys = torch.cat([p for _, p in self._val])
        self._val.clear()
        for name, err in median_relative_errors(mean, phys, self.hparams.names, self.prior).items():
            self.log(f"val_med_rel_{name}", err)

    def configure_optimizers(self):
        opt = torch.optim.AdamW(self.parameters(), lr=self.hparams.lr, weight_decay=self.hparams.weight_decay)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, self.hparams.max_epochs))
        return {"optimizer": opt, "lr_scheduler": sched}


def median_relative_errors(mean: torch.Tensor, phys: torch.Tensor, names, prior, q: float = 0.5) -> dict[str, float]:
    """Quantile ``q`` of |estimate / truth - 1| per parameter."""
    est = from_box(mean, prior, names)
    return {n: float(torch.quantile((est[n] / phys[:, i].double() - 1).abs(), q)) for i, n in enumerate(names)}
