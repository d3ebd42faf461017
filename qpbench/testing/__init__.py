"""The conformance suite: "do the solvers agree?".

:mod:`qpbench.testing.conformance` holds the checks; :mod:`qpbench.testing.plugin` is a pytest
plugin (entry point ``pytest11``) that runs them on any registered backend::

    pytest --qpbench-backend NAME [--qpbench-backend NAME2 ...] [--qpbench-config FILE.toml]

:mod:`qpbench.testing.runner` runs the same checks without pytest (``qpbench conformance NAME``).
"""
