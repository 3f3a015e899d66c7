"""The parameter box and the designs over it, below the sweep, the search, the sensitivity
study and the probability estimators that all use them (docs/design.md §5.5).

`vary` parses `[sweep.vary]` into `Range` / `Choice` specs; `sampling` draws designs over
them (grid, random, LHS, Sobol', Saltelli), whole or chunk by chunk; `saltelli` is the
unit-cube design of Sobol' indices. Pure numpy and scipy; no JAX and no I/O.
"""
