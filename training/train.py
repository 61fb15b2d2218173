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
from tpm_torch.protocol import hide_push_sigma_z

from .data import TwinPeakDataModule
from .module import PriorModule, median_relative_errors

DEFAULTS = {
    "model": "kv",
    "dataset": {
        "root": "data/kv",
        "n": 200000,
        "seed": 0,
        "shard_size": 8192,
        "group_size": 128,
        "workers": None,
        "device": "cpu",
    },
    "data": {"batch_size": 512, "val_fraction": 0.05, "test_fraction": 0.05, "split_seed": 0},
    "network": {"hidden": [384, 384, 192]},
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
        p_unknown_push=float(cfg["network"].get("p_unknown_push", 0.3)),
        max_epochs=cfg["trainer"]["max_epochs"],
        **cfg["optim"],
    )
    # the normalisation sees the inputs as training does: a share with the push length hidden
    # (a constant "known" column would otherwise be scaled by its floor and blow up when hidden)
    hide = torch.rand(desc.shape[0], generator=torch.Generator().manual_seed(1)) < module.hparams.p_unknown_push
    module.net.set_normalisation(module.net.inputs(feats, hide_push_sigma_z(desc, hide)))
    tcfg = cfg["trainer"]
    run_dir = Path(tcfg["default_root_dir"]) / model
    ckpt = ModelCheckpoint(dirpath=run_dir / "ckpt", monitor="val_nll", save_last=True, save_top_k=1)
    trainer = L.Trainer(
        max_epochs=tcfg["max_epochs"],
        accelerator=tcfg["accelerator"],
        devices=tcfg["devices"],
        num_nodes=tcfg.get("num_nodes", 1),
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
    net = module.net.eval().cpu()
    # calibration on the validation split: one scale per parameter on the predicted sigma, so that
    # one sigma covers 68.3 % of the box-space errors (the push length told, as at inference)
    fv, dv, tv, _ = dm.splits["val"].tensors
    with torch.no_grad():
        sigma_scale = calibration_scales(*net(fv, dv), tv)
        sigma_scale_unknown = calibration_scales(*net(fv, hide_push_sigma_z(dv)), tv)
    # held-out synthetic test split, the push length told and hidden
    f, d, t_test, phys = dm.splits["test"].tensors
    metrics_by = {}
    for label, dd, scale in (("", d, sigma_scale), ("_unknown_push", hide_push_sigma_z(d), sigma_scale_unknown)):
        with torch.no_grad():
            mean, logvar = net(f, dd)
        z = ((t_test - mean) / (torch.exp(0.5 * logvar) * torch.tensor(scale))).abs()
        metrics_by[f"test_median_rel_error{label}"] = median_relative_errors(mean, phys, dm.names, dm.prior, 0.5)
        metrics_by[f"test_p90_rel_error{label}"] = median_relative_errors(mean, phys, dm.names, dm.prior, 0.9)
        metrics_by[f"test_coverage_1_2_3_sigma{label}"] = {
            n: [float((z[:, i] <= k).double().mean()) for k in (1, 2, 3)] for i, n in enumerate(dm.names)
        }
    med, p90 = metrics_by["test_median_rel_error"], metrics_by["test_p90_rel_error"]
    train_time = time.perf_counter() - t_start - (gen_time or 0.0)
    val_nll = trainer.callback_metrics.get("val_nll")
    config = {
        "model": model,
        "parameter_names": list(dm.names),
        "prior": {k: list(v) for k, v in dm.prior.items()},
        "protocol": dm.manifest["protocol"],
        "feature_grid": dm.manifest["feature_grid"],
        "descriptors": dm.manifest["descriptors"],
        "calibration": {
            "method": (
                "Gaussian NLL in the box space; sigma scaled per parameter so that on the validation split "
                "one sigma covers >= 68.3 % and three sigmas >= 98.5 %"
            ),
            "sigma_scale": sigma_scale,
            "sigma_scale_unknown_push": sigma_scale_unknown,
        },
        "dataset": {
            "root": str(root),
            "n": dm.manifest["n"],
            "seed": dm.manifest["seed"],
            "generation_time_s": dm.manifest.get("generation_time_s"),
        },
        "metrics": {
            **metrics_by,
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


def calibration_scales(mean: torch.Tensor, logvar: torch.Tensor, target: torch.Tensor) -> list[float]:
    """Per parameter, the factor on the predicted sigma that makes one sigma cover at least 68.3 %
    and three sigmas at least 98.5 % of the given split (the errors have heavier tails than a
    Gaussian, so the second condition can set the scale)."""
    z = ((target - mean) / torch.exp(0.5 * logvar)).abs().double()
    return [
        max(float(torch.quantile(z[:, i], 0.6827)), float(torch.quantile(z[:, i], 0.985)) / 3.0)
        for i in range(z.shape[1])
    ]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--config", help="YAML config (see training/configs/)")
    ap.add_argument("--fast-dev-run", action="store_true", help="one batch of train and val, no export")
    args = ap.parse_args(argv)
    run(load_config(args.config), fast_dev_run=args.fast_dev_run)


if __name__ == "__main__":
    main()
