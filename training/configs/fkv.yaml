# Learned prior for the fractional Kelvin-Voigt model: python -m training.train --config training/configs/fkv.yaml
model: fkv
dataset: {root: data/fkv, n: 300000, seed: 25, shard_size: 16384, group_size: 32}
data: {batch_size: 1024, val_fraction: 0.03, test_fraction: 0.03, split_seed: 0}
network: {hidden: [384, 384, 192], logvar_min: -16.0}
optim: {lr: 0.002, weight_decay: 0.0001}
trainer: {max_epochs: 30, accelerator: auto, devices: 1, strategy: auto, patience: 5, seed: 0, default_root_dir: runs}
export: {path: checkpoints}
