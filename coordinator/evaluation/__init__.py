"""Scoring tracks against truth (seed 4.1): gesture classifier, keypoint
errors, reports and overlays."""
