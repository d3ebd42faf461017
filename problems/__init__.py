"""The built-in problem files (TOML). They live in ``problems/`` at the repository's top level
and are installed as the package ``qpbench.problems`` (``package-dir`` in ``pyproject.toml``).
See :func:`qpbench.problem.builtin_problem_names`."""
