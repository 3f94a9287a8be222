# Stage 2 of the shipped odin_tiny: joint 2D + 3D training, so that one set of weights serves
# `segment_scene` and `segment_image` (the paper's claim). Starts from the stage-1 checkpoint
# (`configs/odin_tiny_synthetic.yaml`, 4500 3D-only steps) and draws each step's modality at
# random with the paper's P(3D) = 0.3; 2D batches are 16 colour frames of the training scenes
# (as many images as a 3D batch of 2 x 8 views). Closed ScanNet-20 head, as in stage 1.
#   odinseg train --config configs/odin_tiny_synthetic_2d3d.yaml --data DATA --out runs/tiny_2d3d \
#     train.init_weights=odinseg/resources/odin_tiny_synthetic --resume
#
# Where this CPU recipe departs from the paper's ScanNet R50 recipe (DESIGN.md sections 1 and 6), and why:
#   model     odin_tiny: MobileNetV2, d 96, 3 deformable / 6 decoder layers, 50 queries, fusion
#             1/2/1 (paper: R50 or Swin-B, d 256, 6 / 9, 100, 2/6/2) -- a step must fit 2 CPU cores
#   input     120x160 frames, 128x128 crops, 8 views x batch 2 (paper: 256 crops, 25 views x 6) -- cost
#   2D data   frames of the training rooms, 128 crops (paper: COCO, large-scale jitter at 1024) --
#             no COCO here; 2D batches of 16 images as in the paper
#   points    3136 = 56^2 sampled mask points (paper: 12544): the mask logits are 32x32 here, so
#             12544 would sample each logit about 12 times
#   schedule  1200 steps, lr drop at 1000 (paper: about 32k) -- one session of CPU time
# Kept as the paper has them: AdamW lr 1e-4 (3e-4 and 1e-3 measured worse, 3e-5 level:
# benchmarks/convergence.py), wd 0.05, backbone lr x0.1, grad clip 0.01, loss weights 2 / 15 / 6,
# no-object 0.1, P(3D) 0.3, 2D points oversample 3 / importance 0.75.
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
  num_workers: 1
  cache_scenes: 16
  val_max_frames: 30
  val_max_scenes: 8
  prob_3d: 0.3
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
  lr_drops: [1000]
  grad_clip_norm: 0.01
train:
  max_steps: 1200
  checkpoint_every: 50
  keep_checkpoints: 3
  val_every: 500
  log_every: 10
  num_threads: 1
  amp: bf16
