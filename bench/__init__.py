"""Benchmarks: they print measured numbers (medians, ratios to a baseline measured in the same run)."""
