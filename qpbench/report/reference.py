"""The committed form of a reference report (the directories under ``reports/``).

A run directory written by ``qpbench run`` holds its step records (``steps.parquet``,
``open_loop.parquet``) and a figure set per solver, several MB in all. The repository keeps
only what a reader needs: ``report.md``, the CSV tables, ``run.json`` and the headline figures.

Headline figures: the runtime distributions (``runtime_*.png``), accuracy against runtime
(``accuracy_runtime.png``), the robustness curves (``robustness_*.png``), the performance
profiles (``performance_profile.png``), the limited problems' joints against their limits and
active-set timeline (``limits_usage.png``, ``active_set_timeline.png``), and the paper's figures (``fig1_``, ``fig3_``,
``fig4_*.png``) of one solver: ``exact`` when it ran, else the first solver of ``summary.csv``
that has them.

:func:`prune` removes the rest and rewrites ``report.md`` so that it links only to the files
kept, with a note naming the command that regenerates the others. ``.gitignore`` keeps the
removed kinds of file out of the repository when a report is regenerated. Run it as
``python -m qpbench.report.reference DIR [DIR ...] [--command "qpbench run ..."]``. The kept figures are
stored as 256-colour palette PNGs (:func:`compact_png`) when that is smaller.
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

from PIL import Image

from qpbench.core.atomic import write_with
from qpbench.engine.rundir import REFERENCE_NOTE_HEADING, STEP_RECORDS

RECORDS = STEP_RECORDS
HEADLINE_PATTERNS = (
    "runtime_*.png",
    "accuracy_runtime.png",
    "robustness_*.png",
    "performance_profile.png",
    "limits_usage.png",  # the limited problems' joints against their limits (qpbench.report.limits)
    "active_set_timeline.png",
)
PAPER_FIGURE = re.compile(r"fig\d_(?P<solver>.+)\.png$")
NOTE_HEADING = REFERENCE_NOTE_HEADING  # what qpbench.engine.rundir.reference_report recognises
_IMAGE = re.compile(r"^!\[[^\]]*\]\(figures/(?P<name>[^)]+)\)\s*$")


def _safe(label: str) -> str:
    """A solver label as :mod:`qpbench.report` writes it in figure names."""
    return label.replace(":", "-").replace(" ", "_").replace("(", "").replace(")", "")


def headline_solver(run_dir: Path) -> str | None:
    """The solver whose paper figures are kept: ``exact`` when it has them, else the first
    solver of ``summary.csv`` that has (a solver that did not run, such as ``exact`` under noise
    in the dynamics channel, has none). The name is as it appears in the figure names."""
    summary = run_dir / "summary.csv"
    if not summary.is_file():
        return None
    with summary.open(newline="") as handle:
        solvers = [_safe(row["solver"]) for row in csv.DictReader(handle)]
    drawn = {m["solver"] for p in (run_dir / "figures").glob("fig*_*.png") if (m := PAPER_FIGURE.match(p.name))}
    ranked = (["exact"] if "exact" in solvers else []) + solvers
    return next((solver for solver in ranked if solver in drawn), None)


def headline_figures(run_dir: str | Path) -> set[str]:
    """The names of the figures of ``run_dir/figures`` that the repository keeps."""
    run_dir = Path(run_dir)
    figures = run_dir / "figures"
    if not figures.is_dir():
        return set()
    kept = {p.name for pattern in HEADLINE_PATTERNS for p in figures.glob(pattern)}
    solver = headline_solver(run_dir)
    kept |= {p.name for p in figures.glob("fig*_*.png") if (m := PAPER_FIGURE.match(p.name)) and m["solver"] == solver}
    return kept


def prune(run_dir: str | Path, command: str | None = None) -> list[Path]:
    """Remove the step records and the non-headline figures of ``run_dir``; rewrite its
    ``report.md`` to link only to what is kept. Returns the removed files. Idempotent."""
    run_dir = Path(run_dir)
    if not (run_dir / "report.md").is_file():
        raise FileNotFoundError(f"{run_dir}: no report.md here; is this a qpbench output directory?")
    kept = headline_figures(run_dir)
    removed = [run_dir / name for name in RECORDS if (run_dir / name).is_file()]
    figures = run_dir / "figures"
    if figures.is_dir():
        removed += sorted(p for p in figures.iterdir() if p.is_file() and p.name not in kept)
    for path in removed:
        path.unlink()
    if figures.is_dir():
        for name in sorted(kept):
            compact_png(figures / name)
    report = run_dir / "report.md"
    report.write_text(_rewrite(report.read_text(), kept, [p.name for p in removed], command))
    return removed


def compact_png(path: Path, colours: int = 256) -> bool:
    """Store the figure ``path`` as a palette PNG of at most ``colours`` colours (matplotlib's
    line plots use few colours; this divides their size by about three) when that is smaller.
    Returns whether the file was rewritten (atomically). A palette image is left as it is."""

    with Image.open(path) as image:
        if image.mode == "P":
            return False
        palette = image.convert("RGB").quantize(colors=colours, method=Image.Quantize.MEDIANCUT)
    size = path.stat().st_size
    written: list[int] = []

    def save(tmp: Path) -> None:
        palette.save(tmp, format="PNG", optimize=True)
        written.append(tmp.stat().st_size)
        if written[0] >= size:
            raise _NotSmaller

    try:
        write_with(path, save)
    except _NotSmaller:
        return False
    return True


class _NotSmaller(Exception):
    """The palette form of a figure is not smaller than the original (kept as it is)."""


def _rewrite(text: str, kept: set[str], removed: list[str], command: str | None) -> str:
    """``text`` without the image blocks (``### caption``, blank line, image) of figures not in
    ``kept``, and with the note on what is not kept (once)."""
    lines = text.split("\n")
    out: list[str] = []
    dropped: list[str] = []
    for line in lines:
        match = _IMAGE.match(line)
        if match and match["name"] not in kept:
            dropped.append(match["name"])
            # drop the caption heading and the blank line before the image
            while out and (out[-1] == "" or out[-1].startswith("### ")):
                heading = out.pop().startswith("### ")
                if heading:
                    break
            continue
        out.append(line)
    text = re.sub(r"\n{3,}", "\n\n", "\n".join(out)).rstrip("\n") + "\n"
    if NOTE_HEADING in text or not (dropped or removed):
        return text
    records = [name for name in removed if name.endswith(".parquet")]
    figures = sorted(set(dropped) | {name for name in removed if name.endswith(".png")})
    how = f"`{command}`" if command else "the command given for this report in the README (*Reading a report*)"
    parts = []
    if records:
        parts.append("the step records (" + ", ".join(f"`{name}`" for name in records) + ")")
    if figures:
        matches = [m for name in figures if (m := PAPER_FIGURE.match(name))]
        kinds = sorted({name.split("_", 1)[0] for name in figures})
        solvers = sorted({m["solver"] for m in matches})
        parts.append(
            "the figures "
            + ", ".join(f"`figures/{kind}_*.png`" for kind in kinds)
            + (" of " + ", ".join(solvers) if len(matches) == len(figures) else "")
        )
    note = [
        NOTE_HEADING,
        "",
        "This is the committed form of the report: its tables, `run.json` and the headline figures. "
        + _sentence(" and ".join(parts))
        + f" are not kept in the repository; {how} regenerates them with the rest of the report. "
        "`qpbench report` needs the step records to redraw the figures.",
        "",
    ]
    return text + "\n" + "\n".join(note)


def _sentence(text: str) -> str:
    return text[:1].upper() + text[1:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m qpbench.report.reference", description=__doc__.split("\n\n")[0])
    parser.add_argument("dirs", nargs="+", help="report directories to prune")
    parser.add_argument("--command", help="the command that regenerates the report (named in report.md)")
    args = parser.parse_args(argv)
    for run_dir in args.dirs:
        try:
            removed = prune(run_dir, args.command)
        except FileNotFoundError as exc:
            print(f"qpbench.report.reference: error: {exc}", file=sys.stderr)
            return 2
        print(f"{run_dir}: removed {len(removed)} file(s), kept {sorted(headline_figures(run_dir))}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
