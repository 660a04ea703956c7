# LATMOS-x (explicit 15-d vector) on DoorKey-8x8: the paper's 36 training layouts, positive-only
# negatives; 80 starts per layout chosen on the tuning layouts (docs/planning.md).
env_id: MiniGrid-DoorKey-8x8-v0
obs_type: vector
train_layouts: 36
negatives: positive
num_starts: 80
epochs: 14
