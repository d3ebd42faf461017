"""``qpbench robustness PROBLEM``: task metrics against noise amplitude, per noise model and
channel (:func:`qpbench.apps.robustness.run_robustness`; printed by
:func:`qpbench.report.console.print_robustness`)."""

from __future__ import annotations

import sys
from pathlib import Path

from qpbench.cli.common import (
    RESULTS,
    default_out,
    force_option,
    guard,
    guard_options,
    load,
    problem_options,
    progress_bar,
    resolve,
    say,
    shown,
    solvers_help,
)
from qpbench.core.errors import QPBenchError


def add_parser(sub) -> None:
    """The ``robustness`` subcommand's parser."""
    rob = sub.add_parser("robustness", help="task metrics against noise amplitude, per model and channel")
    problem_options(rob)
    rob.add_argument("--solvers", default="paper", help=solvers_help() + " (default: paper)")
    rob.add_argument("--models", default="constant,linear", help="noise models (constant, linear, uniform, gaussian)")
    rob.add_argument(
        "--channels",
        default="dynamics,acceleration",
        help="dynamics, acceleration, measurement; actuator, sensor (mujoco plant)",
    )
    rob.add_argument("--amplitudes", default="0.1,1,10", help="comma-separated amplitudes")
    rob.add_argument("--out", help=f"output directory (default: {RESULTS}/<problem>-robustness/)")
    force_option(rob, "another problem's output or other files")
    guard_options(rob)
    rob.set_defaults(func=cmd_robustness)


def floats(text: str, name: str) -> list[float]:
    """``--name``'s comma-separated numbers (a :class:`QPBenchError` naming the option otherwise)."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise QPBenchError(f"--{name} must be comma-separated numbers, got {text!r}") from None


def cmd_robustness(args) -> int:
    """Run the study of ``args``, print its tables, name each failed run on stderr; exit status 3
    when one failed or diverged."""
    from qpbench.apps.robustness import run_robustness
    from qpbench.report.console import print_robustness

    problem = load(args)
    entries = resolve(args, problem)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    channels = [c.strip() for c in args.channels.split(",") if c.strip()]
    amplitudes = floats(args.amplitudes, "amplitudes")
    out = Path(args.out) if args.out else default_out(f"{problem.name}-robustness")
    total = len(models) * len(channels) * len(amplitudes) * len(entries)
    bar = progress_bar(total, f"robustness {problem.name}", shown(args), unit="run")
    try:
        table, theory = run_robustness(
            problem,
            entries,
            models,
            channels,
            amplitudes,
            out,
            guard(args),
            args.threads,
            args.force,
            progress=lambda: bar.update(1),
            say=say,
        )
    finally:
        bar.close()
    print_robustness(table, theory)
    print(f"wrote {out}/report.md, robustness.csv and figures/")
    failed = table[table["status"].isin(["failed", "diverged"])]
    for _, row in failed.iterrows():
        print(
            f"qpbench: {row['solver']} ({row['model']} noise of amplitude {row['amplitude']:g} on the "
            f"{row['channel']} channel): {row['status']}: {row['reason']}",
            file=sys.stderr,
        )
    return 3 if len(failed) else 0
