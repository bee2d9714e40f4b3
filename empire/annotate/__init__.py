"""Caption and manipulation-plan annotation (paper, Dataset (C)): prompts, answer validation, backends."""
