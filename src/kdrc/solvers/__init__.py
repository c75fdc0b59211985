"""The numerical programmes behind the ambiguity sets, over plain arrays.

Each module takes numpy arrays and returns numpy arrays (or small records of
them); none knows an embedding, a problem or an ambiguity-set specification:

- :mod:`~kdrc.solvers.mmd_support`: the exact MMD ball on a finite support
  (batched interior-point methods with certified primal and dual bounds);
- :mod:`~kdrc.solvers.support_path`: the same along a path of query states;
- :mod:`~kdrc.solvers.path_workers`: worker processes that own such paths;
- :mod:`~kdrc.solvers.moment`: the moment set's linear programmes.

The private modules hold their parts: ``_ipm`` (batched interior-point methods),
``_colgen`` (cells, pools, the restricted ball problem), ``_support_records``
(result record, shared checks) and ``_support_problem`` behind ``mmd_support``;
``_moment_highs`` (HiGHS LPs), ``_moment_simplex`` (the scalar revised simplex)
and ``_moment_1d`` (its certified driver) behind ``moment``.
"""
