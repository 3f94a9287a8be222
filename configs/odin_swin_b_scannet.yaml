# ODIN-SwinB on ScanNet (20 classes), the paper's schedule (official scripts/scannet/scannet_swin.sh):
# 19 frames per sample, batch 4, 256x256 crops, lr 1e-4 dropped to 1e-5 at 64k iterations
# (best instance checkpoint ~6k iterations after the drop), otherwise as odin_r50_scannet.yaml.
# Start from converted Mask2Former COCO Swin-B weights: train.init_weights=FOLDER.
preset: odin_swin_b
data:
  classes: scannet20
  train_split: scannetv2_train
  val_split: scannetv2_val
  image_size: [240, 320]
  num_frames: 19
  max_stride: 4
  camera_drop_prob: 0.5
  batch_size: 2            # per process: the paper's global batch 4 = 2 GPUs x 2
  num_workers: 8
  cache_scenes: 4
augment:
  crop_size: 256
loss:
  class_weight: 2.0
  mask_weight: 15.0
  dice_weight: 6.0
  max_tokens: 50000
optim:
  lr: 1.0e-4
  weight_decay: 0.05
  backbone_lr_multiplier: 0.1
  warmup_steps: 10
  warmup_factor: 1.0
  lr_drops: [64000]
  grad_clip_norm: 0.01
train:
  max_steps: 72000
  checkpoint_every: 4000
  keep_checkpoints: 5
  val_every: 4000
  amp: bf16
