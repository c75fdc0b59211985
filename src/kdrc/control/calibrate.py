"""The calibrated set's per-backup level chosen by simulation on the fitted model.

:func:`calibrate_level` is the opt-in, data-specific alternative to the fixed rule
:func:`kdrc.ambiguity.calibrated.backup_level`: a parametric (double) bootstrap that
treats the fitted embedding as the truth and measures which per-backup level α gives
the stated final coverage on data sets drawn from it.

1. The model T̂: from (x, a), the next state is the data's next state ``x_j⁺`` with
   probability ``w⁺_j(x, a)`` (the embedding's weights, negatives clipped to 0,
   renormalised).  Values of any policy under T̂ are exact (a Markov chain on the m
   next states), so no grid and no rollouts are needed.
2. ``replicates`` synthetic data sets: the data's states and actions, next states
   drawn from T̂.  Each is fitted with the original embedding's kernel and λ (as the
   bootstrap radius does) and solved with ``Calibrated(level=α)`` for each candidate α.
3. Coverage of α: the share of (replicate, point) pairs whose robust value lies on
   the safe side of the T̂-value of that replicate's policy (to ``tol``).  The chosen
   level is the largest candidate whose coverage is at least the confidence (the
   tightest that covers); when none does, the smallest.

What it gives: a level under which the construction covers *on the fitted model's
own law*, to the Monte Carlo error of ``replicates`` data sets.  What it does not: a
guarantee for the true system; it inherits the fitted model's errors (a double
bootstrap's usual assumption: the estimator errs about T̂ as it errs about T).
Cost: ``replicates × len(candidates)`` solves and as many policy evaluations, and
the (m + G) × M × m clipped weights in memory; meant for m up to a few thousand.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from kdrc.ambiguity.calibrated import Calibrated
from kdrc.ambiguity.calibration import check_confidence, default_queries
from kdrc.control.dp import solve
from kdrc.core.errors import InputError
from kdrc.core.transitions import Transitions
from kdrc.embedding.cme import ConditionalMeanEmbedding

__all__ = ["LevelCalibration", "calibrate_level"]


@dataclass(frozen=True)
class LevelCalibration:
    """Outcome of :func:`calibrate_level`.

    Attributes
    ----------
    spec : Calibrated
        The set at the chosen level (its ``calibration`` field says how it was chosen).
    level : float
    confidence : float
    candidates : tuple of float
    coverage : tuple of float
        Measured coverage on the fitted model per candidate.
    ratio : tuple of float
        Mean robust value / mean T̂-value of the policy, per candidate.
    replicates : int
    points : int
    seed : int
    """

    spec: Calibrated
    level: float
    confidence: float
    candidates: tuple[float, ...]
    coverage: tuple[float, ...]
    ratio: tuple[float, ...]
    replicates: int
    points: int
    seed: int

    def to_dict(self) -> dict:
        return {
            "level": self.level,
            "confidence": self.confidence,
            "candidates": list(self.candidates),
            "coverage": list(self.coverage),
            "ratio": list(self.ratio),
            "replicates": self.replicates,
            "points": self.points,
            "seed": self.seed,
        }


def _model_weights(cme: ConditionalMeanEmbedding, states: np.ndarray, actions) -> np.ndarray:
    W = np.clip(cme.weights(states, actions), 0.0, None)
    s = W.sum(axis=2, keepdims=True)
    return np.where(s > 0, W / np.where(s > 0, s, 1.0), 1.0 / W.shape[2])


def _policy_value(problem, W: np.ndarray, Z: np.ndarray, m: int, indices) -> np.ndarray:
    """Exact value under T̂ at the rows of ``Z`` (the first m are T̂'s support) of the
    policy whose action indices at stage k are ``indices(k)`` (len(Z),)."""
    terms = problem.terms(Z)
    v = terms.terminal.astype(float)
    for k in range(problem.horizon - 1, -1, -1):
        E = W @ v[:m]  # (n, M)
        q = problem.q_values(E[..., None], terms)[..., 0]
        chosen = np.take_along_axis(q, indices(k)[:, None], 1)
        v = problem.stage_values(chosen, terms)[:, 0]
    return v


def calibrate_level(
    problem,
    cme: ConditionalMeanEmbedding,
    confidence: float = 0.95,
    *,
    points=None,
    replicates: int = 10,
    candidates=(0.02, 0.05, 0.1, 0.2, 0.3, 0.5),
    levels: int = 64,
    tol: float = 0.005,
    seed: int = 0,
) -> LevelCalibration:
    """Choose the calibrated set's per-backup level by simulation on the fitted model.

    Parameters
    ----------
    problem : SafetyProblem, ReachAvoidProblem or CostProblem
    cme : ConditionalMeanEmbedding
        Fitted; each synthetic data set is fitted with its kernel and λ.
    confidence : float
        Target final coverage in (0, 1).
    points : (G, d) array, optional
        Where coverage is measured; default 40 random data states.
    replicates : int
        Synthetic data sets (>= 2).
    candidates : sequence of float
        Per-backup levels tried, each in (0, 1).
    levels : int
        ``Calibrated.levels`` of the solves.
    tol : float
        Slack of the coverage check (as in ``benchmarks/coverage.py``).
    seed : int

    Returns
    -------
    LevelCalibration
    """
    confidence = check_confidence(confidence)
    if int(replicates) != replicates or replicates < 2:
        raise InputError(f"replicates must be an integer >= 2, got {replicates!r}")
    cands = tuple(sorted(float(c) for c in candidates))
    if not cands or not all(0.0 < c < 1.0 for c in cands):
        raise InputError(f"candidates must be levels in (0, 1), got {candidates!r}")
    tr = cme.transitions_
    m = tr.m
    P = default_queries(cme, seed=seed) if points is None else np.asarray(points, dtype=float)
    P = P.reshape(-1, tr.state_dim)
    Z = np.vstack([tr.next_states, P])
    actions = problem.action_array
    W = _model_weights(cme, Z, actions)  # (m + G, M, m)
    # T̂ at the data's own (x_i, a_i): the row of a_i among the problem's actions
    match = np.all(tr.actions[:, None, :] == actions[None, :, :], axis=2)  # (m, M)
    if not match.any(axis=1).all():
        raise InputError(
            "calibrate_level: every data action must be one of the problem's actions "
            "(the fitted model draws the data's own transitions)"
        )
    act_idx = match.argmax(axis=1)
    Wx = _model_weights(cme, tr.states, actions)  # (m, M, m)
    Wx = Wx[np.arange(m), act_idx]  # (m, m)
    cum = np.cumsum(Wx, axis=1)
    refit = replace(
        cme,
        kernel=cme.kernel_,
        regularization=cme.lambda_eff_,
        convention="unscaled",
        bandwidth=None,
    )
    rng = np.random.default_rng(seed)
    sign = 1.0 if problem.maximize else -1.0
    hits = np.zeros(len(cands))
    ratios = np.zeros(len(cands))
    G = P.shape[0]
    for _ in range(int(replicates)):
        draw = rng.uniform(size=(m, 1)) * cum[:, -1:]
        j = np.minimum((cum < draw).sum(axis=1), m - 1)
        synth = Transitions(
            tr.states, tr.actions, tr.next_states[j], tr.state_names, tr.action_names
        )
        fitted = replace(refit).fit(synth)
        for c, alpha in enumerate(cands):
            spec = Calibrated(confidence, level=alpha, levels=levels)
            res = solve(problem, fitted, spec, points=P)
            robust = res.values[0, 0]

            def indices(k, res=res):
                return res.evaluate(Z, k)[1][:, 0]

            truth = _policy_value(problem, W, Z, m, indices)[m:]
            hits[c] += np.sum(sign * (truth - robust) >= -tol)
            ratios[c] += robust.mean() / truth.mean() if truth.mean() != 0 else 0.0
    coverage = hits / (replicates * G)
    ok = [c for c, cov in zip(cands, coverage, strict=True) if cov >= confidence]
    level = max(ok) if ok else cands[0]
    note = (
        f"simulation on the fitted model: {replicates} synthetic data sets, coverage "
        f"{coverage[cands.index(level)]:.3f} at level {level:g} (target {confidence:g})"
    )
    spec = Calibrated(confidence, level=level, levels=levels, calibration=note)
    return LevelCalibration(
        spec,
        level,
        confidence,
        cands,
        tuple(float(c) for c in coverage),
        tuple(float(r / replicates) for r in ratios),
        int(replicates),
        G,
        seed,
    )
