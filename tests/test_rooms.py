"""Small rooms, checked on the package's syntax trees (ARCHITECTURE.md, "Inside a layer"):

- no function longer than 80 lines (its ``def`` to its last line, decorators not counted);
- no ``to_table()`` call in ``qpbench/model/``: the model receives typed sections;
- no ``object.__setattr__`` in ``qpbench/backends/``: a backend gets its settings at construction;
- no access to another module's ``_private`` name: neither ``from m import _name`` nor
  ``x._name`` where no code of the accessing module defines ``_name`` (as a function, class,
  variable, argument or attribute it assigns); ``self._name`` and ``cls._name`` are a class's own.

What is over a rule today and owned by work in progress elsewhere stays in the explicit allowlists
below, each with its size and owner; an entry that no longer applies fails the test, so the lists
only shrink.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "qpbench"
MAX_LINES = 80

#: Functions over 80 lines, ``module: {function: lines}``: none is left, and none may be added
#: (split a long kernel into phases inlined into it, ``core._jit.inline_kernel``).
LONG_FUNCTIONS: dict[str, dict[str, int]] = {}

#: Reach-ins into another module's private names, ``module: {the access}``: none is left, and none
#: may be added (a name another module needs is public, with its docstring, in its home module).
PRIVATE_ACCESS: dict[str, set[str]] = {}

#: Leading-underscore names that are public API of the standard library.
STDLIB_PUBLIC = {"os._exit", "sys._getframe"}


def _modules() -> list[tuple[str, ast.Module]]:
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        name = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts).removesuffix(".__init__")
        out.append((name, ast.parse(path.read_text(), str(path))))
    return out


#: the package's syntax trees, parsed on first use (:func:`modules`): not at import, so that a
#: test process that collects this file without running it (an xdist worker) does not parse them
MODULES: list[tuple[str, ast.Module]] | None = None


def modules() -> list[tuple[str, ast.Module]]:
    global MODULES
    if MODULES is None:
        MODULES = _modules()
    return MODULES


def _functions(tree: ast.Module):
    return [n for n in ast.walk(tree) if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef))]


def _long_functions() -> dict[str, dict[str, int]]:
    found: dict[str, dict[str, int]] = {}
    for module, tree in modules():
        for node in _functions(tree):
            lines = node.end_lineno - node.lineno + 1
            if lines > MAX_LINES:
                found.setdefault(module, {})[node.name] = lines
    return found


def _defined(tree: ast.Module) -> set[str]:
    """Every name the module's code defines: functions, classes, variables, arguments, the
    attributes it assigns, the names it imports."""
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.add(node.name)
        elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
            names.add(node.attr)
        elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
            names.add(node.id)
        elif isinstance(node, ast.arg):
            names.add(node.arg)
    return names


def _private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _private_access() -> dict[str, set[str]]:
    found: dict[str, set[str]] = {}
    for module, tree in modules():
        defined = _defined(tree)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                for alias in node.names:
                    if _private(alias.name):
                        found.setdefault(module, set()).add(f"{node.module}.{alias.name}")
            elif isinstance(node, ast.Attribute) and _private(node.attr):
                if isinstance(node.value, ast.Name) and node.value.id in ("self", "cls"):
                    continue
                access = ast.unparse(node)
                if node.attr in defined or access in STDLIB_PUBLIC:
                    continue
                found.setdefault(module, set()).add(access)
    return found


def test_no_function_over_80_lines_outside_the_allowlist():
    found = _long_functions()
    new = {m: {f: n for f, n in fs.items() if f not in LONG_FUNCTIONS.get(m, {})} for m, fs in found.items()}
    assert not {m: fs for m, fs in new.items() if fs}, f"functions over {MAX_LINES} lines: split them"
    grown = {
        (m, f): (n, LONG_FUNCTIONS[m][f]) for m, fs in found.items() for f, n in fs.items() if n > LONG_FUNCTIONS[m][f]
    }
    assert not grown, f"allowlisted functions grew (now, allowed): {grown}"
    gone = {(m, f) for m, fs in LONG_FUNCTIONS.items() for f in fs if f not in found.get(m, {})}
    assert not gone, f"no longer over {MAX_LINES} lines: remove them from LONG_FUNCTIONS: {sorted(gone)}"


def test_the_model_receives_typed_sections():
    calls = [
        f"{module}:{node.lineno}"
        for module, tree in modules()
        if module.startswith("qpbench.model.")
        for node in ast.walk(tree)
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "to_table"
    ]
    assert not calls, f"to_table() in the model (pass the typed section): {calls}"


def test_no_backend_sets_attributes_around_its_class():
    calls = [
        f"{module}:{node.lineno}"
        for module, tree in modules()
        if module.startswith("qpbench.backends")
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and node.attr == "__setattr__"
        and isinstance(node.value, ast.Name)
        and node.value.id == "object"
    ]
    assert not calls, f"object.__setattr__ on a backend (give it the setting at construction): {calls}"


def test_no_reach_into_another_modules_private_names():
    found = _private_access()
    new = {m: sorted(a - PRIVATE_ACCESS.get(m, set())) for m, a in found.items()}
    assert not {m: a for m, a in new.items() if a}, "private names of another module: make them public or move them"
    gone = {m: sorted(a - found.get(m, set())) for m, a in PRIVATE_ACCESS.items()}
    assert not {m: a for m, a in gone.items() if a}, "no longer reached into: remove them from PRIVATE_ACCESS"


@pytest.mark.parametrize(
    "source, rule",
    [
        ("def f():\n" + "    x = 1\n" * 80, "long"),
        ("from qpbench.core.qp import _hidden\n", "private"),
        ("def f(builder):\n    return builder._P\n", "private"),
    ],
)
def test_the_checks_catch_what_they_forbid(source, rule, monkeypatch):
    """Each check fails on a module that breaks its rule (so none of them cannot fail)."""
    monkeypatch.setitem(globals(), "MODULES", [*modules(), ("qpbench.model.example", ast.parse(source))])
    check = test_no_function_over_80_lines_outside_the_allowlist if rule == "long" else None
    check = check or test_no_reach_into_another_modules_private_names
    with pytest.raises(AssertionError):
        check()


def test_the_typed_section_and_setattr_checks_catch_what_they_forbid(monkeypatch):
    bad = [
        ("qpbench.model.example", ast.parse("table = limits.to_table()\n")),
        ("qpbench.backends.example", ast.parse("object.__setattr__(backend, 'x', 1)\n")),
    ]
    monkeypatch.setitem(globals(), "MODULES", [*modules(), *bad])
    for check in (test_the_model_receives_typed_sections, test_no_backend_sets_attributes_around_its_class):
        with pytest.raises(AssertionError):
            check()
