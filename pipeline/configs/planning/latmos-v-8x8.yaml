# LATMOS-v (32x32 bird's-eye frames, tile-embedding encoder) on DoorKey-8x8: 36 training layouts,
# positive-only negatives, 15 starts per layout (the one candidate measured; docs/planning.md).
env_id: MiniGrid-DoorKey-8x8-v0
obs_type: image
image_size: 32
train_layouts: 36
negatives: positive
num_starts: 15
epochs: 14
