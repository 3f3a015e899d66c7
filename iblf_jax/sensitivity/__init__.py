"""Variance-based global sensitivity (Sobol' indices) of a sweep's box: `iblf sensitivity`."""

from iblf_jax.sensitivity.study import SensitivityResult, analyse, sensitivity, sensitivity_config

__all__ = ["SensitivityResult", "analyse", "sensitivity", "sensitivity_config"]
