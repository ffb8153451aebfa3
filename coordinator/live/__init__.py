"""Live tracking: frame sources, the live session and replay (docs/live.md)."""
