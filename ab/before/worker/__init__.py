"""phalanx worker package."""
