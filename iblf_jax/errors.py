"""The one error class of the package's users: bad input, a folder it cannot use.

`IblfError` is what every config, parameter, folder and usage check raises, with a
message of one line that names the key or path, the value and what is allowed; the
`iblf` command prints it as `iblf CMD: error: MESSAGE` and exits with code 2. It is a
`ValueError`, so `except ValueError` still catches it. Any other exception that reaches
the command is a bug, and shows its traceback.

`IblfWarning` is a problem the package works around (a cached executable it could not
use or keep): the command prints it as `iblf: warning: MESSAGE`, one line.
"""

from __future__ import annotations


class IblfError(ValueError):
    """A problem with the user's input or result folder (reported in one line, exit 2)."""


class IblfWarning(UserWarning):
    """Something worked around: the result is unaffected (`iblf: warning: MESSAGE`)."""
