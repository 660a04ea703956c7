# Protocol v3 of issue 22 (results/job/tuning_v3.md), chosen on tuning world seed 100: ground-truth
# training labels, a step head on the latent state, negatives cut 4 steps after their first wrong
# step, smaller batches and longer training. Needs a world with synth_world.json (the embedded default).
name: procedure-v3
seed: 0
data:
  root: null          # null: generate the embedded default world into RUNDIR/world
  source: omnivore
  features: null
  synth_seed: 0
  synth_size: default # default (procedure world) | small (the fast tests' world)
augment:
  k_train: 0.5        # training negatives per take and position, shared by the families by weight
  k_val: 0.5          # val/test negatives per take and position, per family
  families: {uniform: 1.0, scenario: 1.0, order: 1.0, skip: 1.0, repeat: 1.0}
  eval_families: [uniform, scenario, order, skip, repeat]
  labels: auto        # val/test labels from the task graphs where the world has them
  train_labels: truth      # training labels: the task graph (synthetic world only)
  neg_tail: 4         # training negatives end 4 steps after their first wrong step
  swap_prob: 0.5      # training: swap real segments for other instances of the same step
model:
  hidden_dim: 64
  backbone: attention # the paper's choice
  num_layers: 2
  num_heads: 4
  dropout: 0.2
train:
  max_epochs: 30
  batch_size: 16
  lr: 0.002
  warmup_steps: 20
  patience: 8
  monitor: val/loss
  feature_noise: 0.5  # training: Gaussian noise at half the per-dimension feature std
  resample_negatives: true
  step_loss_weight: 0.5  # step head: key-step class of every segment, read from the latent state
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
