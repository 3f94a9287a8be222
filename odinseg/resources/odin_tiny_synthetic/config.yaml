num_classes: 20
backbone: {name: mobilenet_v2, norm: frozen_bn, frozen_stages: 0, drop_path_rate: null,
  weights: ''}
pixel_decoder: {dim: 96, mask_dim: 96, num_layers: 3, num_heads: 8, num_points: 4,
  ffn_dim: 384, dropout: 0.0, norm_groups: 32, output_conv_kernel: 1}
fusion:
  mode: interleaved
  dim: 96
  heads: 8
  ffn_dim: null
  k: 8
  backbone_layers: [1, 2, 1]
  decoder_layers: 1
  voxel_sizes: [0.02, 0.04, 0.08, 0.16]
decoder:
  dim: 96
  heads: 8
  ffn_dim: 384
  num_queries: 50
  layers: 6
  mask_dim: 96
  train_token_samples: [800, 3200, 12800]
  interpolation_k: 8
  text_cross_attention: false
  enforce_input_project: false
target: {voxel_size: 0.02, k: 8}
freeze_backbone: false
size_divisibility: 32
pixel_mean: [123.675, 116.28, 103.53]
pixel_std: [58.395, 57.12, 57.375]
class_head:
  kind: linear
  temperature: 0.07
  text_encoder: {path: '', max_tokens: 256, prompt_mode: ours}
  class_names: []
token_mode: valid
only_2d: false
