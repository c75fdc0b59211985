"""The paper-size TCL workload shared by the DP benchmarks (bench_moment, bench_mmd_support).

``m`` TCL transitions from states uniform on the safe set, and one method of
``kdrc reproduce tcl`` (``kdrc.experiments.tcl.tcl_methods``), its problem document
optionally changed, parsed and built through the library's normal path
(``Config.build_*``); the embedding is fitted and the fit timed.
"""

from __future__ import annotations

import time
from pathlib import Path

from kdrc.config import parse_config
from kdrc.experiments.tcl import tcl_methods, tcl_transitions
from kdrc.reference.systems import TCL


def tcl_workload(samples: int, seed: int, method: str, base_dir: Path, **changes):
    """(problem, ambiguity, output points, fitted embedding, fit seconds).

    ``changes`` replace whole sections of the method's document (``ambiguity=``,
    ``embedding=``, ``problem=``), each given as a function of the old section.
    """
    tr = tcl_transitions(TCL(), samples, seed)
    _, doc = tcl_methods("tcl.csv")[method]
    for section, change in changes.items():
        doc = {**doc, section: change(doc.get(section, {}))}
    cfg = parse_config(doc, base_dir=base_dir, source=f"{method}.toml")
    problem, amb, points = cfg.build_problem(), cfg.build_ambiguity(), cfg.grid()
    cme = cfg.build_embedding(tr)
    t0 = time.perf_counter()
    cme.fit(tr)
    return problem, amb, points, cme, time.perf_counter() - t0
