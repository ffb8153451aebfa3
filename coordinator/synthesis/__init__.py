"""Synthetic takes: sequences drawn from a known hand with known poses."""
