"""EMPIRE: plan-then-act egocentric two-hand motion forecasting (plain PyTorch library)."""

__version__ = "0.1.0"
