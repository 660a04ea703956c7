# The paper's grid (Tables I and II, the positive-only table): 3 formulas x 3 backbones x 4 hidden
# factors, noisy and novel variants, both positive-only learners, the baselines on every cell's data.
# Every cell records its full resolved settings (its spec) and is cached by their hash.
tasks: [ltl0, ltl1, ltl2]
backbones: [gru, attention, ssm]
hidden_factors: [0.5, 1, 4, 12]
rank_factors: [0.5, 1, 4, 12]
table2_variants: [noisy-0.1, noisy-0.2, novel]
table2_hidden_factor: 12
table2_rank_factor: 1
table2_extract: {novel: [attention]}     # Table II cells that also extract an automaton
table2_distil: {novel: [attention]}      # ... and train the network on its guarded automaton
positive_tasks: [ltl0, ltl1, ltl2, random-10-2-s0, random-10-2-s1, random-10-2-s2]
# GRU only: the stronger positive-only backbone (docs/automata_tuning.md#positive-backbone)
positive_backbones: [gru]
positive_hidden_factor: 4
positive_objectives: [accept, next]
# no rpni-synthesized: on the long training walks its merging takes far longer than the cell itself
positive_baselines: [alergia, spectral, rpni]
extract: true
data: {n_train: 1000, n_test: 1000, max_len: 12}
train: {}
