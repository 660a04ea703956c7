# Benchmark protocol v2, frozen before its held-out run. The suites were fixed first (new held-out
# seed 3003: v1's held-out suite has been seen and counts as tuning data); the learner settings were
# then chosen on the tuning suite only (results/automata/tuning_v2.py, record in
# docs/automata_tuning.md#protocol-v2): run seed 0, paper protocol, six tuning tasks; four
# configurations for the GRU and each baseline, two for attention and the SSM, three dropouts on
# noisy-0.1. A changed value is a new protocol file (v3.yaml), never an edit.
# Every backbone runs the one `train` block (the paper's rule: same epochs and learning rate); the
# positive learners keep their own budgets (settings.positive_train / next_train).
# Not tuned (kept from v1): the positive protocol's settings and the novel variants' input noise.
# Scope (compute: two CPU cores for about 95 minutes): the recommended backbone on base on every
# held-out task; attention, SSM, noisy-0.1, both novel splits and the positive protocol on the
# suite's first tasks (suite order: the 30 random DFAs come first), sized from the tuning cells' times.
version: 2
seeds: [0, 1, 2]
data:
  n_train: 1000
  n_test: 1000
  max_len: 12
  variants: [noisy-0.1, novel, novel-edge]
  positive: true
latmos:
  backbones: [gru, attention, ssm]
  recommended: gru
  hidden_factor: 8
  positive_hidden_factor: 4
  positive_objectives: [next]
  extract: false
  train: {epochs: 200, patience: 30, lr: 0.003, batch_size: 64, weight_decay: 0.0, max_seconds: .inf}
  # noisy-0.1 was tuned at 80 epochs, patience 10 (its three dropouts); the novel splits take `train`
  variant_train: {noisy-0.1: {epochs: 80, patience: 10}}
  scope: {base: {gru: 0, attention: 5, ssm: 3}, noisy-0.1: {gru: 6}, novel: {gru: 4}, novel-edge: {gru: 4},
          positive: {gru: 2}}
baselines:
  methods: [alergia, spectral, rpni]
  alergia_eps: 1.5
  spectral_rank_factor: 1
  spectral_basis: 5
suites:
  tuning:
    seed: 1001
    n_random: 20
    n_patterns: 0
    min_states: 3
    max_states: 16
    min_atoms: 1
    max_atoms: 3
    patterns: [pattern-absence-global, pattern-absence-before, pattern-absence-after, pattern-existence-global,
               pattern-existence-before, pattern-existence-after, pattern-universality-global,
               pattern-universality-before, pattern-universality-after, pattern-precedence-global,
               pattern-precedence-before, pattern-precedence-after, pattern-response-global,
               pattern-response-before, pattern-response-after]
    grammars: [tomita-1, tomita-2, tomita-4]
  heldout:
    seed: 3003
    n_random: 30
    n_patterns: 0
    min_states: 3
    max_states: 16
    min_atoms: 1
    max_atoms: 3
    patterns: [pattern-absence-between, pattern-absence-until, pattern-existence-between, pattern-existence-until,
               pattern-universality-between, pattern-universality-until, pattern-precedence-between,
               pattern-precedence-until, pattern-response-between, pattern-response-until]
    grammars: [tomita-3, tomita-5, tomita-6, tomita-7]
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
  clean_dropout: 0.1
  novel_input_noise: 0.05
  guard_max_depth: 2
  distil_walks: 1.0
  extract_probes: 4000
  alergia_eps: 1.5
  spectral_basis: 5
