# Stage 3 of the shipped odin_tiny: 2000 more joint 2D + 3D steps from the stage-2 weights, on
# 138 training rooms instead of 42, with P(3D) = 0.6 instead of the paper's 0.3. Measured
# (MODEL_CARD.md, "Training"): from the same weights, with the same data, steps and CPU time
# (4420 CPU-s each), P(3D) = 0.6 beat 0.3 on the 8 held-out demo scenes in 3D (AP50 0.132 vs
# 0.086, mIoU 0.306 vs 0.259) and matched it in 2D (AP50 0.176 vs 0.170); on 8 fresh scenes of
# seed 1000004 the two were level in 3D (AP50 0.067 vs 0.068, mIoU 0.205 vs 0.200). So this
# stage departs from the paper there, on the evidence of 16 scenes and one run each. Otherwise
# the stage-2 recipe (configs/odin_tiny_synthetic_2d3d.yaml says where it departs from the
# paper and why): lr 1e-4 after a 50-step warm-up, x0.1 from step 1700; data
# loading in the training process, so that the CPU clock counts it. DATA138: MODEL_CARD.md, "Data".
#   odinseg train --config configs/odin_tiny_synthetic_stage3.yaml --data DATA138 --out runs/stage3 \
#     train.init_weights=STAGE2_WEIGHTS --resume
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
  val_max_frames: 30
  val_max_scenes: 8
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
  lr_drops: [1700]
  grad_clip_norm: 0.01
train:
  max_steps: 2000
  max_seconds: 8400       # a CPU-time cap the run stayed under (4422 s)
  budget_clock: cpu
  checkpoint_every: 100
  keep_checkpoints: 3
  val_every: 1000
  log_every: 10
  num_threads: 1
  amp: bf16
