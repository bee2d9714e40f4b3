"""Exports of EMPIRE's window datasets into the formats other tools read (docs/LEROBOT.md)."""
