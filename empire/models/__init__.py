"""Models: the Stage I planner (planner.py, prefix.py), the Stage II actor (actor.py), their bundles."""
