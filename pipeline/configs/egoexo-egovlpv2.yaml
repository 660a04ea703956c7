# Real Ego-Exo4D with the official precomputed EgoVLPv2 (features/egovlpv2/<take_uid>.pt) features:
#   latmos run --config egoexo-egovlpv2 --root /data/egoexo --out runs/egovlpv2
name: egoexo-egovlpv2
seed: 0
data: {source: egovlpv2}
augment: {k_train: 2, k_val: 1, mode: uniform}
model: {hidden_dim: 512, backbone: attention, num_layers: 4, num_heads: 4, dropout: 0.1}
train: {max_epochs: 60, batch_size: 128, lr: 0.0005, patience: 8, accelerator: auto, devices: 1, precision: bf16-mixed}
keystep: {hidden: 512, max_epochs: 300, patience: 20}
