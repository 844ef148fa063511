"""Research probes behind ``docs/research/``: ``python -m benchmarks.research.<name>``."""
