# Stage 5 of the shipped odin_tiny: the stage-4 run (this file's stage-4 twin) resumed at its step 941
# with its AdamW state, as one run: lr 1e-4 after a 50-step warm-up, x0.3 from step 750 (3e-5,
# the recipe study's best-mIoU arm; steps 750-941 ran at 1e-5 under stage 4's factor 0.1),
# repeat-factor sampling of rooms (threshold 0.3), stopped by hand at step 3200 (6575 s of
# training CPU time, one thread) to fit the session. Held-out (24 balanced scenes of seed
# 1000005, paired with stage 4): 3D AP50 0.135 (+1.5 [-0.4, +8.2] points), mIoU 0.296 (+1.1
# [-0.4, +2.3]), 2D AP50 0.200 (+5.6 [+2.4, +11.5]); MODEL_CARD.md, "Training".
#   odinseg train --config configs/odin_tiny_synthetic_stage5.yaml --data BAL --out runs/stage4 --resume
# (the same --out as stage 4: it continues that run's checkpoints)
preset: odin_tiny
model:
  backbone:
    name: mobilenet_v2
    weights: ""            # every tensor comes from train.init_weights
data:
  classes: scannet20
  train_split: train
  val_split: val
  image_size: [120, 160]
  num_frames: 8
  max_stride: 4
  camera_drop_prob: 0.5
  batch_size: 2
  num_workers: 0
  cache_scenes: 16
  val_max_frames: 16
  val_max_scenes: 4
  val_2d_frames: 4
  prob_3d: 0.6
  repeat_threshold: 0.3
  batch_size_2d: 16
  val_2d: true
augment:
  crop_size: 128
loss:
  class_weight: 2.0
  mask_weight: 15.0
  dice_weight: 6.0
  num_points: 3136         # 2D batches: 56x56 points for the smaller images
optim:
  lr: 1.0e-4
  weight_decay: 0.05
  backbone_lr_multiplier: 0.1
  warmup_steps: 50
  warmup_factor: 0.01
  lr_drops: [750]
  lr_drop_factor: 0.3
  grad_clip_norm: 0.01
train:
  max_steps: 1000000
  max_seconds: 7500       # training CPU seconds (one thread); stopped by hand at step 3200 (6575 s)
  budget_clock: cpu
  checkpoint_every: 100
  keep_checkpoints: 3
  val_every: 300
  log_every: 10
  num_threads: 1
  amp: bf16
