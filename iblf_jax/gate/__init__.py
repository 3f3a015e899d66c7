"""A robustness gate for CI: `[expect]` rules judged on result folders.

`check(DIR)` (`iblf check`) judges one finished folder by its rules; `compare(A, B)`
(`iblf compare`) sets two sweep folders of the same design side by side, sample by
sample, and judges rules written against A. The rules themselves are
`iblf_jax/schema/expect.py`.
"""

from iblf_jax.gate.check import CheckResult, Verdict, check
from iblf_jax.gate.compare import Comparison, compare

__all__ = ["CheckResult", "Comparison", "Verdict", "check", "compare"]
