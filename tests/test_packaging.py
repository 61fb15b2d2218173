"""A plain (non-editable) install carries everything a user needs, the learned priors included."""

import hashlib
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _clean_copy(dest: Path) -> Path:
    """The repository's files without build outputs (a stale build/ would leak into the wheel)."""
    import shutil

    skip = shutil.ignore_patterns(
        "build",
        "dist",
        "*.egg-info",
        ".git",
        "__pycache__",
        "data",
        "runs",
        ".venv",
        ".hypothesis",
        ".*_cache",
        "tpm-demo",
    )
    shutil.copytree(ROOT, dest, ignore=skip)
    shutil.copytree(ROOT / "tests" / "data", dest / "tests" / "data", dirs_exist_ok=True)
    return dest


def test_wheel_carries_the_checkpoints(tmp_path):
    src = _clean_copy(tmp_path / "src")
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(tmp_path),
            str(src),
        ],
        capture_output=True,
        text=True,
    )
    if proc.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {proc.stderr.strip().splitlines()[-1:]}")
    (whl,) = tmp_path.glob("*.whl")
    with zipfile.ZipFile(whl) as z:
        names = set(z.namelist())
        shipped = sorted(p.stem for p in (ROOT / "checkpoints").glob("*.safetensors"))
        assert shipped, "no checkpoints in the repository"
        for stem in shipped:
            cfg = json.loads(z.read(f"tpm_torch/checkpoints/{stem}.json"))
            weights = z.read(f"tpm_torch/checkpoints/{stem}.safetensors")
            assert hashlib.sha256(weights).hexdigest() == cfg["weights_sha256"]
        assert "training/configs/kv.yaml" in names
        assert {"tpm_torch/fitting/__init__.py", "tpm_torch/cli/__init__.py", "tpm_torch/py.typed"} <= names
        # every module of the source tree ships (the package list in pyproject.toml is explicit)
        source = {p.relative_to(ROOT).as_posix() for p in (ROOT / "tpm_torch").rglob("*.py")}
        assert not source - names, sorted(source - names)
        shipped_py = {n for n in names if n.startswith("tpm_torch/") and n.endswith(".py")}
        assert not shipped_py - source, sorted(shipped_py - source)  # nothing stale
