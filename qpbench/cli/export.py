"""``qpbench export PROBLEM --out DIR``: write the QP sequence of a closed-loop run, solved by the
exact backend (:func:`qpbench.apps.export.export_sequence`)."""

from __future__ import annotations

import sys

from qpbench.cli.common import count, force_option, load, problem_options, progress_bar, shown


def add_parser(sub) -> None:
    """The ``export`` subcommand's parser."""
    export = sub.add_parser("export", help="write the QP sequence of a closed-loop run (exact solution)")
    problem_options(export)
    export.add_argument("--out", required=True, help="output directory")
    export.add_argument("--steps", type=count(0, "a non-negative integer"), metavar="K", help="export steps 0..K only")
    force_option(export, "another problem's export or other files")
    export.add_argument(
        "--qp-format",
        choices=["auto", "dense", "sparse"],
        default="auto",
        help="QP files: dense (qpsolvers' Problem.save), sparse (CSC arrays), or auto "
        "(sparse for sparse snapshots; default)",
    )
    export.set_defaults(func=cmd_export)


def cmd_export(args) -> int:
    """Export ``args``' problem into ``--out`` (staged, then committed); exit status 3 when the
    exact backend stopped before the last step."""
    from threadpoolctl import threadpool_limits

    from qpbench.apps.export import export_sequence
    from qpbench.engine.rundir import OutputDirectory

    problem = load(args)
    output = OutputDirectory(
        args.out, "export", problem.hash, force=args.force, problem_name=problem.name
    )  # checked before any work
    if output.replaces:
        print(f"qpbench: note: {output.replaces}", file=sys.stderr)
    for stale in output.removed:
        print(f"qpbench: note: removed {stale.name}, left beside --out by a run that was killed", file=sys.stderr)
    total = problem.steps if args.steps is None else min(args.steps, problem.steps)
    bar = progress_bar(total + 1, f"export {problem.name}", shown(args))
    try:
        with threadpool_limits(limits=args.threads):
            manifest = export_sequence(
                problem,
                output.staging,
                steps=args.steps,
                on_step=lambda k: bar.update(1),
                qp_format=args.qp_format,
                run_id=output.run_id,
            )
        output.commit()
    except BaseException:
        output.discard()
        raise
    finally:
        bar.close()
    print(
        f"wrote {manifest['steps']} QPs ({manifest['variables']} variables, {manifest['equalities']} "
        f"equalities) and manifest.json to {args.out}"
    )
    if manifest["status"] != "solved":
        print(
            f"qpbench: the exact backend stopped: {manifest['status']} at step {manifest['failed_step']}: "
            f"{manifest['reason']}",
            file=sys.stderr,
        )
        return 3
    return 0
