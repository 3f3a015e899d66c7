"""Step methods beside the fixed-step RK4 family: the embedded Tsitouras 5(4) pair
(`tsit5`) and its step-size controller (`pid`), which the error-controlled rollout
(`iblf_jax.adaptive`) takes (docs/design.md §3.9)."""
