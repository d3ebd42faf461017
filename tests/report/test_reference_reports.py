"""The committed reference reports are lean and consistent: each report.md links only to files
that are in the tree, the step records and per-solver figure sets are left out
(:mod:`qpbench.report.reference`), and re-rendering a pruned report says what is missing."""

import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from qpbench.analysis.metrics import SOLUTION_TOLERANCE
from qpbench.apps.sweep import load_sweep
from qpbench.cli import main
from qpbench.report.reference import NOTE_HEADING, headline_figures, prune

ROOT = Path(__file__).resolve().parents[2]
REPORTS = ROOT / "reports"
LINK = re.compile(r"\]\((?P<target>[^)#\s]+)\)")


def _tracked(folder: Path) -> list[Path] | None:
    """The files of ``folder`` under version control (None outside a git checkout)."""
    if shutil.which("git") is None:
        return None
    listing = subprocess.run(["git", "ls-files", "-z", str(folder)], cwd=ROOT, capture_output=True)
    if listing.returncode != 0:
        return None
    return [ROOT / name for name in listing.stdout.decode().split("\0") if name]


def _links(report: Path) -> list[str]:
    return [m["target"] for m in LINK.finditer(report.read_text()) if "://" not in m["target"]]


@pytest.mark.skipif(not REPORTS.is_dir(), reason="no reports/ folder (not a source checkout)")
def test_committed_reports_link_only_committed_files():
    tracked = _tracked(REPORTS)
    if tracked is None:
        pytest.skip("not a git checkout")
    tracked_set = set(tracked)
    reports = [p for p in tracked if p.name == "report.md"]
    assert len(reports) >= 6
    for report in reports:
        for target in _links(report):
            assert (report.parent / target).resolve() in tracked_set, f"{report}: links {target}, not committed"
    assert not [p for p in tracked if p.suffix == ".parquet"], "step records are not committed"
    assert not [p for p in tracked if p.suffix == ".toml"], "inputs (sweep files) live outside reports/"
    size = sum(p.stat().st_size for p in tracked)
    # small: Markdown, small CSVs and headline figures, about 300 kB a report at most (21 reports and
    # the bench: about 165 kB each on average; the bulk records a run writes are tens of MB)
    assert size < 4_000_000, f"reports/ holds {size / 1e6:.2f} MB; keep it under 4 MB"
    per_report: dict[str, int] = {}
    for p in tracked:
        top = p.relative_to(REPORTS).parts[0]
        per_report[top] = per_report.get(top, 0) + p.stat().st_size
    large = {name: n for name, n in per_report.items() if n > 300_000}
    assert not large, f"reports over 300 kB (prune them: python -m qpbench.report.reference DIR): {large}"


def test_sweep_file_lives_in_sweeps():
    sweep = load_sweep(ROOT / "sweeps" / "paper-tasks.toml")
    assert len(sweep.cells) == 3 * 2 * 2


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_prune_keeps_the_headline_and_report_says_what_is_missing(tmp_path, capsys):
    out = tmp_path / "run"
    assert (
        main(
            [
                "run",
                "pentagram",
                "--solvers",
                "exact,osqp",
                "--out",
                str(out),
                "--quiet",
                "--no-cache",
                "--set",
                "time.duration=0.05",
            ]
        )
        == 0
    )
    figures = {p.name for p in (out / "figures").iterdir()}
    assert {"fig3_osqp.png", "fig4_osqp.png", "fig3_exact.png"} <= figures
    before = set(_links(out / "report.md"))
    removed = prune(out, command="qpbench run pentagram --solvers exact,osqp")
    assert {p.name for p in removed} == {
        "steps.parquet",
        "arms.parquet",
        "open_loop.parquet",
        "fig3_osqp.png",
        "fig4_osqp.png",
    }
    kept = headline_figures(out)
    assert kept == {
        "fig3_exact.png",
        "fig4_exact.png",
        "runtime_closed_loop.png",
        "runtime_open_loop.png",
        "accuracy_runtime.png",
    }
    text = (out / "report.md").read_text()
    links = set(_links(out / "report.md"))
    assert links == before - {"figures/fig3_osqp.png", "figures/fig4_osqp.png"}
    assert all((out / target).is_file() for target in links)
    assert NOTE_HEADING in text and "`qpbench run pentagram --solvers exact,osqp`" in text
    assert "| osqp |" in text  # the tables keep every solver
    assert prune(out) == [] and (out / "report.md").read_text() == text  # idempotent
    capsys.readouterr()
    assert main(["report", str(out)]) == 2
    err = capsys.readouterr().err
    assert "steps.parquet is not here" in err and "Traceback" not in err
    assert (out / "report.md").read_text() == text  # the committed form is left as it was


def test_prune_keeps_the_limits_figures_and_stores_palette_pngs(tmp_path):
    """The limited problems' headline figures (joints against their limits, the active-set
    timeline) are kept; every kept figure is stored as a smaller palette PNG that still shows
    the same picture (each pixel within the quantisation's error)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from PIL import Image

    from qpbench.report.reference import compact_png

    run = tmp_path / "run"
    (run / "figures").mkdir(parents=True)
    (run / "summary.csv").write_text("solver,status\nexact-structured,solved\n")
    names = ["limits_usage.png", "active_set_timeline.png", "fig3_exact-structured.png", "fig3_osqp.png"]
    t = np.linspace(0, 20, 2000)
    for k, name in enumerate(names):
        fig, ax = plt.subplots(figsize=(6, 3), dpi=100)
        ax.plot(t, np.sin(t * (k + 1)), t, np.minimum(np.cos(t), 0.5))
        fig.savefig(run / "figures" / name)
        plt.close(fig)
    lines = [f"### {name}\n\n![{name}](figures/{name})\n" for name in names]
    (run / "report.md").write_text("# report\n\n" + "\n".join(lines))
    before = {name: np.asarray(Image.open(run / "figures" / name).convert("RGB"), dtype=int) for name in names}
    sizes = {name: (run / "figures" / name).stat().st_size for name in names}
    removed = prune(run)
    assert [p.name for p in removed] == ["fig3_osqp.png"]
    for name in names[:3]:
        path = run / "figures" / name
        with Image.open(path) as image:
            assert image.mode == "P"
            after = np.asarray(image.convert("RGB"), dtype=int)
        assert path.stat().st_size < sizes[name]
        error = np.abs(after - before[name])
        assert error.mean() < 1.0 and error.max() <= 64  # 256 of the picture's colours: edges move a little
    assert not compact_png(run / "figures" / names[0])  # already a palette: left as it is


#: the reference reports made from a built-in problem with overrides (README, "Reference reports")
REPORT_OVERRIDES = {"pentagram-mujoco-robustness": ["time.duration=5"]}


@pytest.mark.parametrize("run_json", sorted(REPORTS.glob("*/run.json")), ids=lambda path: path.parent.name)
def test_committed_reports_are_of_the_shipped_problems(run_json):
    """Each committed reference report is of the problem qpbench ships today: the problem it
    recorded (``resolved_problem``) reads back to the hash it recorded, and that hash is the
    built-in problem's (with the overrides its command names). A problem file or format that
    changed without the report being regenerated fails here, naming the directory."""
    import json

    from qpbench.spec.problem import load_problem, problem_from_dict

    meta = json.loads(run_json.read_text())
    recorded = meta["problem_hash"]
    assert problem_from_dict(meta["resolved_problem"], source=str(run_json)).hash == recorded, (
        f"{run_json.parent}: its recorded problem no longer reads to its hash; regenerate the report"
    )
    shipped = load_problem(meta["problem"], REPORT_OVERRIDES.get(run_json.parent.name)).hash
    assert shipped == recorded, (
        f"{run_json.parent} is of problem hash {recorded[:12]}, the shipped {meta['problem']} is {shipped[:12]}: "
        "regenerate it with the command its report.md names"
    )


@pytest.mark.parametrize("table", sorted(REPORTS.glob("*/open_loop.csv")), ids=lambda path: path.parent.name)
def test_committed_open_loop_tables_follow_the_success_rule(table):
    """Each committed open-loop table was judged by qpbench's check of the answers
    (:func:`qpbench.analysis.metrics.step_success`), not by the backends' word: it has the
    backend's claim beside it (``reported_solved_rate``), a row whose largest answered error is
    past the tolerance has failed steps, and ``failed_steps`` counts what ``success_rate`` misses."""
    frame = pd.read_csv(table)
    assert "reported_solved_rate" in frame.columns, f"{table.parent}: judged by an older rule; regenerate it"
    judged = frame[frame["success_rate"].notna()]
    off = judged[judged["primal_error_rel_max"] > SOLUTION_TOLERANCE]
    assert (off["success_rate"] < 1).all(), f"{table.parent}: {list(off['solver'])} off the solution but 'successful'"
    missed = np.rint(judged["steps"] * (1 - judged["success_rate"])).astype(int)
    assert (missed == judged["failed_steps"]).all(), f"{table.parent}: failed_steps and success_rate disagree"
