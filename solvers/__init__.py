"""The shipped solver configuration files (TOML). They live in ``solvers/`` at the repository's
top level and are installed as the package ``qpbench.solvers`` (``package-dir`` in
``pyproject.toml``). See :mod:`qpbench.solver_config`."""
