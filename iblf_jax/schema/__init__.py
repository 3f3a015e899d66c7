"""The config schema: one module per table (`simulation`, `sweep`, `sensitivity`,
`execution`, `search`, `probability`), each a frozen dataclass and its parser, and one set
of value rules (`values`) they all use.

Only `simulation` imports JAX (through `params` and `controllers`, which own the allowed
names); `iblf_jax.config` assembles them with `[params]` and the plant into a
`Config` and checks the rules that span tables.
"""
