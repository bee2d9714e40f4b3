"""Evaluation: plan scores so far (trajectory metrics and baselines come with Stage II)."""
