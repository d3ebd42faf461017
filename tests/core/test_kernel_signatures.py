"""The compiled kernels take their run's constants as a workspace and their step's data in a few
grouped arguments: no kernel of the package has more than :data:`LIMIT` parameters; and a
process counts what it pays for compiling them (``run.json``'s ``kernel_compilation``)."""

import ast
from pathlib import Path

import numba
import numpy as np

import qpbench
from qpbench.core import _jit
from qpbench.core.compile_clock import compile_record

LIMIT = 12
#: the decorators that compile a function: numba's own and the package's wrappers (core/_jit.py)
COMPILERS = {"njit", "jit", "kernel", "reduction_kernel", "inline_kernel", "generated_jit", "vectorize", "guvectorize"}


def _name(decorator: ast.expr) -> str | None:
    if isinstance(decorator, ast.Call):
        decorator = decorator.func
    if isinstance(decorator, ast.Attribute):
        return decorator.attr
    if isinstance(decorator, ast.Name):
        return decorator.id
    return None


def _parameters(function: ast.FunctionDef) -> int:
    a = function.args
    return len(a.posonlyargs) + len(a.args) + len(a.kwonlyargs) + (a.vararg is not None) + (a.kwarg is not None)


def kernels(package: Path) -> list[tuple[str, int]]:
    """``(file:line name, parameter count)`` of every compiled function under ``package``."""
    out = []
    for path in sorted(package.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef) and any(_name(d) in COMPILERS for d in node.decorator_list):
                out.append((f"{path.relative_to(package.parent)}:{node.lineno} {node.name}", _parameters(node)))
    return out


def test_no_kernel_has_more_than_twelve_parameters():
    found = kernels(Path(qpbench.__file__).parent)
    assert len(found) > 40  # the scan sees the package's kernels (57 when this was written)
    over = [f"{where} ({count})" for where, count in found if count > LIMIT]
    assert not over, f"kernels over {LIMIT} parameters (group the step's data, constants into a workspace): {over}"


def test_the_scan_finds_a_long_kernel_under_each_decorator(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    params = ", ".join(f"a{i}" for i in range(13))
    (package / "m.py").write_text(
        "import numba\nfrom qpbench.core._jit import kernel\n"
        f"@kernel\ndef one({params}): pass\n"
        f"@numba.njit(cache=True)\ndef two({params}): pass\n"
        f"@numba.jit\ndef three({params}): pass\n"
        f"def plain({params}): pass\n"
    )
    assert sorted(name.split()[-1] for name, count in kernels(package) if count > LIMIT) == ["one", "three", "two"]


def test_a_compilation_is_counted():
    before = compile_record()

    @numba.njit(cache=False)
    def doubled(x):
        return 2.0 * x

    assert doubled(np.ones(3)).sum() == 6.0
    after = compile_record()
    assert after["kernels_compiled"] >= before["kernels_compiled"] + 1
    assert after["compile_s"] > before["compile_s"] and after["compile_cpu_s"] > before["compile_cpu_s"]
    assert _jit.TOTALS["depth"] == 0  # every compilation that started has ended
