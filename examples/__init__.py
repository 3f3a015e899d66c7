"""Runnable examples of iblf-jax.

Each file runs alone (`python examples/NAME.py`) and, with a short horizon, in
tests/test_docs.py.
"""
