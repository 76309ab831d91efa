"""Timed figures of ppguide_jax (issue 6); see benchmarks/README.md for the commands."""
