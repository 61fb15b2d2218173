"""Argument types shared by the command-line modules."""

from __future__ import annotations

import argparse
import math


def finite_float(text: str) -> float:
    """A finite number, or an argparse error that names what came."""
    try:
        v = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from exc
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v
