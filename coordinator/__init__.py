"""phalanx coordinator package."""
