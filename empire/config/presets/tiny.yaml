# CPU tests and the demo: the paper's data rules, small synthetic data, small everything else.
inherit: paper
data:
  observation_width: 256
  part_windows: 8            # several parts even on the demo: resume is exercised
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
    unseen_tasks: [handover]   # the test split's unseen task (metrics.json analysis.seen_unseen)
    mid_motion_episodes: 0.5   # half the episodes start and end with the hands moving
hands:
  fit_iterations: 100
planner:
  pretrained: ""
  image_size: 64
  num_image_tokens: 16
  depth_encoder: ""
  depth_feature_dim: 32
  depth_grid: 4
  # A small Gemma-2 / SigLIP pair, random-initialised (empire.standins.planner), BPE tokenizer.
  vocab_size: 1024
  text_hidden_size: 128
  text_intermediate_size: 256
  text_layers: 2
  text_heads: 4
  text_kv_heads: 2
  text_head_dim: 32
  vision_hidden_size: 64
  vision_intermediate_size: 128
  vision_layers: 2
  vision_heads: 2
  patch_size: 16
  depth_mapper_hidden: 256
actor:
  depth: 2
  width: 64
  heads: 4
  representation: absolute
train:
  zero_stage: 2
stage1:
  # A random-initialised tiny planner needs a larger lr and many passes over few windows.
  epochs: 1000
  lr: 1.0e-3
  max_steps: 300
  global_batch_size: 8
  micro_batch: 2            # x 2 accumulation x 2 workers = 8
  checkpoint_every_steps: 100
  log_every_steps: 10
  eval_every_steps: 100
  eval_windows: 4
  final_eval_windows: 0
  cache_shard: true
  adapter_lr: 1.0e-2        # the public code's ratio: the depth mapper and FoV encoder at 10 x lr
  augment: {enabled: false} # off: the tiny runs compare against fixed views
  resources: {workers: 2, cpus: 0.5, gpus: 0}   # 2 workers on 2 cores still leave Ray Data its read tasks
stage2:
  epochs: 1000
  lr: 1.0e-3
  max_steps: 300
  global_batch_size: 4
  micro_batch: 2            # x 1 accumulation x 2 workers = 4 windows (x 8 draws each)
  checkpoint_every_steps: 100
  log_every_steps: 10
  eval_every_steps: 50
  eval_windows: 16
  final_eval_windows: 0
  cache_shard: true
  flip_prob: 0.0            # the tiny plan cache keeps H_plan, which a flip cannot change
  augment: {enabled: false} # the tiny plan cache keeps H_plan, which a new view cannot change
  resources: {workers: 2, cpus: 0.5, gpus: 0}
plan_cache:
  splits: [part1, test]     # the held-out windows too: Stage II's held-out flow loss and eval.json
  resources: {workers: 1, cpus: 0.5, gpus: 0}
  batch_size: 8
  part_windows: 8           # several parts on the demo: resume is exercised
  keep_hidden: true
eval:
  num_samples: 8            # the paper's K (the tiny actor samples 8 in milliseconds)
  renders: 4                # windows drawn (PNGs and a 61-frame MP4 each, about 0.5 s a window on 2 cores)
  resources: {workers: 1, cpus: 0.5, gpus: 0}
  batch_size: 8
  part_windows: 8
annotate:
  part_windows: 8
  resources: {workers: 1, cpus: 0.5, gpus: 0}
