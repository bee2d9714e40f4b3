# CPU tests and the demo: the paper's data rules, small synthetic data, small everything else.
inherit: paper
data:
  observation_width: 256
  recordings_per_shard: 2
  fit_workers: 1
  depth_workers: 1
  cpus_per_actor: 0.5
  fit_batch_windows: 8
  synthetic:
    recordings: 8
    seed: 0
    splits: [part1, test]
    width: 256
    height: 144
hands:
  fit_iterations: 100
planner:
  pretrained: ""
  image_size: 64
  num_image_tokens: 16
  depth_encoder: ""
  depth_feature_dim: 32
  depth_grid: 4
actor:
  depth: 2
  width: 64
  heads: 4
train:
  global_batch_size: 8
  zero_stage: 2
  num_workers: 2
  use_gpu: false
eval:
  num_samples: 4
annotate:
  part_windows: 8
