# Real Ego-Exo4D with the official precomputed Omnivore features:
#   latmos run --config egoexo-omnivore --root /data/egoexo --out runs/omnivore
name: egoexo-omnivore
seed: 0
data: {source: omnivore}
augment: {k_train: 2, k_val: 1, mode: uniform}
model: {hidden_dim: 512, backbone: attention, num_layers: 4, num_heads: 4, dropout: 0.1}
train: {max_epochs: 60, batch_size: 128, lr: 0.0005, patience: 8, accelerator: auto, devices: 1, precision: bf16-mixed}
keystep: {hidden: 512, max_epochs: 300, patience: 20}
