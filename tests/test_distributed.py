"""Beyond one process on existing engines: torchrun for generation, Lightning DDP for training
(2 CPU processes, gloo)."""

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def _hashes(root: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.glob("shard_*.h5"))}


@pytest.mark.slow
def test_torchrun_generation_equals_one_process(tmp_path):
    args = ["generate", "--model", "kv", "--samples", "640", "--shard-size", "128", "--group-size", "64",
            "--seed", "9", "--workers", "1", "--no-progress"]  # fmt: skip
    one, two = tmp_path / "one", tmp_path / "two"
    subprocess.run([sys.executable, "-m", "tpm_torch", *args, "--out", str(one)], check=True, capture_output=True)
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            "--nproc-per-node",
            "2",
            "-m",
            "tpm_torch",
            *args,
            "--out",
            str(two),
        ],  # fmt: skip
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    assert run.stdout.count("wrote 640 samples") == 1  # rank 0 reports
    assert _hashes(one) == _hashes(two) and len(_hashes(two)) == 5
    m1, m2 = (json.loads((d / "manifest.json").read_text()) for d in (one, two))
    m1.pop("generation_time_s")
    m2.pop("generation_time_s")
    assert m1 == m2


@pytest.mark.slow
def test_lightning_ddp_on_two_cpu_processes_matches_one(tmp_path):
    """Same global batch (2 x 128 vs 1 x 256): the validation loss agrees within 0.05 nats."""
    pytest.importorskip("lightning")
    base = {
        "model": "kv",
        "dataset": {
            "root": str(tmp_path / "data"),
            "n": 16384,
            "seed": 5,
            "shard_size": 1024,
            "group_size": 32,
            "workers": 2,
        },  # fmt: skip
        "data": {"batch_size": 256, "val_fraction": 0.1, "test_fraction": 0.05, "split_seed": 0},
        # no hidden push lengths: their mask is drawn per process, so the two runs would see other inputs
        "network": {"hidden": [64, 64], "p_unknown_push": 0.0},
        "optim": {"lr": 0.003, "weight_decay": 0.0001},
        "trainer": {
            "max_epochs": 4,
            "accelerator": "cpu",
            "devices": 1,
            "strategy": "auto",
            "patience": 10,
            "seed": 0,
            "default_root_dir": str(tmp_path / "runs1"),
        },  # fmt: skip
        "export": {"path": str(tmp_path / "out1")},
    }
    ddp = json.loads(json.dumps(base))
    ddp["data"]["batch_size"] = 128
    ddp["trainer"].update(devices=2, strategy="ddp", default_root_dir=str(tmp_path / "runs2"))
    ddp["export"]["path"] = str(tmp_path / "out2")
    metrics = []
    for cfg, name in ((base, "one.json"), (ddp, "ddp.json")):
        path = tmp_path / name
        path.write_text(json.dumps(cfg))  # YAML is a superset of JSON
        run = subprocess.run(
            [sys.executable, "-m", "training.train", "--config", str(path)], cwd=ROOT, capture_output=True, text=True
        )
        assert run.returncode == 0, run.stderr[-2000:]
        metrics.append(json.loads((Path(cfg["export"]["path"]) / "kv.json").read_text())["metrics"])
    assert metrics[0]["world_size"] == 1 and metrics[1]["world_size"] == 2
    assert abs(metrics[0]["val_nll"] - metrics[1]["val_nll"]) < 0.05, metrics
