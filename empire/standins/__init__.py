"""Stand-ins for what users bring and tests cannot download, in the real on-disk formats, so
the same loading code runs on them (`from_pretrained(path)`, `load_mano(dir)`):

- `planner`: a tiny random PaliGemma base checkpoint (`save_tiny_paligemma`; `base_checkpoint`
  picks it when `planner.pretrained` is empty) with an offline BPE tokenizer (`tokenizer`);
- `annotation`: tiny Qwen2.5-VL and Qwen3 checkpoints for the `transformers` annotation backend;
- `mano`: a MANO-format hand model in the official pickle layout (`python -m empire.standins.mano`);
- `depth`: tiny Depth Anything 3 and DepthAnything (V1/V2) encoders.

Nothing in `empire/` but the jobs and tests imports this package.
"""
