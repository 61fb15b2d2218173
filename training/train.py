"""Train a learned prior and export it to checkpoints/: ``python -m training.train --config FILE``.

The config (YAML) names the model, the dataset directory and how to generate it (generation runs
first, resumably, when the directory is not complete), the network, the optimiser and the trainer
(accelerator, devices, strategy: Lightning's own, e.g. ``ddp`` for several GPUs or nodes).
With ``ensemble: {seeds: [0, 1, 2]}`` one network is trained per seed (each saved under
``runs/<model>/member<seed>/``; ``--reuse-members`` loads those instead of training them again)
and the checkpoint holds the ensemble, calibrated as one.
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
from tpm_torch.prior import LOGVAR_MIN, PriorEnsemble, load_checkpoint_net, read_checkpoint_config, save_checkpoint
from tpm_torch.protocol import FeatureGrid, hide_push_sigma_z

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


def run(cfg: dict, fast_dev_run: bool = False, reuse_members: bool = False) -> dict:
    t_start = time.perf_counter()
    model = cfg["model"]
    ds_cfg = dict(cfg["dataset"])
    root = Path(ds_cfg.pop("root"))
    if "feature_grid" in ds_cfg:
        ds_cfg["grid"] = FeatureGrid(**ds_cfg.pop("feature_grid"))
    gen_time = None
    if not _dataset_complete(root, ds_cfg["n"]):
        t0 = time.perf_counter()
        generate_dataset(root, model=model, **ds_cfg, progress=not fast_dev_run)
        gen_time = time.perf_counter() - t0
    dm = TwinPeakDataModule(str(root), **cfg["data"])
    dm.setup()
    tcfg = cfg["trainer"]
    run_dir = Path(tcfg["default_root_dir"]) / model
    seeds = [int(x) for x in (cfg.get("ensemble") or {}).get("seeds") or [tcfg["seed"]]]
    nets, member_epochs, trainer = [], [], None
    reused_seconds = 0.0  # members reused from an earlier run count with the time they took then
    for seed in seeds:
        t_member = time.perf_counter()
        member_dir = run_dir if len(seeds) == 1 else run_dir / f"member{seed}"
        reused = _load_member(member_dir, cfg, seed, dm.manifest) if reuse_members and not fast_dev_run else None
        if reused is not None:
            net, seconds, epochs = reused
            nets.append(net)
            member_epochs.append(epochs)
            reused_seconds += seconds
            continue
        net, trainer = train_member(cfg, dm, seed, member_dir, fast_dev_run)
        nets.append(net)
        seconds = round(time.perf_counter() - t_member, 1)
        member_epochs.append(int(trainer.current_epoch))
        if not fast_dev_run and trainer.is_global_zero:
            _save_member(member_dir, cfg, seed, net, seconds, member_epochs[-1], dm)
    net = nets[0] if len(nets) == 1 else PriorEnsemble.of(nets).eval()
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
    train_time = time.perf_counter() - t_start - (gen_time or 0.0) + reused_seconds
    # validation NLL of the exported network (before the calibration scales), told and hidden
    # push lengths weighted as in training
    p_hide = float(cfg["network"].get("p_unknown_push", 0.3))
    with torch.no_grad():
        val_told = PriorModule.nll(*net(fv, dv), tv)
        val_hidden = PriorModule.nll(*net(fv, hide_push_sigma_z(dv)), tv)
    val_nll = (1 - p_hide) * val_told + p_hide * val_hidden
    world_size = int(trainer.world_size) if trainer is not None else 1
    is_zero = trainer is None or trainer.is_global_zero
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
            "val_nll": float(val_nll),
            "world_size": world_size,
            "members": len(nets),
            "member_seeds": seeds,
            "epochs": member_epochs if len(nets) > 1 else member_epochs[0],
            "train_time_s": round(train_time, 1),
        },
        "version": tpm_torch.__version__,
        "torch": torch.__version__,
    }
    if not fast_dev_run and is_zero:
        out = Path(cfg["export"]["path"]) / model
        save_checkpoint(net, config, out)
        print(f"exported {out}.safetensors and {out}.json; test median relative error {med}, p90 {p90}")
    return config


def train_member(cfg: dict, dm: TwinPeakDataModule, seed: int, run_dir: Path, fast_dev_run: bool = False):
    """One network trained from ``seed`` (best validation checkpoint): (net in eval mode on the CPU, trainer)."""
    L.seed_everything(seed, workers=True)
    feats, desc = dm.train_inputs()
    module = PriorModule(
        n_features=feats.shape[1],
        n_params=len(dm.names),
        names=list(dm.names),
        prior={k: list(v) for k, v in dm.prior.items()},
        hidden=list(cfg["network"]["hidden"]),
        p_unknown_push=float(cfg["network"].get("p_unknown_push", 0.3)),
        logvar_min=float(cfg["network"].get("logvar_min", LOGVAR_MIN)),
        max_epochs=cfg["trainer"]["max_epochs"],
        **cfg["optim"],
    )
    # the normalisation sees the inputs as training does: a share with the push length hidden
    # (a constant "known" column would otherwise be scaled by its floor and blow up when hidden)
    hide = torch.rand(desc.shape[0], generator=torch.Generator().manual_seed(1)) < module.hparams.p_unknown_push
    module.net.set_normalisation(module.net.inputs(feats, hide_push_sigma_z(desc, hide)))
    tcfg = cfg["trainer"]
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
    return module.net.eval().cpu(), trainer


def _member_key(cfg: dict, seed: int, manifest: dict) -> dict:
    """What makes a trained member reusable: the same data (as its manifest records them: size,
    seed, grouping, protocol, feature grid), network, optimiser, epochs and seed."""
    keep = ("max_epochs", "patience", "accelerator", "devices", "strategy", "num_nodes")
    return {
        "model": cfg["model"],
        "dataset": {
            k: manifest.get(k)
            for k in ("schema", "model", "n", "seed", "shard_size", "group_size", "protocol", "feature_grid")
        },
        "data": cfg["data"],
        "network": cfg["network"],
        "optim": cfg["optim"],
        "trainer": {k: cfg["trainer"][k] for k in keep if k in cfg["trainer"]},
        "seed": int(seed),
    }


def _save_member(member_dir: Path, cfg: dict, seed: int, net, train_time_s: float, epochs: int, dm) -> None:
    """The member as a checkpoint (safetensors + JSON with its SHA-256) with the key that makes it reusable."""
    meta = {
        "model": cfg["model"],
        "parameter_names": list(dm.names),
        "prior": {k: list(v) for k, v in dm.prior.items()},
        "key": _member_key(cfg, seed, dm.manifest),
        "train_time_s": train_time_s,
        "epochs": epochs,
    }
    save_checkpoint(net, meta, member_dir / "net")


def _load_member(member_dir: Path, cfg: dict, seed: int, manifest: dict):
    """A member saved by an earlier run with the same key: (net, its training time, its epochs), else None."""
    stem = member_dir / "net"
    try:
        meta = read_checkpoint_config(stem)
    except ValueError:
        return None
    if meta.get("key") != json.loads(json.dumps(_member_key(cfg, seed, manifest))):
        return None
    net = load_checkpoint_net(stem, meta)  # SHA-256 and architecture checked
    print(f"reusing member seed {seed} from {member_dir}")
    return net.eval(), float(meta.get("train_time_s", 0.0)), int(meta.get("epochs", 0))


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
    ap.add_argument(
        "--reuse-members",
        action="store_true",
        help="ensemble members already trained under runs/ with the same data, network, optimiser and seed are "
        "loaded instead of trained again",
    )
    args = ap.parse_args(argv)
    run(load_config(args.config), fast_dev_run=args.fast_dev_run, reuse_members=args.reuse_members)


if __name__ == "__main__":
    main()
