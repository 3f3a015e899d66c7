"""The config schema's parts that are not the config itself: one set of value rules
(`values`) and the `[search]` (`search`) and `[probability]` (`probability`) tables.

Pure Python, no JAX; `iblf_jax.config` assembles them with the `[sweep.vary]` box of
`iblf_jax.designs` into a `Config`.
"""
