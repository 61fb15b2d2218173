# Learned prior for Kelvin-Voigt: python -m training.train --config training/configs/kv.yaml
model: kv
dataset: {root: data/kv, n: 320000, seed: 11, shard_size: 8192, group_size: 64}
data: {batch_size: 512, val_fraction: 0.05, test_fraction: 0.05, split_seed: 0}
network: {hidden: [256, 256, 128]}
optim: {lr: 0.002, weight_decay: 0.0001}
trainer: {max_epochs: 50, accelerator: auto, devices: 1, strategy: auto, patience: 8, seed: 0, default_root_dir: runs}
export: {path: checkpoints}
