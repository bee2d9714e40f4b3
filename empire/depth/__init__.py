"""Frozen monocular-depth encoders whose patch features become the planner's depth tokens."""

from empire.depth.encoder import DepthFeatureEncoder, save_tiny_da3, save_tiny_depth_encoder

__all__ = ["DepthFeatureEncoder", "save_tiny_da3", "save_tiny_depth_encoder"]
