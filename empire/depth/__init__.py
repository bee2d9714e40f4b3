"""Frozen monocular-depth encoders whose patch features become the planner's depth tokens."""

from empire.depth.encoder import DepthFeatureEncoder

__all__ = ["DepthFeatureEncoder"]
