"""``qpbench bench``: measure qpbench's own speed and its backends' (:func:`qpbench.apps.bench.suite.run_bench`),
writing ``STEM.md`` and ``STEM.json``."""

from __future__ import annotations

import os
from pathlib import Path

from qpbench.cli.common import RESULTS


def add_parser(sub) -> None:
    """The ``bench`` subcommand's parser."""
    bench = sub.add_parser("bench", help="measure qpbench's own speed and its backends' (medians, ratios)")
    bench.add_argument(
        "--out",
        default=str(RESULTS / "bench"),
        help=f"output stem: writes STEM.md and STEM.json (default {RESULTS}/bench; the reference is reports/bench)",
    )
    bench.add_argument("--quick", action="store_true", help="fewer steps and sizes (a smoke run)")
    bench.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    """Check that ``--out``'s two files can be written (before minutes of timing), run the bench,
    print ``STEM.md``; exit status 1 when nothing was measured."""
    from qpbench.apps.bench.suite import run_bench
    from qpbench.engine.rundir import OutputDirectoryError, refuse_own_files

    out = Path(args.out).absolute()
    for path in (out.with_suffix(".md"), out.with_suffix(".json")):  # before minutes of timing, not after
        refuse_own_files(path)
        if path.is_dir():
            raise OutputDirectoryError(f"{path}: --out {args.out} would write this file, which is a directory")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputDirectoryError(f"{out.parent}: --out cannot be written here ({exc.strerror or exc})") from None
    if not os.access(out.parent, os.W_OK):
        raise OutputDirectoryError(f"{out.parent}: --out is not writable; choose a writable --out")
    results = run_bench(out, quick=args.quick)
    print((out.with_suffix(".md")).read_text())
    print(f"wrote {out.with_suffix('.md')} and {out.with_suffix('.json')}")
    return 0 if results else 1
