"""The machine line every benchmark prints first, measured at run time (never written by hand)."""

from __future__ import annotations

import datetime
import os
import platform

import torch


def cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_line(device: str = "cpu") -> str:
    """CPU model, cores, torch threads, torch version, the device, the load at start and the date."""
    dev = "CPU"
    if str(device).startswith("cuda") and torch.cuda.is_available():
        dev = f"CUDA {torch.cuda.get_device_name(0)}"
    try:
        load = f", 1-minute load average {os.getloadavg()[0]:.1f} at start"
    except OSError:
        load = ""
    return (
        f"Machine: {cpu_model()}, {os.cpu_count()} cores, {torch.get_num_threads()} torch threads, "
        f"torch {torch.__version__}, Python {platform.python_version()}, device {dev}{load}; "
        f"run {datetime.date.today().isoformat()}."
    )


def allocator_line(retained: bool) -> str:
    """Which allocator settings a benchmark ran with (see ``tpm_torch.retain_freed_memory``)."""
    how = "freed memory retained for reuse (tpm_torch.retain_freed_memory)" if retained else "glibc defaults"
    return f"Allocator: {how}"


def compare(a: float, b: float, lower: str = "lower", higher: str = "higher", same: str = "equal", rel=1e-3) -> str:
    """The word for how a stands to b (``same`` within ``rel``): sentences computed from their numbers."""
    if abs(a - b) <= rel * max(abs(a), abs(b)):
        return same
    return lower if a < b else higher
