"""The numerical programmes behind the ambiguity sets, over plain arrays.

Each module takes numpy arrays and returns numpy arrays (or small records of
them); none knows an embedding, a problem or an ambiguity-set specification:

- :mod:`~kdrc.solvers.mmd_support`: the exact MMD ball on a finite support
  (batched interior-point methods with certified primal and dual bounds);
- :mod:`~kdrc.solvers.support_path`: the same along a path of query states;
- :mod:`~kdrc.solvers.path_workers`: worker processes that own such paths;
- :mod:`~kdrc.solvers.moment`: the moment set's linear programmes.
"""
