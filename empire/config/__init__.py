"""Typed configs and their YAML presets (`tiny`, `paper`); the paper-table rows are in configs/paper/."""

from empire.config.loader import (
    ConfigError,
    available_presets,
    config_to_dict,
    config_yaml,
    load_config,
    row_fields,
    row_overrides,
    save_config,
)
from empire.config.schema import (
    ActorConfig,
    AnnotateConfig,
    DataConfig,
    EmpireConfig,
    EvalConfig,
    HandsConfig,
    PlanCacheConfig,
    PlannerConfig,
    ServeConfig,
    SyntheticConfig,
    TrackingConfig,
    TrainConfig,
)

__all__ = [
    "ActorConfig", "AnnotateConfig", "ConfigError", "DataConfig", "EmpireConfig", "EvalConfig", "HandsConfig",
    "PlanCacheConfig", "PlannerConfig", "ServeConfig", "SyntheticConfig", "TrackingConfig", "TrainConfig",
    "available_presets", "config_to_dict", "config_yaml", "load_config", "row_fields", "row_overrides", "save_config",
]
