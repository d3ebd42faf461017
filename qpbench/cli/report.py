"""``qpbench report DIR``: re-render ``report.md`` and the figures from a directory's saved
results (:func:`qpbench.apps.rerender.rerender`)."""

from __future__ import annotations


def add_parser(sub) -> None:
    """The ``report`` subcommand's parser."""
    rep = sub.add_parser("report", help="re-render report.md and the figures from saved results")
    rep.add_argument("results", help="a run, robustness or sweep output directory")
    rep.set_defaults(func=cmd_report)


def cmd_report(args) -> int:
    """Re-render ``args.results`` and say which report it wrote."""
    from qpbench.apps.rerender import rerender

    print(f"re-rendered {rerender(args.results)}")
    return 0
