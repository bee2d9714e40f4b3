"""Models: the Stage I planner's modality adapters so far (Stage I, II and the actor come next)."""
