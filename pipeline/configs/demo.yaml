# The embedded default: the procedure world (8 scenarios, Ego-Exo4D layout, Omnivore-style features),
# negatives of five families, LATMOS and its baselines on val (selection) and test (report).
name: demo
seed: 0
data:
  root: null          # null: generate the embedded default world into RUNDIR/world
  source: omnivore
  features: null
  synth_seed: 0
  synth_size: default # default (procedure world) | small (fast tests) | eighth, quarter, half, full (keystep scale)
augment:
  k_train: 0.25       # training negatives per take and position, shared by the families by weight
  k_val: 0.5          # val/test negatives per take and position, per family
  families: {uniform: 1.0, scenario: 1.0, order: 1.0, skip: 1.0, repeat: 1.0}
  eval_families: [uniform, scenario, order, skip, repeat]
  labels: auto        # val/test labels from the task graphs where the world has them
  train_labels: synthesis  # training labels: the synthesis rule (positives only)
  swap_prob: 0.5      # training: swap real segments for other instances of the same step
model:
  hidden_dim: 64
  backbone: attention # the paper's choice
  num_layers: 2
  num_heads: 4
  dropout: 0.2
train:
  max_epochs: 8
  batch_size: 64
  lr: 0.002
  warmup_steps: 20
  patience: 3
  monitor: val/loss
  feature_noise: 0.5  # training: Gaussian noise at half the per-dimension feature std
  resample_negatives: true
  accelerator: cpu
  devices: 1
keystep:
  hidden: 128
  max_epochs: 40
  patience: 5
  features: latent+segment
baselines:
  enabled: true
  gru: true
  gru_max_epochs: 3
