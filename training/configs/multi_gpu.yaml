# Several GPUs with Lightning's DDP strategy (generation on one GPU first).
model: kv
dataset: {root: data/kv, n: 1000000, seed: 21, shard_size: 16384, group_size: 128, device: cuda}
data: {batch_size: 2048}
trainer: {max_epochs: 40, accelerator: gpu, devices: -1, strategy: ddp}
export: {path: checkpoints}
