"""Benchmarks (run as scripts under jobs/; never as timed tests)."""
