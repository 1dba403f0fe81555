"""Benchmarks that print figures (not timed tests): ``python benchmarks/bench.py --help``."""
