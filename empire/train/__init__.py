"""Training pieces shared by the Stage I and Stage II jobs (DeepSpeed config, checkpoints)."""
