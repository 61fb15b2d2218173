"""Reading a generated twin-peak dataset directory (:func:`tpm_torch.datasets.generate_dataset`):
its manifest and HDF5 shards, as a ``torch.utils.data.Dataset``."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["TwinPeakDataset", "SCHEMA_VERSION"]

#: Version of the dataset layout (manifest fields and shard datasets) this release reads and writes.
SCHEMA_VERSION = 2


class TwinPeakDataset(torch.utils.data.Dataset):
    """Samples of a generated dataset directory.

    Each item is a dict with ``features`` [F] (float32), ``descriptors`` [10] (SI,
    :data:`tpm_torch.protocol.DESCRIPTOR_NAMES`), ``params`` [P] (SI)
    and ``noise`` [2] (eq. 24 levels; [4] with the tracker's level and cutoff). HDF5 files are
    opened lazily in each process, so the dataset is safe with DataLoader workers.
    """

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(root)
        mpath = self.root / "manifest.json"
        try:
            self.manifest = json.loads(mpath.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ValueError(f"{self.root}: no readable manifest.json ({exc})") from exc
        if self.manifest.get("schema") != SCHEMA_VERSION:
            raise ValueError(f"{self.root}: dataset schema {self.manifest.get('schema')} != {SCHEMA_VERSION}")
        shards = self.manifest.get("shards") or []
        if not shards or any(s is None for s in shards):
            raise ValueError(f"{self.root}: dataset is incomplete; run the same generate command again to resume")
        self.files = [self.root / s["file"] for s in shards]
        self.counts = np.array([s["n"] for s in shards])
        self.offsets = np.concatenate([[0], np.cumsum(self.counts)])
        self._handles: dict[int, Any] = {}
        self._pid = None

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def _file(self, i: int):
        import h5py

        if self._pid != os.getpid():
            self._handles, self._pid = {}, os.getpid()
        if i not in self._handles:
            self._handles[i] = h5py.File(self.files[i], "r")
        return self._handles[i]

    def __getitem__(self, idx: int) -> dict[str, torch.Tensor]:
        if idx < 0:
            idx += len(self)
        if not 0 <= idx < len(self):
            raise IndexError(idx)
        s = int(np.searchsorted(self.offsets, idx, side="right") - 1)
        j = idx - int(self.offsets[s])
        f = self._file(s)
        return {
            "features": torch.as_tensor(f["features"][j]),
            "descriptors": torch.as_tensor(f["descriptors"][j]),
            "params": torch.as_tensor(f["params"][j]),
            "noise": torch.as_tensor(f["noise"][j]),
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """Every sample in memory: features, descriptors, params, noise, group (numpy)."""
        import h5py

        keys = {
            "features": "features",
            "descriptors": "descriptors",
            "params": "params",
            "noise": "noise",
            "group": "group",
        }
        parts: dict[str, list] = {k: [] for k in keys}
        for path in self.files:
            with h5py.File(path, "r") as f:
                for k, d in keys.items():
                    parts[k].append(np.asarray(f[d]))
        return {k: np.concatenate(v) for k, v in parts.items()}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_handles"], state["_pid"] = {}, None
        return state
