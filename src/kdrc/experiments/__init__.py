"""The paper's experiments, run end to end: data, problem files, results, ground truth.

:func:`kdrc.experiments.tcl.reproduce_tcl` is ``kdrc reproduce tcl``;
:func:`kdrc.experiments.sweep.plan_sweep` is ``kdrc sweep`` (a parameter sweep of a
problem file).  Nothing is imported here: ``import kdrc.experiments.tcl`` (or
``.sweep``) for what you need.
"""
