# Benchmark protocol v1, frozen before its held-out run. The suite seeds were fixed first; the
# learner settings were then chosen on the tuning suite only (results/automata/tuning_v1.py, record in
# docs/automata_tuning.md#protocol-v1): a grid of four configurations per method on four tuning tasks,
# seed 0, paper protocol, base. The held-out suite is run once with this file; a changed value is a
# new protocol file (v2.yaml), never an edit (docs/automata.md, "Protocol and suites").
# Every key below is mandatory but `settings`; budgets are in epochs (max_seconds: .inf), so a
# result does not depend on the machine's load.
# Scope (compute: about one CPU core for 100 minutes in all): the recommended backbone on every
# held-out task; attention, the paper's backbone, on base on the suite's first 2 tasks; noisy-0.1 for
# the recommended backbone on the first 2 tasks; the SSM (3x slower per cell, not tuned), the novel
# variant and the positive protocol (2-10 minutes a cell) are not run.
version: 1
seeds: [0, 1, 2]
data:
  n_train: 1000
  n_test: 1000
  max_len: 12
  variants: [noisy-0.1]
  positive: false
latmos:
  backbones: [gru, attention]
  recommended: gru
  hidden_factor: 8
  positive_hidden_factor: 4
  positive_objectives: [next]
  extract: false
  train: {epochs: 80, patience: 10, lr: 0.003, batch_size: 64, weight_decay: 0.0, max_seconds: .inf}
  scope: {base: {gru: 0, attention: 2}, noisy-0.1: {gru: 2}}
baselines:
  methods: [alergia, spectral, rpni]
  alergia_eps: 1.5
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
  alergia_eps: 1.5
  spectral_basis: 5
