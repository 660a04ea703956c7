# Benchmark protocol v1. The suite seeds are fixed; the learner settings below are the current
# constants until they are chosen on the tuning suite. Once the held-out suite has been run with
# it, the file is frozen: a changed value is a new protocol file (v2.yaml), never an edit, because
# the held-out suite is run once per protocol version (docs/automata.md, "Protocol and suites").
# Every key below is mandatory but `settings`; budgets are in epochs (max_seconds: .inf), so a
# result does not depend on the machine's load.
version: 1
seeds: [0, 1, 2]
data:
  n_train: 1000
  n_test: 1000
  max_len: 12
  variants: [noisy-0.1, novel]
  positive: true
latmos:
  backbones: [attention, gru, ssm]
  recommended: attention
  hidden_factor: 4
  positive_hidden_factor: 4
  positive_objectives: [next]
  extract: false
  train: {epochs: 80, patience: 10, lr: 0.003, batch_size: 64, weight_decay: 0.0, max_seconds: .inf}
  scope: {}
baselines:
  methods: [alergia, spectral, rpni]
  alergia_eps: 0.05
  spectral_rank_factor: 1
  spectral_basis: 5
suites:
  tuning: {seed: 1001, n_random: 20, n_patterns: 7, min_states: 3, max_states: 16, min_atoms: 1, max_atoms: 3}
  heldout: {seed: 2002, n_random: 30, n_patterns: 8, min_states: 3, max_states: 16, min_atoms: 1, max_atoms: 3}
# the remaining tuned constants (pipeline/automata/settings.py), written out so the code's defaults
# cannot move a frozen protocol; ALERGIA's eps and Sp-Learn's basis come from `baselines`
settings:
  positive_train: {epochs: 20, weight_decay: 0.1, max_seconds: .inf}
  next_train: {objective: next, epochs: 200, weight_decay: 0.0, val_frac: 0.1, patience: 15, max_seconds: .inf,
               support_weight: 10.0, support_power: 4.0, support_in_val: true}
  positive_train_len_factor: 3
  next_train_len_factor: 6
  positive_threshold: 0.02
  next_ratio: 0.32
  next_prior_strength: 40.0
  next_dropout: 0.5
  noisy_dropout: 0.1
  novel_input_noise: 0.05
  guard_max_depth: 2
  distil_walks: 1.0
  extract_probes: 4000
  alergia_eps: 0.05
  spectral_basis: 5
