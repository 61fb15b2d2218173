"""Warnings attributed to the caller's code, not to the line inside the package that raised them."""

from __future__ import annotations

import sys
import warnings
from functools import lru_cache
from pathlib import Path

import torch

# frames of this package, and of torch's decorators around its functions (no_grad), are skipped
_INSIDE = (str(Path(__file__).resolve().parent), str(Path(torch.__file__).resolve().parent))


@lru_cache(maxsize=512)
def _is_inside(filename: str) -> bool:
    # resolving a path costs system calls; a fit over many windows warns per window
    return str(Path(filename).resolve()).startswith(_INSIDE)


def warn_caller(message: str, category: type[Warning] = UserWarning) -> None:
    """``warnings.warn`` with the stack level of the first frame outside ``tpm_torch``."""
    level, frame = 2, sys._getframe(1)
    while frame is not None and _is_inside(frame.f_code.co_filename):
        frame = frame.f_back
        level += 1
    warnings.warn(message, category, stacklevel=level)
