# LATMOS-v on DoorKey-16x16 (32x32 frames = 2-pixel tiles), trained on 36 16x16 layouts with
# positive-only negatives; the 8x8 settings otherwise (docs/planning.md: its limits, measured).
env_id: MiniGrid-DoorKey-16x16-v0
obs_type: image
image_size: 32
train_layouts: 36
negatives: positive
num_starts: 15
epochs: 14
