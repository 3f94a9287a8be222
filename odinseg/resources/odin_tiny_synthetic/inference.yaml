{views_per_pass: 30, short_edge: 120, score_threshold: 0.0, topk: null, superpoints: true,
  voxel_size: 0.02, pixel_match_distance: 0.05, merge_iou: 0.5}
