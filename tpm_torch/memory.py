"""Process memory settings for batched work: keep freed memory for reuse instead of returning it.

A batch of simulations or fits allocates and frees tensors of a few MB many times per second.
With glibc's default settings the memory freed at the end of a batch is returned to the operating
system (large blocks unmapped, the heap top trimmed), so the next batch pays a page fault per
4 KiB page on its first write: the twin peaks of 256 Kelvin-Voigt samples on the paper grid took
6400-9500 faults and 22-29 ms of kernel time per call on a 2-core machine, 300-470 faults and
1-2 ms with :func:`retain_freed_memory`, which tells glibc's allocator to serve such blocks from
its heap and keep freed memory there. The price is that the process's resident memory stays near
its peak until it exits.

The ``tpm`` command and the workers of ``tpm generate`` call it at start (environment variable
``TPM_TORCH_RETAIN_MEMORY=0`` to leave the allocator as it is); a library user calls it once.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

__all__ = ["retain_freed_memory", "RETAIN_ENV"]

#: set to "0" to keep glibc's default allocator settings in the ``tpm`` command and its workers
RETAIN_ENV = "TPM_TORCH_RETAIN_MEMORY"

# mallopt parameters (glibc's malloc.h)
_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3
_MMAP_THRESHOLD = 256 << 20  # blocks below 256 MiB come from the heap
_TRIM_THRESHOLD = 512 << 20  # up to 512 MiB of free heap top is kept
_TOP_PAD = 64 << 20  # the heap grows by 64 MiB at a time

_APPLIED = False


def retain_freed_memory() -> bool:
    """Keep freed memory in the process for reuse (glibc only; see the module docstring).

    Returns True when the settings are in effect (now or from an earlier call), False where the
    C library is not glibc (macOS, Windows, musl) and nothing was changed.
    """
    global _APPLIED
    if _APPLIED:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
        _ = libc.gnu_get_libc_version  # glibc only (musl's mallopt is a stub that changes nothing)
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = all(
        mallopt(param, value) == 1
        for param, value in (
            (_M_MMAP_THRESHOLD, _MMAP_THRESHOLD),
            (_M_TRIM_THRESHOLD, _TRIM_THRESHOLD),
            (_M_TOP_PAD, _TOP_PAD),
        )
    )
    _APPLIED = ok
    return ok


def retain_unless_disabled() -> bool:
    """:func:`retain_freed_memory` unless ``TPM_TORCH_RETAIN_MEMORY=0`` (the command line's choice)."""
    if os.environ.get(RETAIN_ENV, "1").strip() == "0":
        return False
    return retain_freed_memory()
