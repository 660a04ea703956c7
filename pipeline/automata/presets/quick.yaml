# A CI-sized grid: one formula, two backbones, one factor, tiny data, 4 epochs of at most 10 s.
tasks: [ltl1]
backbones: [gru, attention]
hidden_factors: [4]
rank_factors: [4]
table2_variants: [noisy-0.1]
table2_hidden_factor: 4
table2_rank_factor: 1
positive_tasks: [ltl1]
positive_backbones: [gru]
positive_hidden_factor: 4
positive_objectives: [accept, next]
positive_baselines: [alergia, spectral, rpni]
extract: true
data: {n_train: 200, n_test: 200, max_len: 8}
train: {epochs: 4, max_seconds: 10.0}
