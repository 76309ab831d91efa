"""Timed figures of ppguide_jax; see benchmarks/README.md for the commands."""
