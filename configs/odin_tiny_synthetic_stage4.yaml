# Stage 4 of the shipped odin_tiny: 941 more joint 2D + 3D steps from the stage-3 weights on the
# class-balanced benchmark (120 training rooms, every ScanNet-20 class at least 20 times; 12
# validation rooms), one schedule with the optimiser state carried: lr 1e-4 after a 50-step
# warm-up, x0.1 from step 750, stopped at 2100 s of training CPU time (one thread). It is the
# `base` arm of the pre-registered recipe study (docs/recipe_study.md) continued: no other arm
# met the study's criterion, so the stage-3 recipe stays. Held-out (24 balanced scenes of seed
# 1000005, paired with the stage-3 weights): 3D AP50 0.120 (+3.1 [-1.1, +6.8] points), mIoU
# 0.285 (+3.1 [+0.8, +5.0]), 2D AP50 0.143 (-1.8 [-4.2, +2.1]); MODEL_CARD.md, "Training".
#   odinseg synth --out BAL --scenes 132 --seed 2000 --height 240 --width 320 --workers 2 \
#     --val-fraction 0.0909 --balance --min-per-class 2
#   odinseg train --config configs/odin_tiny_synthetic_stage4.yaml --data BAL --out runs/stage4 \
#     train.init_weights=STAGE3_WEIGHTS --resume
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
  grad_clip_norm: 0.01
train:
  max_steps: 1000000
  max_seconds: 2100       # training CPU seconds (one thread): the stop, at step 941
  budget_clock: cpu
  checkpoint_every: 100
  keep_checkpoints: 3
  val_every: 300
  log_every: 10
  num_threads: 1
  amp: bf16
