"""Benchmarks: `python -m bench.<name>`; each writes JSON and compares against a baseline measured in the same run
(ratios, not seconds). `make bench` runs them all at full size; tests/test_bench.py at a smoke size."""
