"""Benchmarks: measured and reported, never asserted (`crowdflow bench ...`)."""
