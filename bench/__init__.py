"""Benchmarks: HTTP load against a running server (loadtest) and raw engine comparisons (engine)."""
