"""Benchmark-only baselines: other people's algorithms, re-implemented to time ours against.

Nothing in the running system imports this package; ``scripts/bench.py`` and
the tests of the baselines do.
"""
