"""A user-defined plant of order 3 (`plant.py`).

Importable as `examples.order3.plant` from the repository root.
"""
