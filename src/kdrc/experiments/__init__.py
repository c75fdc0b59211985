"""The paper's experiments, run end to end: data, problem files, results, ground truth.

:func:`kdrc.experiments.tcl.reproduce_tcl` is ``kdrc reproduce tcl``.  Nothing is
imported here: ``import kdrc.experiments.tcl`` for the experiment.
"""
