"""What a run imports: the heavy optional modules only where the run uses them (ARCHITECTURE.md,
the deferred imports). ``qpbench run``'s modules and a kinematic plant load neither MuJoCo (nor
its GLFW) nor cvxpy nor Dask; a MuJoCo plant loads MuJoCo when it is made."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

RUN = """
import json, sys
import qpbench
import qpbench.apps.orchestrate  # what qpbench run imports, the report's renderers with it
from qpbench.model.instance import instantiate
from qpbench.model.plants import make_plant
problem = qpbench.load_problem({problem!r}, ["time.duration=0.004"])
plant = make_plant(problem, instantiate(problem), 3)
print(json.dumps({{"plant": type(plant).__name__,
                  "loaded": sorted(m for m in {heavy!r} if m in sys.modules)}}))
"""
HEAVY = ("mujoco", "glfw", "cvxpy", "dask", "distributed")


def _run(problem: str, tmp_path) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", RUN.format(problem=problem, heavy=HEAVY)],
        capture_output=True,
        text=True,
        env=dict(os.environ),  # (numba's cache as the tests have it: the kernels compiled once)
        cwd=tmp_path,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_a_kinematic_run_imports_no_mujoco_cvxpy_or_dask(tmp_path):
    got = _run("three-axis-circle", tmp_path)
    assert got == {"plant": "KinematicPlant", "loaded": []}


@pytest.mark.slow  # the default run stays under four minutes; run with -m slow
def test_a_mujoco_plant_loads_mujoco_when_asked_for(tmp_path):
    got = _run("pentagram-mujoco", tmp_path)
    assert got["plant"] == "MujocoPlant" and "mujoco" in got["loaded"]
    assert not {"cvxpy", "dask", "distributed"} & set(got["loaded"])
