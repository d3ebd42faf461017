"""The shipped solver configuration files (TOML), installed with the package; ``solvers/`` at the
repository's top level points here. See :mod:`qpbench.solver_config`."""
