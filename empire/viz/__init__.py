"""Looking at forecasts in the tools users already have: Rerun recordings (docs/RERUN.md)."""
