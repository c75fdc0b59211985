"""Ambiguity sets around the embedding: the worst-case expectation the DP backs up.

- :mod:`~kdrc.ambiguity.base`: the protocol (:class:`AmbiguitySet`,
  :class:`BoundAmbiguity`, :class:`WorstCase`, :class:`Bound`) and the registry;
- :mod:`~kdrc.ambiguity.nominal`, :mod:`~kdrc.ambiguity.mmd_ball`,
  :mod:`~kdrc.ambiguity.mmd_support`, :mod:`~kdrc.ambiguity.moment`,
  :mod:`~kdrc.ambiguity.calibrated`:
  the sets;
- :mod:`~kdrc.ambiguity.calibration`: the bootstrap radius (``radii = "auto"``).
"""

from kdrc.ambiguity.base import (
    AMBIGUITY_SETS,
    AmbiguitySet,
    Bound,
    BoundAmbiguity,
    WorstCase,
    register,
)
from kdrc.ambiguity.calibration import RadiusCalibration, bootstrap_radius

# isort: off
# the registry lists the sets in this order (problem-file messages name them so)
from kdrc.ambiguity.nominal import Nominal
from kdrc.ambiguity.mmd_ball import MMDBall
from kdrc.ambiguity.mmd_support import MMDSupport
from kdrc.ambiguity.moment import Moment
from kdrc.ambiguity.calibrated import Calibrated
# isort: on

__all__ = [
    "AMBIGUITY_SETS",
    "AmbiguitySet",
    "Bound",
    "BoundAmbiguity",
    "Calibrated",
    "MMDBall",
    "MMDSupport",
    "Moment",
    "Nominal",
    "RadiusCalibration",
    "WorstCase",
    "bootstrap_radius",
    "register",
]
