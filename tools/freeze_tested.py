"""Write ``constraints/tested.txt``: the installed version of every package in qpbench's
dependency closure (its requirements, with the ``test``, ``docs`` and ``release`` extras, and
theirs, recursively, for this interpreter's platform markers), as ``name==version`` lines.

Run it in the environment the committed reports and CI were made with::

    python tools/freeze_tested.py > constraints/tested.txt

A package the closure names but this environment lacks is reported on stderr and left out."""

from __future__ import annotations

import sys
from importlib import metadata

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

EXTRAS = ("test", "docs", "release")


def closure(root: str = "qpbench", extras: tuple[str, ...] = EXTRAS) -> dict[str, str]:
    """``{canonical name: installed version}`` of ``root``'s dependency closure."""
    found: dict[str, str] = {}
    todo = [(root, set(extras))]
    while todo:
        name, wanted = todo.pop()
        try:
            dist = metadata.distribution(name)
        except metadata.PackageNotFoundError:
            print(f"not installed: {name}", file=sys.stderr)
            continue
        key = canonicalize_name(dist.metadata["Name"])
        if key in found and not wanted:
            continue
        found[key] = dist.version
        for line in dist.requires or []:
            req = Requirement(line)
            if req.marker is None or any(req.marker.evaluate({"extra": e}) for e in wanted or {""}):
                if canonicalize_name(req.name) not in found or req.extras:
                    todo.append((req.name, set(req.extras)))
    found.pop(canonicalize_name(root), None)
    return found


if __name__ == "__main__":
    print("# qpbench's dependency closure at the versions CI and the committed reports were made with")
    print("# (python tools/freeze_tested.py > constraints/tested.txt; docs/getting-started.md)")
    for key, version in sorted(closure().items()):
        print(f"{key}=={version}")
