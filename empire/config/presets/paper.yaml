# The published settings (paper: Dataset, Experiment, appendix "Training and Evaluation").
# Every section is spelled out so that a reader sees the paper's numbers in one place.
data:
  source_fps: 30
  target_fps: 12
  window_frames: 150        # 5 s at 30 fps
  future_frames: 60         # 5 s at 12 fps
  min_hand_confidence: 0.5
  episode_gap_frames: 15
  max_camera_step_m: 0.25
  min_valid_fraction: 0.5
  require_video: true
  train_splits: [part1, part2, part3, part4, part5]
  test_splits: [test]
hands:
  num_pca_comps: 15
  fit_iterations: 500
  fit_lr: 0.01
  weight_joint: 100.0
  weight_smooth: 0.2
planner:
  pretrained: google/paligemma2-3b-mix-224
  image_size: 224
  num_image_tokens: 256
  depth_encoder: depth-anything/Depth-Anything-V2-Metric-Indoor-Large-hf  # paper: DA3 metric-large (not wired in yet)
  depth_feature_dim: 1024
  depth_grid: 16
  max_plan_tokens: 96
actor:                      # DiT-B
  depth: 12
  width: 768
  heads: 12
  condition_dropout: 0.1
  euler_steps: 4
train:
  stage1_epochs: 1
  stage1_lr: 1.0e-5
  stage2_epochs: 4
  stage2_lr: 1.0e-4
  global_batch_size: 64
  weight_decay: 0.1
  grad_clip: 1.0
  zero_stage: 2
  num_workers: 8            # 8x A40
  use_gpu: true
eval:
  num_samples: 8            # best-of-K
  euler_steps: 4
annotate:
  backend: sidecar
  caption_model: Qwen/Qwen2.5-VL-7B-Instruct       # captions and plans, frames at 3 fps
  consistency_model: Qwen/Qwen3-30B-A3B-Instruct-2507
  frames_fps: 3
  max_retries: 2
