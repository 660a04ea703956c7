# The embedded default: a synthetic procedural world in the Ego-Exo4D layout, Omnivore-style features.
name: demo
seed: 0
data:
  root: null          # null: generate the embedded default world into RUNDIR/world
  source: omnivore
  features: null
  synth_seed: 0
augment:
  k_train: 2          # negatives per take and deviation step
  k_val: 1
  mode: uniform       # uniform over step ids | scenario (hard negatives)
  swap_prob: 0.5      # training: swap real segments for other instances of the same step
model:
  hidden_dim: 128
  backbone: attention # the paper's choice
  num_layers: 4
  num_heads: 4
  dropout: 0.2
train:
  max_epochs: 20
  batch_size: 64
  lr: 0.001
  patience: 5
  monitor: val/loss
  feature_noise: 0.5  # training: Gaussian noise at half the per-dimension feature std
  resample_negatives: true
  accelerator: cpu
  devices: 1
keystep:
  hidden: 128
  max_epochs: 200
  patience: 15
