"""retain_freed_memory: glibc keeps freed blocks for reuse, so repeated allocations stop faulting."""

from __future__ import annotations

import ctypes.util
import json
import subprocess
import sys

import pytest

from tpm_torch.memory import RETAIN_ENV, retain_unless_disabled

GLIBC = sys.platform.startswith("linux") and "libc.so" in (ctypes.util.find_library("c") or "libc.so.6")

_FAULTS = """
import json, resource, sys, torch
from tpm_torch import retain_freed_memory
applied = retain_freed_memory() if sys.argv[1] == "retain" else False
torch.set_num_threads(1)
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
def batch():  # six 8 MB blocks alive at once, written, then all freed (as in one forward batch)
    blocks = [torch.ones(2_000_000) for _ in range(6)]
    return sum(float(b.sum()) for b in blocks)
for _ in range(3):  # warm-up: the heap grows once
    batch()
f0 = faults()
for _ in range(10):
    batch()
print(json.dumps({"applied": applied, "faults": faults() - f0}))
"""


def _faults(mode: str) -> dict:
    """Minor page faults of ten batches in a fresh process (``mode`` "retain" or "default")."""
    out = subprocess.run([sys.executable, "-c", _FAULTS, mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(not GLIBC, reason="glibc's allocator only")
def test_retained_memory_stops_the_page_faults_of_repeated_large_allocations():
    retained = _faults("retain")
    assert retained["applied"] is True
    # ten batches of six 8 MB blocks: with glibc's defaults the freed heap top is usually trimmed
    # after every batch (6 x 2048 fresh pages each, 116870 faults here; the layout of the address
    # space sometimes spares it); retained, the pages of the first batches are reused
    assert retained["faults"] < 6 * 2048 / 2


def test_the_command_line_switch(monkeypatch):
    monkeypatch.setenv(RETAIN_ENV, "0")
    assert retain_unless_disabled() is False
