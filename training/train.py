"""Train a learned prior and export it to checkpoints/: ``python -m training.train --config FILE``.

The config (YAML) names the model, the dataset directory and how to generate it (generation runs
first, resumably, when the directory is not complete), the network, the optimiser and the trainer
(accelerator, devices, strategy: Lightning's own, e.g. ``ddp`` for several GPUs or nodes).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import lightning as L
import torch
import yaml
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint

import tpm_torch
from tpm_torch.datasets import TwinPeakDataset, generate_dataset
from tpm_torch.prior import save_checkpoint

from .data import TwinPeakDataModule
from .module import PriorModule, median_relative_errors

DEFAULTS = {
    "model": "kv",
    "dataset": {
        "root": "data/kv",
        "n": 200000,
        "seed": 0,
        "shard_size": 8192,
        "group_size": 64,
        "workers": None,
        "device": "cpu",
    },
    "data": {"batch_size": 512, "val_fraction": 0.05, "test_fraction": 0.05, "split_seed": 0},
    "network": {"hidden": [256, 256, 128]},
    "optim": {"lr": 2e-3, "weight_decay": 1e-4},
    "trainer": {
        "max_epochs": 40,
        "accelerator": "auto",
        "devices": 1,
        "strategy": "auto",
        "patience": 6,
        "seed": 0,
        "default_root_dir": "runs",
    },
    "export": {"path": "checkpoints"},
}


def load_config(path: str | None) -> dict:
    cfg = json.loads(json.dumps(DEFAULTS))
    if path:
        try:
            user = yaml.safe_load(Path(path).read_text()) or {}
        except (OSError, yaml.YAMLError) as exc:
            raise SystemExit(f"error: cannot read config {path}: {exc}") from exc
        for k, v in user.items():
            if isinstance(v, dict) and isinstance(cfg.get(k), dict):
                cfg[k].update(v)
            else:
                cfg[k] = v
    return cfg


def _dataset_complete(root: Path, n: int) -> bool:
    """Whether ``root`` already holds exactly the n samples the config asks for."""
    try:
        return TwinPeakDataset(root).manifest["n"] == int(n)
    except ValueError:
        return False


def run(cfg: dict, fast_dev_run: bool = False) -> dict:
    t_start = time.perf_counter()
    model = cfg["model"]
    ds_cfg = dict(cfg["dataset"])
    root = Path(ds_cfg.pop("root"))
    gen_time = None
    if not _dataset_complete(root, ds_cfg["n"]):
        t0 = time.perf_counter()
        generate_dataset(root, model=model, **ds_cfg, progress=not fast_dev_run)
        gen_time = time.perf_counter() - t0
    L.seed_everything(cfg["trainer"]["seed"], workers=True)
    dm = TwinPeakDataModule(str(root), **cfg["data"])
    dm.setup()
    feats, desc = dm.train_inputs()
    module = PriorModule(
        n_features=feats.shape[1],
        n_params=len(dm.names),
        names=list(dm.names),
        prior={k: list(v) for k, v in dm.prior.items()},
        hidden=list(cfg["network"]["hidden"]),
        max_epochs=cfg["trainer"]["max_epochs"],
        **cfg["optim"],
    )
    module.net.set_normalisation(module.net.inputs(feats, desc))
    tcfg = cfg["trainer"]
    run_dir = Path(tcfg["default_root_dir"]) / model
    ckpt = ModelCheckpoint(dirpath=run_dir / "ckpt", monitor="val_nll", save_last=True, save_top_k=1)
    trainer = L.Trainer(
        max_epochs=tcfg["max_epochs"],
        accelerator=tcfg["accelerator"],
        devices=tcfg["devices"],
        strategy=tcfg["strategy"],
        callbacks=[ckpt, EarlyStopping(monitor="val_nll", patience=tcfg["patience"])],
        default_root_dir=str(run_dir),
        fast_dev_run=fast_dev_run,
        enable_progress_bar=not fast_dev_run,
        logger=not fast_dev_run,
        deterministic=True,
    )
    trainer.fit(module, datamodule=dm)
    if not fast_dev_run and ckpt.best_model_path:
        best = PriorModule.load_from_checkpoint(ckpt.best_model_path, weights_only=False)
        module.net.load_state_dict(best.net.state_dict())
    # held-out synthetic test split
    net = module.net.eval().cpu()
    f, d, _, phys = dm.splits["test"].tensors
    with torch.no_grad():
        mean, _ = net(f, d)
    med = median_relative_errors(mean, phys, dm.names, dm.prior, 0.5)
    p90 = median_relative_errors(mean, phys, dm.names, dm.prior, 0.9)
    train_time = time.perf_counter() - t_start - (gen_time or 0.0)
    val_nll = trainer.callback_metrics.get("val_nll")
    config = {
        "model": model,
        "parameter_names": list(dm.names),
        "prior": {k: list(v) for k, v in dm.prior.items()},
        "protocol": dm.manifest["protocol"],
        "feature_grid": dm.manifest["feature_grid"],
        "descriptors": dm.manifest["descriptors"],
        "dataset": {
            "root": str(root),
            "n": dm.manifest["n"],
            "seed": dm.manifest["seed"],
            "generation_time_s": dm.manifest.get("generation_time_s"),
        },
        "metrics": {
            "test_median_rel_error": med,
            "test_p90_rel_error": p90,
            "n_test": int(f.shape[0]),
            "val_nll": None if val_nll is None else float(val_nll),
            "world_size": int(trainer.world_size),
            "epochs": int(trainer.current_epoch),
            "train_time_s": round(train_time, 1),
        },
        "version": tpm_torch.__version__,
        "torch": torch.__version__,
    }
    if not fast_dev_run and trainer.is_global_zero:
        out = Path(cfg["export"]["path"]) / model
        save_checkpoint(net, config, out)
        print(f"exported {out}.safetensors and {out}.json; test median relative error {med}, p90 {p90}")
    return config


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", help="YAML config (see training/configs/)")
    ap.add_argument("--fast-dev-run", action="store_true", help="one batch of train and val, no export")
    args = ap.parse_args(argv)
    run(load_config(args.config), fast_dev_run=args.fast_dev_run)


if __name__ == "__main__":
    main()
