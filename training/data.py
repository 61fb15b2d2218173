"""DataModule over a generated twin-peak dataset directory."""

from __future__ import annotations

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, TensorDataset

from tpm_torch.datasets import TwinPeakDataset
from tpm_torch.prior import to_box


class TwinPeakDataModule(L.LightningDataModule):
    """Loads a dataset into memory and splits it reproducibly into train / val / test.

    The split is by acquisition group, so held-out samples never share an acquisition with
    training samples.

    Parameters
    ----------
    root : str
        Dataset directory (``manifest.json`` + shards).
    batch_size : int
    val_fraction, test_fraction : float
        Held-out fractions (by a seeded permutation).
    split_seed : int
    num_workers : int
        DataLoader workers (0 = in process; the in-memory tensors need none).
    """

    def __init__(
        self,
        root: str,
        batch_size: int = 512,
        val_fraction: float = 0.05,
        test_fraction: float = 0.05,
        split_seed: int = 0,
        num_workers: int = 0,
    ) -> None:
        super().__init__()
        self.save_hyperparameters()
        self.root = root
        self._ready = False

    def setup(self, stage: str | None = None) -> None:
        if self._ready:
            return
        ds = TwinPeakDataset(self.root)
        self.manifest = ds.manifest
        arr = ds.arrays()
        names = self.manifest["parameter_names"]
        prior = {k: tuple(v) for k, v in self.manifest["prior"].items()}
        params = {n: torch.as_tensor(arr["params"][:, i]) for i, n in enumerate(names)}
        target = to_box(params, prior, names).float()
        feats = torch.as_tensor(arr["features"]).float()
        desc = torch.as_tensor(arr["descriptors"]).float()
        phys = torch.as_tensor(arr["params"])
        groups = np.asarray(arr["group"])
        uniq = np.unique(groups)
        order = np.random.default_rng(self.hparams.split_seed).permutation(uniq.size)
        n_val = max(1, int(round(self.hparams.val_fraction * uniq.size)))
        n_test = max(1, int(round(self.hparams.test_fraction * uniq.size)))
        which = np.empty(uniq.size, dtype=np.int64)
        which[order[:n_val]], which[order[n_val : n_val + n_test]], which[order[n_val + n_test :]] = 1, 2, 0
        split_of = which[np.searchsorted(uniq, groups)]
        parts = {
            "val": np.nonzero(split_of == 1)[0],
            "test": np.nonzero(split_of == 2)[0],
            "train": np.nonzero(split_of == 0)[0],
        }
        self.splits = {k: TensorDataset(feats[i], desc[i], target[i], phys[i]) for k, i in parts.items()}
        self.names, self.prior = names, prior
        self._ready = True

    def train_inputs(self) -> tuple[torch.Tensor, torch.Tensor]:
        ds = self.splits["train"]
        return ds.tensors[0], ds.tensors[1]

    def _loader(self, split: str, shuffle: bool) -> DataLoader:
        return DataLoader(
            self.splits[split],
            batch_size=self.hparams.batch_size,
            shuffle=shuffle,
            num_workers=self.hparams.num_workers,
            drop_last=shuffle and len(self.splits[split]) > self.hparams.batch_size,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader("train", True)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", False)

    def test_dataloader(self) -> DataLoader:
        return self._loader("test", False)
