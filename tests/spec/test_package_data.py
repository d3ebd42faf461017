"""The built-in problem and solver files live in the repository's top-level ``problems/`` and
``solvers/`` folders and are installed as ``qpbench.problems`` and ``qpbench.solvers``."""

from pathlib import Path

import qpbench
from qpbench.engine.solver_config import shipped_configs
from qpbench.spec.problem import builtin_problem_names

ROOT = Path(__file__).resolve().parents[2]


def _stems(folder: Path) -> list[str]:
    return sorted(p.stem for p in folder.glob("*.toml"))


def test_top_level_folders_are_what_the_package_reads():
    for name in ("problems", "solvers"):
        folder = ROOT / name
        assert folder.is_dir() and not folder.is_symlink(), f"{folder} must be a real folder"
        # In the source tree, a folder of the same name inside the package would shadow the
        # mapping of the editable install (a non-editable install does have one).
        package = Path(qpbench.__file__).resolve().parent
        assert package != ROOT / "qpbench" or not (package / name).exists(), (
            f"qpbench/{name}/ exists: built-in {name} files go in the top-level {name}/ folder"
        )
    assert builtin_problem_names() == _stems(ROOT / "problems")
    assert shipped_configs() == _stems(ROOT / "solvers")
    assert {"pentagram", "point-to-point", "three-axis-circle"} <= set(builtin_problem_names())
