"""The conformance suite: "do the solvers agree?".

:mod:`qpbench.apps.testing.conformance` holds the checks; :mod:`qpbench.apps.testing.plugin` is a pytest
plugin (entry point ``pytest11``) that runs them on any registered backend::

    pytest --qpbench-backend NAME [--qpbench-backend NAME2 ...] [--qpbench-config FILE.toml]

:mod:`qpbench.apps.testing.runner` runs the same checks without pytest (``qpbench conformance NAME``).
"""
