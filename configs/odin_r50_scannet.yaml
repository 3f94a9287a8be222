# ODIN-R50 on ScanNet (20 classes), the paper's schedule (official scripts/scannet/scannet_resnet.sh):
# 25 frames per sample, batch 6, 256x256 crops, lr 1e-4 dropped to 1e-5 at 32k iterations
# (the best checkpoint came ~1.5k iterations after the drop), AdamW wd 0.05, backbone lr x0.1,
# grad clip 0.01, mask/dice weights 15/6, 50k target tokens for matching and loss.
# DATA: ScanNet exported in the ScanNet layout at every 20th frame, with
# scannetv2_train.txt / scannetv2_val.txt (or train.txt / val.txt) listing the scenes.
#   torchrun --nproc_per_node=2 -m odinseg train --config configs/odin_r50_scannet.yaml --data DATA --out RUN
# The paper starts from Mask2Former COCO weights: convert them (odinseg convert-weights) and set
# train.init_weights=FOLDER.
preset: odin_r50
data:
  classes: scannet20
  train_split: scannetv2_train
  val_split: scannetv2_val
  image_size: [240, 320]
  num_frames: 25
  max_stride: 4
  camera_drop_prob: 0.5
  batch_size: 3            # per process: the paper's global batch 6 = 2 GPUs x 3
  num_workers: 8
  cache_scenes: 4
  use_segments: true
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
  lr_drops: [32000]
  grad_clip_norm: 0.01
train:
  max_steps: 34000
  checkpoint_every: 2000
  keep_checkpoints: 5
  val_every: 2000
  amp: bf16
