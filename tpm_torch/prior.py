"""Learned prior: a small network mapping twin peaks to an initial parameter estimate."""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["LearnedPrior", "checkpoint_dirs"]


def checkpoint_dirs() -> list[Path]:
    """Where checkpoints are looked up: $TPM_CHECKPOINTS, then the repository's checkpoints/."""
    dirs = []
    env = os.environ.get("TPM_CHECKPOINTS")
    if env:
        dirs.append(Path(env))
    dirs.append(Path(__file__).resolve().parent.parent / "checkpoints")
    return dirs


class LearnedPrior:
    """Loads a shipped prior network (safetensors weights + JSON config)."""

    @staticmethod
    def find(model: str) -> Path | None:
        for d in checkpoint_dirs():
            if (d / f"{model}.safetensors").is_file() and (d / f"{model}.json").is_file():
                return d / model
        return None

    @classmethod
    def available(cls, model: str) -> bool:
        return cls.find(model) is not None
