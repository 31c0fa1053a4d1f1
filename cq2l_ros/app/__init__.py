"""The application layer: what the package does, as typed requests and functions.

The ``cq2l`` command (``cli.py``) parses its arguments into these requests and calls these
functions; the study, the sweeps and the QPU study call them in-process. Bad input is a
``cq2l_ros.errors.Cq2lError``. Nothing here parses an argv or builds an ``argparse.Namespace``.
"""
