"""Studies: the Monte-Carlo study of global convergence, its runs, its report, and the path to a Dask cluster.

- :mod:`.study`: :class:`~.study.StudySpec` (cells, runs, seeds; validated), its dict form, the critical points the
  near-critical family starts from.
- :mod:`.starts`: the draws of a run's start (random and near-critical), a pure function of (spec, cell, run).
- :mod:`.task`: one run of a study (``run_task``, ``run_one``, ``run_critical``), its record, the timing fields.
- :mod:`.cells`: records → cells (converged fraction, convergence times, the relative criterion under noise).
- :mod:`.runs`: running a study's tasks exactly once: the record log (resume), local worker processes, progress,
  Ctrl-C, the code fingerprint.
- :mod:`.cluster`: the Dask backend (``vslam_study --scheduler``): workers checked, a lost worker survived.
- :mod:`.report`: the results page (``docs/results.md``) and its figures.
"""

__all__ = ['cells', 'cluster', 'report', 'runs', 'starts', 'study', 'task']
