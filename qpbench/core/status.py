"""The statuses of a step's solve and of a rollout, shared by every layer.

- ``solved``: the backend returned a finite answer that passed qpbench's checks;
- ``failed``: it raised, returned nothing usable, overran its budget or changed its input;
- ``diverged``: the closed loop passed its divergence thresholds (``simulation.divergence_*``);
- ``infeasible``: the backend reported the step infeasible (a hard limited task, qpbench.model.limited_task);
- ``iteration-limit``: an iterative backend stopped at its iteration budget (its own setting,
  ``Backend.iteration_setting``) and returned its current iterate; the real-time closed loop
  (``[realtime] iterations``) applies that iterate, every other use counts it as unsolved;
- ``not-applicable``: the rollout was labelled, not run (a noise channel or limits the backend lacks).
"""

SOLVED, FAILED, DIVERGED, INFEASIBLE = "solved", "failed", "diverged", "infeasible"
ITERATION_LIMIT = "iteration-limit"

#: Status of a rollout whose noise channel does not exist in its backend (labelled, not run).
NOT_APPLICABLE = "not-applicable"

#: Every status a step's solve may have.
STATUSES = (SOLVED, FAILED, DIVERGED, INFEASIBLE, ITERATION_LIMIT)
