"""phalanx common package."""
