"""The package's one family of user errors.

``Cq2lError`` is bad input a user can fix (a missing bag, a flag out of range, a checkpoint of
another task): the application layer (``cq2l_ros.app``) and the modules it calls raise it with a
one-line reason, and the ``cq2l`` command reports it as that line and exit code 2. It is a
``ValueError``, so callers that already catch ``ValueError`` keep working.
"""

from __future__ import annotations


class Cq2lError(ValueError):
    """Bad input: a one-line reason a user can act on (``cq2l`` exit code 2)."""
