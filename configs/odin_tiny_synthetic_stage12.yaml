# Stage 12 of the shipped odin_tiny: stage 10's run (configs/odin_tiny_synthetic_stage10.yaml) resumed at its
# step 8729 with its AdamW state, nothing changed (lr 3e-5 since step 7213), for 5000 more training CPU
# seconds (one thread; stage 11 to step 9583 at 20475 s, not shipped; stage 12 to step 10973 at 23475 s),
# 2026-12-18 (docs/recipe_study.md "Stage 11", "Stage 12"). Held-out (24 balanced scenes of seed 1000005,
# paired with stage 10): 3D AP50 0.326 (+1.0 [-7.3, +10.0] points), mIoU 0.402 (+0.2 [-3.0, +3.6]),
# 2D AP50 0.347 (+2.3 [+0.6, +4.7]); MODEL_CARD.md, "Training".
#   odinseg train --config configs/odin_tiny_synthetic_stage12.yaml --data BAL --out runs/stage4 --resume
# (the same --out as stages 4-10: it continues that run's checkpoints)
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
  color_jitter_prob: 0.0
  scale_jitter_prob: 0.0
  augment_3d: false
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
  lr_drops: [7212]         # 3e-5 from step 7213 (stages 4-5 ran steps 750-3200 at 1e-5 / 3e-5 under a drop at 750)
  lr_drop_factor: 0.3
  grad_clip_norm: 0.01
train:
  max_steps: 1000000
  max_seconds: 23475      # training CPU seconds (one thread), all stages; reached at step 10973
  budget_clock: cpu
  checkpoint_every: 100
  keep_checkpoints: 3
  val_every: 300
  log_every: 10
  num_threads: 1
  amp: bf16
