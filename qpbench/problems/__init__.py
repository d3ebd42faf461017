"""The built-in problem files (TOML), installed with the package; ``problems/`` at the
repository's top level points here. See :func:`qpbench.problem.builtin_problem_names`."""
