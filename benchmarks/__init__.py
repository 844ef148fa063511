"""Scripts that measure SDP: run them from the repository root as ``python -m benchmarks.<name>``.

``benchmarks.research`` holds the one-off probes behind ``docs/research/``.
"""
