"""Every report qpbench writes, rendered from the files of an output directory.

- :mod:`qpbench.report.markdown`: the Markdown helpers every section uses;
- :mod:`qpbench.report.run`: a run directory (``qpbench run``): its records, its tables and
  ``report.md`` (closed loop, open loop, theory against measurement, figures);
- :mod:`qpbench.report.limits`, :mod:`qpbench.report.distributed`: the sections of a run's report
  for problems with joint limits and for the distributed solvers;
- :mod:`qpbench.report.figures`: the figures;
- :mod:`qpbench.report.robustness`: a robustness directory (``qpbench robustness``);
- :mod:`qpbench.report.sweep`: a sweep directory (``qpbench sweep``);
- :mod:`qpbench.report.bench`: ``bench.md`` (``qpbench bench``);
- :mod:`qpbench.report.reference`: the committed form of a reference report.
"""
